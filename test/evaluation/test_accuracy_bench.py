"""`jointfusion bench accuracy` end to end on one tiny scene: table, JSON and the sweep figure."""

import dataclasses
import json
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest

from jointfusion_ros.evaluation.accuracy_bench import BenchSettings, Method, render_frames


def test_method_strings():
    assert Method.parse("tsdf") == Method("tsdf")
    assert Method.parse("v1+gt@/w.safetensors") == Method("v1", "gt", "/w.safetensors")
    assert Method.parse("v3+net") == Method("v3", "net")
    assert Method.parse("v3+net").label == "v3 + predicted semantics"
    assert Method.parse("tsdf+net/vote") == Method("tsdf", "net", None, "vote")
    assert Method.parse("tsdf+net/vote").label == "tsdf + predicted semantics (vote rule)"
    assert Method.parse("v1+gt/max@/w.safetensors") == Method("v1", "gt", "/w.safetensors")
    assert Method.parse("splat").label == "tsdf ray_splat" and Method.parse("splat+gt") == Method("splat", "gt")
    assert Method.parse("open3d").label == "open3d VoxelBlockGrid"
    assert Method.parse("v1+net:density@/w.safetensors") == Method("v1", "net", "/w.safetensors", "max", "density")
    assert Method.parse("v1+net:density").label == "v1 + predicted semantics (density splat weights)"
    assert Method.parse("splat:frame") == Method("splat")  # the default splat weights
    assert Method.parse("v1+net:unit").label == "v1 + predicted semantics (unit splat weights)"
    assert Method.parse("v1+gt~0.125") == Method("v1", "gt", classic_blend=0.125)
    assert Method.parse("v1+gt~0.125").label == "v1 + GT semantics (classic blend 0.125, cap 1)"
    assert Method.parse("v1~0").label == "v1 (no classic blend)" and Method.parse("v1").label == "v1"
    assert Method.parse("v1~0.25=shared").label == "v1 (classic blend 0.25, shared)"
    assert Method.parse("v1~0.25^1").classic_blend_cap == 1.0
    assert Method.parse("v1~0.25^0").classic_blend_cap == 0.0
    assert Method.parse("v2:unit~0.5=separate@/w.safetensors") == Method("v2", "none", "/w.safetensors", "max", "unit",
                                                                         0.5, "separate")
    for bad in ("v4", "tsdf+net/median", "tsdf+pred", "open3d+gt", "open3d/vote", "splat@w.safetensors",
                "tsdf:density", "open3d:unit", "v1:dense", "tsdf~0.25", "open3d~1", "v1~", "v1~-1", "v1~nan",
                "v1~x", "v1~0.5=both", "v1~0.5^-1"):
        with pytest.raises(ValueError, match="bad method"):
            Method.parse(bad)


def test_bench_accuracy_writes_the_table_json_and_sweep(tmp_path):
    out = tmp_path / "bench"
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "accuracy", "--out", str(out),
                        "--methods", "tsdf", "tsdf+gt", "v1+gt", "tsdf+net", "tsdf+net/vote", "--seeds", "100",
                        "--frames", "6", "--size", "64",
                        "--voxel-size", "0.02", "--min-weight", "1", "--samples", "5000", "--fps-sizes", "32",
                        "--fps-frames", "1", "--sweep", "0.5", "1"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    data = json.loads((out / "accuracy.json").read_text())
    rows = {row["method"]: row for row in data["summary"]}
    assert set(rows) == {"tsdf", "tsdf + GT semantics", "v1 + GT semantics", "tsdf + predicted semantics",
                         "tsdf + predicted semantics (vote rule)"}
    assert rows["v1 + GT semantics"]["parameters"] > 70_000 and rows["tsdf"]["parameters"] == 0
    for row in rows.values():
        assert 0 < row["precision_1cm"] <= 100 and row["scenes"] == [100] and set(row["sweep"]) == {"0.5", "1"}
        assert row["fps"]["32"] > 0
        # recall over the seen surface: at least the whole room's, since unseen surface only adds misses
        assert 0 < row["seen_share"] < 100 and row["recall_1cm"] >= row["recall_room_1cm"] > 0
        # the surface's spread about the room's walls and floor: millimetres, under a voxel
        assert 0 < row["plane_sigma_mm"] < 20
    assert "plane sigma mm" in (out / "accuracy.md").read_text()
    # labels are fused only when the frames carry them: the upper-bound row has a real mIoU
    assert rows["tsdf + GT semantics"]["miou"] > rows["tsdf"]["miou"]
    # the segmenter's labels land in the map too (same geometry as classic fusion)
    pred = rows["tsdf + predicted semantics"]
    assert pred["miou"] > rows["tsdf"]["miou"] and pred["fscore_1cm"] == pytest.approx(rows["tsdf"]["fscore_1cm"])
    assert len(pred["per_class_iou"]) == 21
    # the label rule changes labels, never geometry
    vote = rows["tsdf + predicted semantics (vote rule)"]
    assert vote["fscore_1cm"] == pytest.approx(pred["fscore_1cm"]) and vote["miou"] > rows["tsdf"]["miou"]
    assert (out / "iou_tsdf_predicted_semantics_vote_rule.png").is_file()
    # each predicted-semantics row names the ground-truth row of its geometry as its upper bound
    assert pred["upper_bound"] == vote["upper_bound"] == "tsdf + GT semantics"
    assert rows["tsdf + GT semantics"]["upper_bound"] is None
    assert "| tsdf + GT semantics |" in (out / "accuracy.md").read_text()
    assert mpimg.imread(out / "outlier_sweep.png").std() > 0.05


