"""Procedural scenes: exact depth and labels, reproducible seeds, sane layouts, make-scene."""

import json
import subprocess
import sys

import numpy as np
import pytest

from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.data.scenes import OrientedBox, generate_scene
from jointfusion_ros.resources import load_label_map

K = pinhole(96, 96, 90.0)


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(seed, n_frames=20) for seed in (0, 1, 2, 3)]


def _backproject(depth, T):
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(np.float64)
    z = depth.astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    return pts @ T[:3, :3].T + T[:3, 3]


def test_rendered_depth_lies_on_the_surface_and_labels_match_the_hit_part(scenes):
    for sc in scenes:
        for T in sc.poses[::7]:
            depth, rgb, labels = sc.render(K, T, 96, 96)
            valid = depth > 0
            assert valid.mean() > 0.99  # a closed room: every ray hits something
            pts = _backproject(depth, T)[valid.reshape(-1)]
            assert np.abs(sc.geometry.sdf(pts)).max() < 1e-4  # float32 depth rounding
            assert np.mean(sc.geometry.label_at(pts) == labels[valid]) > 0.98  # ties only at part seams
            assert rgb.dtype == np.uint8 and rgb.shape == (96, 96, 3)


def test_rooms_vary_and_seeds_reproduce(scenes):
    again = generate_scene(2, n_frames=20)
    assert again.geometry == scenes[2].geometry
    assert all(np.array_equal(a, b) for a, b in zip(again.poses, scenes[2].poses))
    assert len({len(s.room.boxes) for s in scenes}) == 2  # rectangles and L-shapes
    assert len({len(s.geometry.primitives) for s in scenes}) > 1
    labels = set()
    for s in scenes:
        labels |= {p.label for p in s.geometry.primitives}
    assert len(labels) >= 12
    assert any(getattr(p, "thickness", 1.0) < 0.05 for s in scenes for p in s.geometry.primitives)


def test_objects_stand_on_the_floor_do_not_interpenetrate_and_cameras_are_in_free_space(scenes):
    rng = np.random.default_rng(0)
    for sc in scenes:
        eyes = np.array([T[:3, 3] for T in sc.poses])
        assert sc.geometry.sdf(eyes).min() > 0.1
        floor_parts = [p for p in sc.geometry.primitives[2:] if isinstance(p, OrientedBox)
                       and p.centre[2] - p.half_extents[2] < 0.001]
        assert floor_parts and all(abs(p.centre[2] - p.half_extents[2]) < 1e-9 for p in floor_parts)
        # points inside one piece of furniture are not inside a part of another label
        prims = sc.geometry.primitives[2:]
        for p in prims:
            if not isinstance(p, OrientedBox):
                continue
            local = rng.uniform(-1, 1, (50, 3)) * np.asarray(p.half_extents) * 0.8
            c, s = np.cos(p.yaw), np.sin(p.yaw)
            pts = np.asarray(p.centre) + np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                                                   local[:, 2]], 1)
            assert (p.sdf(pts) < 0).all()
            for q in prims:
                if q.label != p.label:
                    assert (q.sdf(pts) > -1e-9).all(), (p, q)


def test_gt_mesh_has_labels_and_thin_parts(scenes):
    mesh = scene_gt_mesh(scenes[0], 0.05, load_label_map().palette())
    assert mesh.n_faces > 5000
    assert np.abs(scenes[0].geometry.sdf(mesh.vertices.astype(np.float64))).max() < 0.05
    assert {1, 2} <= set(np.unique(mesh.labels))
    assert 0 < mesh.confidence.mean() < 0.5  # the thin-part flag marks some vertices


def test_make_scene_writes_a_bag_that_replays(tmp_path):
    cmd = [sys.executable, "-m", "jointfusion_ros.cli"]
    r = subprocess.run(cmd + ["make-scene", str(tmp_path / "s"), "--frames", "8", "--size", "64", "--gt-step", "0.06",
                              "--noise", "kinect"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert manifest["frames"] == 8 and manifest["noise"] == "kinect"
    r = subprocess.run(cmd + ["replay", str(tmp_path / "s" / "bag"), "--out", str(tmp_path / "o"), "--voxel-size",
                              "0.04", "--truncation", "0.12", "--min-weight", "0.2", "--semantics", "topic", "--fusion", "tsdf",
                              "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["frames_processed"] == 8 and metrics["mesh_faces"] > 100
    r = subprocess.run(cmd + ["make-scene", str(tmp_path / "s")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "exists" in r.stderr
    # the same scene with image_transport's compressed topics: PNG is lossless, so the same map
    r = subprocess.run(cmd + ["make-scene", str(tmp_path / "c"), "--frames", "8", "--size", "64", "--gt-step", "0.06",
                              "--noise", "kinect", "--compression", "png"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    from jointfusion_ros.data.bags import COMPRESSED_IMAGE, bag_topics

    types = bag_topics(tmp_path / "c" / "bag")
    assert types["/camera/depth/image_raw/compressedDepth"] == COMPRESSED_IMAGE
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["compression"] == "png"
    r = subprocess.run(cmd + ["replay", str(tmp_path / "c" / "bag"), "--out", str(tmp_path / "oc"), "--voxel-size",
                              "0.04", "--truncation", "0.12", "--min-weight", "0.2", "--semantics", "topic", "--fusion",
                              "tsdf", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "oc" / "mesh.ply").read_bytes() == (tmp_path / "o" / "mesh.ply").read_bytes()


def test_the_floor_is_floor_in_every_wing(scenes):
    for sc in scenes:
        for lo, hi in sc.room.boxes:
            xy = np.random.default_rng(0).uniform(np.array(lo[:2]) + 0.05, np.array(hi[:2]) - 0.05, (200, 2))
            pts = np.concatenate([xy, np.zeros((200, 1))], 1)
            labels = sc.geometry.label_at(pts)
            assert np.mean(labels == 2) > 0.7  # floor, but where furniture stands on it


def test_analytic_normals_agree_with_the_sdf_gradient(scenes):
    from jointfusion_ros.data.scenes import _surface_normals

    agree, total = 0, 0
    for sc in scenes:
        prims = sc.geometry.primitives
        for T in sc.poses[::5]:
            depth, index = sc.geometry.hit(K, T, 96, 96)
            pts, idx = _backproject(depth, T), index.reshape(-1)
            for i in np.unique(idx[idx >= 0]):
                p = pts[idx == i]
                eps = 1e-4
                fd = np.stack([prims[i].sdf(p + eps * e) - prims[i].sdf(p - eps * e) for e in np.eye(3)], 1)
                fd /= np.linalg.norm(fd, axis=1, keepdims=True)
                agree += int((np.einsum("ij,ij->i", fd, _surface_normals(prims[i], p)) > 0.99).sum())
                total += p.shape[0]
    assert agree / total > 0.98  # only pixels on part edges and corners differ


def test_clipped_sdf_equals_the_exact_sdf_clipped(scenes):
    rng = np.random.default_rng(1)
    for sc in scenes:
        lo, hi = sc.room.bounds
        p = rng.uniform(lo - 0.1, hi + 0.1, (20000, 3))
        assert np.abs(sc.sdf_clipped(p, 0.1) - np.clip(sc.geometry.sdf(p), -0.1, 0.1)).max() < 1e-12
