"""Declarative pipelines: load + validate files, run stages with staleness, the demo."""
