"""Fusion strategies: what TSDF observation each ray sample contributes.

Both strategies share the extraction / integration path (`jointfusion_ros.core.integrator`);
they differ only in the ray window and in how the per-sample observations are made.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Protocol

import torch

from jointfusion_ros.core.config import CLASSIC_MODES, MapperConfig
from jointfusion_ros.core.inference import InferenceCopy


@dataclass(frozen=True)
class FusionInputs:
    """Image-space inputs of a learned fusion network for one frame.

    Attributes:
        depth_m: (H, W) float32 depth, 0 where invalid.
        valid: (H, W) bool, pixels that are rays.
        values: (H, W, T) float32 TSDF values (metres) extracted along each ray; +truncation
            and weight 0 at invalid pixels.
        weights: (H, W, T) float32 extracted weights.
        labels: (H, W) int64 class ids, or None.
        confidence: (H, W) float32 label confidence, or None.
    """

    depth_m: torch.Tensor
    valid: torch.Tensor
    values: torch.Tensor
    weights: torch.Tensor
    labels: torch.Tensor | None = None
    confidence: torch.Tensor | None = None


@dataclass(frozen=True)
class Observations:
    """What a fusion strategy makes of one frame's rays.

    Attributes:
        values: (N, n_integrate) float32 TSDF observations in metres, in ray order.
        ray_weights: (N,) float32 factors of each ray's splat weights (a learned confidence), or
            None: every ray weight 1.
    """

    values: torch.Tensor
    ray_weights: torch.Tensor | None = None


class Fusion(Protocol):
    """What the integrator needs from a fusion strategy."""

    @property
    def offsets_vox(self) -> torch.Tensor:
        """(T,) sample offsets along the ray in voxels, camera side first."""

    @property
    def n_integrate(self) -> int:
        """The first `n_integrate` samples of the window are integrated."""

    @property
    def needs_extraction(self) -> bool:
        """Whether `observations` reads the extracted map values."""

    @property
    def needs_incidence(self) -> bool:
        """Whether `observations` needs the per-ray incidence cosines."""

    @property
    def projective(self) -> bool:
        """Whether the frame is fused voxel-projectively (then `offsets_vox` only bounds the
        band of blocks that are updated, and `observations` is not called)."""

    @property
    def observation_weight(self) -> float:
        """Projective fusion only: the weight of each voxel's observation (1 but for the classic
        share of a blend, `IntegratorConfig.classic_blend`)."""

    def observe(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> Observations:
        """The frame's `Observations`, in ray order of `inputs.valid`."""


