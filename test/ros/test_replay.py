"""`jointfusion replay` on bags written here: determinism, storage formats, topics, bad bags."""

import json
import subprocess
import sys

import numpy as np
import pytest
from ros_helpers import make_room_bag, room_frames, room_gt_mesh

from jointfusion_ros.data.bags import bag_topics, read_bag
from jointfusion_ros.evaluation.io import read_labelled_ply


def jf(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return {
        "mcap": make_room_bag(root / "room_mcap", n=10, size=96),
        "sqlite3": make_room_bag(root / "room_sqlite", storage="sqlite3", n=10, size=96),
        "32FC1": make_room_bag(root / "room_f32", depth_encoding="32FC1", n=10, size=96),
        "gt": room_gt_mesh(root / "gt.ply"),
    }


def test_bags_open_with_rosbags_and_rclpy_and_name_every_topic(bags):
    import yaml
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    meta = yaml.safe_load((bags["mcap"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    names = {t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]}
    assert names == set(bag_topics(bags["mcap"])) and "/camera/depth/image_raw" in names
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == 60
    m = next(read_bag(bags["mcap"], ["/camera/depth/image_raw"]))
    img = deserialize_message(m.raw, Image)
    assert (img.width, img.height, img.encoding) == (96, 96, "16UC1")


def test_replay_is_deterministic_and_the_same_for_mcap_sqlite_and_32fc1(bags, tmp_path):
    outs = {}
    for key in ("mcap", "sqlite3", "32FC1"):
        r = jf("replay", bags[key], "--out", tmp_path / key, "--voxel-size", "0.02", "--semantics", "topic",
               "--min-weight", "0.5", "--quiet")
        assert r.returncode == 0, r.stderr
        outs[key] = read_labelled_ply(tmp_path / key / "mesh.ply")
        metrics = json.loads((tmp_path / key / "metrics.json").read_text())
        assert metrics["frames_processed"] == 10 and metrics["frames_dropped"] == 0
    r = jf("replay", bags["mcap"], "--out", tmp_path / "again", "--voxel-size", "0.02", "--semantics", "topic",
           "--min-weight", "0.5", "--quiet")
    again = read_labelled_ply(tmp_path / "again" / "mesh.ply")
    assert np.array_equal(again.vertices, outs["mcap"].vertices) and np.array_equal(again.labels, outs["mcap"].labels)
    assert np.array_equal(outs["sqlite3"].vertices, outs["mcap"].vertices)
    # 32FC1 keeps sub-millimetre depth, 16UC1 rounds to millimetres: the meshes agree to ~1 mm
    # (but for cubes at the rim of the observed region that the weight threshold keeps in one only)
    from jointfusion_ros.evaluation.metrics import point_mesh_distance

    d = point_mesh_distance(outs["32FC1"].vertices, outs["mcap"].vertices, outs["mcap"].faces)
    assert np.median(d) < 0.0005 and np.percentile(d, 95) < 0.002
    ev = jf("eval", "--gt", bags["gt"], tmp_path / "mcap" / "mesh.ply", "--samples", "50000", "--out",
            tmp_path / "ev.json")
    assert ev.returncode == 0, ev.stderr
    scores = json.loads((tmp_path / "ev.json").read_text())
    assert scores["geometry"]["precision"][0] > 95  # at 1 cm
    assert scores["geometry"]["recall"][2] > 30  # 10 low-resolution views see a part of the room
    from jointfusion_ros.data.analytic import demo_room

    mesh = outs["mcap"]
    assert np.mean(demo_room().label_at(mesh.vertices.astype(np.float64)) == mesh.labels) > 0.95


def test_replay_errors_are_one_line(bags, tmp_path):
    r = jf("replay", tmp_path / "nope", "--out", tmp_path / "o")
    assert r.returncode == 2 and "bag not found" in r.stderr and r.stderr.count("\n") == 1
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("not: [a, bag")
    r = jf("replay", broken, "--out", tmp_path / "o")
    assert r.returncode == 2 and "error" in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    r = jf("replay", bags["mcap"], "--out", tmp_path / "o", "--depth-topic", "/nope")
    assert r.returncode == 2 and "/camera/depth/image_raw" in r.stderr  # lists the bag's topics
    # a truncated MCAP file
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(bags["mcap"], cut)
    mcap = next(cut.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    r = jf("replay", cut, "--out", tmp_path / "o2", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_replay_with_learned_fusion_uses_the_shipped_weights_and_rejects_bad_ones(bags, tmp_path):
    out = tmp_path / "v1"
    r = jf("replay", bags["mcap"], "--out", out, "--fusion", "v1", "--semantics", "topic", "--voxel-size", "0.02",
           "--min-weight", "0.5", "--quiet")
    assert r.returncode == 0, r.stderr
    mesh = read_labelled_ply(out / "mesh.ply")
    assert mesh.n_faces > 1000
    # the analytic room: learned fusion keeps the surface within 2 cm
    from jointfusion_ros.data.analytic import demo_room

    assert np.median(np.abs(demo_room().sdf(mesh.vertices.astype(np.float64)))) < 0.01
    # a checkpoint of another variant, a missing and a corrupt one: one-line errors
    from jointfusion_ros.models.checkpoint import shipped_weights

    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"garbage" * 10)
    for ckpt, msg in ((shipped_weights("v2"), "holds fusion v2, not v1"), (tmp_path / "none.safetensors", "not found"),
                      (bad, "not a safetensors file")):
        r = jf("replay", bags["mcap"], "--out", tmp_path / "o3", "--fusion", "v1", "--checkpoint", ckpt, "--quiet")
        assert r.returncode == 2 and msg in r.stderr and r.stderr.count("\n") == 1, r.stderr
    r = jf("replay", bags["mcap"], "--out", tmp_path / "o4", "--fusion", "tsdf", "--checkpoint", shipped_weights("v1"), "--quiet")
    assert r.returncode == 2 and "fusion is tsdf" in r.stderr


def test_replay_with_the_segmenter_labels_the_map(bags, tmp_path):
    import torch

    from jointfusion_ros.models.seg_checkpoint import save_seg_net
    from jointfusion_ros.models.segmentation import SegNet, SegNetConfig

    torch.manual_seed(0)
    weights = tmp_path / "seg.safetensors"
    save_seg_net(weights, SegNet(SegNetConfig()).eval())  # untrained: labels are arbitrary but present
    out = tmp_path / "net"
    r = jf("replay", bags["mcap"], "--out", out, "--fusion", "tsdf", "--semantics", "net", "--seg-checkpoint", weights,
           "--voxel-size", "0.04", "--min-weight", "0.5", "--quiet")
    assert r.returncode == 0, r.stderr
    mesh = read_labelled_ply(out / "mesh.ply")
    # (a vertex whose 8 voxels were never within the label band is unlabelled, with confidence 0)
    assert mesh.n_faces > 100 and (mesh.labels > 0).mean() > 0.5 and (mesh.confidence[mesh.labels > 0] > 0).all()
    assert mesh.confidence.max() <= 1.0  # max rule: a softmax confidence
    # one forward pass per image: same geometry, labels present
    r = jf("replay", bags["mcap"], "--out", tmp_path / "noflip", "--fusion", "tsdf", "--semantics", "net",
           "--seg-checkpoint", weights, "--voxel-size", "0.04", "--min-weight", "0.5", "--no-seg-flip", "--quiet")
    assert r.returncode == 0, r.stderr
    noflip = read_labelled_ply(tmp_path / "noflip" / "mesh.ply")
    assert np.array_equal(noflip.vertices, mesh.vertices) and (noflip.labels > 0).mean() > 0.5
    # two focal-length scales: same geometry, labels present; a bad scale is one line, exit 2
    r = jf("replay", bags["mcap"], "--out", tmp_path / "scales", "--fusion", "tsdf", "--semantics", "net",
           "--seg-checkpoint", weights, "--voxel-size", "0.04", "--min-weight", "0.5", "--seg-scales", "1", "1.5",
           "--quiet")
    assert r.returncode == 0, r.stderr
    scales = read_labelled_ply(tmp_path / "scales" / "mesh.ply")
    assert np.array_equal(scales.vertices, mesh.vertices) and (scales.labels > 0).mean() > 0.5
    r = jf("replay", bags["mcap"], "--out", tmp_path / "bad_scales", "--semantics", "net", "--seg-checkpoint", weights,
           "--seg-scales", "9", "--quiet")
    assert r.returncode == 2 and "segmentation scales" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    # the vote rule on the bag's consistent ground-truth labels (confidence 1): the same labels as
    # the max rule, and the stored score is the vote margin, about one per frame that saw a voxel
    runs = {}
    for rule in ("max", "vote"):
        r = jf("replay", bags["mcap"], "--out", tmp_path / rule, "--fusion", "tsdf", "--semantics", "topic",
               "--voxel-size", "0.04", "--min-weight", "0.5", "--label-update", rule, "--quiet")
        assert r.returncode == 0, r.stderr
        runs[rule] = read_labelled_ply(tmp_path / rule / "mesh.ply")
    assert np.array_equal(runs["vote"].vertices, runs["max"].vertices)
    assert np.mean(runs["vote"].labels == runs["max"].labels) > 0.97
    assert runs["max"].confidence.max() <= 1.0 and runs["vote"].confidence.max() > 3.0
    r = jf("replay", bags["mcap"], "--out", tmp_path / "o5", "--semantics", "net", "--seg-checkpoint",
           tmp_path / "none.safetensors", "--quiet")
    assert r.returncode == 2 and "segmentation weights not found" in r.stderr and r.stderr.count("\n") == 1


def test_replay_segments_by_default_when_the_bag_has_colour(tmp_path):
    import dataclasses

    from jointfusion_ros.data.bags import write_bag

    frames = room_frames(n=8, size=64, with_semantics=False)
    bags = {"colour": write_bag(tmp_path / "colour", frames),
            "depth_only": write_bag(tmp_path / "depth_only", [dataclasses.replace(f, rgb=None) for f in frames])}
    labelled = {}
    for key, bag in bags.items():
        r = jf("replay", bag, "--out", tmp_path / f"out_{key}", "--voxel-size", "0.04", "--min-weight", "0.5",
               "--quiet")
        assert r.returncode == 0, r.stderr
        mesh = read_labelled_ply(tmp_path / f"out_{key}" / "mesh.ply")
        assert mesh.n_faces > 100
        labelled[key] = float((mesh.labels > 0).mean())
    assert labelled["colour"] > 0.9 and labelled["depth_only"] == 0.0  # the shipped segmenter, or no semantics


def test_our_bags_carry_chunk_checksums_so_damage_is_an_error(tmp_path):
    """A bag with 1 KiB zeroed in the middle replayed with rc 0 and another map: rosbags' writer
    stores no chunk CRC. Ours now do; the mcap library validates them."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    bag = make_room_bag(tmp_path / "bag", n=6, size=64)
    mcap_file = next(bag.glob("*.mcap"))
    with mcap_file.open("rb") as f:
        chunks = [r for r in StreamReader(f, skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    with mcap_file.open("rb") as f:  # another tool verifies them
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == 36
    raw = bytearray(mcap_file.read_bytes())
    mid = len(raw) // 2
    raw[mid: mid + 1024] = bytes(1024)
    mcap_file.write_bytes(bytes(raw))
    r = jf("replay", bag, "--out", tmp_path / "o", "--fusion", "tsdf", "--quiet")
    assert r.returncode == 2 and "checksum mismatch" in r.stderr.lower() and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_replay_checks_its_output_folder_before_mapping(bags, tmp_path):
    (tmp_path / "file").write_text("x")
    r = jf("replay", bags["mcap"], "--out", tmp_path / "file" / "out", "--fusion", "tsdf", "--quiet")
    assert r.returncode == 2 and "is a file, not a folder" in r.stderr and "Traceback" not in r.stderr
    assert "frames integrated" not in r.stdout  # refused before the replay ran
