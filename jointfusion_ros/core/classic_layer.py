"""The classic layer of a learned-plus-classic blend (`IntegratorConfig.classic_blend` with
`classic_blend_layer: separate`).

Projective classic fusion of every frame runs into a block map of its own, at weight 1, and the
learned map is never written by it: the network keeps reading only its own observations. What
the map gives out (meshes, points, the occupancy grid) is the blend of both, made when read: per
voxel of the learned map's blocks

    v = (w_l v_l + b v_c) / (w_l + b),    w = w_l + b,    b = min(a w_c, cap),

with (v_l, w_l) the learned map's value and weight, (v_c, w_c) the classic layer's, `a` the
share (`classic_blend`, 0.25 by default) and `cap` its cap (`classic_blend_cap`, 1 by default;
0 = none). Voxels only the classic layer holds stay out, as in the post-hoc blend that
`test/benchmarks/learned_classic_blend.py` measures. It costs a second map of values and weights
only (`BlockMap(geometry_only=True)`: 6 bytes a voxel with float16 values, against the learned
map's 13) and the classic pass's time per frame.
"""

from __future__ import annotations

import math

import torch

from jointfusion_ros.core.block_map import BlockMap
from jointfusion_ros.core.config import MapperConfig
from jointfusion_ros.core.frame import Frame, IntegrationResult
from jointfusion_ros.core.fusion import classic_fusion_of
from jointfusion_ros.core.integrator import Integrator


def blend_layers(values: torch.Tensor, weights: torch.Tensor, classic_values: torch.Tensor,
                 classic_weights: torch.Tensor, share: float, cap: float = math.inf
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The blended value and weight of voxels (any matching shapes, float32).

    Args:
        values, weights: the learned map's.
        classic_values, classic_weights: the classic layer's at the same voxels (weight 0 where it
            has none).
        share: `a`, the weight of one classic observation against one learned frame.
        cap: the classic share's weight `a w_c` is at most this.

    Returns:
        (values, weights): `(w_l v_l + a w_c v_c) / (w_l + a w_c)` (the learned value where both
        weights are 0) and `w_l + a w_c`.
    """
    if not (values.shape == weights.shape == classic_values.shape == classic_weights.shape):
        raise ValueError(f"layer shapes differ: {tuple(values.shape)}, {tuple(weights.shape)}, "
                         f"{tuple(classic_values.shape)}, {tuple(classic_weights.shape)}")
    # in place on three temporaries: as fast as the arithmetic (each new tensor of a chunk batch's
    # size costs its page faults; five times slower written as one expression), the same bits
    wc = classic_weights.mul(share).clamp_max_(cap)
    w = weights + wc
    v = weights.mul(values).add_(wc.mul_(classic_values)).div_(w.clamp_min(1e-12))
    return torch.where(w > 0, v, values), w


class ClassicLayer:
    """Projective classic fusion into a block map of its own, blended into the learned map's
    outputs at `share` (see the module docstring).

    Args:
        config: the mapper's configuration (the layer's map has the same voxels, truncation,
            budget and device; its fusion the `classic_*` settings).
        share: `a` of the blend, > 0.
    """

    def __init__(self, config: MapperConfig, share: float) -> None:
        if not share > 0:
            raise ValueError(f"the classic layer's share must be positive, got {share}")
        mcfg, icfg = config.map, config.integrator
        self.share = float(share)
        self.cap = icfg.classic_blend_cap or math.inf  # 0 = none
        self.map = BlockMap(mcfg, geometry_only=True)  # values and weights: 6 bytes a voxel, not 13
        self.map.dirty_min_weight = 0.0  # any change may move the blend: the learned map decides what to mesh
        self.integrator = Integrator(self.map, icfg)
        self.fusion = classic_fusion_of(config, "projective")

    def integrate(self, frame: Frame) -> tuple[IntegrationResult, torch.Tensor]:
        """Fuse the frame's depth (labels and colour are the learned map's business).

        Returns:
            (result, changed): the pass's result and the (M, 3) coordinates of the blocks it
            changed (the learned map's blocks among them must be meshed again).
        """
        result = self.integrator.integrate(frame.depth_only(), self.fusion)
        changed, _ = self.map.take_changed_blocks()
        return result, changed

    def read(self, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The layer's (M, B^3) float32 values and weights of the (M, 3) blocks (+truncation and
        0 for blocks it does not hold), on the compute device."""
        if coords.ndim != 2 or coords.shape[1] != 3:
            raise ValueError(f"block coordinates must be (M, 3), got {tuple(coords.shape)}")
        m = self.map
        dev, nv = m.compute_device, m.config.voxels_per_block
        slots = m.lookup(coords.to(dev, torch.int64))
        values = torch.full((coords.shape[0], nv), m.config.truncation_m, dtype=torch.float32, device=dev)
        weights = torch.zeros((coords.shape[0], nv), dtype=torch.float32, device=dev)
        held = torch.nonzero(slots >= 0, as_tuple=True)[0]
        if held.numel():
            idx = slots[held].to(m.storage_device)
            values[held] = m.values.index_select(0, idx).to(dev, torch.float32)
            weights[held] = m.weights.index_select(0, idx).to(dev, torch.float32)
        return values, weights

    def blend(self, coords: torch.Tensor, values: torch.Tensor, weights: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """`blend_layers` of the learned map's (M, B^3) float32 values and weights of the (M, 3)
        blocks with this layer's."""
        classic_values, classic_weights = self.read(coords)
        return self.blend_voxels(values, weights, classic_values.to(values.device), classic_weights.to(values.device))

    def blend_voxels(self, values: torch.Tensor, weights: torch.Tensor, classic_values: torch.Tensor,
                     classic_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`blend_layers` at this layer's share (voxels already gathered from both)."""
        return blend_layers(values, weights, classic_values, classic_weights, self.share, self.cap)

    def reset(self) -> None:
        """Forget the layer."""
        self.map.reset()
