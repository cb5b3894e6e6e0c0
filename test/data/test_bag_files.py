"""The MCAP reader's file handling: a split bag's files in split order."""

import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.data.bags import BagDamage, read_bag, split_order, write_bag


def _one_frame_bag(path, stamp_ns):
    K = np.array([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])
    frame = FrameArrays(depth_m=np.full((16, 16), 1.5, np.float32), K=K, T_W_C=np.eye(4), stamp_ns=stamp_ns)
    write_bag(path, [frame])
    return next(path.glob("*.mcap"))


def test_a_split_bag_is_read_in_split_order(tmp_path):
    """Twelve splits `bag_0.mcap` ... `bag_11.mcap`, one frame each in time order: read with the
    chunk-skipping reader (`--skip-corrupt`), their messages come in time order (by name,
    `bag_10` would come after `bag_1`)."""
    split = tmp_path / "split"
    split.mkdir()
    for i in range(12):
        _one_frame_bag(tmp_path / f"part{i}", (i + 1) * 1_000_000_000).rename(split / f"bag_{i}.mcap")
    assert [p.name for p in sorted(split.glob("*.mcap"), key=split_order)][9:] == [
        "bag_9.mcap", "bag_10.mcap", "bag_11.mcap"]
    damage = BagDamage()
    stamps = [m.log_time_ns for m in read_bag(split, damage=damage) if m.topic.endswith("depth/image_raw")]
    assert stamps == [(i + 1) * 1_000_000_000 for i in range(12)] and damage.chunks == 0
