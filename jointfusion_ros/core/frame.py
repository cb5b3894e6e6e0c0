"""The input frame and the per-frame result of the mapper."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch


class FrameError(ValueError):
    """A frame failed its shape or value checks."""


def _as_tensor(x: object, dtype: torch.dtype, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach()
    elif isinstance(x, np.ndarray):
        arr = np.ascontiguousarray(x)
        t = torch.from_numpy(arr if arr.flags.writeable else arr.copy())
    else:
        raise FrameError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    return t.to(dtype)


@dataclass(frozen=True)
class Frame:
    """One RGB-D observation with a known pose.

    Attributes:
        depth_m: (H, W) float32 depth in metres along the optical axis; 0, NaN and inf are
            invalid pixels.
        K: (3, 3) float64 pinhole intrinsics; pixel centres at integer coordinates.
        T_W_C: (4, 4) float64 pose mapping optical-frame camera points to world points.
        stamp_ns: stamp in integer nanoseconds.
        rgb: optional (H, W, 3) uint8 RGB image.
        labels: optional (H, W) int64 class ids (0 = unlabeled).
        confidence: optional (H, W) float32 label confidence in [0, 1]; defaults to 1 where
            labels are given.
    """

    depth_m: torch.Tensor
    K: torch.Tensor
    T_W_C: torch.Tensor
    stamp_ns: int = 0
    rgb: torch.Tensor | None = None
    labels: torch.Tensor | None = None
    confidence: torch.Tensor | None = None

    def __post_init__(self) -> None:
        depth = _as_tensor(self.depth_m, torch.float32, "depth_m")
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
            raise FrameError(f"depth_m must have shape (H, W), got {tuple(depth.shape)}")
        height, width = depth.shape
        depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))

        K = _as_tensor(self.K, torch.float64, "K")
        if K.shape != (3, 3):
            raise FrameError(f"K must have shape (3, 3), got {tuple(K.shape)}")
        if not torch.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FrameError("K must be finite with positive focal lengths")
        if K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1 or K[1, 0] != 0:
            raise FrameError("K must be an upper-triangular pinhole matrix with K[2, 2] = 1")

        T = _as_tensor(self.T_W_C, torch.float64, "T_W_C")
        if T.shape != (4, 4):
            raise FrameError(f"T_W_C must have shape (4, 4), got {tuple(T.shape)}")
        if not torch.isfinite(T).all():
            raise FrameError("T_W_C must be finite")
        if not torch.allclose(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
            raise FrameError("T_W_C must have last row [0, 0, 0, 1]")
        R = T[:3, :3]
        if not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-4) or torch.det(R) < 0:
            raise FrameError("T_W_C rotation must be orthonormal with determinant +1")

        rgb = self.rgb
        if rgb is not None:
            rgb = _as_tensor(rgb, torch.uint8, "rgb")
            if rgb.shape != (height, width, 3):
                raise FrameError(f"rgb must have shape ({height}, {width}, 3), got {tuple(rgb.shape)}")

        labels = self.labels
        confidence = self.confidence
        if labels is not None:
            labels = _as_tensor(labels, torch.int64, "labels")
            if labels.shape != (height, width):
                raise FrameError(f"labels must have shape ({height}, {width}), got {tuple(labels.shape)}")
            if (labels < 0).any():
                raise FrameError("labels must be non-negative class ids")
            if confidence is None:
                confidence = torch.ones((height, width), dtype=torch.float32)
        if confidence is not None:
            if labels is None:
                raise FrameError("confidence given without labels")
            confidence = _as_tensor(confidence, torch.float32, "confidence")
            if confidence.shape != (height, width):
                raise FrameError(
                    f"confidence must have shape ({height}, {width}), got {tuple(confidence.shape)}"
                )
            confidence = torch.nan_to_num(confidence, nan=0.0, posinf=1.0, neginf=0.0).clamp(0.0, 1.0)

        object.__setattr__(self, "depth_m", depth)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_W_C", T)
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "confidence", confidence)

    @property
    def height(self) -> int:
        return int(self.depth_m.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth_m.shape[1])

    def with_depth(self, depth_m: torch.Tensor) -> Frame:
        """This frame with another depth image of its shape, without checking the rest again:
        `depth_m` is an (H, W) float32 tensor with 0 at invalid pixels (a filter's output)."""
        if depth_m.shape != self.depth_m.shape or depth_m.dtype != torch.float32:
            raise FrameError(f"depth_m must be float32 of shape {tuple(self.depth_m.shape)}, "
                             f"got {depth_m.dtype} of shape {tuple(depth_m.shape)}")
        frame = copy.copy(self)
        object.__setattr__(frame, "depth_m", depth_m)
        return frame

    def depth_only(self) -> Frame:
        """This frame without colour, labels and confidence (the classic pass of a blend fuses
        geometry only), without checking the rest again."""
        frame = copy.copy(self)
        for name in ("rgb", "labels", "confidence"):
            object.__setattr__(frame, name, None)
        return frame


@dataclass(frozen=True)
class FrameArrays:
    """A frame's raw numpy arrays before any check: what a bag holds and what the
    synchroniser assembles. `to_frame` runs the checks (raising `FrameError`)."""

    stamp_ns: int
    depth_m: np.ndarray
    K: np.ndarray
    T_W_C: np.ndarray
    rgb: np.ndarray | None = None
    labels: np.ndarray | None = None
    confidence: np.ndarray | None = None

    def to_frame(self) -> Frame:
        return Frame(self.depth_m, self.K, self.T_W_C, stamp_ns=self.stamp_ns, rgb=self.rgb, labels=self.labels,
                     confidence=self.confidence)


@dataclass(frozen=True)
class StageTimings:
    """Wall-clock time of each stage of one `Mapper.integrate` call, in milliseconds.

    `blend_ms` is the whole classic pass of a learned-plus-classic blend
    (`IntegratorConfig.classic_blend`), 0 without one; `total_ms` includes it."""

    prepare_ms: float = 0.0
    allocate_ms: float = 0.0
    extract_ms: float = 0.0
    fuse_ms: float = 0.0
    integrate_ms: float = 0.0
    blend_ms: float = 0.0
    total_ms: float = 0.0


@dataclass(frozen=True)
class IntegrationResult:
    """What one `Mapper.integrate` call did.

    Attributes:
        stamp_ns: the frame's stamp.
        n_valid_rays: depth pixels that were used.
        n_blocks_touched: blocks read or written this frame.
        n_blocks_new: blocks allocated this frame.
        n_blocks_evicted: blocks evicted this frame to stay within the memory budget.
        n_blocks_total: blocks allocated after this frame.
        timings: per-stage wall-clock times.
    """

    stamp_ns: int
    n_valid_rays: int
    n_blocks_touched: int
    n_blocks_new: int
    n_blocks_evicted: int
    n_blocks_total: int
    timings: StageTimings

    def with_blend(self, blend: IntegrationResult) -> IntegrationResult:
        """This (learned) frame's result with its classic blend pass `blend` added: the blocks
        touched by the larger pass, new and evicted blocks of both, the total after both, and
        the blend's whole time as `timings.blend_ms`."""
        timings = dataclasses.replace(self.timings, blend_ms=blend.timings.total_ms,
                                      total_ms=self.timings.total_ms + blend.timings.total_ms)
        return dataclasses.replace(self, n_blocks_touched=max(self.n_blocks_touched, blend.n_blocks_touched),
                                   n_blocks_new=self.n_blocks_new + blend.n_blocks_new,
                                   n_blocks_evicted=self.n_blocks_evicted + blend.n_blocks_evicted,
                                   n_blocks_total=blend.n_blocks_total, timings=timings)
