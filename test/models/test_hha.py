"""The gravity-aware depth encoding (HHA-style), the floor tracker and widened weights."""

import numpy as np
import pytest
import torch

from jointfusion_ros.core.frame import Frame
from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.data.scenes import FLOOR, TABLE, WALL, generate_scene
from jointfusion_ros.models.hha import CAMERA_HEIGHT_PRIOR_M, FloorTracker, hha_from_depth
from jointfusion_ros.models.segmentation import SegNet, SegNetConfig, transfer_weights
from jointfusion_ros.core.geometry import resized_intrinsics
from jointfusion_ros.models.segmenter import Segmenter


@pytest.fixture(scope="module")
def views():
    scene = generate_scene(100, n_frames=20)
    K = pinhole(96, 96, 90.0)
    out = []
    for T in scene.poses[::4]:
        depth, rgb, labels = scene.render(K, T, 96, 96)
        out.append((depth, rgb, labels, T))
    return K, out


def _world_z(depth, K, T):
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    return pts @ T[:3, :3].T[:, 2] + T[2, 3]


def test_height_and_up_cosine_match_the_scene(views):
    K, frames = views
    floor_px = wall_px = 0
    for depth, _, labels, T in frames:
        hha = hha_from_depth(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T), 0.0).numpy()
        valid = depth > 0
        assert hha.shape == (3, 96, 96) and np.all(hha[:, ~valid] == 0)
        np.testing.assert_allclose(hha[0][valid], depth[valid] / 3.0, rtol=1e-5)
        np.testing.assert_allclose(hha[1][valid], _world_z(depth, K, T)[valid] / 3.0, atol=1e-4)  # floor at z = 0
        up = hha[2]
        floor = (labels == FLOOR) & (up != 0)
        if floor.sum() > 20:
            assert np.median(up[floor]) > 0.99 and np.mean(up[floor] > 0.9) > 0.9
            assert np.abs(hha[1][floor]).max() < 0.01  # the floor is at height 0
            floor_px += floor.sum()
        # walls (not the ceiling, also labelled wall) are vertical
        wall = (labels == WALL) & (up != 0) & (hha[1] * 3 < 2.0)
        if wall.sum() > 20:
            assert np.median(np.abs(up[wall])) < 0.05
            wall_px += wall.sum()
    assert floor_px > 500 and wall_px > 500


def test_table_tops_face_up_at_table_height():
    scene = generate_scene(11, n_frames=30)  # a scene with a table in view
    K = pinhole(96, 96, 90.0)
    tops = []
    for T in scene.poses:
        depth, _, labels = scene.render(K, T, 96, 96)
        hha = hha_from_depth(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T), 0.0).numpy()
        sel = (labels == TABLE) & (hha[2] > 0.95)
        tops += list(hha[1][sel] * 3.0)
    assert len(tops) > 1000
    assert 0.6 < np.median(tops) < 0.85  # tables are 0.70-0.78 m high in family A


def test_floor_tracker_finds_the_floor_and_resets(views):
    K, frames = views
    tr = FloorTracker()
    T0 = frames[0][3]
    no_floor = np.zeros((96, 96), np.float32)
    assert tr.update(torch.from_numpy(no_floor), torch.from_numpy(K), torch.from_numpy(T0)) == \
        pytest.approx(T0[2, 3] - CAMERA_HEIGHT_PRIOR_M)
    for depth, _, _, T in frames:
        z = tr.update(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T))
    assert abs(z) < 0.02  # the floor is at z = 0
    # the same views shifted by 2 m in z: the tracker follows (it knows nothing of the world's origin)
    tr.reset()
    for depth, _, _, T in frames:
        Ts = T.copy()
        Ts[2, 3] += 2.0
        z = tr.update(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(Ts))
    assert abs(z - 2.0) < 0.02


def test_widened_weights_compute_what_the_depth_only_net_did():
    torch.manual_seed(0)
    src = SegNet(SegNetConfig()).eval()
    dst = SegNet(SegNetConfig(depth_input="hha")).eval()
    transfer_weights(src.state_dict(), dst)
    rgb, depth = torch.rand(2, 3, 48, 48), torch.rand(2, 1, 48, 48) * 3
    hha = torch.cat([depth / 3.0, torch.rand(2, 2, 48, 48)], 1)  # other channels: anything
    with torch.no_grad():
        torch.testing.assert_close(dst(rgb, hha)[0], src(rgb, depth)[0], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="depth \\(B, 3"):
        dst(rgb, depth)
    with pytest.raises(ValueError, match="cannot start"):
        transfer_weights(SegNet(SegNetConfig(size="light", n_classes=5)).state_dict(), dst)


def test_a_gravity_aware_segmenter_needs_and_uses_the_pose(views):
    K, frames = views
    depth, rgb, _, T = frames[0]
    net = SegNet(SegNetConfig(depth_input="hha")).eval()
    seg = Segmenter(net, focal_px=24.0)
    with pytest.raises(ValueError, match="K and T_W_C"):
        seg.segment(torch.from_numpy(rgb), torch.from_numpy(depth), 48.0)
    frame = Frame(depth, K, T, rgb=rgb)
    labelled = seg.label_frame(frame)
    assert labelled.labels.shape == (96, 96) and seg.floor.floor_z_m is not None
    # the floor's height matters: the same images with another floor give other scores
    seg.reset()
    assert seg.floor.floor_z_m is None
    a = seg.segment(torch.from_numpy(rgb), torch.from_numpy(depth), 48.0, torch.from_numpy(K), torch.from_numpy(T))[1]
    seg.floor.floor_z_m = -5.0  # a wrong floor: every pixel 5 m higher
    b = seg.segment(torch.from_numpy(rgb), torch.from_numpy(depth), 48.0, torch.from_numpy(K), torch.from_numpy(T))[1]
    assert not torch.allclose(a, b)


def test_resized_intrinsics_keep_pixel_centres():
    K = torch.tensor([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]], dtype=torch.float64)
    Ks = resized_intrinsics(K, (80, 100), (40, 50))
    assert Ks[0, 0] == 50 and Ks[1, 1] == 50 and Ks[0, 2] == pytest.approx(24.5) and Ks[1, 2] == pytest.approx(19.5)
    Kn = resized_intrinsics(K.numpy(), (80, 100), (40, 50))
    assert isinstance(Kn, np.ndarray) and np.allclose(Kn, Ks.numpy())
