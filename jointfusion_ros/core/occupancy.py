"""A 2D occupancy grid for planners: the map's voxels in a height band, projected down."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jointfusion_ros.core.block_map import BlockMap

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


def occupancy_grid(block_map: BlockMap, resolution_m: float, z_min_m: float, z_max_m: float,
                   min_weight: float) -> OccupancyGrid2D:
    """Project observed voxels with centres in [z_min_m, z_max_m] onto the xy plane.

    A voxel is occupied when its TSDF value is at most half a voxel (at or inside a surface) and
    free when larger; a cell is occupied if any of its voxels is, free if it has only free
    voxels, unknown otherwise. Only voxels with weight >= `min_weight` count.
    """
    if not resolution_m > 0 or not z_max_m > z_min_m:
        raise ValueError("need resolution_m > 0 and z_max_m > z_min_m")
    cfg = block_map.config
    vs, b = cfg.voxel_size_m, cfg.block_size
    slots = block_map.active_slots()
    coords = block_map.block_coords[slots]
    z_lo = coords[:, 2].to(torch.float64) * b * vs
    in_band = (z_lo <= z_max_m) & (z_lo + (b - 1) * vs >= z_min_m)
    empty = OccupancyGrid2D(np.zeros((0, 0), np.int8), (0.0, 0.0), resolution_m, z_min_m, z_max_m)
    if not bool(in_band.any()):
        return empty
    slots, coords = slots[in_band], coords[in_band]
    dev = block_map.compute_device
    n = slots.shape[0]
    idx = slots.to(block_map.storage_device)
    # per block, reduce each voxel column over the height band first (storage is x-major:
    # local = (lx * b + ly) * b + lz), then place the b x b columns: no per-voxel coordinates
    values = block_map.values.index_select(0, idx).to(dev, torch.float32).reshape(n, b, b, b)
    weights = block_map.weights.index_select(0, idx).to(dev, torch.float32).reshape(n, b, b, b)
    z = (coords[:, 2:3] * b + torch.arange(b, device=dev)[None]).to(torch.float64) * vs  # (n, b) voxel centres
    z_ok = ((z >= z_min_m) & (z <= z_max_m))[:, None, None, :]
    keep = (weights > 0) & (weights >= min_weight) & z_ok
    seen_col = keep.any(dim=3).reshape(-1)  # (n * b * b,) columns
    hit_col = (keep & (values <= 0.5 * vs)).any(dim=3).reshape(-1)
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
