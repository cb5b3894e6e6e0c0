"""`jointfusion convert` / `convert-gt` on exact-format fixtures of ScanNet, Replica and TUM, and
`replay --pose-source tf`: converted data must map like the generated scene's own bag."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ros"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import dataset_fixtures as fx  # noqa: E402
from ros_helpers import room_frames, room_gt_mesh  # noqa: E402

from jointfusion_ros.cli import main  # noqa: E402
from jointfusion_ros.data.bags import bag_topics, read_bag, write_bag  # noqa: E402
from jointfusion_ros.data.datasets.scannet import read_sens  # noqa: E402
from jointfusion_ros.data.datasets.sequence import DatasetError  # noqa: E402
from jointfusion_ros.evaluation.io import read_labelled_ply  # noqa: E402

HZ = "5"  # the fixture's orbit moves 0.3 m per frame: a 5 Hz camera


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    frames = room_frames(n=24, size=80)
    write_bag(root / "own", frames)
    gt = room_gt_mesh(root / "gt.ply")
    return {"root": root, "frames": frames, "gt": gt, "own": score(root, root / "own", gt, "topic")}


def score(root: Path, bag: Path, gt: Path, semantics: str = "none", extra: tuple = ()) -> dict:
    out = root / f"out_{bag.name}_{semantics}"
    rc = main(["replay", str(bag), "--out", str(out), "--voxel-size", "0.02", "--fusion", "tsdf", "--semantics",
               semantics, "--min-weight", "0.5", "--quiet", *extra])
    assert rc == 0
    rc = main(["eval", "--gt", str(gt), str(out / "mesh.ply"), "--out", str(out / "eval.json")])
    assert rc == 0
    result = json.loads((out / "eval.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    return {"f": result["geometry"]["fscore"], "miou": result["semantics"]["miou"],
            "iou": result["semantics"].get("iou"), "frames": metrics["frames_processed"],
            "dropped": metrics["frames_dropped"]}


def one_error(err: str) -> str:
    """The single `jointfusion ...: error:` line of a failed command (notes may precede it)."""
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1, err
    return errors[0]


def assert_maps_like_own(result: dict, own: dict, frames: int) -> None:
    assert result["frames"] == frames and result["dropped"] == 0
    for f, f_own in zip(result["f"], own["f"]):  # F at 1, 2, 5 cm
        assert abs(f - f_own) < 1.5, (result["f"], own["f"])


def test_scannet_sens_converts_streams_skips_invalid_poses_and_maps_like_the_scene(data, capsys):
    root = data["root"]
    sens = fx.write_sens(root / "scene.sens", data["frames"], color="jpeg", depth="zlib", invalid=(5,))
    assert main(["convert", "scannet", str(sens), "--out", str(root / "sens_bag"), "--hz", HZ, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "23 frames written" in out and "(1 invalid_pose skipped)" in out
    topics = bag_topics(root / "sens_bag")
    assert topics["/tf"] == topics["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert {"/camera/depth/image_raw", "/camera/color/image_raw", "/camera/depth/camera_info", "/camera/pose"} <= set(topics)
    info = next(read_bag(root / "sens_bag", ["/camera/depth/camera_info"])).decode()
    assert np.allclose(np.asarray(info.k).reshape(3, 3), data["frames"][0].K, atol=1e-4)
    # full-length sequence minus the invalid frame; the poses of the skipped frame's neighbours
    # jump 0.6 m, within the default pose-jump limit
    result = score(root, root / "sens_bag", data["gt"])
    assert result["frames"] == 23 and result["dropped"] == 0
    for f, f_own in zip(result["f"], data["own"]["f"]):
        assert abs(f - f_own) < 2.0


def test_scannet_raw_and_png_payloads_decode_and_colour_is_registered_to_depth(data, tmp_path):
    frames = data["frames"][:3]
    for color, depth in (("raw", "raw"), ("png", "zlib")):
        seq = read_sens(fx.write_sens(tmp_path / f"{color}.sens", frames, color=color, depth=depth, factor=3))
        got = list(seq.frames)
        assert len(got) == 3 and seq.n_frames == 3
        for g, f in zip(got, frames):
            mm = np.round(np.nan_to_num(f.depth_m) * 1000) / 1000
            assert np.array_equal(g.depth_m, mm.astype(np.float32))
            assert g.rgb.shape == f.rgb.shape  # registered onto the depth image
            inner = (slice(3, -3), slice(3, -3))  # away from colour edges a 3x upsampled image resamples exactly
            assert np.mean(np.abs(g.rgb[inner].astype(int) - f.rgb[inner].astype(int))) < 3.0


def test_sens_frames_are_read_one_at_a_time_and_a_truncated_file_is_a_one_line_error(data, tmp_path, capsys):
    sens = fx.write_sens(tmp_path / "t.sens", data["frames"][:6])
    raw = sens.read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(raw[: len(raw) * 2 // 3])
    frames = read_sens(cut).frames
    assert next(frames).depth_m.shape == (80, 80)  # streamed: the first frame comes before the damage is reached
    with pytest.raises(DatasetError, match="truncated"):
        list(frames)
    assert main(["convert", "scannet", str(cut), "--out", str(tmp_path / "cut_bag"), "--quiet"]) == 2
    assert "truncated .sens" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "cut_bag").exists() and not list(tmp_path.glob(".cut_bag*"))  # no partial output


@pytest.mark.parametrize("patch, message", [((0, b"\x03\x00\x00\x00"), "not a ScanNet .sens v4"),
                                            ("color", "unknown colour compression"),
                                            ("depth", "unsupported depth compression")])
def test_a_bad_sens_header_is_a_one_line_error(data, tmp_path, capsys, patch, message):
    raw = bytearray(fx.write_sens(tmp_path / "h.sens", data["frames"][:2]).read_bytes())
    n = len("StructureSensor")
    if patch == "color":
        raw[268 + n: 272 + n] = (7).to_bytes(4, "little", signed=True)
    elif patch == "depth":
        raw[272 + n: 276 + n] = (2).to_bytes(4, "little", signed=True)  # occi, not readable
    else:
        raw[0:4] = patch[1]
    (tmp_path / "bad.sens").write_bytes(bytes(raw))
    assert main(["convert", "scannet", str(tmp_path / "bad.sens"), "--out", str(tmp_path / "b"), "--quiet"]) == 2
    assert message in one_error(capsys.readouterr().err)


def test_scannet_export_tree_converts_in_numeric_order(data, capsys):
    root = data["root"]
    fx.write_scannet_export(root / "export", data["frames"])
    assert main(["convert", "scannet", str(root / "export"), "--out", str(root / "export_bag"), "--hz", HZ,
                 "--frames", "0:24:1", "--quiet"]) == 0
    stamps = [m.log_time_ns for m in read_bag(root / "export_bag", ["/camera/depth/image_raw"])]
    assert stamps == sorted(stamps) and len(stamps) == 24  # 0, 1, 2, ..., 10, 11 (not 0, 1, 10, 11, 2)
    poses = [m.decode().pose.position.x for m in read_bag(root / "export_bag", ["/camera/pose"])]
    assert np.allclose(poses, [f.T_W_C[0, 3] for f in data["frames"]], atol=1e-5)
    assert_maps_like_own(score(root, root / "export_bag", data["gt"]), data["own"], 24)


def test_frame_selection_and_max_frames(data, tmp_path, capsys):
    fx.write_scannet_export(tmp_path / "e", data["frames"])
    assert main(["convert", "scannet", str(tmp_path / "e"), "--out", str(tmp_path / "sel"), "--frames", "2:20:3",
                 "--max-frames", "4", "--quiet"]) == 0
    xs = [m.decode().pose.position.x for m in read_bag(tmp_path / "sel", ["/camera/pose"])]
    assert np.allclose(xs, [data["frames"][i].T_W_C[0, 3] for i in (2, 5, 8, 11)], atol=1e-5)
    assert main(["convert", "scannet", str(tmp_path / "e"), "--out", str(tmp_path / "x"), "--frames", "5:2"]) == 2


def test_replica_nice_slam_layout_with_cam_params_in_the_parent(data, capsys):
    root = data["root"]
    (root / "Replica").mkdir()
    fx.write_replica_nice_slam(root / "Replica" / "room0", data["frames"], cam_params_in_parent=True)
    assert main(["convert", "replica", str(root / "Replica" / "room0"), "--out", str(root / "nice_bag"), "--hz", HZ,
                 "--quiet"]) == 0
    assert "cam_params.json" in capsys.readouterr().err
    assert_maps_like_own(score(root, root / "nice_bag", data["gt"]), data["own"], 24)


def test_replica_without_cam_params_uses_the_published_camera_and_says_so(data, tmp_path, capsys):
    fx.write_replica_nice_slam(tmp_path / "seq", data["frames"][:2], cam_params_in_parent=True)
    (tmp_path / "cam_params.json").unlink()
    assert main(["convert", "replica", str(tmp_path / "seq"), "--out", str(tmp_path / "b"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "published NICE-SLAM defaults" in err and "80x80 pixels, the camera says 1200x680" in one_error(err)


def test_replica_semantic_nerf_labels_reach_the_map(data):
    root = data["root"]
    fx.write_replica_semantic_nerf(root / "snerf", data["frames"])
    assert main(["convert", "replica", str(root / "snerf"), "--out", str(root / "snerf_bag"), "--hz", HZ,
                 "--quiet"]) == 0
    labels = next(read_bag(root / "snerf_bag", ["/camera/semantic/image_raw"])).decode()
    ids = np.frombuffer(labels.data, np.uint16).reshape(80, 80)
    assert np.array_equal(ids, data["frames"][0].labels.astype(np.uint16))  # Replica ids mapped back to ours
    result = score(root, root / "snerf_bag", data["gt"], semantics="topic")
    assert_maps_like_own(result, data["own"], 24)
    assert result["miou"] > 70 and abs(result["miou"] - data["own"]["miou"]) < 2


def test_replica_trajectory_shorter_than_the_images_is_a_one_line_error(data, tmp_path, capsys):
    seq = fx.write_replica_nice_slam(tmp_path / "seq", data["frames"][:4])
    lines = (seq / "traj.txt").read_text().splitlines()
    (seq / "traj.txt").write_text("\n".join(lines[:3]) + "\n")
    assert main(["convert", "replica", str(seq), "--out", str(tmp_path / "b"), "--quiet"]) == 2
    assert "3 poses for 4 depth images" in one_error(capsys.readouterr().err)
    assert not (tmp_path / "b").exists()


def test_tum_associates_colour_interpolates_poses_and_maps_like_the_scene(data, capsys):
    root = data["root"]
    seq = fx.write_tum(root / "rgbd_dataset_freiburg1_xyz", data["frames"])
    K = data["frames"][0].K
    assert main(["convert", "tum", str(seq), "--out", str(root / "tum_bag"), "--quiet", "--intrinsics",
                 *(str(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]) == 0
    depth_stamps = [m.log_time_ns for m in read_bag(root / "tum_bag", ["/camera/depth/image_raw"])]
    expected = np.array([f.stamp_ns for f in data["frames"]], np.int64)
    assert np.abs(np.array(depth_stamps, np.int64) - expected).max() < 2000  # the dataset's stamps (in us)
    assert_maps_like_own(score(root, root / "tum_bag", data["gt"]), data["own"], 24)


def test_tum_camera_from_the_folder_name_and_frames_without_pose_or_colour_are_counted(data, tmp_path, capsys):
    seq = fx.write_tum(tmp_path / "rgbd_dataset_freiburg3_office", data["frames"][:4], colour_offset_s=0.008)
    rgb_list = (seq / "rgb.txt").read_text().splitlines()
    rgb_list[2] = rgb_list[2].replace(rgb_list[2].split()[0], f"{float(rgb_list[2].split()[0]) + 0.05:.6f}", 1)
    (seq / "rgb.txt").write_text("\n".join(rgb_list) + "\n")  # frame 1's colour is now 58 ms away
    gt_lines = (seq / "groundtruth.txt").read_text().splitlines()
    (seq / "groundtruth.txt").write_text("\n".join(gt_lines[:-2]) + "\n")  # no pose around the last frame
    assert main(["convert", "tum", str(seq), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "freiburg3 (published)" in captured.err
    assert "2 frames written" in captured.out and "1 no_colour" in captured.out and "1 no_pose" in captured.out
    info = next(read_bag(tmp_path / "b", ["/camera/depth/camera_info"])).decode()
    assert np.allclose(np.asarray(info.k)[[0, 4, 2, 5]], [535.4, 539.2, 320.1, 247.6])


def test_replay_takes_the_pose_from_a_three_link_tf_chain(data):
    root = data["root"]
    bag = fx.write_tf_chain_bag(root / "tf_bag", data["frames"])
    assert "/camera/pose" not in bag_topics(bag)
    assert_maps_like_own(score(root, bag, data["gt"]), data["own"], 24)  # auto: no pose topic, /tf present
    # the converted bags carry TF too: the two-link chain map -> camera_link -> camera_optical_frame
    # gives the same map as their PoseStamped
    fx.write_scannet_export(root / "export_tf", data["frames"])
    assert main(["convert", "scannet", str(root / "export_tf"), "--out", str(root / "export_tf_bag"), "--hz", HZ,
                 "--quiet"]) == 0
    via_tf = score(root, root / "export_tf_bag", data["gt"], extra=("--pose-source", "tf", "--world-frame", "map"))
    assert_maps_like_own(via_tf, data["own"], 24)


def test_a_broken_tf_chain_and_a_missing_tf_are_one_line_errors(data, tmp_path, capsys):
    bag = fx.write_tf_chain_bag(tmp_path / "gap", data["frames"][:3], gap=True)
    assert main(["replay", str(bag), "--out", str(tmp_path / "o"), "--world-frame", "map", "--quiet"]) == 2
    assert "no TF chain from 'map' to 'camera_optical'" in one_error(capsys.readouterr().err)
    write_bag(tmp_path / "plain", data["frames"][:3])
    assert main(["replay", str(tmp_path / "plain"), "--out", str(tmp_path / "o2"), "--pose-source", "tf"]) == 2
    assert "needs a /tf topic" in one_error(capsys.readouterr().err)


def test_convert_refuses_an_existing_output_and_a_missing_source(data, tmp_path, capsys):
    (tmp_path / "exists").mkdir()
    fx.write_scannet_export(tmp_path / "e", data["frames"][:2])
    assert main(["convert", "scannet", str(tmp_path / "e"), "--out", str(tmp_path / "exists")]) == 2
    assert "exists" in one_error(capsys.readouterr().err)
    assert main(["convert", "tum", str(tmp_path / "nothing"), "--out", str(tmp_path / "b")]) == 2
    assert "not found" in one_error(capsys.readouterr().err)


def test_a_converted_bag_replays_with_every_default(data, tmp_path, capsys):
    """The learned default (v1) and the shipped segmenter (the bag has colour) on a converted bag."""
    fx.write_replica_semantic_nerf(tmp_path / "snerf", data["frames"][:6])
    assert main(["convert", "replica", str(tmp_path / "snerf"), "--out", str(tmp_path / "bag"), "--hz", HZ,
                 "--quiet"]) == 0
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["fusion"] == "v1" and metrics["frames_processed"] == 6 and metrics["frames_dropped"] == 0
    mesh = read_labelled_ply(tmp_path / "out" / "mesh.ply")
    assert mesh.n_faces > 1000 and (mesh.labels > 0).mean() > 0.5