def test_test_scenes_render_with_the_material_noise_of_their_labels():
    test = render_frames(100, 12, 96, "material")
    curtain = []
    for frame, clean in zip(test.frames, test.clean_depths):
        noisy, labels = frame.depth_m.numpy(), frame.labels.numpy()
        sel = (labels == 14) & (noisy > 0) & (clean > 0)
        curtain += list((noisy - clean)[sel])
    assert len(curtain) > 500
    assert 0.01 < float(np.median(curtain)) < 0.025  # curtains read 1.5 cm too far


def test_bench_accuracy_refuses_an_unknown_noise_and_two_methods_with_one_row(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "accuracy", "--out",
                               str(tmp_path / "b"), "--seeds", "100", *args], capture_output=True, text=True,
                              timeout=300)
    r = run("--noise", "fog", "--methods", "tsdf")
    assert r.returncode != 0 and "unknown noise preset 'fog'" in r.stderr and "Traceback" not in r.stderr
    r = run("--methods", "v1@a/fusion_v1.safetensors", "v1@b/fusion_v1.safetensors")
    assert r.returncode != 0 and "would share the row" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "b").exists()


def test_upper_bound_of_a_predicted_row_is_its_own_geometry_with_ground_truth_labels():
    from jointfusion_ros.evaluation.accuracy_bench import summarise
    methods = [Method.parse(m) for m in ("tsdf+gt", "v1+gt@w/a.safetensors", "v1+net@w/a.safetensors",
                                         "v1+net/vote@w/a.safetensors", "v1+net", "v1")]
    rows = {r["method"]: r for r in summarise([], methods, {}, {})}
    assert rows["v1 + predicted semantics (a.safetensors)"]["upper_bound"] == "v1 + GT semantics (a.safetensors)"
    assert rows["v1 + predicted semantics (vote rule) (a.safetensors)"]["upper_bound"] == \
        "v1 + GT semantics (a.safetensors)"
    assert rows["v1 + predicted semantics"]["upper_bound"] == "tsdf + GT semantics"  # no v1+gt row: classic's
    assert rows["v1"]["upper_bound"] is None
    assert summarise([], [Method.parse("v1+net")], {}, {})[0]["upper_bound"] is None


