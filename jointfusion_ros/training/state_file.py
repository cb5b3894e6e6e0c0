"""Reading a training run's `state.pt` safely (weights_only) with a one-line error."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch


def load_training_state(path: str | Path, device: str) -> dict:
    """`torch.load(path, weights_only=True)`: tensors and plain containers only, never code.

    Raises:
        ValueError: missing, truncated, or not a state file (including one whose pickle holds
            anything but tensors and plain data, which weights_only refuses).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"training state not found: {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, zipfile.BadZipFile, AttributeError,
            ValueError) as exc:
        first = " ".join(str(exc).split())[:160]
        raise ValueError(f"{path}: not a readable training state, refused ({exc.__class__.__name__}: {first})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise ValueError(f"{path}: not a training state (no 'model' entry)")
    return state
