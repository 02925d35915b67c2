"""The estimator protocol and registry: ``load_estimator(name, **options)``, and what a name means.

This module is the one place that decides what an estimator name implies: ``auto``
(``resolve_estimator``), which command-line options it takes (``estimator_options``),
whether it needs a GPU (``needs_gpu``) and how it is set up in a one-core Dask worker
(``worker_options``).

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


def resolve_estimator(name: str) -> str:
    """``auto`` -> neuflow where a GPU and the default weights are present, else dis; other names as given."""
    if name != "auto":
        return name
    import torch

    from sofdata.flow.neuflow.checkpoint import default_weights_path

    if torch.cuda.is_available() and default_weights_path().is_file():
        return "neuflow"
    return "dis"


def estimator_options(estimator: str, preset: str | None = None, weights: Any = None, device: str = "auto",
                      precision: str = "fp32", channels_last: bool = False,
                      backend: str | None = None) -> dict[str, Any]:
    """The options of ``estimator`` out of the user-facing ones (those left unset are dropped)."""
    if estimator == "dis":
        options: dict[str, Any] = {"preset": preset or "medium"}
    elif estimator == "neuflow":
        options = {"weights": str(weights) if weights else None, "device": device, "precision": precision,
                   "channels_last": channels_last or None, "backend": backend}
    else:
        options = {}
    return {k: v for k, v in options.items() if v is not None}


def needs_gpu(estimator: str, options: dict[str, Any]) -> bool:
    """Does this estimator, so configured, run on a GPU (one per Dask worker)?"""
    return estimator == "neuflow" and str(options.get("device", "auto")) != "cpu"


def worker_options(estimator: str, options: dict[str, Any]) -> dict[str, Any]:
    """The options for a Dask worker process, which has one core: no thread pool of its own."""
    options = dict(options)
    if estimator in ("dis", "farneback"):
        options["threads"] = 1
    return options


def check_pair(frames_a: np.ndarray, frames_b: np.ndarray) -> None:
    if frames_a.shape != frames_b.shape or frames_a.ndim != 4 or frames_a.shape[-1] != 3:
        raise ConfigError(
            f"flow inputs must be two (B,H,W,3) uint8 arrays of one shape, got {frames_a.shape} and {frames_b.shape}"
        )
