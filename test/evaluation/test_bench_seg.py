"""`jointfusion bench seg` and the shipped segmentation weights."""

import json
import subprocess
import sys

import pytest
import torch

from jointfusion_ros.models.seg_checkpoint import load_seg_net, seg_focal_px, shipped_seg_weights
from jointfusion_ros.models.segmentation import SegNet
from jointfusion_ros.training.seg_trainer import SegTrainConfig, evaluate, validation_images


def test_shipped_light_weights_are_trained():
    path = shipped_seg_weights("light")
    assert path.is_file() and path.stat().st_size < 4_000_000
    net = load_seg_net("light")
    assert net.config.size == "light" and net.config.modality == "rgbd" and not net.training
    assert seg_focal_px("light") == pytest.approx(64.0)  # trained on 128x128 renders, 90 degrees
    held_out = validation_images(SegTrainConfig(size=96, net=net.config), per_scene=2)  # test scenes 100-104
    torch.manual_seed(0)
    _, untrained = evaluate(SegNet(net.config).eval(), held_out)
    ious, trained = evaluate(net, held_out)
    assert trained > 15.0 and trained > 3 * untrained, (trained, untrained)
    assert ious[1] > 40 and ious[2] > 40  # wall and floor, the big classes


def test_bench_seg_reports_miou_and_fps(tmp_path):
    out = tmp_path / "seg.json"
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", "light",
                        "untrained:light", "--image-sizes", "64", "--per-scene", "1", "--frames", "1", "--out",
                        str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = {row["net"]: row for row in json.loads(out.read_text())}
    assert set(rows) == {"light", "untrained:light"}
    for family in ("a", "b"):  # each family's test scenes scored on their own
        assert 0 < rows["light"]["miou"][f"{family}/64"] <= 100
        assert len(rows["light"]["per_class_iou"][f"{family}/64"]) == 21
    assert rows["light"]["miou"]["a/64"] != rows["light"]["miou"]["b/64"]
    assert rows["untrained:light"]["miou"] == {} and rows["light"]["focal_px"] == pytest.approx(64.0)
    for row in rows.values():
        assert all(row[k] > 0 for k in ("fps_256x256", "fps_640x480", "fps_640x480_full_res"))
    assert "| light | light |" in r.stdout
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", str(tmp_path / "x.st")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not found" in r.stderr and r.stderr.count("\n") == 1


def test_bench_seg_measures_with_and_without_flip_averaging_and_at_several_scales(tmp_path):
    out = tmp_path / "seg.json"
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", "light", "--image-sizes",
                        "64", "--per-scene", "1", "--frames", "1", "--flip", "both", "--families", "a",
                        "--scales", "1", "1,1.5", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = {row["net"]: row for row in json.loads(out.read_text())}
    assert set(rows) == {"light", "light (no flip)", "light (scales 1,1.5)", "light (no flip) (scales 1,1.5)"}
    assert rows["light"]["flip"] is True and rows["light (no flip)"]["flip"] is False
    assert rows["light"]["scales"] == [1.0] and rows["light (scales 1,1.5)"]["scales"] == [1.0, 1.5]
    for row in rows.values():
        assert 0 < row["miou"]["a/64"] <= 100 and row["fps_256x256"] > 0 and "b/64" not in row["miou"]
        assert row["fps_320x240"] > 0
    assert rows["light (scales 1,1.5)"]["miou"]["a/64"] != rows["light"]["miou"]["a/64"]
    assert "fps 320x240" in r.stdout
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", "light", "--scales",
                        "1,x"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "bad --scales" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_bench_seg_with_no_timed_frames_reports_accuracy_only(tmp_path):
    out = tmp_path / "seg.json"
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", "light", "--image-sizes",
                        "64", "--per-scene", "1", "--frames", "0", "--families", "a", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    (row,) = json.loads(out.read_text())
    assert 0 < row["miou"]["a/64"] <= 100 and row["fps_320x240"] is None and row["fps_640x480_full_res"] is None
    assert "| - | - | - |" in r.stdout and "nan" not in r.stdout and "Warning" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "seg", "--nets", "light", "--frames",
                        "-1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--frames must not be negative" in r.stderr and r.stderr.count("\n") == 1, r.stderr