class ClassicFusion:
    """Classic TSDF fusion.

    `mode="projective"` (the default, as KinectFusion, Open3D, voxblox and nvblox): every voxel
    of the blocks around the frame's surface band is projected into the depth image and takes
    `min(d(u, v) - z, truncation)`, weight 1 (skipped more than `truncation` behind).
    `mode="ray_splat"` (the paper's TSDF baseline and the learned nets' residual base): the
    clamped signed distance of each ray sample to the measured point, splatted trilinearly.

    The window runs from `front_m` in front of the measured point to `back_m` behind it: the
    ray-splat samples, one voxel apart, and in projective mode the blocks that are updated (every
    block holding a point of the window), so the whole truncation band in front of a surface is
    carved. Projective mode finds those blocks from points `mark_step_vox` apart, both ends
    included: with half a block (the mapper's choice) a block is missed only where a ray's window
    clips less than half a block of it, and a neighbouring ray marks most of those. Measured on
    a 50-frame 320x240 ToF-like scene at 1 cm: 15 points a ray -> 5, 1.3 % fewer blocks, the
    marking kernel 6.5 -> 1.7 ms, F@1cm 66.85 -> 66.86.

    Args:
        distance: ray-splat only: "ray" measures along the ray; "normal" multiplies by the
            incidence cosine from depth-image normals, i.e. measures to the local tangent plane,
            which removes the projective over-estimate at oblique views.
        mode: "projective" or "ray_splat".
        mark_step_vox: projective mode: the spacing of the points that mark the window's blocks.
        observation_weight: projective mode: the weight of each voxel's observation (the classic
            share of a learned-plus-classic blend; 1 for classic fusion on its own).
    """

    def __init__(self, voxel_size_m: float, truncation_m: float, front_m: float, back_m: float,
                 distance: str = "ray", mode: str = "projective", mark_step_vox: int = 1,
                 observation_weight: float = 1.0) -> None:
        if distance not in ("ray", "normal"):
            raise ValueError(f"distance must be 'ray' or 'normal', got {distance!r}")
        if mode not in CLASSIC_MODES:
            raise ValueError(f"mode must be one of {CLASSIC_MODES}, got {mode!r}")
        if not (observation_weight > 0 and math.isfinite(observation_weight)):
            raise ValueError(f"observation_weight must be a positive number, got {observation_weight}")
        if mode != "projective" and observation_weight != 1.0:
            raise ValueError("observation_weight applies to projective mode only")
        self.mode = mode
        self._observation_weight = float(observation_weight)
        n_front = int(round(front_m / voxel_size_m))
        n_back = int(round(back_m / voxel_size_m))
        self._offsets = torch.arange(-n_front, n_back + 1, dtype=torch.float32)
        if mark_step_vox < 1:
            raise ValueError(f"mark_step_vox must be at least 1, got {mark_step_vox}")
        marks = list(range(0, self._offsets.numel(), mark_step_vox))
        if marks[-1] != self._offsets.numel() - 1:
            marks.append(self._offsets.numel() - 1)
        self._marks = self._offsets[marks]
        self._along = -self._offsets * voxel_size_m
        self._truncation_m = truncation_m
        self._obs = self._along.clamp(-truncation_m, truncation_m)
        self.distance = distance

    @property
    def offsets_vox(self) -> torch.Tensor:
        return self._marks if self.projective else self._offsets

    @property
    def n_integrate(self) -> int:
        return int(self.offsets_vox.numel())

    @property
    def needs_extraction(self) -> bool:
        return False

    @property
    def needs_incidence(self) -> bool:
        return self.distance == "normal" and not self.projective

    @property
    def projective(self) -> bool:
        return self.mode == "projective"

    @property
    def observation_weight(self) -> float:
        return self._observation_weight

    def observe(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> Observations:
        return Observations(self.observations(n_rays, inputs, cos_incidence))

    def observations(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> torch.Tensor:
        """(n_rays, n_integrate) observations in metres."""
        if self.distance == "ray":
            return self._obs[None, :].expand(n_rays, -1)
        if cos_incidence is None:
            raise ValueError("normal-corrected distances need incidence cosines")
        along = self._along.to(cos_incidence.device)
        return (along[None, :] * cos_incidence[:, None]).clamp(-self._truncation_m, self._truncation_m)


def classic_fusion_of(config: MapperConfig, mode: str | None = None, observation_weight: float = 1.0
                      ) -> ClassicFusion:
    """The mapper's classic fusion from its `classic_*` settings: `mode` the configured
    `classic_mode` where None, its blocks marked half a block apart (the mapper's choice, see
    `ClassicFusion`), each projective observation of `observation_weight`."""
    icfg, mcfg = config.integrator, config.map
    return ClassicFusion(mcfg.voxel_size_m, mcfg.truncation_m, icfg.classic_front_m, icfg.classic_back_m,
                         icfg.classic_distance, mode or icfg.classic_mode, mark_step_vox=max(1, mcfg.block_size // 2),
                         observation_weight=observation_weight)


class NetworkFusion:
    """Learned fusion: a network maps the image-space inputs to T observations per ray.

    Args:
        net: a module taking `FusionInputs` and returning (H, W, T) observations in metres
            (already `truncation * tanh(.)`).
        n_samples: T, odd; the window is one voxel apart, centred on the depth.
        n_tail: the first `n_tail` samples are integrated.
        precision: torch.float32, or torch.bfloat16 (autocast: the convolutions in bfloat16, 1.7x
            faster on CPUs with AMX or AVX512-BF16; observations differ from float32 by at most
            about 0.5 % of the truncation).
    """

    def __init__(self, net: torch.nn.Module, n_samples: int, n_tail: int, precision: torch.dtype = torch.float32) -> None:
        if precision not in (torch.float32, torch.bfloat16):
            raise ValueError(f"precision must be torch.float32 or torch.bfloat16, got {precision}")
        half = n_samples // 2
        self.net = net
        self._fast_net = InferenceCopy(net)  # see `observe`
        self.precision = precision
        self._offsets = torch.arange(-half, half + 1, dtype=torch.float32)
        self._n_tail = n_tail

    @property
    def offsets_vox(self) -> torch.Tensor:
        return self._offsets

    @property
    def n_integrate(self) -> int:
        return self._n_tail

    @property
    def needs_extraction(self) -> bool:
        return True

    @property
    def needs_incidence(self) -> bool:
        return False

    @property
    def projective(self) -> bool:
        return False

    @property
    def observation_weight(self) -> float:
        return 1.0

    def observations(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> torch.Tensor:
        """(n_rays, n_integrate) observations in metres (`observe` without the confidences)."""
        return self.observe(n_rays, inputs, cos_incidence).values

    def observe(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> Observations:
        if inputs is None:
            raise ValueError("network fusion needs extracted inputs")
        cuda = inputs.depth_m.is_cuda
        # the inference copy (`inference.InferenceCopy`: channels-last weights, 2-3x over the plain
        # net on the CPU, batch norms folded, a few percent more); the plain net with oneDNN off
        net = self._fast_net.for_device(cuda)
        autocast = (torch.autocast("cuda" if cuda else "cpu", dtype=torch.bfloat16)
                    if self.precision == torch.bfloat16 else contextlib.nullcontext())
        with torch.no_grad(), autocast:
            # a net with a confidence head (`FusionNet.forward_confidence`) also weighs its rays
            out, conf = net.forward_confidence(inputs) if hasattr(net, "forward_confidence") else (net(inputs), None)
        expected = tuple(inputs.values.shape)
        if tuple(out.shape) != expected:
            raise ValueError(f"fusion network returned shape {tuple(out.shape)}, expected {expected}")
        if conf is not None and tuple(conf.shape) != expected[:2]:
            raise ValueError(f"fusion network returned confidences of shape {tuple(conf.shape)}, "
                             f"expected {expected[:2]}")
        obs = out[inputs.valid][:, : self._n_tail]
        if obs.shape[0] != n_rays:
            raise ValueError("fusion network output does not match the number of rays")
        weights = None if conf is None else conf[inputs.valid].to(torch.float32).contiguous()
        return Observations(obs.to(torch.float32), weights)


class ProjectiveSdfNet(torch.nn.Module):
    """A parameter-free stand-in for a fusion network: the clamped along-ray distance.

    Runs the learned-fusion path (extraction, image-space inputs, T outputs per ray) with the
    classic observation; used to time extraction and to test the path against classic fusion.
    """

    def __init__(self, n_samples: int, voxel_size_m: float, truncation_m: float) -> None:
        super().__init__()
        half = n_samples // 2
        obs = (-torch.arange(-half, half + 1, dtype=torch.float32) * voxel_size_m).clamp(-truncation_m, truncation_m)
        self.register_buffer("obs", obs)

    def forward(self, inputs: FusionInputs) -> torch.Tensor:
        """(H, W, T) observations."""
        return self.obs.expand(inputs.values.shape).clone()
