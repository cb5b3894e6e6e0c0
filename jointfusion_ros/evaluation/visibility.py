"""Which ground-truth surface points a trajectory saw (for recall on the observed surface).

A point counts as seen when at least one frame sees it: it projects inside the image, lies in
front of the camera within the depth range, and is not occluded (its depth along the optical
axis is within `tol_m` of the noise-free rendered depth at its pixel). This is the culling of
the NICE-SLAM Replica protocol (GT faces outside every camera frustum removed) with an occlusion
test added, since frustum culling alone keeps the back of every cupboard.
"""

from __future__ import annotations

import numpy as np


def seen_mask(points_W: np.ndarray, K: np.ndarray, T_W_C: list[np.ndarray], depths: list[np.ndarray],
              max_depth_m: float, tol_m: float = 0.05) -> np.ndarray:
    """(N, 3) world points -> (N,) bool, seen by at least one frame.

    Args:
        points_W: (N, 3) points in the world frame.
        K: (3, 3) intrinsics shared by the frames.
        T_W_C: per frame, the (4, 4) camera-to-world pose.
        depths: per frame, the (H, W) noise-free depth in metres (0 = nothing there).
        max_depth_m: points farther than this along the optical axis are not seen.
        tol_m: largest gap between a point's depth and the rendered depth at its pixel.
    """
    points_W = np.asarray(points_W, np.float64)
    if points_W.ndim != 2 or points_W.shape[1] != 3:
        raise ValueError(f"points_W must be (N, 3), got {points_W.shape}")
    if len(T_W_C) != len(depths):
        raise ValueError(f"{len(T_W_C)} poses but {len(depths)} depth images")
    seen = np.zeros(len(points_W), bool)
    for T, depth in zip(T_W_C, depths):
        h, w = depth.shape
        T_C_W = np.linalg.inv(T)
        p = points_W @ T_C_W[:3, :3].T + T_C_W[:3, 3]
        z = p[:, 2]
        front = (z > 1e-6) & (z <= max_depth_m)
        u = np.full(len(z), -1, np.int64)
        v = np.full(len(z), -1, np.int64)
        u[front] = np.rint(K[0, 0] * p[front, 0] / z[front] + K[0, 2]).astype(np.int64)
        v[front] = np.rint(K[1, 1] * p[front, 1] / z[front] + K[1, 2]).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(inside)[0]
        d = depth[v[idx], u[idx]]
        seen[idx[(d > 0) & (np.abs(z[idx] - d) <= tol_m)]] = True
    return seen
