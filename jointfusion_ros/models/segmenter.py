"""Per-frame segmentation for the mapper's adapters (node, replay): label and confidence images."""

from __future__ import annotations

import dataclasses

import torch

from jointfusion_ros.core.frame import Frame
from jointfusion_ros.models.seg_checkpoint import load_seg_net
from jointfusion_ros.models.segmentation import SegNet


class Segmenter:
    """Runs a segmentation network on a frame's colour and depth.

    Args:
        net: the network (eval mode), or None to load `source`.
        source: "light", "full" (shipped weights) or a `.safetensors` path.
        device: where to run it.
    """

    def __init__(self, net: SegNet | None = None, source: str = "light", device: str = "cpu") -> None:
        self.net = net if net is not None else load_seg_net(source, device)
        self.net.eval()
        self.device = device

    @torch.no_grad()
    def segment(self, rgb: torch.Tensor, depth_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W, 3) uint8 and (H, W) metres -> (H, W) int64 labels and (H, W) float32 confidence."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or depth_m.shape != rgb.shape[:2]:
            raise ValueError(f"rgb must be (H, W, 3) and depth (H, W); got {tuple(rgb.shape)}, {tuple(depth_m.shape)}")
        x = rgb.to(self.device).permute(2, 0, 1)[None].float() / 255.0
        d = depth_m.to(self.device)[None, None].float()
        label, conf = self.net.predict(x, d)
        return label[0].cpu(), conf[0].cpu()

    def label_frame(self, frame: Frame) -> Frame:
        """The frame with the network's labels and confidences (unchanged when it has no colour)."""
        if frame.rgb is None:
            return frame
        labels, conf = self.segment(frame.rgb, frame.depth_m)
        return dataclasses.replace(frame, labels=labels, confidence=conf)
