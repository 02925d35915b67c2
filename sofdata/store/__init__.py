"""The episode store: the only package that knows the Zarr layout (see ``layout``)."""

from sofdata.store.store import Episode, ProductVersion, Store, create_store, is_store, open_store

__all__ = ["Episode", "ProductVersion", "Store", "create_store", "is_store", "open_store"]
