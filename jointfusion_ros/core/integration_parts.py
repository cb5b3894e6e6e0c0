"""What the eager reference (`eager`) and the kernel path (`integrator`) share: the frame each
fusion mode reads, the projective camera, the network's image inputs, the splat weight scales,
the label keys and rule, and the integration result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jointfusion_ros.core.config import SPLAT_SCALE_MAX, IntegratorConfig
from jointfusion_ros.core.frame import Frame, IntegrationResult, StageTimings
from jointfusion_ros.core.fusion import Fusion, FusionInputs
from jointfusion_ros.core.geometry import (Rays, downsample_factor, downsample_pixels, downsampled_intrinsics,
                                           support_filtered)

SCORE_SCALE = float(1 << 20)
# A corner takes part in the label update when its trilinear weight exceeds this.
LABEL_TOUCH_MIN_WEIGHT = 1e-3


def profile_window(offsets_vox: torch.Tensor) -> tuple[float, float]:
    """(first offset, spacing) of an evenly spaced observation window of at least 2 samples."""
    o = offsets_vox.detach().to("cpu", torch.float64)
    steps = o[1:] - o[:-1] if o.numel() > 1 else o[:0]
    if o.numel() < 2 or not bool(torch.all(steps > 0)) or float(steps.max() - steps.min()) > 1e-6:
        raise ValueError(f"per-voxel integration needs evenly spaced offsets (2 or more), got {o.tolist()}")
    return float(o[0]), float(steps[0])


def profile_centres(rays: Rays, cam: ProjectiveCamera, voxel_size_m: float) -> torch.Tensor:
    """(N, 3) float32 measured points in voxel units relative to the camera's voxel `cam.origin_vox`
    (computed in float64, so precise however far the map is from the world origin)."""
    origin = torch.tensor(cam.origin_vox, dtype=torch.float64, device=rays.points_W.device)
    return (rays.points_W.to(torch.float64) / voxel_size_m - origin).to(torch.float32).contiguous()


@dataclass(frozen=True)
class ProjectiveCamera:
    """A frame's camera for voxel-projective fusion, in the form the kernel takes.

    Voxel centres are taken relative to the camera from integer voxel offsets
    (`voxel - origin_vox`) minus `origin_frac_m`, the camera centre's remainder, so that the
    float32 arithmetic stays precise however far the map is from the world origin.
    """

    origin_vox: tuple[int, int, int]
    origin_frac_m: tuple[float, float, float]
    R_C_W: tuple[tuple[float, float, float], ...]
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float

    @staticmethod
    def from_frame(frame: Frame, voxel_size_m: float) -> "ProjectiveCamera":
        T = frame.T_W_C.to(torch.float64)
        t = T[:3, 3]
        origin = torch.round(t / voxel_size_m)
        frac = t - origin * voxel_size_m
        K = frame.K.to(torch.float64)
        R = T[:3, :3].T
        return ProjectiveCamera(
            origin_vox=tuple(int(c) for c in origin.tolist()),
            origin_frac_m=tuple(float(c) for c in frac.tolist()),
            R_C_W=tuple(tuple(float(c) for c in row) for row in R.tolist()),
            fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), skew=float(K[0, 1]),
        )


def fusion_input(frame: Frame, fusion: Fusion, config: IntegratorConfig) -> Frame:
    """The frame the fusion mode reads: projective fusion its depth support-filtered
    (`IntegratorConfig.classic_min_support`), learned fusion the frame downsampled to
    `IntegratorConfig.fusion_resolution` (nearest-valid depth, colour and labels of the same
    pixels, K scaled); ray-splat classic fusion the frame as it is."""
    if fusion.projective:
        if config.classic_min_support == 0:
            return frame
        return frame.with_depth(support_filtered(frame.depth_m, config.classic_min_support))
    factor = downsample_factor(frame.width, config.fusion_resolution) if fusion.needs_extraction else 1
    if factor == 1:
        return frame
    depth, index = downsample_pixels(frame.depth_m, factor)

    def pick(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t.reshape((-1,) + tuple(t.shape[2:]))[index]

    return Frame(depth, downsampled_intrinsics(frame.K, factor), frame.T_W_C, frame.stamp_ns, rgb=pick(frame.rgb),
                 labels=pick(frame.labels), confidence=pick(frame.confidence))


def integration_result(frame: Frame, n_rays: int, n_rows: int, n_new: int, n_evicted: int, n_total: int,
                       t: tuple[float, ...]) -> IntegrationResult:
    """The result of one integrated frame from its counts and the six stage clock readings."""
    ms = 1000.0
    return IntegrationResult(
        stamp_ns=frame.stamp_ns, n_valid_rays=n_rays, n_blocks_touched=n_rows, n_blocks_new=n_new,
        n_blocks_evicted=n_evicted, n_blocks_total=n_total,
        timings=StageTimings(prepare_ms=(t[1] - t[0]) * ms, allocate_ms=(t[2] - t[1]) * ms,
                             extract_ms=(t[3] - t[2]) * ms, fuse_ms=(t[4] - t[3]) * ms,
                             integrate_ms=(t[5] - t[4]) * ms, total_ms=(t[5] - t[0]) * ms),
    )


def image_inputs(frame: Frame, rays: Rays, values: torch.Tensor, weights: torch.Tensor, truncation_m: float
                 ) -> FusionInputs:
    """The network's image-space inputs from the (N, T) values and weights extracted at the rays'
    samples: +truncation and weight 0 at pixels that are no rays."""
    dev = values.device
    h, wd = frame.height, frame.width
    t = values.shape[1]
    img_values = torch.full((h * wd, t), truncation_m, device=dev)
    img_weights = torch.zeros((h * wd, t), device=dev)
    img_values[rays.pixel_index] = values
    img_weights[rays.pixel_index] = weights
    return inputs_from_images(frame, rays, img_values, img_weights)


def inputs_from_images(frame: Frame, rays: Rays, img_values: torch.Tensor, img_weights: torch.Tensor
                       ) -> FusionInputs:
    """`image_inputs` from the (H * W, T) value and weight images themselves (the kernels'
    extraction writes them in place)."""
    dev = img_values.device
    h, wd = frame.height, frame.width
    t = img_values.shape[1]
    valid = torch.zeros(h * wd, dtype=torch.bool, device=dev)
    valid[rays.pixel_index] = True
    depth = torch.where(valid, frame.depth_m.to(dev).reshape(-1), torch.zeros(1, device=dev))
    return FusionInputs(
        depth_m=depth.reshape(h, wd),
        valid=valid.reshape(h, wd),
        values=img_values.reshape(h, wd, t),
        weights=img_weights.reshape(h, wd, t),
        labels=None if frame.labels is None else frame.labels.to(dev),
        confidence=None if frame.confidence is None else frame.confidence.to(dev),
    )


def splat_scales(frame: Frame, rays: Rays, voxel_size_m: float, splat_weight: str = "density") -> torch.Tensor:
    """(N,) float32 per-ray splat weight scales (`IntegratorConfig.splat_weight`), with f =
    sqrt(fx * fy) and z the ray's depth, at most `SPLAT_SCALE_MAX`: "density" (z / (f * voxel))**2
    per ray; "frame" the one scale (z_med / (f * voxel))**2 of the rays' median depth z_med."""
    if splat_weight not in ("density", "frame"):
        raise ValueError(f"splat_scales: splat_weight 'density' or 'frame', got {splat_weight!r}")
    dev = rays.points_W.device
    z = frame.depth_m.to(dev, torch.float32).reshape(-1)[rays.pixel_index]
    K = frame.K.to(torch.float64)
    f_vox = float(torch.sqrt(K[0, 0] * K[1, 1])) * voxel_size_m
    if splat_weight == "frame":
        scale = min((lower_median(z) / f_vox) ** 2, SPLAT_SCALE_MAX) if z.numel() else 1.0
        return torch.full((rays.n,), scale, dtype=torch.float32, device=dev)
    return ((z / f_vox) ** 2).clamp_max(SPLAT_SCALE_MAX).contiguous()


