"""Segmentation-network weights: safetensors with the architecture in the metadata."""

from __future__ import annotations

from pathlib import Path

import torch

from jointfusion_ros.models.checkpoint import WEIGHTS_DIR, CheckpointError, load_weights_into, \
    read_weights_metadata, write_weights
from jointfusion_ros.models.segmentation import SIZES, SegNet, SegNetConfig

FORMAT = "jointfusion-seg-net/1"


def shipped_seg_weights(size: str) -> Path:
    if size not in SIZES:
        raise CheckpointError(f"no shipped segmentation weights for size {size!r} (one of {', '.join(SIZES)})")
    return WEIGHTS_DIR / f"seg_{size}.safetensors"


def save_seg_net(path: str | Path, net: SegNet, info: dict | None = None) -> None:
    cfg = net.config
    write_weights(path, net, FORMAT, {"size": cfg.size, "modality": cfg.modality, "n_classes": cfg.n_classes,
                                      "depth_scale_m": cfg.depth_scale_m, "depth_input": cfg.depth_input}, info)


def _weights_path(source: str | Path) -> Path:
    """A shipped size name's weights file, or the path as given."""
    return shipped_seg_weights(str(source)) if str(source) in SIZES else Path(source)


def seg_focal_px(source: str | Path) -> float | None:
    """The focal length (pixels) of the images a weights file was trained on, if recorded."""
    path = _weights_path(source)
    _, info = read_weights_metadata(path, FORMAT, "segmentation")
    focal = info.get("focal_px")
    return float(focal) if isinstance(focal, (int, float)) and focal > 0 else None


def load_seg_net(source: str | Path, device: str | torch.device = "cpu") -> SegNet:
    """A segmentation network in eval mode from a weights file or a shipped size name."""
    path = _weights_path(source)
    config, _ = read_weights_metadata(path, FORMAT, "segmentation")
    try:
        cfg = SegNetConfig(**config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad network config in the metadata ({exc})") from None
    net = SegNet(cfg)
    load_weights_into(net, path, f"segmentation {cfg.size}")
    return net.to(device).eval()
