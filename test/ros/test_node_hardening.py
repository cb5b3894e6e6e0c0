"""The node against a hostile user: bursts with the lossless recipe, stamps far in the future,
two signals, bad parameters and output paths (DDS on loopback, a random domain per test)."""

from __future__ import annotations

import math
import signal
import time

import pytest
from ros_helpers import Listener, NodeProcess, Publisher, play, random_domain, rewrite_bag, room_frames

BASE = {"voxel_size_m": 0.05, "fusion": "tsdf", "semantics": "none", "min_weight": 0.5, "diagnostics_rate_hz": 4.0,
        "mesh_rate_hz": 0.5, "points_rate_hz": 0.0, "occupancy_rate_hz": 0.0}
DAY_NS = 86_400 * 10**9


def _counts(listener: Listener) -> tuple[int, int]:
    d = listener.diagnostics
    return int(d.get("frames_integrated", 0)), int(d.get("frames_dropped", 0))


@pytest.fixture
def live(tmp_path):
    """(listener, publisher, start(params) -> NodeProcess); everything is closed afterwards."""
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs()
    pub = Publisher(listener)
    nodes = []

    def start(params: dict) -> NodeProcess:
        node = NodeProcess(domain, dict(BASE, **params), tmp_path / f"node{len(nodes)}.log")
        nodes.append(node)
        assert listener.spin_until(lambda: bool(listener.diagnostics), 40), f"node not discovered\n{node.stop()}"
        pub.wait_matched()
        return node

    yield listener, pub, start
    for node in nodes:
        node.stop()
    listener.close()


def test_a_burst_with_the_lossless_recipe_integrates_every_frame(live):
    """queue_policy all + reliable inputs: 200 frames published at once are all integrated (it was
    12 integrated, 3 counted, 185 lost)."""
    listener, pub, start = live
    node = start({"queue_policy": "all", "input_qos": "reliable"})
    frames = room_frames(n=200, size=32, period_ns=50_000_000, with_semantics=False)
    for f in frames:
        pub.frame(f)
    assert listener.spin_until(lambda: sum(_counts(listener)) >= 200, 90), listener.diagnostics
    listener.spin_until(lambda: False, 1.0)
    assert _counts(listener) == (200, 0), listener.diagnostics
    assert node.alive()


def test_stamps_a_day_ahead_are_dropped_and_counted_and_reset_clears_the_synchroniser(live):
    """A future pose made every later frame no_pose, a future frame every later one out_of_order,
    and ~/reset did not help."""
    listener, pub, start = live
    node = start({"queue_policy": "all", "input_qos": "reliable"})
    frames = room_frames(n=24, size=32, period_ns=100_000_000, with_semantics=False)  # 0.29 m apart
    for i, f in enumerate(frames[:6]):
        if i == 2:
            pub.frame(f, pose_stamp=f.stamp_ns + DAY_NS)  # a future pose (its frame then has no pose)
        elif i == 4:
            pub.frame(f, depth_stamp=f.stamp_ns + DAY_NS, pose_stamp=f.stamp_ns + DAY_NS)  # a future frame
        else:
            pub.frame(f)
        listener.spin_until(lambda: False, 0.1)
    assert listener.spin_until(lambda: _counts(listener) == (4, 2), 20), \
        {k: v for k, v in listener.diagnostics.items() if "drop" in k or "err" in k}
    d = listener.diagnostics
    assert d["dropped_no_pose"] == "1" and d["dropped_stamp_jump"] == "1" and d["errors_stamp_jump_pose"] == "2"
    # ~/reset: the map and the synchroniser start over; an earlier timeline is accepted again
    assert listener.trigger("/mapper/reset").success
    for f in frames[:6]:
        pub.frame(f)
        listener.spin_until(lambda: False, 0.1)
    assert listener.spin_until(lambda: _counts(listener)[0] == 10, 20), \
        {k: v for k, v in listener.diagnostics.items() if "drop" in k or "err" in k}
    assert node.alive()


