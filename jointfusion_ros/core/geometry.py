"""Camera geometry: back-projection and ray samples, and trilinear corner weights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Rays:
    """Valid depth pixels of one frame as world-frame rays.

    Attributes:
        pixel_index: (N,) int64 flat index `row * W + col` of each valid pixel.
        points_W: (N, 3) float32 measured surface points in the world frame, metres.
        dirs_W: (N, 3) float32 unit ray directions (camera towards the point), world frame.
        origin_W: (3,) float32 camera centre in the world frame, metres.
    """

    pixel_index: torch.Tensor
    points_W: torch.Tensor
    dirs_W: torch.Tensor
    origin_W: torch.Tensor

    @property
    def n(self) -> int:
        return int(self.pixel_index.shape[0])


def rays_from_depth(
    depth_m: torch.Tensor,
    K: torch.Tensor,
    T_W_C: torch.Tensor,
    min_depth_m: float,
    max_depth_m: float,
    device: torch.device | str = "cpu",
) -> Rays:
    """Back-project valid depth pixels to world-frame rays.

    Args:
        depth_m: (H, W) z-depth in metres; 0 is invalid.
        K: (3, 3) intrinsics; pixel centres at integer coordinates (u = col, v = row).
        T_W_C: (4, 4) camera-to-world pose of the optical frame.
        min_depth_m: depths below are invalid.
        max_depth_m: depths above are invalid.
        device: compute device of the result.

    Returns:
        The valid rays.
    """
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {tuple(depth_m.shape)}")
    if K.shape != (3, 3) or T_W_C.shape != (4, 4):
        raise ValueError("K must be (3, 3) and T_W_C (4, 4)")
    depth = depth_m.to(device=device, dtype=torch.float32)
    height, width = depth.shape
    pixel_index = valid_pixel_index(depth, min_depth_m, max_depth_m)
    z = depth.reshape(-1)[pixel_index].to(torch.float64)
    rows = torch.div(pixel_index, width, rounding_mode="floor").to(torch.float64)
    cols = (pixel_index % width).to(torch.float64)
    fx, fy, cx, cy, skew = intrinsics64(K)
    y_c = (rows - cy) / fy * z
    x_c = ((cols - cx) - skew * (rows - cy) / fy) / fx * z
    # sums written out term by term (not a matmul or a norm), the order the ray kernel follows
    n = (x_c * x_c + y_c * y_c + z * z).sqrt().clamp_min(1e-12)
    unit = (x_c / n, y_c / n, z / n)
    T = T_W_C.to(device="cpu", dtype=torch.float64).tolist()
    points_W = torch.stack([T[r][0] * x_c + T[r][1] * y_c + T[r][2] * z + T[r][3] for r in range(3)], dim=1)
    dirs_W = torch.stack([T[r][0] * unit[0] + T[r][1] * unit[1] + T[r][2] * unit[2] for r in range(3)], dim=1)
    return Rays(
        pixel_index=pixel_index,
        points_W=points_W.to(torch.float32),
        dirs_W=dirs_W.to(torch.float32),
        origin_W=torch.tensor([T[r][3] for r in range(3)], dtype=torch.float64, device=device).to(torch.float32),
    )


def valid_pixel_index(depth_m: torch.Tensor, min_depth_m: float, max_depth_m: float) -> torch.Tensor:
    """(N,) int64 flat indices of the (H, W) float32 depth's pixels inside [min, max] metres."""
    valid = (depth_m >= min_depth_m) & (depth_m <= max_depth_m) & torch.isfinite(depth_m)
    return torch.nonzero(valid.reshape(-1), as_tuple=False).squeeze(1)


def intrinsics64(K: torch.Tensor) -> tuple[float, float, float, float, float]:
    """(fx, fy, cx, cy, skew) of (3, 3) intrinsics as Python (float64) numbers."""
    k = K.to(device="cpu", dtype=torch.float64).tolist()
    return k[0][0], k[1][1], k[0][2], k[1][2], k[0][1]


def sample_points_vox(rays: Rays, offsets_vox: torch.Tensor, voxel_size_m: float) -> torch.Tensor:
    """Points along each ray, in voxel units (world / voxel size).

    Args:
        rays: N rays.
        offsets_vox: (T,) signed offsets along the ray in voxels; negative = camera side.
        voxel_size_m: voxel edge length.

    Returns:
        (N, T, 3) float32 sample positions in voxel coordinates (voxel i is centred at i).
    """
    offsets = offsets_vox.to(device=rays.points_W.device, dtype=torch.float32)
    centre = rays.points_W / voxel_size_m
    return centre[:, None, :] + offsets[None, :, None] * rays.dirs_W[:, None, :]