def test_bench_accuracy_compares_the_classic_baselines(tmp_path):
    """Rows for the ray-splat baseline and, where the benchmark-only extra is installed, Open3D on
    the same frames; without it, a one-line error naming the package."""
    try:
        import open3d  # noqa: F401
        peer = ["open3d"]
    except ImportError:
        peer = []
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "jointfusion_ros.cli", "bench", "accuracy", "--out", str(out), "--seeds", "100",
           "--frames", "6", "--size", "64", "--voxel-size", "0.02", "--min-weight", "1", "--samples", "5000",
           "--fps-sizes", "32", "--fps-frames", "1", "--sweep", "0.5", "1", "--methods", "tsdf", "splat", *peer]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    rows = {row["method"]: row for row in json.loads((out / "accuracy.json").read_text())["summary"]}
    assert set(rows) == {"tsdf", "tsdf ray_splat"} | ({"open3d VoxelBlockGrid"} if peer else set())
    for row in rows.values():
        assert 0 < row["fscore_1cm"] <= 100 and row["fps"]["32"] > 0 and set(row["sweep"]) == {"0.5", "1"}
    assert rows["tsdf ray_splat"]["fscore_1cm"] != rows["tsdf"]["fscore_1cm"]  # another fusion, other geometry
    if peer:
        assert rows["open3d VoxelBlockGrid"]["miou"] is None and rows["open3d VoxelBlockGrid"]["parameters"] == 0
    else:
        r = subprocess.run(cmd[:-2] + ["open3d"], capture_output=True, text=True, timeout=300)
        assert r.returncode != 0 and "open3d-cpu==0.19.0" in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_bench_accuracy_scores_family_b_test_scenes(tmp_path):
    """`--family b`: the second generator's test scenes, mapped and scored like family A's, with
    their results kept apart from family A's in the resumable scene files; `--fps-frames 0` times
    nothing, and the table then has no fps columns (a negative count is a one-line error)."""
    a, b = render_frames(100, 2, 32, "clean"), render_frames(100, 2, 32, "clean", family="b")
    assert b.scene.family == "b" and not np.array_equal(a.clean_depths[0], b.clean_depths[0])
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "jointfusion_ros.cli", "bench", "accuracy", "--out", str(out), "--seeds", "100",
           "--frames", "5", "--size", "64", "--voxel-size", "0.02", "--min-weight", "1", "--samples", "5000",
           "--fps-sizes", "32", "--sweep", "1", "--methods", "tsdf+gt", "--family", "b", "--fps-frames"]
    r = subprocess.run(cmd + ["-1"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "--fps-frames must be >= 0" in r.stderr and r.stderr.strip().count("\n") == 0
    r = subprocess.run(cmd + ["0"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert (out / "scenes" / "scene_b100.json").is_file() and not (out / "scenes" / "scene_100.json").exists()
    row = json.loads((out / "accuracy.json").read_text())["summary"][0]
    assert 0 < row["fscore_2cm"] <= 100 and row["miou"] > 15  # ground-truth labels fused into its geometry
    assert row["fps"] == {}
    head, rule, first = (out / "accuracy.md").read_text().splitlines()[:3]
    assert head.endswith("| plane sigma mm | 3D mIoU |")
    assert head.count("|") == rule.count("|") == first.count("|") == 11
    assert 0 < row["plane_sigma_mm"] < 20  # the second generator's rooms have walls and a floor too
    assert "family b" in r.stdout


def test_a_rerun_with_more_methods_maps_only_the_new_ones(tmp_path, monkeypatch):
    """The resumable scene files: a scene's cached methods are read back, the missing ones mapped
    and added to the file (before, a scene file without a requested method gave it no results)."""
    from jointfusion_ros.evaluation import accuracy_bench as ab

    st = BenchSettings(n_frames=3, size=32, noise="clean", voxel_size_m=0.04, min_weight=1.0, sweep=(1.0,),
                       samples=2000)
    mapped = []
    real = ab.run_scene

    def run_scene(seed, methods, settings, progress=None):
        mapped.append([m.label for m in methods])
        return real(seed, methods, settings, progress)

    monkeypatch.setattr(ab, "run_scene", run_scene)
    tsdf, splat = Method.parse("tsdf"), Method.parse("splat")
    first = ab.run_scenes([100], [tsdf], st, scene_dir=tmp_path)
    both = ab.run_scenes([100], [splat, tsdf], st, scene_dir=tmp_path)
    again = ab.run_scenes([100], [tsdf, splat], st, scene_dir=tmp_path)
    assert mapped == [["tsdf"], ["tsdf ray_splat"]]  # the third run read everything
    assert [r.method for r in both] == ["tsdf ray_splat", "tsdf"] and both[1] == first[0]
    assert [r.method for r in again] == ["tsdf", "tsdf ray_splat"] and all(0 < r.fscore[0] <= 100 for r in again)
    assert len(json.loads((tmp_path / "scene_100.json").read_text())) == 2
    # other settings refuse the folder instead of mixing its results with new ones (one line at the CLI)
    with pytest.raises(ValueError, match=r"other settings: n_frames 3 \(now 4\)"):
        ab.run_scenes([100], [tsdf], dataclasses.replace(st, n_frames=4), scene_dir=tmp_path)
    with pytest.raises(ValueError, match=r"seg_scales \[1.0\] \(now \[1.0, 1.5\]\)"):
        ab.check_cached_settings(tmp_path, dataclasses.replace(st, seg_scales=(1.0, 1.5)))
    ab.check_cached_settings(tmp_path, dataclasses.replace(st, family="b"))  # a family has its own scene files
    (tmp_path / "cli" / "scenes").mkdir(parents=True)
    (tmp_path / "cli" / "scenes" / "settings.json").write_text((tmp_path / "settings.json").read_text())
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "bench", "accuracy", "--methods", "tsdf",
                        "--seeds", "100", "--frames", "5", "--out", str(tmp_path / "cli")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "other settings" in r.stderr and r.stderr.count("\n") == 1, r.stderr
