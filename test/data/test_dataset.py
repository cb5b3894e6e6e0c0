"""Training dataset folders written by `make-scene --dataset`: images, poses and the SDF grid."""

import json
import subprocess
import sys

import numpy as np
import pytest

from jointfusion_ros.data.dataset import read_frame, read_sdf_grid
from jointfusion_ros.data.scenes import generate_scene


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "scene"
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "make-scene", str(out), "--seed", "5",
                        "--frames", "4", "--size", "48", "--dataset", "--sdf-voxel-size", "0.05", "--gt-step", "0.05"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out


def test_frames_round_trip_and_lie_on_the_scene_surface(folder):
    scene = generate_scene(5, n_frames=4)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["dataset"]["gt_sdf"] == "gt_sdf.npz"
    for i in range(4):
        clean, f = read_frame(folder, i)
        assert np.allclose(f.T_W_C, scene.poses[i], atol=1e-8)
        depth, rgb, labels = scene.render(f.K, f.T_W_C, 48, 48)
        assert np.abs(clean - depth).max() <= 0.0005 + 1e-6  # millimetre PNG
        assert np.array_equal(f.labels, labels)
        assert np.array_equal(f.rgb, rgb)
        assert f.depth_m.shape == (48, 48) and not np.array_equal(f.depth_m, clean)  # the noisy copy
    with pytest.raises(FileNotFoundError):
        read_frame(folder, 4)


def test_sdf_grid_matches_the_analytic_distance(folder):
    scene = generate_scene(5, n_frames=4)
    g = read_sdf_grid(folder / "gt_sdf.npz")
    sdf, labels, origin, vs = g["sdf"], g["labels"], g["origin_m"], float(g["voxel_size_m"])
    assert float(g["truncation_m"]) == 0.1 and sdf.dtype == np.float16
    rng = np.random.default_rng(0)
    ijk = np.stack([rng.integers(0, n, 3000) for n in sdf.shape], axis=1)
    pts = origin + vs * ijk
    exact = scene.sdf_clipped(pts, 0.1)
    assert np.abs(sdf[tuple(ijk.T)].astype(np.float64) - exact).max() < 1e-3  # float16 rounding
    band = np.abs(exact) < 0.1
    assert np.mean(labels[tuple(ijk.T)][band] == scene.geometry.label_at(pts[band])) == 1.0
    assert (labels[tuple(ijk.T)][~band] == 0).all()
