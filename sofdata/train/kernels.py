"""Which CPU kernels training runs on, pinned so that a run gives the same weights on another machine.

Measured on MT9-cpu's tiny tokenizer (60 steps, seed 0, this 2-core AMD EPYC): two runs with the same
settings give the same weights bit for bit, but each of these alone gives other weights:
one intra-op thread instead of two, ATen's ``DEFAULT`` kernels instead of ``AVX2``, MKL's
``COMPATIBLE`` branch instead of its automatic one, oneDNN capped at SSE4.1. A machine of another CPU
generation (AVX-512, or Intel instead of AMD) picks other kernels by itself, and so trains other
weights from the same data. So sofdata fixes what it can before torch loads its libraries, by
``SOFDATA_KERNELS``:

- ``portable`` (the default): ``ATEN_CPU_CAPABILITY=avx2`` (ATen's vectorised kernels are the AVX2 ones on
  every x86 CPU that has AVX2; an older CPU falls back to its own best) and ``ONEDNN_MAX_CPU_ISA=AVX2``
  (oneDNN's convolutions never use AVX-512 / AMX code). On this CPU (no AVX-512) these are its own
  kernels: the same floats, no cost beyond noise (15 tiny-tokenizer steps, 1 thread, median of 3 on a
  loaded machine: native 2.44 s, ATen pin 2.72 s, oneDNN pin 2.66 s of CPU time);
- ``strict``: also ``MKL_CBWR=COMPATIBLE``, MKL's reproducible branch for Intel and non-Intel CPUs alike
  (its ``AVX2`` branch holds on Intel CPUs only; on AMD it falls back to automatic dispatch, Intel's docs
  say). It costs 1.37x (3.35 s against 2.44 s in the measurement above), so it is not the default;
- ``native``: none of them (each machine's fastest kernels; weights differ between machines).

Training's intra-op threads are fixed per run too (``SOFDATA_TRAIN_THREADS``, or the pipeline's
``threads``) and recorded with it, since the thread count changes float reductions.

A variable the user set is never overwritten. The pins act only when sofdata is imported before torch
(the ``sofdata`` command always is); the record says which kernels a run really used, so two runs are
compared only where their records agree.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import MutableMapping
from typing import Any

MODES = {
    "portable": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
    "strict": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "COMPATIBLE"},
    "native": {},
}
PINNED = MODES["strict"]  # every variable a mode may set
MODE_ENV = "SOFDATA_KERNELS"
THREADS_ENV = "SOFDATA_TRAIN_THREADS"

_state: dict[str, Any] = {}


def pin_kernels() -> bool:
    """Set the kernel variables of ``SOFDATA_KERNELS``'s mode (as defaults); True when they act, i.e. torch
    was not loaded yet. Called once, from ``sofdata/__init__`` (an unknown mode is reported by
    ``check_mode`` when training starts, not at import)."""
    if not _state:
        _state.update(apply_pins(os.environ, torch_loaded="torch" in sys.modules))
    return bool(_state["pinned"])


def apply_pins(environ: MutableMapping[str, str], *, torch_loaded: bool) -> dict[str, Any]:
    """Set the mode's variables in ``environ`` where unset; what was done: ``mode``, ``pinned`` (some
    variable is pinned and acts: torch not loaded yet), ``env`` (the variables as they are now)."""
    mode = environ.get(MODE_ENV, "").strip().lower() or "portable"
    for key, value in MODES.get(mode, {}).items():
        environ.setdefault(key, value)
    return {"mode": mode, "torch_loaded_first": torch_loaded, "pinned": bool(MODES.get(mode)) and not torch_loaded,
            "env": {k: environ.get(k) for k in PINNED}}


def check_mode() -> str:
    """The kernel mode in force; a ConfigError for an unknown ``SOFDATA_KERNELS``."""
    from sofdata.errors import ConfigError

    pin_kernels()
    if _state["mode"] not in MODES:
        raise ConfigError(f"{MODE_ENV}={_state['mode']!r}: expected one of {', '.join(MODES)}")
    return str(_state["mode"])


def training_threads(requested: int | None = None) -> int:
    """Intra-op threads for a training run: ``requested``, else ``SOFDATA_TRAIN_THREADS``, else torch's own
    default (the machine's cores); the loop sets it and the run records it."""
    import torch

    from sofdata.errors import ConfigError

    raw: Any = requested if requested is not None else os.environ.get(THREADS_ENV)
    if raw in (None, ""):
        return torch.get_num_threads()
    try:
        n = int(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"{THREADS_ENV}={raw!r}: expected a whole number of threads >= 1") from None
    if n < 1:
        raise ConfigError(f"training threads must be >= 1, got {n}")
    return n


def kernel_record() -> dict[str, Any]:
    """What decides a training run's floats on this machine: torch and its libraries, the kernels they
    chose, the threads, the CPU. Two runs can give the same weights only where these agree."""
    import torch

    mode = check_mode()
    return {
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "mode": mode,
        "env": dict(_state["env"]),
        "pinned": bool(_state["pinned"]),
        "threads": torch.get_num_threads(),
        "cpu": _cpu_name(),
        "machine": platform.machine(),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
    }


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
