"""Slow, obvious reference implementations of extraction and integration (for tests).

Plain Python loops over samples and corners on a dict-of-voxels map; the fast, vectorised
code in `integrator.py` must agree with these.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch

from jointfusion_ros.core import occupancy
from jointfusion_ros.core.block_map import BlockMap

Voxel = tuple[int, int, int]

# The 8 corners of a unit cube, in the order (dx, dy, dz) with dz fastest.
CORNER_OFFSETS = torch.tensor(
    [[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], dtype=torch.int64
)


def trilinear_reference(p: tuple[float, float, float]) -> list[tuple[Voxel, float]]:
    """The 8 (voxel, weight) pairs of the trilinear stencil at `p` (voxel coordinates)."""
    base = [math.floor(c) for c in p]
    frac = [c - b for c, b in zip(p, base)]
    out = []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = 1.0
                for d, f in zip((dx, dy, dz), frac):
                    w *= f if d else 1.0 - f
                out.append(((base[0] + dx, base[1] + dy, base[2] + dz), w))
    return out


def trilinear_corners(points_vox: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The trilinear stencil, vectorised (test-only: the kernels inline it; tests check it against
    `trilinear_reference` and linear fields).

    Args:
        points_vox: (..., 3) positions in voxel coordinates.

    Returns:
        corners: (..., 8, 3) int64 voxel indices, `floor(p) + CORNER_OFFSETS`.
        weights: (..., 8) float32 weights, products of `1 - f` and `f` per axis with
            `f = p - floor(p)`; they sum to 1 and reproduce linear fields exactly.
    """
    if points_vox.shape[-1] != 3:
        raise ValueError(f"points_vox must end in 3, got {tuple(points_vox.shape)}")
    base = torch.floor(points_vox)
    frac = (points_vox - base).to(torch.float32)
    offsets = CORNER_OFFSETS.to(points_vox.device)
    corners = base.to(torch.int64)[..., None, :] + offsets
    w_axis = torch.where(offsets.bool(), frac[..., None, :], 1.0 - frac[..., None, :])
    return corners, w_axis.prod(dim=-1)


class ReferenceMap:
    """A dict-of-voxels TSDF map with the same update rules as the fast path."""

    def __init__(self, voxel_size_m: float, truncation_m: float, max_weight: float) -> None:
        self.voxel_size_m = voxel_size_m
        self.truncation_m = truncation_m
        self.max_weight = max_weight
        self.values: dict[Voxel, float] = {}
        self.weights: dict[Voxel, float] = {}
        self.labels: dict[Voxel, int] = {}
        self.scores: dict[Voxel, float] = {}

    def read(self, p: tuple[float, float, float]) -> tuple[float, float]:
        """Trilinear (value, weight) at `p`; unobserved voxels read (+truncation, 0)."""
        value = weight = 0.0
        for voxel, w in trilinear_reference(p):
            value += w * self.values.get(voxel, self.truncation_m)
            weight += w * self.weights.get(voxel, 0.0)
        return value, weight

    def integrate(
        self,
        points_W: np.ndarray,
        dirs_W: np.ndarray,
        offsets_vox: np.ndarray,
        obs: np.ndarray,
        labels: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
        label_band_vox: float = 2.0,
        label_update: str = "max",
        label_score_max: float = 100.0,
    ) -> None:
        """Integrate N rays: points (N, 3), dirs (N, 3), offsets (T,), observations (N, T)."""
        acc_w: dict[Voxel, float] = defaultdict(float)
        acc_wv: dict[Voxel, float] = defaultdict(float)
        best: dict[Voxel, tuple[float, int]] = {}
        vs = self.voxel_size_m
        for i in range(points_W.shape[0]):
            for k, off in enumerate(offsets_vox):
                p = tuple(float(points_W[i, a] / vs + off * dirs_W[i, a]) for a in range(3))
                for voxel, w in trilinear_reference(p):
                    acc_w[voxel] += w
                    acc_wv[voxel] += w * float(obs[i, k])
                    if labels is not None and confidence is not None and abs(off) <= label_band_vox and w > 1e-3:
                        cand = (float(confidence[i]), -int(labels[i]))
                        if voxel not in best or cand > best[voxel]:
                            best[voxel] = cand
        for voxel, sw in acc_w.items():
            if sw <= 0:
                continue
            W = self.weights.get(voxel, 0.0)
            V = self.values.get(voxel, self.truncation_m)
            self.values[voxel] = (W * V + acc_wv[voxel]) / (W + sw)
            self.weights[voxel] = min(W + sw, self.max_weight)
        for voxel, (score, neg_label) in best.items():
            stored, stored_label = self.scores.get(voxel, 0.0), self.labels.get(voxel, 0)
            if label_update == "vote":
                signed = stored + score if -neg_label == stored_label else stored - score
                self.labels[voxel] = -neg_label if signed < 0 else stored_label
                self.scores[voxel] = min(abs(signed), label_score_max)
                continue
            if score >= stored:
                self.labels[voxel] = -neg_label
            self.scores[voxel] = max(score, stored)


def occupancy_grid_reference(block_map: BlockMap, resolution_m: float, z_min_m: float, z_max_m: float,
                             min_weight: float) -> occupancy.OccupancyGrid2D:
    """`core.occupancy.occupancy_grid` voxel by voxel, in a plain loop over `BlockMap.all_voxels()`
    (slow, for tests): a cell is occupied if one of its band voxels is at or inside a surface,
    free if it has only voxels in front of one, unknown without observed band voxels."""
    vs = block_map.config.voxel_size_m
    vox = block_map.all_voxels()
    xyz = vox.coords.to(torch.float64).cpu().numpy() * vs
    w = vox.weights.cpu().numpy()
    keep = (w > 0) & (w >= min_weight) & (xyz[:, 2] >= z_min_m) & (xyz[:, 2] <= z_max_m)
    if not keep.any():
        return occupancy.OccupancyGrid2D(np.zeros((0, 0), np.int8), (0.0, 0.0), resolution_m, z_min_m, z_max_m)
    state: dict[tuple[int, int], bool] = {}
    for (x, y), value in zip(xyz[keep, :2].tolist(), vox.values.cpu().numpy()[keep].tolist()):
        key = (math.floor(x / resolution_m), math.floor(y / resolution_m))
        state[key] = state.get(key, False) or value <= 0.5 * vs
    lo_x, lo_y = min(k[0] for k in state), min(k[1] for k in state)
    width, height = max(k[0] for k in state) - lo_x + 1, max(k[1] for k in state) - lo_y + 1
    cells = np.full((height, width), occupancy.UNKNOWN, np.int8)
    for (cx, cy), hit in state.items():
        cells[cy - lo_y, cx - lo_x] = occupancy.OCCUPIED if hit else occupancy.FREE
    return occupancy.OccupancyGrid2D(cells, (lo_x * resolution_m, lo_y * resolution_m), resolution_m, z_min_m, z_max_m)
