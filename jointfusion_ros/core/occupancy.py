"""A 2D occupancy grid for planners: the map's voxels in a height band, projected down."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from jointfusion_ros.core.block_map import BlockMap

if TYPE_CHECKING:
    from jointfusion_ros.core.classic_layer import ClassicLayer

OCCUPIED = 100
FREE = 0
UNKNOWN = -1


@dataclass(frozen=True)
class OccupancyGrid2D:
    """cells: (rows = y, cols = x) int8 in {-1 unknown, 0 free, 100 occupied};
    cell (r, c) covers x in origin_x + [c, c+1) * resolution, y likewise with r."""

    cells: np.ndarray
    origin_xy_m: tuple[float, float]
    resolution_m: float
    z_min_m: float
    z_max_m: float


@dataclass(frozen=True)
class OccupancySnapshot:
    """Copies of the blocks a height band touches (what `occupancy_grid_from` needs), taken under
    the caller's lock so that the grid itself can be computed without it."""

    coords: torch.Tensor  # (n, 3) int64 block coordinates
    values: torch.Tensor  # (n, b, b, b) x-major like the storage, in its dtype (float32 where blended)
    weights: torch.Tensor  # (n, b, b, b) float32
    voxel_size_m: float
    z_min_m: float
    z_max_m: float


def occupancy_snapshot(block_map: BlockMap, z_min_m: float, z_max_m: float,
                       classic: ClassicLayer | None = None) -> OccupancySnapshot:
    """Copy the blocks that reach into [z_min_m, z_max_m] (fast; the part that reads the map),
    blended with the `classic` layer where one is given (`Mapper.classic_layer`). The values keep
    the storage dtype (float16 by default) unless blended: the copy a caller holds its lock for
    is then half the size, and `occupancy_grid_from` compares them in float32."""
    if not z_max_m > z_min_m:
        raise ValueError(f"need z_max_m > z_min_m, got {z_min_m}..{z_max_m}")
    cfg = block_map.config
    vs, b = cfg.voxel_size_m, cfg.block_size
    slots = block_map.active_slots()
    coords = block_map.block_coords[slots]
    z_lo = coords[:, 2].to(torch.float64) * b * vs
    in_band = (z_lo <= z_max_m) & (z_lo + (b - 1) * vs >= z_min_m)
    slots, coords = slots[in_band], coords[in_band].clone()
    dev, n = block_map.compute_device, int(slots.shape[0])
    idx = slots.to(block_map.storage_device)
    values = block_map.values.index_select(0, idx).to(dev).reshape(n, b, b, b)
    weights = block_map.weights.index_select(0, idx).to(dev, torch.float32).reshape(n, b, b, b)
    if classic is not None:
        values, weights = (t.reshape(n, b, b, b) for t in classic.blend(coords, values.reshape(n, -1).float(),
                                                                         weights.reshape(n, -1)))
    return OccupancySnapshot(coords, values, weights, vs, z_min_m, z_max_m)


def occupancy_grid(block_map: BlockMap, resolution_m: float, z_min_m: float, z_max_m: float,
                   min_weight: float, classic: ClassicLayer | None = None) -> OccupancyGrid2D:
    """Project observed voxels with centres in [z_min_m, z_max_m] onto the xy plane.

    A voxel is occupied when its TSDF value is at most half a voxel (at or inside a surface) and
    free when larger; a cell is occupied if any of its voxels is, free if it has only free
    voxels, unknown otherwise. Only voxels with weight >= `min_weight` count.
    """
    return occupancy_grid_from(occupancy_snapshot(block_map, z_min_m, z_max_m, classic), resolution_m, min_weight)


def occupancy_grid_from(snap: OccupancySnapshot, resolution_m: float, min_weight: float) -> OccupancyGrid2D:
    """The grid of `occupancy_grid` from a snapshot (no access to the map)."""
    if not resolution_m > 0:
        raise ValueError(f"need resolution_m > 0, got {resolution_m}")
    vs, z_min_m, z_max_m = snap.voxel_size_m, snap.z_min_m, snap.z_max_m
    empty = OccupancyGrid2D(np.zeros((0, 0), np.int8), (0.0, 0.0), resolution_m, z_min_m, z_max_m)
    if snap.coords.shape[0] == 0:
        return empty
    coords, values, weights = snap.coords, snap.values, snap.weights
    b, dev = values.shape[1], values.device
    # reduce each voxel column over the height band first (storage is x-major: local =
    # (lx * b + ly) * b + lz), then place the b x b columns: no per-voxel coordinates
    z = (coords[:, 2:3] * b + torch.arange(b, device=dev)[None]).to(torch.float64) * vs  # (n, b) voxel centres
    z_ok = ((z >= z_min_m) & (z <= z_max_m))[:, None, None, :]
    keep = (weights > 0) & (weights >= min_weight) & z_ok
    seen_col = keep.any(dim=3).reshape(-1)  # (n * b * b,) columns
    hit_col = (keep & (values.to(torch.float32) <= 0.5 * vs)).any(dim=3).reshape(-1)
    if not bool(seen_col.any()):
        return empty
    g = torch.arange(b, device=dev)
    col = torch.stack(torch.meshgrid(g, g, indexing="ij"), dim=-1).reshape(-1, 2)  # (b*b, 2) (lx, ly)
    xy_vox = (coords[:, None, :2] * b + col[None]).reshape(-1, 2)[seen_col]
    hit_col = hit_col[seen_col]
    cell = torch.floor(xy_vox.to(torch.float64) * vs / resolution_m).to(torch.int64)
    lo = cell.amin(dim=0)
    dims = (cell.amax(dim=0) - lo + 1).tolist()
    lin = (cell[:, 1] - lo[1]) * dims[0] + (cell[:, 0] - lo[0])
    seen = torch.zeros(dims[0] * dims[1], dtype=torch.bool, device=dev)
    seen[lin] = True
    hit = torch.zeros_like(seen)
    hit[lin[hit_col]] = True
    cells = torch.full((dims[1] * dims[0],), UNKNOWN, dtype=torch.int8, device=dev)
    cells[seen] = FREE
    cells[hit] = OCCUPIED
    origin = (float(lo[0]) * resolution_m, float(lo[1]) * resolution_m)
    return OccupancyGrid2D(cells.reshape(dims[1], dims[0]).cpu().numpy(), origin, resolution_m, z_min_m, z_max_m)