def test_a_second_sigint_still_saves_the_map(live, tmp_path):
    listener, pub, start = live
    out = tmp_path / "saved"
    node = start({"queue_policy": "all", "input_qos": "reliable", "save_on_shutdown": True, "output_dir": str(out)})
    for f in room_frames(n=10, size=32, period_ns=100_000_000, with_semantics=False):
        pub.frame(f)
    assert listener.spin_until(lambda: _counts(listener)[0] == 10, 30), listener.diagnostics
    node.proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    node.proc.send_signal(signal.SIGINT)
    node.proc.wait(60)
    log = node.stop()
    assert (out / "mesh.ply").is_file() and (out / "map.npz").is_file(), log
    assert "Traceback" not in log and "terminate called" not in log and "map saved" in log


@pytest.mark.parametrize("params, message", [
    ({"output_dir": "FILE/map"}, "is a file, not a folder"),
    ({"output_dir": "/"}, "root folder"),
    ({"voxel_size_m": -1}, "voxel_size_m"),
    ({"voxel_size_m": "abc"}, "voxel_size_m must be a float"),
    ({"device": "tpu"}, "device must be cpu, cuda or cuda:N"),
    ({"queue_size": 0}, "queue_size must be positive"),
    ({"input_qos": "fast"}, "input_qos must be one of sensor, reliable"),
    ({"pose_type": "tf"}, "pose_type must be one of pose, odometry"),
])
def test_bad_parameters_and_output_paths_are_refused_at_start(tmp_path, params, message):
    (tmp_path / "FILE").write_text("a regular file")
    params = {k: (str(tmp_path / v) if isinstance(v, str) and v.startswith("FILE") else v) for k, v in params.items()}
    node = NodeProcess(random_domain(), dict(BASE, **params), tmp_path / "node.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and message in log and "Traceback" not in log, log
    assert sum("mapper: error:" in line for line in log.splitlines()) == 1


def test_unknown_parameters_are_warned_about_and_run_time_values_are_validated(live):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    listener, pub, start = live
    node = start({"voxel_sise_m": 0.02})
    client = listener.node.create_client(SetParameters, "/mapper/set_parameters")
    assert client.wait_for_service(timeout_sec=20)

    def set_one(name: str, value: object) -> bool:
        v = ParameterValue()
        if isinstance(value, str):
            v.type, v.string_value = ParameterType.PARAMETER_STRING, value
        else:
            v.type, v.double_value = ParameterType.PARAMETER_DOUBLE, float(value)
        future = client.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=v)]))
        assert listener.spin_until(future.done, 20)
        return future.result().results[0].successful

    assert not set_one("sync_tolerance_s", -1.0)
    assert not set_one("occupancy_resolution_m", 0.0)
    assert not set_one("world_frame", "")
    assert not set_one("max_pose_jump_m", math.nan)
    assert not set_one("min_weight", "heavy")
    assert set_one("min_weight", 1.5)
    for f in room_frames(n=4, size=32, period_ns=100_000_000, with_semantics=False):
        pub.frame(f)
    assert listener.spin_until(lambda: _counts(listener)[0] >= 1, 30), listener.diagnostics  # still mapping
    log = node.stop()
    assert "unknown parameter voxel_sise_m (did you mean voxel_size_m?)" in log


def test_a_pose_in_another_frame_than_world_frame_is_warned_about(live):
    """A pose in `odom` while world_frame is `map` was accepted without a word."""
    listener, pub, start = live
    node = start({"queue_policy": "all", "input_qos": "reliable"})
    for f in room_frames(n=24, size=32, period_ns=100_000_000, with_semantics=False)[:4]:
        pub.frame(f, pose_frame="odom")
    assert listener.spin_until(lambda: _counts(listener)[0] == 4, 20), listener.diagnostics
    assert listener.diagnostics.get("errors_frame_mismatch_pose") == "1"  # once, not per message
    log = node.stop()
    assert "pose messages are in frame 'odom', but world_frame is 'map'" in log



