"""sofdata: optical-flow and skill-token datasets from action-free robot videos.

The public API mirrors the CLI: ``open_store`` / ``create_store`` for the episode
store, ``sofdata.flow.load_estimator`` for flow estimators, and one function per
stage in the stage subpackages.
"""

from sofdata.errors import SofdataError
from sofdata.store import Episode, Store, create_store, open_store

__version__ = "0.1.0"

__all__ = ["Episode", "SofdataError", "Store", "create_store", "open_store", "__version__"]
