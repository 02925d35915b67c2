"""Ingest readers: one module per input format, all yielding ``EpisodeRecord``.

Importing this package registers the built-in readers.
"""

from sofdata.sources import bridge, lerobot, libero, libero_sim, mcap, metaworld, rlds, robosuite_sim, rosbag, video  # noqa: F401, I001
from sofdata.sources.base import EpisodeFailure, EpisodeRecord, Unit, available_sources, get_source

__all__ = ["EpisodeFailure", "EpisodeRecord", "Unit", "available_sources", "get_source"]