def test_the_node_and_replay_count_the_same_drops_for_the_same_bag(live, tmp_path):
    """One dispatch path (ros/dispatch.py): a bag with a pose jump, an empty depth image and a
    depth image in a colour encoding gives the same integrated frames and the same drops by
    reason in the node's /diagnostics as in replay's metrics.json."""
    import json
    import subprocess
    import sys

    import numpy as np

    from jointfusion_ros.data.bags import IMAGE, TYPESTORE, image, write_bag

    frames = room_frames(n=24, size=48, with_semantics=False)[:12]  # 0.29 m between frames
    frames[4].T_W_C[:3, 3] += [30.0, 0.0, 0.0]  # a pose glitch
    frames[6].depth_m[:] = np.nan  # nothing valid
    good = write_bag(tmp_path / "good", frames)
    rgb = TYPESTORE.serialize_cdr(image(np.zeros((48, 48, 3), np.uint8), "rgb8", frames[8].stamp_ns,
                                        "camera_optical"), IMAGE)
    bag = rewrite_bag(good, tmp_path / "bad", lambda i, m: rgb if m.topic.endswith("depth/image_raw") and i == 8
                      else m.raw)
    expected = {"bad_depth": 1, "empty_depth": 1, "pose_jump": 1}
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "replay", str(bag), "--out", str(tmp_path / "r"),
                        "--fusion", "tsdf", "--semantics", "none", "--voxel-size", "0.05", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["dropped"] == expected and metrics["frames_processed"] == 9

    listener, _, start = live
    node = start({"queue_policy": "all", "input_qos": "reliable", "color_topic": "/camera/color/image_raw",
                  "sync_timeout_s": 5.0})
    assert play(bag, listener.domain, rate=2.0).returncode == 0
    assert listener.spin_until(lambda: sum(_counts(listener)) >= 12, 60), listener.diagnostics
    listener.spin_until(lambda: False, 1.0)
    d = listener.diagnostics
    assert {k[len("dropped_"):]: int(v) for k, v in d.items() if k.startswith("dropped_")} == expected, d
    assert d["frames_integrated"] == "9" and node.alive()


def test_poses_1000_km_out_map_exactly_with_a_map_origin(live):
    """UTM-sized poses: 0 points were published at 500 km. With map_origin_m near the robot the
    points (float64 x, y, z) and the mesh markers (posed at the origin) are exact world
    coordinates on the scene's surface."""
    import numpy as np

    from jointfusion_ros.data.analytic import demo_room
    from jointfusion_ros.ros.encode import mesh_from_markers, points_from_pointcloud2

    shift = np.array([1_000_000.0, -250_000.0, 0.0])
    listener, pub, start = live
    start({"queue_policy": "all", "input_qos": "reliable", "map_origin_m": "[1000000.0, -250000.0, 0.0]",
           "points_rate_hz": 2.0, "mesh_rate_hz": 2.0, "voxel_size_m": 0.04})
    for f in room_frames(n=8, size=48, with_semantics=False):
        f.T_W_C[:3, 3] += shift
        pub.frame(f)
    assert listener.spin_until(lambda: _counts(listener)[0] >= 8 and listener.points is not None
                               and listener.points.width > 100 and listener.markers, 60), listener.diagnostics
    cloud = points_from_pointcloud2(listener.points)
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)
    assert xyz.dtype == np.float64 and np.abs(xyz - shift).max() < 5.0  # world coordinates, 1000 km out
    scene = demo_room()
    assert np.percentile(np.abs(scene.sdf(xyz - shift)), 90) < 0.04
    tris = mesh_from_markers(listener.markers).reshape(-1, 3)
    assert len(tris) > 100 and np.percentile(np.abs(scene.sdf(tris - shift)), 90) < 0.04
    assert _counts(listener)[1] == 0


def test_a_shutdown_that_races_the_executors_wait_set_is_a_clean_stop(tmp_path, monkeypatch):
    """SIGINT can shut the context down while the executor builds its wait set; rclpy then raises
    RCLError ("the given context is not valid"). The node stops as on any SIGINT and saves."""
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import MultiThreadedExecutor

    from jointfusion_ros.ros import node as node_module

    def racing_spin(self):
        rclpy.try_shutdown()
        raise RCLError("failed to initialize wait set: the given context is not valid")

    monkeypatch.setattr(MultiThreadedExecutor, "spin", racing_spin)
    out = tmp_path / "saved"
    code = node_module.main(["mapper", "--ros-args", "-p", f"output_dir:={out}", "-p", "save_on_shutdown:=true",
                             "-p", "voxel_size_m:=0.05"])
    assert code == 0 and (out / "map.npz").is_file()

    def failing_spin(self):  # the same error with the context still up is a bug to see, not a stop
        raise RCLError("failed to initialize wait set: something else")

    monkeypatch.setattr(MultiThreadedExecutor, "spin", failing_spin)
    with pytest.raises(RCLError):
        node_module.main(["mapper", "--ros-args", "-p", f"output_dir:={tmp_path / 'other'}"])
