"""sofdata: optical-flow and skill-token datasets from action-free robot videos.

The public API mirrors the CLI: ``open_store`` / ``create_store`` for the episode
store, ``sofdata.flow.load_estimator`` for flow estimators, and one function per
stage in the stage subpackages.
"""

from sofdata._version import __version__
from sofdata.errors import SofdataError
from sofdata.store import Episode, Store, create_store, open_store

__all__ = ["Episode", "SofdataError", "Store", "create_store", "open_store", "__version__"]
