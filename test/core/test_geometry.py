"""Back-projection and the trilinear stencil."""

import numpy as np
import pytest
import torch

from jointfusion_ros.core.geometry import rays_from_depth, sample_points_vox
from jointfusion_ros.core.reference import trilinear_corners
from jointfusion_ros.core.reference import trilinear_reference
from jointfusion_ros.data.analytic import look_at, pinhole


def test_back_projection_reprojects_to_the_pixel():
    K = torch.tensor(pinhole(32, 24, 80.0))
    T = torch.tensor(look_at(np.array([0.3, -0.2, 1.0]), np.array([2.0, 1.0, 0.5])))
    depth = torch.linspace(0.5, 4.0, 32 * 24).reshape(24, 32)
    depth[3, 5] = 0.0  # invalid
    rays = rays_from_depth(depth, K, T, 0.05, 5.0)
    assert rays.n == 32 * 24 - 1
    T_C_W = torch.linalg.inv(T)
    p_C = rays.points_W.double() @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    uv = p_C @ K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    rows, cols = rays.pixel_index // 32, rays.pixel_index % 32
    assert torch.allclose(u, cols.double(), atol=1e-3) and torch.allclose(v, rows.double(), atol=1e-3)
    assert torch.allclose(p_C[:, 2].float(), depth.reshape(-1)[rays.pixel_index], rtol=1e-5)
    assert torch.allclose(torch.linalg.norm(rays.dirs_W, dim=1), torch.ones(rays.n), atol=1e-5)


def test_samples_are_one_voxel_apart_centred_on_the_depth_camera_side_first():
    K = torch.tensor(pinhole(8, 8, 60.0))
    T = torch.eye(4, dtype=torch.float64)
    rays = rays_from_depth(torch.full((8, 8), 2.0), K, T, 0.05, 5.0)
    offsets = torch.arange(-4, 5, dtype=torch.float32)
    pts = sample_points_vox(rays, offsets, 0.01)
    steps = torch.linalg.norm(pts[:, 1:] - pts[:, :-1], dim=-1)
    assert torch.allclose(steps, torch.ones_like(steps), atol=1e-3)
    assert torch.allclose(pts[:, 4] * 0.01, rays.points_W, atol=1e-5)
    dist_cam = torch.linalg.norm(pts * 0.01 - rays.origin_W, dim=-1)
    assert (dist_cam[:, 1:] > dist_cam[:, :-1]).all()


def test_trilinear_reproduces_linear_fields_to_float_precision():
    gen = torch.Generator().manual_seed(0)
    p = torch.rand((1000, 3), generator=gen, dtype=torch.float64) * 40 - 20
    a, c = torch.tensor([0.3, -1.2, 2.5], dtype=torch.float64), 0.7
    corners, w = trilinear_corners(p)
    field = corners.double() @ a + c
    interp = (field * w.double()).sum(-1)
    assert torch.allclose(w.sum(-1), torch.ones(1000, dtype=torch.float32), atol=1e-6)
    assert torch.allclose(interp, p @ a + c, atol=1e-5)


@pytest.mark.parametrize("p", [(3.0, 3.25, -0.5), (3.99, 4.0, 4.01), (-1.75, 0.5, 2.125)])
def test_trilinear_matches_the_reference_and_is_monotone(p):
    corners, w = trilinear_corners(torch.tensor([p], dtype=torch.float64))
    ref = dict(trilinear_reference(p))
    fast = {tuple(c.tolist()): float(x) for c, x in zip(corners[0], w[0])}
    assert fast.keys() == ref.keys()
    for key in ref:
        assert fast[key] == pytest.approx(ref[key], abs=1e-6)
    # the published code's inverted neighbour gives a saw-tooth on f(i) = i; ours is the identity
    xs = torch.linspace(2.0, 5.0, 301, dtype=torch.float64)[:, None].expand(-1, 3).contiguous()
    c, wx = trilinear_corners(xs)
    interp = (c[..., 0].double() * wx.double()).sum(-1)
    assert torch.allclose(interp, xs[:, 0], atol=1e-6)


def test_nearest_valid_downsampling_keeps_the_geometry_of_the_chosen_pixels():
    from jointfusion_ros.core.geometry import downsample_factor, downsample_pixels, downsampled_intrinsics

    assert downsample_factor(320, 0) == 1 and downsample_factor(320, 320) == 1
    assert downsample_factor(320, 160) == 2 and downsample_factor(320, 120) == 3
    gen = torch.Generator().manual_seed(0)
    depth = torch.rand((9, 12), generator=gen) + 1.0
    depth[1, 1] = 0.0  # the centre of cell (0, 0) is invalid: its nearest valid neighbour is taken
    depth[3:6, 3:6] = 0.0  # cell (1, 1) has no valid pixel at all
    small, index = downsample_pixels(depth, 3)
    assert small.shape == (3, 4) and float(small[1, 1]) == 0.0
    assert float(small[0, 0]) in [float(depth[r, c]) for r, c in ((0, 1), (1, 0), (1, 2), (2, 1))]
    assert float(small[2, 3]) == float(depth[7, 10])  # a valid centre pixel is kept
    assert torch.equal(small.reshape(-1), depth.reshape(-1)[index.reshape(-1)])
    K = torch.tensor([[10.0, 0.0, 5.5], [0.0, 11.0, 4.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    Ks = downsampled_intrinsics(K, 3)
    # a cell's centre pixel back-projects along the same ray in both images
    for r, c in ((0, 0), (2, 3)):
        u, v = 3 * c + 1, 3 * r + 1
        full = torch.linalg.solve(K, torch.tensor([u, v, 1.0], dtype=torch.float64))
        down = torch.linalg.solve(Ks, torch.tensor([c, r, 1.0], dtype=torch.float64))
        assert torch.allclose(full, down)


def test_the_support_filter_removes_speckles_and_flying_pixels_and_keeps_surfaces():
    from jointfusion_ros.core.geometry import support_filtered

    depth = torch.full((12, 16), 2.0)
    depth[:, 8:] = 3.0  # a depth edge between two walls
    depth[:, 8] = 2.5  # flying pixels between them (multipath at the edge)
    depth[4, 3] = 1.2  # an isolated speckle in front of the left wall
    depth[0, 0] = 0.0  # an invalid pixel
    out = support_filtered(depth, 5)
    assert float(out[4, 3]) == 0.0 and bool((out[:, 8] == 0).all())
    # the walls' interiors stay, bit for bit; border pixels have 3 or 5 neighbours
    assert torch.equal(out[2:10, 1:7][depth[2:10, 1:7] == 2.0], depth[2:10, 1:7][depth[2:10, 1:7] == 2.0])
    assert torch.equal(out[1:11, 10:15], depth[1:11, 10:15])
    assert float(out[0, 0]) == 0.0
    assert torch.equal(support_filtered(depth, 0), depth)
