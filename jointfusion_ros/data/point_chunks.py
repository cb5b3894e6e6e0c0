"""Points near a sphere, looked for only in the chunks of points whose bounding box is near it.

`IndoorScene.sdf_clipped` (the training target of the fusion nets: the exact TSDF at every ray
sample of a frame) and `IndoorScene.nearest_part` evaluate each part only at the points within
its bounding sphere plus a margin. Finding those points tested every point against every part: P
x N distance tests (about 100 parts x 147 000 ray samples a frame for family B). Here consecutive
points form chunks (ray samples in ray order, so a chunk covers a few neighbouring rays), each with
its axis-aligned bounding box; a part tests only the points of the chunks whose box lies within
the radius. The test on those points is the callers' own expression, so the points found, and
everything computed from them, are the same.
"""

from __future__ import annotations

import numpy as np

from jointfusion_ros.data.ray_bundle import concatenated_ranges

CHUNK_POINTS = 256
_BOX_SLACK = 1e-9  # relative slack of the box test, against rounding (the per-point test decides)


class PointChunks:
    """(N, 3) points in chunks of `chunk` consecutive ones, each with its bounding box."""

    def __init__(self, points: np.ndarray, chunk: int = CHUNK_POINTS) -> None:
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"expected (N, 3) points, got {points.shape}")
        self.points, self.chunk = points, chunk
        n = points.shape[0]
        n_chunks = -(-n // chunk)
        if n == 0:
            self.lo = self.hi = np.zeros((0, 3))
            return
        padded = np.concatenate([points, np.repeat(points[-1:], n_chunks * chunk - n, axis=0)])
        grid = padded.reshape(n_chunks, chunk, 3)
        self.lo, self.hi = grid.min(axis=1), grid.max(axis=1)

    def within(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Ascending indices of the points p with `einsum((p - centre)**2) <= radius ** 2`: what
        `np.nonzero` of that test over all points gives."""
        gap = np.maximum(self.lo - centre, 0.0) + np.maximum(centre - self.hi, 0.0)  # per axis, to the box
        close = np.nonzero(np.einsum("ij,ij->i", gap, gap) <= radius ** 2 * (1.0 + _BOX_SLACK) + 1e-12)[0]
        if close.size == 0:
            return np.zeros(0, np.int64)
        n = self.points.shape[0]
        starts = close * self.chunk
        idx = concatenated_ranges(starts, np.minimum(starts + self.chunk, n) - starts)
        rel = self.points[idx] - centre
        return idx[np.einsum("ij,ij->i", rel, rel) <= radius ** 2]
