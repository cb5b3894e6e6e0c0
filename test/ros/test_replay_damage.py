"""Damaged bags: an undecodable message or a chunk that fails its checksum is a one-line error
naming it, or with `replay --skip-corrupt` a counted skip that keeps the rest of the bag."""

import json
import subprocess
import sys

import pytest
from ros_helpers import make_room_bag, random_domain, rewrite_bag, ros_env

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


def _refused_then_skipped(bag, out, what):
    """`replay` of a damaged bag: a one-line error naming `what` and pointing to --skip-corrupt,
    then, with it, a map; returns the second run and its metrics."""
    r = jf("replay", bag, "--out", out, "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert what in r.stderr and "--skip-corrupt" in r.stderr, r.stderr
    r = jf("replay", bag, "--out", out, "--fusion", "tsdf", "--voxel-size", "0.04", "--quiet", "--skip-corrupt")
    assert r.returncode == 0, r.stderr
    return r, json.loads((out / "metrics.json").read_text())


def test_an_undecodable_message_is_named_or_skipped_and_counted(room, tmp_path):
    bad = _copy_with_garbage(room["bag"], tmp_path / "garbage", garbage_index=3)
    r, metrics = _refused_then_skipped(bad, tmp_path / "o", "undecodable /camera/depth/image_raw message")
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


def _cut_copy(src, dst, cut):
    """A copy of the bag directory whose MCAP file stops at byte `cut(raw, summary_start)`: a
    recording that was never finished (no summary, no footer)."""
    import shutil

    shutil.copytree(src, dst)
    mcap = next(dst.glob("*.mcap"))
    raw = mcap.read_bytes()
    # the file ends with the footer record (opcode, u64 length, u64 summary start, u64 summary
    # offset start, u32 CRC) and the 8-byte magic
    footer = len(raw) - 8 - (1 + 8 + 8 + 8 + 4)
    assert raw[footer] == 0x02
    summary_start = int.from_bytes(raw[footer + 9: footer + 17], "little")
    mcap.write_bytes(raw[:cut(raw, summary_start)])
    return dst


def test_an_unfinished_recording_is_named_or_read_up_to_its_cut(room, tmp_path):
    """A bag whose recorder stopped (no summary, no footer: mcap and rosbags cannot open it) is a
    one-line error that says so, or with `--skip-corrupt` is read up to the cut (every complete
    chunk), the cut counted; `play` reads it the same way."""
    from jointfusion_ros.data.bags import BagDamage, bag_message_count, bag_topics

    intact = list(read_bag(room["bag"]))
    cut = _cut_copy(room["bag"], tmp_path / "cut", lambda raw, summary_start: int(len(raw) * 0.6))
    r, metrics = _refused_then_skipped(cut, tmp_path / "o", "unfinished recording")
    assert metrics["errors"] == {"corrupt_chunk": 1} and 0 < metrics["frames_processed"] < 16
    assert "unfinished recording" in r.stderr and "cut at byte" in r.stderr
    # what it reads is the intact bag's messages up to the cut, in log-time order; the topics and the
    # depth count come from the readable part too
    damage = BagDamage()
    part = list(read_bag(cut, damage=damage))
    times = [m.log_time_ns for m in part]
    assert damage.chunks == 1 and times == sorted(times) and 0 < len(part) < len(intact)
    key = lambda m: (m.topic, m.log_time_ns, m.raw)  # noqa: E731
    assert set(map(key, part)) <= set(map(key, intact))
    assert bag_topics(cut) == bag_topics(room["bag"])
    depth = "/camera/depth/image_raw"
    assert bag_message_count(cut, depth) == sum(m.topic == depth for m in part) == metrics["frames_processed"]
    # a file that lost only its summary keeps every message
    no_summary = _cut_copy(room["bag"], tmp_path / "no_summary", lambda raw, summary_start: summary_start)
    damage = BagDamage()
    assert sorted(map(key, read_bag(no_summary, damage=damage))) == sorted(map(key, intact)) and damage.chunks == 1
    # `play` without the flag: the same one-line error, before its node starts; with it, every
    # readable message is published (on loopback, in a domain of its own)
    r = jf("play", cut, "--wait", "0")
    assert r.returncode == 2 and "unfinished recording" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "play", str(cut), "--wait", "0", "--rate", "50",
                        "--skip-corrupt"], env=ros_env(random_domain()), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"published {len(part)} messages" in r.stdout and "skipped 1 damaged chunk" in r.stderr
