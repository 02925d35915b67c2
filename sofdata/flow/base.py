"""The estimator protocol and registry: ``load_estimator(name, **options)``.

An estimator is called as ``est(frames_a, frames_b)`` on uint8 RGB arrays
(B,H,W,3) and returns forward flow (B,H,W,2) float32 in pixels, channel 0 = x.
``est.record()`` describes it (name, version, parameters, weights hash) and is
stored with every flow it produced.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from sofdata.errors import ConfigError


class Estimator(Protocol):
    name: str
    default_batch: int

    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray: ...

    def record(self) -> dict[str, Any]: ...


_REGISTRY: dict[str, Callable[..., Estimator]] = {}


def register(name: str) -> Callable[[Callable[..., Estimator]], Callable[..., Estimator]]:
    def deco(factory: Callable[..., Estimator]) -> Callable[..., Estimator]:
        _REGISTRY[name] = factory
        return factory

    return deco


# Where each estimator lives; only the requested one is imported (a DIS worker never loads torch).
_MODULES = {"dis": "sofdata.flow.opencv", "farneback": "sofdata.flow.opencv", "neuflow": "sofdata.flow.neuflow"}


def available_estimators() -> list[str]:
    return sorted(set(_MODULES) | set(_REGISTRY))


def load_estimator(name: str, **options: Any) -> Estimator:
    """Build an estimator by name: ``dis``, ``farneback`` or ``neuflow`` (options are per estimator)."""
    if name not in _REGISTRY and name in _MODULES:
        importlib.import_module(_MODULES[name])
    if name not in _REGISTRY:
        raise ConfigError(f"unknown flow estimator {name!r}; available: {', '.join(available_estimators())}")
    options = {k: v for k, v in options.items() if v is not None}
    try:
        return _REGISTRY[name](**options)
    except TypeError as err:
        raise ConfigError(f"estimator {name!r}: {err}") from err


def check_pair(frames_a: np.ndarray, frames_b: np.ndarray) -> None:
    if frames_a.shape != frames_b.shape or frames_a.ndim != 4 or frames_a.shape[-1] != 3:
        raise ConfigError(
            f"flow inputs must be two (B,H,W,3) uint8 arrays of one shape, got {frames_a.shape} and {frames_b.shape}"
        )
