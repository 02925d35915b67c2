"""Named presets of the model configs: each a partial dict over the config dataclass's defaults."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any, TypeVar

from sofdata.errors import ConfigError

C = TypeVar("C")


def from_preset(cls: type[C], presets: Mapping[str, dict[str, Any]], name: str, **overrides: Any) -> C:
    """``cls`` built from preset ``name``, then ``overrides`` applied; an unknown name is a ConfigError."""
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(presets)}")
    return replace(cls(**presets[name]), **overrides)
