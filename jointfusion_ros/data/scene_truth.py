"""Exact ground truth of generated scenes: the clipped SDF on a grid and the labelled mesh."""

from __future__ import annotations

import math

import numpy as np

from jointfusion_ros.data.scenes import THIN_M, IndoorScene, OrientedBox, bounding_sphere


def sdf_volume(scene: IndoorScene, axes: list[np.ndarray], margin_m: float) -> np.ndarray:
    """The scene's signed distance on the grid `axes` (three increasing 1-D coordinate arrays),
    clipped to [-margin_m, margin_m]: (len(x), len(y), len(z)) float32.

    The same values as `IndoorScene.sdf_clipped` on the grid's points, but each part is evaluated
    only on the sub-grid around its bounding sphere (scenes with hundreds of parts, such as
    family B's filled bookshelves, stay fast).
    """
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    # the room (free space = a union of axis-aligned boxes) and unrotated boxes are separable:
    # per-axis distances broadcast over the grid
    vol = -np.min(np.stack([_grid_box_sdf(axes, np.asarray(lo, float), np.asarray(hi, float))
                            for lo, hi in scene.room.boxes]), axis=0)
    vol = np.clip(vol, -margin_m, margin_m)
    for p in scene.geometry.primitives[1:]:
        c, r = bounding_sphere(p)
        if c is None:
            vol = np.minimum(vol, p.sdf(grid.reshape(-1, 3)).reshape(vol.shape))
            continue
        half = np.full(3, r)
        if isinstance(p, OrientedBox):  # the axis-aligned box around the rotated one (tighter)
            cy, sy = abs(math.cos(p.yaw)), abs(math.sin(p.yaw))
            hx, hy, hz = p.half_extents
            half = np.array([cy * hx + sy * hy, sy * hx + cy * hy, hz])
        sl = tuple(slice(int(np.searchsorted(a, c[i] - half[i] - margin_m)),
                         int(np.searchsorted(a, c[i] + half[i] + margin_m, side="right"))) for i, a in enumerate(axes))
        sub = grid[sl]
        if not sub.size:
            continue
        if isinstance(p, OrientedBox) and p.yaw == 0.0:
            he = np.asarray(p.half_extents, float)
            d = _grid_box_sdf([a[k] for a, k in zip(axes, sl)], np.asarray(p.centre) - he, np.asarray(p.centre) + he)
        else:
            d = p.sdf(sub.reshape(-1, 3)).reshape(sub.shape[:3])
        vol[sl] = np.minimum(vol[sl], d)
    return np.clip(vol, -margin_m, margin_m).astype(np.float32)


def _grid_box_sdf(axes: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to the solid axis-aligned box [lo, hi] on the grid `axes` (exact)."""
    c, h = (lo + hi) / 2, (hi - lo) / 2
    q = [np.abs(a - c[i]) - h[i] for i, a in enumerate(axes)]
    qx, qy, qz = q[0][:, None, None], q[1][None, :, None], q[2][None, None, :]
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)


def scene_gt_mesh(scene: IndoorScene, step_m: float, palette: np.ndarray):  # noqa: ANN201
    """The labelled ground-truth mesh of the room's inside (marching cubes of the exact SDF at
    `step_m`), with a per-vertex thin-part flag (parts thinner than 5 cm) as `confidence`
    (1 = thin, 0 = not). Parts are evaluated only near their bounding spheres."""
    from skimage.measure import marching_cubes

    from jointfusion_ros.core.meshing import Mesh

    lo, hi = scene.room.bounds
    lo, hi = lo - 2 * step_m, hi + 2 * step_m
    axes = [np.arange(lo[i], hi[i] + step_m / 2, step_m) for i in range(3)]
    vol = sdf_volume(scene, axes, 3 * step_m)
    verts, faces, _, _ = marching_cubes(vol, 0.0, spacing=(step_m,) * 3)
    verts = verts + lo
    part = scene.nearest_part(verts, 2 * step_m)
    labels = np.array([p.label for p in scene.geometry.primitives])[part]
    thin = (scene.part_thickness[part] < THIN_M).astype(np.float32)
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), palette[np.clip(labels, 0, len(palette) - 1)],
                labels.astype(np.int64), thin)
