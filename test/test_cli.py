"""The `jointfusion` command line: help, demo outputs readable by other tools, one-line errors."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh


def jf(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("cmd", [[], ["demo"], ["replay"], ["play"], ["eval"], ["bench", "integrate"],
                                 ["bench", "accuracy"], ["bench", "seg"], ["make-scene"], ["train-fusion"],
                                 ["train-seg"]])
def test_every_command_has_help(cmd):
    r = jf(*cmd, "--help")
    assert r.returncode == 0 and "usage: jointfusion" in r.stdout


def test_demo_writes_a_mesh_labels_map_metrics_and_report(tmp_path):
    r = jf("demo", "--out", tmp_path, "--frames", "8", "--size", "96")
    assert r.returncode == 0, r.stderr
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert len(mesh.faces) > 1000
    labels = json.loads((tmp_path / "labels.json").read_text())
    assert labels["classes"][0] == {"id": 0, "name": "unlabeled", "color": [0, 0, 0]}
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["frames_processed"] == 8 and metrics["frames_dropped"] == 0
    assert set(metrics["median_stage_ms"]) >= {"extract_ms", "integrate_ms", "total_ms"}
    with np.load(tmp_path / "map.npz", allow_pickle=False) as data:
        assert data["values"].shape[0] == metrics["blocks_allocated"]
    report = (tmp_path / "report.md").read_text()
    assert "Generated room (seed 200" in report and "kinect depth noise" in report
    within = re.search(r"within 1 cm / 2 cm of the surface: ([0-9.]+) % / ([0-9.]+) %", report)
    within_1cm, within_2cm = float(within.group(1)), float(within.group(2))
    labels_ok = float(re.search(r"labels equal to the ground truth: ([0-9.]+) %", report).group(1))
    # the first 8 frames see walls and floor from ~1-3 m; projective fusion (the default) of 8 noisy
    # frames puts 72 % of the vertices within 1 cm and 92 % within one voxel (2 cm)
    assert within_1cm > 65 and within_2cm > 88 and labels_ok > 95
    raw = mesh.metadata["_ply_raw"]["vertex"]["data"]
    assert set(np.unique(raw["label"])) <= set(range(21)) and len(np.unique(raw["label"])) >= 3
    assert (tmp_path / "demo_bag" / "metadata.yaml").is_file()
    # a second run over the same folder works (idempotent)
    assert jf("demo", "--out", tmp_path, "--frames", "4", "--size", "96").returncode == 0
    # too little data for a surface: a clear error, still no traceback
    r = jf("demo", "--out", tmp_path / "tiny", "--frames", "1", "--size", "8")
    assert r.returncode == 2 and "no surface" in r.stderr and r.stderr.count("\n") == 1


def test_bad_input_is_a_one_line_error(tmp_path):
    cases = [
        ("eval", "--gt", tmp_path / "nope.ply", tmp_path / "nope2.ply"),
        ("bench", "integrate", "--sizes", "12by12"),
        ("play", tmp_path / "nobag"),
    ]
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    cases.append(("eval", "--gt", tmp_path / "bad.ply", tmp_path / "bad.ply"))
    for args in cases:
        r = jf(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and "error" in r.stderr, r.stderr


def test_bench_integrate_prints_a_table():
    r = jf("bench", "integrate", "--sizes", "32x24", "--frames", "3", "--warmup", "0", "--voxel-size", "0.04",
           "--min-weight", "0.5", "--truncation", "0.16", "--samples", "3000", "--quiet")
    assert r.returncode == 0, r.stderr
    rows = [line.split("|") for line in r.stdout.splitlines() if line.startswith("| 32x24")]
    assert [row[2].strip() for row in rows] == ["projective", "projective_unfiltered", "projective_rgbd", "ray_splat",
                                                "extract+integrate", "extract+integrate_rgbd", "extract+per_voxel",
                                                "extract+integrate+blend"]
    for row in rows:
        assert float(row[9]) > 0  # total ms
    # only the blend mode runs the classic pass
    assert float(rows[7][8]) > 0 and all(float(row[8]) == 0.0 for row in rows[:7])
    # the learned modes have a network stage (the stand-in's); projective fusion has none
    assert all(float(row[6]) > 0 for row in rows[4:]) and all(float(row[6]) == 0.0 for row in rows[:3])
    # the classic modes' meshes are scored against the scene's ground truth (F@2cm of 4 cm voxels)
    assert all(0.0 < float(row[14]) <= 100.0 for row in rows[:4])
    assert all(row[14].strip() == "-" for row in rows[4:])  # the stand-in's maps are not scored


def test_bench_integrate_peer_open3d_runs_or_says_what_to_install():
    r = jf("bench", "integrate", "--sizes", "32x24", "--frames", "3", "--warmup", "0", "--voxel-size", "0.04",
           "--min-weight", "0.5", "--truncation", "0.16", "--samples", "3000", "--modes", "projective", "--peer",
           "open3d", "--quiet")
    try:
        import open3d  # noqa: F401  (a benchmark-only extra, not in requirements.txt)
    except ImportError:
        assert r.returncode == 2 and "open3d-cpu==0.19.0" in r.stderr and r.stderr.count("\n") == 1, r.stderr
        return
    assert r.returncode == 0, r.stderr
    rows = [line.split("|") for line in r.stdout.splitlines() if line.startswith("| 32x24")]
    assert [row[2].strip() for row in rows] == ["projective", "open3d VoxelBlockGrid"]
    assert float(rows[0][11]) > 0 and 0.0 < float(rows[1][14]) <= 100.0  # speed ratio, Open3D's F@2cm
    # no network stage in projective fusion: both ratios are the same
    assert float(rows[0][12]) == float(rows[0][11]) and float(rows[1][12]) == 1.0