def incidence_cosines(depth_m: torch.Tensor, K: torch.Tensor, rays: Rays, max_rel_jump: float = 0.05,
                      min_cos: float = 0.15) -> torch.Tensor:
    """|cos| of the angle between each ray and the surface normal estimated from the depth image.

    Normals come from central differences of the back-projected points; where a neighbour is
    invalid or the depth jumps by more than `max_rel_jump` (a depth edge), the cosine is 1.

    Args:
        depth_m: (H, W) z-depth in metres, 0 = invalid.
        K: (3, 3) intrinsics.
        rays: the frame's valid rays (their `pixel_index` selects the outputs).
        max_rel_jump: relative depth difference to a neighbour treated as an edge.
        min_cos: lower clamp of the cosine.

    Returns:
        (N,) float32 cosines in [min_cos, 1].
    """
    dev = rays.points_W.device
    z = depth_m.to(dev, torch.float32)
    h, w = z.shape
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    Kf = K.to(dev, torch.float32)
    x = (u - Kf[0, 2]) / Kf[0, 0]
    y = (v - Kf[1, 2]) / Kf[1, 1]
    pts = torch.stack([x * z, y * z, z], dim=-1)
    cos = torch.ones((h, w), device=dev)
    if h >= 3 and w >= 3:
        du = pts[1:-1, 2:] - pts[1:-1, :-2]
        dv = pts[2:, 1:-1] - pts[:-2, 1:-1]
        n = torch.cross(du, dv, dim=-1)
        n = n / torch.linalg.norm(n, dim=-1, keepdim=True).clamp_min(1e-12)
        ray = torch.stack([x, y, torch.ones_like(x)], dim=-1)[1:-1, 1:-1]
        ray = ray / torch.linalg.norm(ray, dim=-1, keepdim=True)
        c = (n * ray).sum(-1).abs()
        zc = z[1:-1, 1:-1]
        neigh = torch.stack([z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]])
        smooth = (neigh > 0).all(0) & ((neigh - zc).abs() <= max_rel_jump * zc.clamp_min(1e-6)).all(0) & (zc > 0)
        cos[1:-1, 1:-1] = torch.where(smooth, c.clamp(min_cos, 1.0), torch.ones_like(c))
    return cos.reshape(-1)[rays.pixel_index]


SUPPORT_MAX_REL_DIFF = 0.03  # the support filter's neighbour tolerance, relative to the depth


def support_filtered(depth_m: torch.Tensor, min_support: int, max_rel_diff: float = SUPPORT_MAX_REL_DIFF
                     ) -> torch.Tensor:
    """Depth with unsupported pixels removed: a valid pixel stays when at least `min_support` of
    its 8 neighbours are valid and within `max_rel_diff` of its depth (relative). Isolated
    speckles and flying pixels at depth edges have too few such neighbours.

    Args:
        depth_m: (H, W) metres, 0 = invalid.
        min_support: neighbours needed (0 = no filtering, 1..8).

    Returns:
        (H, W) float32 depth, 0 where removed.
    """
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {tuple(depth_m.shape)}")
    if min_support <= 0:
        return depth_m
    d = depth_m.to(torch.float32)
    pad = torch.nn.functional.pad(d[None, None], (1, 1, 1, 1))[0, 0]
    h, w = d.shape
    support = torch.zeros((h, w), dtype=torch.int32, device=d.device)
    tol = max_rel_diff * d
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy == 1 and dx == 1:
                continue
            n = pad[dy:dy + h, dx:dx + w]
            support += ((n > 0) & ((n - d).abs() <= tol)).to(torch.int32)
    return torch.where((d > 0) & (support >= min_support), d, torch.zeros_like(d))


def downsample_factor(width: int, max_width: int) -> int:
    """The smallest integer factor that brings `width` to at most `max_width` pixels (1 when
    `max_width` is 0 or the image is already small enough)."""
    if max_width <= 0 or width <= max_width:
        return 1
    return -(-width // max_width)


def downsample_pixels(depth_m: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-valid downsampling: each f x f cell takes the valid pixel nearest its centre pixel
    (row and column `f // 2` of the cell), 0 where the cell has none; a remainder of rows or
    columns is dropped.

    Args:
        depth_m: (H, W) metres, 0 = invalid.
        factor: f >= 1.

    Returns:
        depth: (H // f, W // f) float32, and index: (H // f, W // f) int64 flat index
        `row * W + col` of the chosen pixel in the full image (for colour and labels).
    """
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {tuple(depth_m.shape)}")
    h, w = depth_m.shape
    hs, ws = h // factor, w // factor
    dev = depth_m.device
    c = factor // 2
    offsets = sorted(((dy, dx) for dy in range(factor) for dx in range(factor)),
                     key=lambda o: ((o[0] - c) ** 2 + (o[1] - c) ** 2, o))
    rows = torch.arange(hs, device=dev)[:, None] * factor
    cols = torch.arange(ws, device=dev)[None, :] * factor
    out = torch.zeros((hs, ws), dtype=torch.float32, device=dev)
    index = ((rows + c) * w + cols + c).expand(hs, ws).clone()
    for dy, dx in offsets:
        cand_index = (rows + dy) * w + cols + dx
        cand = depth_m.reshape(-1)[cand_index]
        take = (out == 0) & (cand > 0)
        out = torch.where(take, cand, out)
        index = torch.where(take, cand_index, index)
    return out, index


def resized_intrinsics(K: torch.Tensor | np.ndarray, size_hw: tuple[int, int], new_size_hw: tuple[int, int]
                       ) -> torch.Tensor | np.ndarray:
    """(3, 3) intrinsics of an image of `size_hw` (H, W) resized (interpolated, not subsampled:
    see `downsampled_intrinsics`) to `new_size_hw`: focal lengths and skew scale with the image,
    and pixel centres stay pixel centres (c' = (c + 0.5) s - 0.5). A tensor gives a tensor, an
    array a float64 array."""
    sy, sx = new_size_hw[0] / size_hw[0], new_size_hw[1] / size_hw[1]
    out = K[:3, :3].clone() if isinstance(K, torch.Tensor) else np.array(K[:3, :3], dtype=np.float64)
    out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out


def downsampled_intrinsics(K: torch.Tensor, factor: int) -> torch.Tensor:
    """K of an image downsampled by `downsample_pixels`: pixel u' stands for u = f u' + f // 2."""
    c = float(factor // 2)
    Ks = K.clone().to(torch.float64)
    Ks[0, 0], Ks[1, 1], Ks[0, 1] = K[0, 0] / factor, K[1, 1] / factor, K[0, 1] / factor
    Ks[0, 2], Ks[1, 2] = (K[0, 2] - c) / factor, (K[1, 2] - c) / factor
    return Ks
