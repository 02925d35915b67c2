"""Scale-out of per-unit stage work on Dask (local processes or a running cluster); knows no stage."""
