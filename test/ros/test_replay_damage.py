"""Damaged bags: an undecodable message or a chunk that fails its checksum is a one-line error
naming it, or with `replay --skip-corrupt` a counted skip that keeps the rest of the bag."""

import json
import subprocess
import sys

import pytest
from ros_helpers import make_room_bag, rewrite_bag

from jointfusion_ros.data.bags import read_bag


def jf(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _copy_with_garbage(src, dst, garbage_index):
    """The bag's messages again, with the `garbage_index`-th depth payload cut to 12 bytes."""
    return rewrite_bag(src, dst, lambda i, m: m.raw[:12] if m.topic.endswith("depth/image_raw") and i == garbage_index
                       else m.raw)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("damage")
    return {"bag": make_room_bag(root / "bag", n=16, size=128), "root": root}


def test_an_undecodable_message_is_named_or_skipped_and_counted(room, tmp_path):
    bad = _copy_with_garbage(room["bag"], tmp_path / "garbage", garbage_index=3)
    r = jf("replay", bad, "--out", tmp_path / "o", "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "undecodable /camera/depth/image_raw message" in r.stderr and "--skip-corrupt" in r.stderr
    r = jf("replay", bad, "--out", tmp_path / "o", "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet",
           "--skip-corrupt")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["errors"] == {"corrupt_message": 1}
    assert metrics["frames_processed"] == 15 and metrics["frames_dropped"] == 0
    assert "corrupt_message: 1" in r.stdout


def test_a_chunk_that_fails_its_checksum_is_skipped_and_counted(room, tmp_path):
    import shutil

    bag = tmp_path / "damaged"
    shutil.copytree(room["bag"], bag)
    mcap = next(bag.glob("*.mcap"))
    raw = bytearray(mcap.read_bytes())
    at = len(raw) // 5  # inside the first of the bag's chunks
    raw[at: at + 1024] = bytes(1024)
    mcap.write_bytes(bytes(raw))
    r = jf("replay", bag, "--out", tmp_path / "o", "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet")
    assert r.returncode == 2 and "checksum mismatch" in r.stderr.lower() and len(r.stderr.strip().splitlines()) == 1
    r = jf("replay", bag, "--out", tmp_path / "o", "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet",
           "--skip-corrupt")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["errors"]["corrupt_chunk"] == 1
    assert 0 < metrics["frames_processed"] < 16  # the frames of the good chunks
    assert "skipped 1 damaged chunk" in r.stderr and "Traceback" not in r.stderr
    # the intact bag read chunk by chunk gives every message, in log-time order
    from jointfusion_ros.data.bags import BagDamage

    damage = BagDamage()
    whole = list(read_bag(room["bag"], damage=damage))
    times = [m.log_time_ns for m in whole]
    assert times == sorted(times) and damage.chunks == 0
    assert sorted((m.topic, m.log_time_ns, m.raw) for m in whole) == sorted((m.topic, m.log_time_ns, m.raw)
                                                                            for m in read_bag(room["bag"]))
