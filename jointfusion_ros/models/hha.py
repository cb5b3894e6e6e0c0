"""Gravity-aware depth encoding for the segmentation network (HHA-style, Gupta et al. 2014).

The mapper knows every frame's pose, so it knows where up is and how high each pixel lies. The
depth encoder's input becomes three channels per pixel:

- depth / `depth_scale_m` (HHA uses disparity; plain depth keeps the first channel equal to the
  depth-only network's input, so a depth-only net warm-starts the encoder with its first layer
  unchanged),
- height above the floor / `depth_scale_m` (world z of the pixel minus the floor's z),
- the cosine of the angle between the surface normal and gravity's up (world +z, REP 103):
  1 on floors and seats, 0 on walls and cabinet fronts, -1 under table tops.

Invalid pixels (depth 0) are 0 in every channel. The floor's height comes from `FloorTracker`,
which needs no ground truth: the lowest up-facing surface seen so far, well below the camera.
"""

from __future__ import annotations

import math

import torch

DEPTH_INPUTS = ("depth", "hha")
UP_FACING_COS = 0.9  # normals within ~26 degrees of up
CAMERA_HEIGHT_PRIOR_M = 1.3  # the floor's assumed depth below the camera before one is seen


def camera_points(depth_m: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(H, W) depth and (3, 3) intrinsics -> (H, W, 3) points in the optical frame."""
    h, w = depth_m.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth_m.dtype, device=depth_m.device),
                          torch.arange(w, dtype=depth_m.dtype, device=depth_m.device), indexing="ij")
    K = K.to(depth_m)
    x = (u - K[0, 2]) / K[0, 0] * depth_m
    y = (v - K[1, 2]) / K[1, 1] * depth_m
    return torch.stack([x, y, depth_m], dim=-1)


def camera_normals(points_C: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) points and (H, W) validity -> (H, W, 3) unit normals facing the camera.

    Central differences over the four neighbours; 0 where a neighbour is invalid or the depth
    jumps by more than 10 % between them (an occlusion edge, whose normal is meaningless).
    """
    p = torch.nn.functional.pad(points_C.permute(2, 0, 1)[None], (1, 1, 1, 1), mode="replicate")[0].permute(1, 2, 0)
    ok = torch.nn.functional.pad(valid[None, None].float(), (1, 1, 1, 1))[0, 0] > 0
    du, dv = p[1:-1, 2:] - p[1:-1, :-2], p[2:, 1:-1] - p[:-2, 1:-1]
    n = torch.cross(dv, du, dim=-1)
    z = points_C[..., 2]
    edge = (du[..., 2].abs() > 0.1 * z) | (dv[..., 2].abs() > 0.1 * z)
    good = valid & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & ~edge
    norm = n.norm(dim=-1, keepdim=True)
    n = n / norm.clamp_min(1e-12)
    facing = (n * points_C).sum(-1, keepdim=True) > 0
    n = torch.where(facing, -n, n)
    return torch.where((good & (norm[..., 0] > 0))[..., None], n, torch.zeros_like(n))


def gravity_geometry(depth_m: torch.Tensor, K: torch.Tensor, T_W_C: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the encoding and the floor tracker need from one depth image, computed once.

    Args:
        depth_m: (H, W) depth in metres, 0 (or not finite) = invalid.
        K: (3, 3) intrinsics of this image.
        T_W_C: (4, 4) pose of the optical frame in a z-up world.

    Returns:
        depth (H, W) float32 with invalid pixels at 0, validity (H, W) bool, world z of each
        pixel (H, W; the camera's z where invalid) and the normal's up-cosine (H, W; 0 where no
        normal).
    """
    if depth_m.ndim != 2 or tuple(K.shape) != (3, 3) or tuple(T_W_C.shape) != (4, 4):
        raise ValueError(f"depth must be (H, W), K (3, 3), T_W_C (4, 4); got {tuple(depth_m.shape)}, "
                         f"{tuple(K.shape)}, {tuple(T_W_C.shape)}")
    d = torch.nan_to_num(depth_m.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0)
    valid = d > 0
    pts = camera_points(d, K.float())
    R = T_W_C[:3, :3].to(d)
    z_W = pts @ R[2] + float(T_W_C[2, 3])
    up = camera_normals(pts, valid) @ R[2]
    return d, valid, z_W, up


def hha_encoding(depth_m: torch.Tensor, valid: torch.Tensor, z_W: torch.Tensor, up: torch.Tensor, floor_z_m: float,
                 depth_scale_m: float = 3.0) -> torch.Tensor:
    """(3, H, W) float32 from `gravity_geometry`'s outputs: depth, height above the floor (both /
    depth_scale_m) and up-cosine, 0 at invalid pixels."""
    out = torch.stack([depth_m / depth_scale_m, (z_W - floor_z_m) / depth_scale_m, up])
    return torch.where(valid[None], out, torch.zeros_like(out))


def hha_from_depth(depth_m: torch.Tensor, K: torch.Tensor, T_W_C: torch.Tensor, floor_z_m: float,
                   depth_scale_m: float = 3.0) -> torch.Tensor:
    """The three-channel gravity-aware encoding of one depth image.

    Args:
        depth_m: (H, W) depth in metres, 0 = invalid.
        K: (3, 3) intrinsics of this image.
        T_W_C: (4, 4) pose of the optical frame in a z-up world.
        floor_z_m: world z of the floor.
        depth_scale_m: normalisation of depth and height.

    Returns:
        (3, H, W) float32: depth, height above the floor (both / depth_scale_m), up-cosine.
    """
    return hha_encoding(*gravity_geometry(depth_m, K, T_W_C), floor_z_m, depth_scale_m)


class FloorTracker:
    """The floor's world z, from what the camera has seen (no ground truth).

    Each frame's estimate is a low percentile of the world z of its up-facing pixels that lie at
    least `min_drop_m` below the camera (a table top 0.75 m high is not lower than the floor
    of the same room, so the minimum over frames settles on the floor). Until a frame shows
    enough floor, the floor is assumed `CAMERA_HEIGHT_PRIOR_M` below the camera.
    """

    def __init__(self, min_drop_m: float = 0.6, min_fraction: float = 0.02) -> None:
        self.min_drop_m, self.min_fraction = min_drop_m, min_fraction
        self.floor_z_m: float | None = None

    def reset(self) -> None:
        self.floor_z_m = None

    def update(self, depth_m: torch.Tensor, K: torch.Tensor, T_W_C: torch.Tensor) -> float:
        """Fold one frame in; returns the floor's z to use for this frame."""
        _, _, z_W, up = gravity_geometry(depth_m, K, T_W_C)
        return self.observe(z_W, up, float(T_W_C[2, 3]))

    def observe(self, z_W: torch.Tensor, up: torch.Tensor, camera_z_m: float) -> float:
        """`update` from `gravity_geometry`'s world z and up-cosine (invalid pixels have up 0)."""
        floor = (up > UP_FACING_COS) & (z_W < camera_z_m - self.min_drop_m)
        if int(floor.sum()) >= max(16, self.min_fraction * z_W.numel()):
            est = float(torch.quantile(z_W[floor], 0.05))
            if math.isfinite(est):
                self.floor_z_m = est if self.floor_z_m is None else min(self.floor_z_m, est)
        return self.floor_z_m if self.floor_z_m is not None else camera_z_m - CAMERA_HEIGHT_PRIOR_M
