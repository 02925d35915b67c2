"""Scale-out: Dask for per-episode stages, torch DDP for training."""
