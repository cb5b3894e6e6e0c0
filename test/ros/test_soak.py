"""Soak: the node fed a generated sequence in a loop for a bounded time, with malformed messages,
resets and saves mixed in. It must stay up, keep within its block budget and its memory, count
every depth image it was sent, and leave files another process can load."""

from __future__ import annotations

import os
import random
import time

import numpy as np
from ros_helpers import Listener, NodeProcess, Publisher, random_domain, room_frames

SOAK_S = float(os.environ.get("JOINTFUSION_SOAK_S", "60"))
MAX_BLOCKS = 400


def _rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def test_the_node_survives_a_soak_of_good_and_bad_input(tmp_path):
    from jointfusion_ros.core.mapper import Mapper
    from jointfusion_ros.data.bags import TYPESTORE, image, pose_stamped
    from jointfusion_ros.evaluation.io import read_labelled_ply
    from jointfusion_ros.ros.params import mapper_config_from
    from jointfusion_ros.resources import load_label_map

    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs()
    pub = Publisher(listener)
    params = {"voxel_size_m": 0.05, "fusion": "tsdf", "semantics": "none", "min_weight": 0.5, "max_blocks": MAX_BLOCKS,
              "queue_policy": "all", "input_qos": "reliable", "mesh_rate_hz": 2.0, "points_rate_hz": 1.0,
              "occupancy_rate_hz": 1.0, "diagnostics_rate_hz": 4.0, "output_dir": str(tmp_path / "saved")}
    frames = room_frames(n=48, size=32, period_ns=20_000_000, with_semantics=False)
    rng = random.Random(0)
    ser = TYPESTORE.serialize_cdr
    sent = {"depth": 0, "good": 0, "bad": 0, "nan_pose": 0}
    blocks_seen, rss = [], []
    with NodeProcess(domain, params, tmp_path / "node.log") as node:
        assert listener.spin_until(lambda: bool(listener.diagnostics), 40), node.stop()
        pub.wait_matched()
        t0 = time.monotonic()
        stamp = 1_700_000_000_000_000_000
        next_reset, next_save, k = t0 + SOAK_S / 3, t0 + SOAK_S / 2, 0
        while time.monotonic() - t0 < SOAK_S:
            f = frames[k % len(frames)]
            k += 1
            stamp += 40_000_000  # (more than sync_tolerance_s apart)
            f = type(f)(stamp, f.depth_m, f.K, f.T_W_C, f.rgb, None, None)
            roll = rng.random()
            if roll < 0.04:  # a depth image in a colour encoding
                pub.pose.publish(ser(pose_stamped(f.T_W_C, stamp, "map"), "geometry_msgs/msg/PoseStamped").tobytes())
                pub.depth.publish(ser(image(np.zeros((32, 32, 3), np.uint8), "rgb8", stamp, "cam"),
                                      "sensor_msgs/msg/Image").tobytes())
                sent["bad"] += 1
            elif roll < 0.08:  # a NaN pose: its frame has no pose
                T = f.T_W_C.copy()
                T[0, 3] = np.nan
                pub.frame(type(f)(stamp, f.depth_m, f.K, T))
                sent["bad"] += 1
                sent["nan_pose"] += 1  # (its depth image drops as no_pose)
            elif roll < 0.11:  # all-NaN depth
                pub.pose.publish(ser(pose_stamped(f.T_W_C, stamp, "map"), "geometry_msgs/msg/PoseStamped").tobytes())
                pub.depth.publish(ser(image(np.full((32, 32), np.nan, np.float32), "32FC1", stamp, "cam"),
                                      "sensor_msgs/msg/Image").tobytes())
                sent["bad"] += 1
            elif roll < 0.14:  # a depth image of another size than the camera info
                pub.pose.publish(ser(pose_stamped(f.T_W_C, stamp, "map"), "geometry_msgs/msg/PoseStamped").tobytes())
                pub.depth.publish(ser(image(np.ones((16, 16), np.uint16) * 1500, "16UC1", stamp, "cam"),
                                      "sensor_msgs/msg/Image").tobytes())
                sent["bad"] += 1
            else:
                pub.frame(f)
                sent["good"] += 1
            sent["depth"] += 1
            now = time.monotonic()
            if now > next_reset:
                next_reset = float("inf")
                assert listener.trigger("/mapper/reset").success
            if now > next_save:
                next_save = float("inf")
                assert listener.trigger("/mapper/save_map").success
            listener.executor.spin_once(timeout_sec=0)
            time.sleep(0.02)  # about 40 Hz: a fast camera, not a flood (the burst test covers floods)
            if listener.diagnostics:
                blocks_seen.append(int(listener.diagnostics["blocks_allocated"]))
            if k % 100 == 0:
                rss.append(_rss_mb(node.proc.pid))
        # every depth image sent is integrated or counted as dropped
        def settled() -> bool:
            d = listener.diagnostics
            return int(d.get("frames_integrated", 0)) + int(d.get("frames_dropped", 0)) >= sent["depth"]

        assert listener.spin_until(settled, 120), (sent, listener.diagnostics)
        listener.spin_until(lambda: False, 1.0)
        d = listener.diagnostics
        integrated, dropped = int(d["frames_integrated"]), int(d["frames_dropped"])
        assert integrated + dropped == sent["depth"], (sent, d)
        reasons = {k: v for k, v in d.items() if k.startswith(("dropped_", "errors_"))}
        if integrated != sent["good"] or dropped != sent["bad"]:  # say which reason took a good frame
            warnings = [line for line in node.log_path.read_text().splitlines() if "WARN" in line]
            raise AssertionError(f"sent {sent}, integrated {integrated}, drops {reasons}; "
                                 f"node warnings: {warnings[-20:]}")
        assert node.alive()
        assert max(blocks_seen) <= MAX_BLOCKS
        # after the warm-up (kernels, meshing buffers) RSS stays within 300 MB: this catches a gross leak
        # (per-frame images kept, say, at larger sizes), not a slow one
        assert rss[-1] - rss[len(rss) // 3] < 300, rss
        assert listener.trigger("/mapper/save_map").success
        log = node.stop()
    listener.close()
    assert "Traceback" not in log, log[-3000:]
    saved = tmp_path / "saved"
    mapper = Mapper(mapper_config_from(params), load_label_map())
    mapper.load(saved / "map.npz")
    assert 0 < mapper.map.n_blocks <= MAX_BLOCKS
    assert read_labelled_ply(saved / "mesh.ply").n_faces > 0
    print(f"soak: {SOAK_S:.0f} s, {sent['depth']} depth images ({sent['bad']} bad), {integrated} integrated, "
          f"RSS {rss[0]:.0f} -> {rss[-1]:.0f} MB ({[round(r) for r in rss]}), blocks <= {max(blocks_seen)}")
