"""Loading NeuFlow v2 weights from local files: the official ``{'model': sd}`` and ptlflow's ``{'state_dict': sd}``.

Untrusted files are data: ``torch.load(..., weights_only=True)`` only.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from sofdata.errors import ConfigError

DEFAULT_WEIGHTS = "neuflow_mixed.pth"


def weights_dir() -> Path:
    return Path(os.environ.get("SOFDATA_WEIGHTS_DIR", "~/.cache/sofdata/weights")).expanduser()


def default_weights_path() -> Path:
    return weights_dir() / DEFAULT_WEIGHTS


def missing_weights_message(path: Path) -> str:
    return (
        f"NeuFlow v2 weights not found at {path}. Download the official {DEFAULT_WEIGHTS} from the "
        f"NeuFlow_v2 repository (neufieldrobotics/NeuFlow_v2), put it at {default_weights_path()} "
        "(or set SOFDATA_WEIGHTS_DIR), or pass --weights PATH; `--estimator dis` needs no weights."
    )


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint file and return its state_dict with floating tensors cast to fp32."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise ConfigError(missing_weights_message(path))
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for bad files; all mean "not a checkpoint"
        raise ConfigError(f"{path}: not a loadable PyTorch checkpoint ({str(err).splitlines()[0]})") from err
    if isinstance(ckpt, dict) and "model" in ckpt and isinstance(ckpt["model"], dict):
        sd = ckpt["model"]
    elif isinstance(ckpt, dict) and "state_dict" in ckpt and isinstance(ckpt["state_dict"], dict):
        sd = ckpt["state_dict"]
    elif isinstance(ckpt, dict) and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        sd = ckpt
    else:
        raise ConfigError(f"{path}: expected {{'model': state_dict}} or {{'state_dict': ...}}")
    out = {}
    for key, value in sd.items():
        for prefix in ("module.", "model."):
            if key.startswith(prefix):
                key = key[len(prefix):]
        out[key] = value.float() if value.is_floating_point() else value
    return out


def load_model(path: str | Path):
    """A NeuFlowV2 in eval mode with the weights of ``path`` loaded strictly."""
    from sofdata.flow.neuflow.model import NeuFlowV2

    model = NeuFlowV2()
    sd = load_state_dict(path)
    missing, unexpected = set(model.state_dict()) - set(sd), set(sd) - set(model.state_dict())
    if missing or unexpected:
        raise ConfigError(
            f"{path}: not a NeuFlow v2 checkpoint ({len(missing)} missing keys, e.g. "
            f"{sorted(missing)[:2]}; {len(unexpected)} unexpected, e.g. {sorted(unexpected)[:2]})"
        )
    model.load_state_dict(sd, strict=True)
    return model.eval()
