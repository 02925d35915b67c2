"""The simulated MetaWorld environment: used by the MetaWorld data source and the evaluation bench."""
