"""Fusion-network weights: safetensors files with the architecture in their metadata.

The shipped weights live in `jointfusion_ros/models/weights/fusion_<variant>.safetensors` and are
produced by `jointfusion train-fusion` (see the README for the recipe). Loading never unpickles:
safetensors holds only tensors and a JSON header.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import torch

from jointfusion_ros.core.export import atomic_write_bytes
from jointfusion_ros.models.fusion_nets import VARIANTS, FusionNet, FusionNetConfig

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
FORMAT = "jointfusion-fusion-net/1"


class CheckpointError(RuntimeError):
    """A weights file is missing, unreadable or does not fit the network asked for."""


def shipped_weights(variant: str) -> Path:
    """Path of the shipped weights of a variant."""
    if variant not in VARIANTS:
        raise CheckpointError(f"no shipped weights for fusion {variant!r} (one of {', '.join(VARIANTS)})")
    return WEIGHTS_DIR / f"fusion_{variant}.safetensors"


def write_weights(path: str | Path, net: torch.nn.Module, fmt: str, config: dict, info: dict | None) -> None:
    """A module's tensors plus `format`, `config` and `info` JSON metadata, written atomically."""
    from safetensors.torch import save

    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    meta = {"format": fmt, "config": json.dumps(config), "info": json.dumps(info or {})}
    atomic_write_bytes(path, save(state, metadata=meta))


def read_weights_metadata(path: str | Path, fmt: str, what: str) -> tuple[dict, dict]:
    """The `config` and `info` metadata of a weights file of format `fmt`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} weights not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise CheckpointError(f"{path}: not a safetensors file ({' '.join(str(exc).split())})") from None
    if meta.get("format") != fmt:
        raise CheckpointError(f"{path}: not a jointfusion {what}-network file (format {meta.get('format')!r})")
    try:
        return json.loads(meta["config"]), json.loads(meta.get("info", "{}"))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad network config in the metadata ({exc})") from None


def load_weights_into(net: torch.nn.Module, path: Path, what: str) -> None:
    """Load a weights file into `net` (strict), as a `CheckpointError` when it does not fit."""
    from safetensors.torch import load_file

    try:
        net.load_state_dict(load_file(str(path)), strict=True)
    except (RuntimeError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: weights do not fit {what} ({' '.join(str(exc).split())[:200]})") from None


def save_fusion_net(path: str | Path, net: FusionNet, info: dict | None = None) -> None:
    """Write a network's weights and config (plus free-form `info`, e.g. how it was trained)."""
    write_weights(path, net, FORMAT, net.config.to_dict(), info)


def read_metadata(path: str | Path) -> tuple[FusionNetConfig, dict]:
    """The config and training info stored in a weights file."""
    config, info = read_weights_metadata(path, FORMAT, "fusion")
    try:
        return FusionNetConfig(**config), info
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad network config in the metadata ({exc})") from None


_WARNED: set[tuple[str, str, str | None]] = set()
# "frame" is "unit" rescaled by one factor per frame: a net trained with either reads the other's
# weights at the same relative scale within every frame (measured with the shipped nets: docs/measurements.md)
_SAME_SPLAT_WEIGHTS = {"unit": "unit", "frame": "unit"}


def trained_splat_weight(info: dict) -> str:
    """The `splat_weight` a fusion network was trained with (runs before the setting: "unit")."""
    train = info.get("train_config") if isinstance(info, dict) else None
    return str(train.get("splat_weight", "unit")) if isinstance(train, dict) else "unit"


def load_fusion_net(source: str | Path, device: str | torch.device = "cpu", variant: str | None = None,
                    truncation_m: float | None = None, voxel_size_m: float | None = None,
                    splat_weight: str | None = None) -> FusionNet:
    """A network in eval mode from a weights file, or from the shipped weights of a variant name.

    Args:
        source: "v1", "v2", "v3" (the shipped weights) or a path to a `.safetensors` file.
        device: where to put the network.
        variant: when given, the file must hold this variant.
        truncation_m: when given, the network must have been trained for this truncation.
        voxel_size_m: the map's voxel size; a residual network's classic base follows it (its
            learned corrections were trained at the voxel size in its config; a warning says so).
        splat_weight: the map's `splat_weight`; a warning says so where the network was trained
            with another (the weights it reads then grow at another rate than in training);
            "unit" and "frame" count as one (one factor per frame).

    Raises:
        CheckpointError: missing or corrupt file, or a network that does not fit.
    """
    path = shipped_weights(str(source)) if str(source) in VARIANTS else Path(source)
    config, info = read_metadata(path)
    mismatch = (str(path), trained_splat_weight(info), splat_weight)
    same = _SAME_SPLAT_WEIGHTS.get(mismatch[1], mismatch[1]) == _SAME_SPLAT_WEIGHTS.get(splat_weight, splat_weight)
    if splat_weight is not None and not same and mismatch not in _WARNED:
        _WARNED.add(mismatch)  # once per file and setting in a process
        logging.getLogger("jointfusion").warning(
            "%s was trained with splat_weight %s; the map uses %s", path.name, mismatch[1], splat_weight)
    if variant is not None and config.variant != variant:
        raise CheckpointError(f"{path}: holds fusion {config.variant}, not {variant}")
    if truncation_m is not None and abs(config.truncation_m - truncation_m) > 1e-9:
        raise CheckpointError(f"{path}: trained for truncation {config.truncation_m} m, the map uses {truncation_m} m "
                              "(use that truncation, or classic fusion: fusion tsdf)")
    if voxel_size_m is not None and abs(voxel_size_m - config.voxel_size_m) > 1e-9:
        logging.getLogger("jointfusion").warning(
            "%s was trained at %g m voxels; using it at %g m", path.name, config.voxel_size_m, voxel_size_m)
        config = dataclasses.replace(config, voxel_size_m=voxel_size_m)
    net = FusionNet(config)
    load_weights_into(net, path, f"fusion {config.variant}")
    return net.to(device).eval()
