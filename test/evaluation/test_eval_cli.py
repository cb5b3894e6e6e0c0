"""`jointfusion eval`: scores, the upper bound beside the prediction, and the PNG figures."""

import json
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np

from jointfusion_ros.core.export import write_ply
from jointfusion_ros.core.meshing import Mesh
from jointfusion_ros.data import analytic
from jointfusion_ros.resources import load_label_map


def _room_mesh(shift=0.0, relabel=None):
    palette = load_label_map().palette()
    scene = analytic.demo_room()
    m = analytic.ground_truth_mesh(scene, np.array([-1.6, -1.6, -0.1]), np.array([1.6, 1.6, 2.6]), 0.04, palette)
    labels = m.labels.copy() if relabel is None else np.where(m.labels == relabel[0], relabel[1], m.labels)
    v = m.vertices + np.float32(shift / np.sqrt(3)) * np.ones(3, np.float32)  # every face plane moves
    return Mesh(v, m.faces, palette[labels], labels, np.ones(len(v), np.float32))


def test_eval_writes_scores_upper_bound_and_figures(tmp_path):
    write_ply(tmp_path / "gt.ply", _room_mesh())
    write_ply(tmp_path / "pred.ply", _room_mesh(0.02, relabel=(1, 7)))  # walls called doors
    write_ply(tmp_path / "ub.ply", _room_mesh(0.02))
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "eval", "--gt", tmp_path / "gt.ply",
                        tmp_path / "pred.ply", "--upper-bound", tmp_path / "ub.ply", "--samples", "20000",
                        "--out", tmp_path / "s.json", "--figures", tmp_path / "fig"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    p, rec = s["geometry"]["precision"], s["geometry"]["recall"]
    assert p[0] < 40 and p[2] > 99 and rec[2] > 99  # 1.15 cm off along every axis: wrong at 1 cm, right at 5 cm
    ious = s["semantics"]["per_class_iou"]
    ub = s["upper_bound"]["semantics"]["per_class_iou"]
    assert ious["wall"] == 0.0 and ub["wall"] > 95 and ub["floor"] > 95
    assert s["upper_bound"]["semantics"]["miou"] > s["semantics"]["miou"]
    for name in ("iou_per_class.png", "precision_recall.png", "topdown.png"):
        img = mpimg.imread(tmp_path / "fig" / name)
        assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 0.05  # a real picture, not blank


def test_eval_scores_a_point_set_and_refuses_empty_or_broken_predictions(tmp_path):
    """The node's points.ply read as 0 vertices (rc 0, "accuracy inf"); NaN vertices gave a traceback."""
    from jointfusion_ros.cli import main

    gt = _room_mesh()
    write_ply(tmp_path / "gt.ply", gt)
    write_ply(tmp_path / "points.ply", _room_mesh(), with_faces=False)
    assert main(["eval", "--gt", str(tmp_path / "gt.ply"), str(tmp_path / "points.ply"), "--samples", "20000",
                 "--out", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["geometry"]["precision"][0] > 99 and s["semantics"]["miou"] > 95  # the vertices lie on the surface
    empty = Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8),
                 np.zeros(0, np.int64), np.zeros(0, np.float32))
    write_ply(tmp_path / "empty.ply", empty)
    bad = _room_mesh()
    bad.vertices[5] = np.nan
    write_ply(tmp_path / "nan.ply", bad)
    for name, message in (("empty.ply", "the prediction is empty"), ("nan.ply", "1 of")):
        r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "eval", "--gt", tmp_path / "gt.ply",
                            tmp_path / name], capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