def ray_scales(frame: Frame, rays: Rays, voxel_size_m: float, splat_weight: str,
               ray_weights: torch.Tensor | None) -> torch.Tensor | None:
    """(N,) float32 factors of each ray's splat weights: `splat_scales` ("density", "frame")
    times the fusion's per-ray `ray_weights` (a learned confidence); None where both are 1
    ("unit" splat weights and no confidences)."""
    scale = splat_scales(frame, rays, voxel_size_m, splat_weight) if splat_weight in ("density", "frame") else None
    if ray_weights is None:
        return scale
    if ray_weights.shape != (rays.n,):
        raise ValueError(f"ray_weights must have shape ({rays.n},), got {tuple(ray_weights.shape)}")
    w = ray_weights.to(rays.points_W.device, torch.float32)
    return w.contiguous() if scale is None else (scale * w).contiguous()


def lower_median(x: torch.Tensor) -> float:
    """`float(x.median())` of a (N,) tensor, N >= 1: the element at sorted position (N - 1) // 2;
    on the CPU through numpy's selection (0.2 against 1.9 ms for 77k values)."""
    if x.device.type != "cpu":
        return float(x.median())
    k = (x.numel() - 1) // 2
    return float(np.partition(x.detach().numpy(), k)[k])


def label_keys(labels: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """(N,) int64 keys `round(confidence * 2**20) * 65536 + (65535 - label)`: the larger key is
    the more confident label, and on equal confidence the smaller id."""
    return (confidence * SCORE_SCALE).round().to(torch.int64) * 65536 + (65535 - labels.to(torch.int64))


def apply_label_rule(stored_label: torch.Tensor, stored_score: torch.Tensor, key: torch.Tensor,
                     config: IntegratorConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The voxel label rule (`IntegratorConfig.label_update`) on (M,) stored labels and scores
    and the frame's (M,) best keys; returns the new labels and scores."""
    frame_score = (key >> 16).to(torch.float32) / SCORE_SCALE
    frame_label = 65535 - (key & 0xFFFF)
    if config.label_update == "vote":
        signed = torch.where(frame_label == stored_label, stored_score + frame_score, stored_score - frame_score)
        return (torch.where(signed < 0, frame_label, stored_label),
                signed.abs().clamp_max(config.label_score_max))
    wins = frame_score >= stored_score
    return torch.where(wins, frame_label, stored_label), torch.maximum(stored_score, frame_score)
