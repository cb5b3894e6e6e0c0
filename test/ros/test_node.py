"""The mapper node over real DDS on loopback (random ROS_DOMAIN_ID per test)."""

import contextlib
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import Listener, NodeProcess, make_room_bag, play, random_domain, room_gt_mesh, scene_frames

from jointfusion_ros.data.analytic import demo_room
from jointfusion_ros.evaluation.metrics import mesh_scores

BASE = {"voxel_size_m": 0.02, "min_weight": 0.5, "input_qos": "reliable", "mesh_rate_hz": 2.0,
        "points_rate_hz": 1.0, "occupancy_rate_hz": 1.0, "diagnostics_rate_hz": 2.0}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("room")
    return {"bag": make_room_bag(root / "bag", n=12, size=96), "gt": room_gt_mesh(root / "gt.ply"), "root": root}


def _wait_integrated(listener, n, timeout=90.0):
    return listener.spin_until(lambda: int(listener.diagnostics.get("frames_integrated", 0)) >= n, timeout)


@contextlib.contextmanager
def _node_playing(tmp_path, params, bag, rate, outputs=("mesh", "points", "occupancy")):
    """The node started with `params` and discovered, then `bag` played into it at `rate`.
    Yields (domain, node, listener), the listener subscribed to /diagnostics and `outputs`; it
    is closed afterwards."""
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs(outputs)
    try:
        with NodeProcess(domain, params, tmp_path / "node.log") as node:
            assert listener.spin_until(lambda: bool(listener.diagnostics), 30), f"node not discovered\n{node.stop()}"
            r = play(bag, domain, rate=rate)
            assert r.returncode == 0, r.stderr
            yield domain, node, listener
    finally:
        listener.close()


@pytest.fixture(scope="module")
def played(room, tmp_path_factory):
    """The node (classic fusion, lossless recipe) fed the room bag once; what it published, what a
    late subscriber received, and the results of ~/save_map and ~/reset. The tests below each
    check one part of it, so that one failure does not hide the others."""
    tmp = tmp_path_factory.mktemp("played")
    # classic fusion: this is about the node's plumbing (the learned default has its own test below);
    # a long sync timeout: on a loaded machine a pose may reach the node more than 1 s after its image
    params = dict(BASE, fusion="tsdf", queue_policy="all", semantics="topic", sync_timeout_s=5.0,
                  output_dir=str(tmp / "saved"))
    out = {"saved": tmp / "saved"}
    with _node_playing(tmp, params, room["bag"], 1.0) as (domain, node, listener):
        assert _wait_integrated(listener, 12), f"diagnostics: {listener.diagnostics}\n{node.stop()}"
        assert listener.spin_until(lambda: listener.mesh_msgs > 0 and listener.points is not None
                                   and listener.occupancy is not None, 20)
        listener.spin_until(lambda: False, 3.0)  # the last increments (mesh at 2 Hz)
        out["alive"] = node.alive()
        out.update(markers=dict(listener.markers), points=listener.points, occupancy=listener.occupancy,
                   diagnostics=dict(listener.diagnostics))
        late = Listener(domain, "late")
        late.subscribe_outputs()
        late.spin_until(lambda: len(late.markers) >= len(listener.markers) and late.points is not None, 20)
        out["late_markers"] = dict(late.markers)
        late.close()
        out["save"] = listener.trigger("/mapper/save_map")
        out["reset"] = listener.trigger("/mapper/reset")
        out["cleared"] = listener.spin_until(lambda: listener.diagnostics.get("blocks_allocated") == "0", 10)
        out["log"] = node.stop()
    return out


def test_the_node_integrates_every_frame_of_the_bag(played):
    d = played["diagnostics"]
    assert played["alive"] and d["frames_integrated"] == "12" and d["frames_dropped"] == "0", d
    assert float(d["processing_fps"]) > 0 and "Traceback" not in played["log"]
    # the stalls and the outputs' CPU: the slowest frame took at least the median integration, and
    # meshing (at 2 Hz over 12 frames) and the point cloud have taken CPU time
    assert float(d["frame_ms_max"]) >= float(d["stage_ms_integrate"]) > 0
    assert 0 <= float(d["lock_wait_ms_max"]) <= float(d["frame_ms_max"])
    assert float(d["output_cpu_s_mesh"]) > 0 and float(d["output_cpu_s_points"]) > 0, d
    assert re.search(r"\[mapper\] output CPU s: .*mesh \d", played["log"]), played["log"]


def test_outputs_nobody_subscribes_to_cost_no_cpu_and_a_first_subscriber_gets_them_whole(room, tmp_path):
    """Meshing, the point cloud's welding and the occupancy grid run only for subscribers (the
    mitigation of shared/reference/ros_anchors.md: gate on the subscription count); one that
    subscribes later gets the whole mesh, the points and the grid of the map built meanwhile."""
    params = dict(BASE, fusion="tsdf", queue_policy="all", sync_timeout_s=5.0)
    with _node_playing(tmp_path, params, room["bag"], 1.0, outputs=()) as (domain, node, listener):
        assert _wait_integrated(listener, 12), f"diagnostics: {listener.diagnostics}\n{node.stop()}"
        listener.spin_until(lambda: False, 2.5)  # several output ticks (mesh 2 Hz, points and grid 1 Hz)
        idle = dict(listener.diagnostics)
        late = Listener(domain, "late")
        late.subscribe_outputs()
        got = late.spin_until(lambda: len(late.markers) > 0 and late.points is not None
                              and late.occupancy is not None, 20)
        late.spin_until(lambda: False, 1.5)  # the rest of the first full resend, if split
        markers, points, occupancy = dict(late.markers), late.points, late.occupancy
        late.close()
        log = node.stop()
    # the outputs' timers ran, but did nothing: no meshing, no welding, no grid
    assert idle["frames_integrated"] == "12", idle
    for name in ("mesh", "points", "occupancy"):
        assert float(idle.get(f"output_cpu_s_{name}", "0")) < 0.02, (name, idle)
    assert got and "Traceback" not in log, log
    from jointfusion_ros.ros.encode import mesh_from_markers

    assert len(mesh_from_markers(markers)) > 1000  # the whole room, not the last increment
    assert points.width > 1000 and occupancy.info.width > 0


def test_the_mesh_markers_lie_on_the_scene_surface(room, played):
    from jointfusion_ros.evaluation.io import read_labelled_ply
    from jointfusion_ros.ros.encode import mesh_from_markers

    tris = mesh_from_markers(played["markers"])
    assert len(tris) > 1000
    verts = tris.reshape(-1, 3)
    gt = read_labelled_ply(room["gt"])
    scores = mesh_scores(verts, np.arange(len(verts)).reshape(-1, 3), gt.vertices, gt.faces, n_samples=40000)
    assert scores.precision[1] > 95 and scores.fscore[1] > 40, scores  # 2 cm


def test_the_point_cloud_carries_the_true_labels(played):
    from jointfusion_ros.ros.encode import points_from_pointcloud2

    cloud = points_from_pointcloud2(played["points"])
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
    assert len(cloud) > 1000
    assert np.mean(demo_room().label_at(xyz) == cloud["label"]) > 0.95


def test_the_occupancy_grid_has_free_and_occupied_cells(played):
    occ = np.array(played["occupancy"].data, dtype=np.int8)
    assert (occ == 100).sum() > 50 and (occ == 0).sum() > 50


def test_a_late_subscriber_receives_the_whole_mesh(played):
    from jointfusion_ros.ros.encode import mesh_from_markers

    assert len(mesh_from_markers(played["late_markers"])) == len(mesh_from_markers(played["markers"])) > 1000


def test_save_and_reset_services(played):
    assert played["save"].success, played["save"].message
    assert played["reset"].success and played["cleared"]  # reset empties the map
    assert (played["saved"] / "mesh.ply").is_file() and (played["saved"] / "map.npz").is_file()


def test_the_saved_map_scores_as_the_offline_replay(room, played, tmp_path):
    out = tmp_path / "offline"
    cmd = [sys.executable, "-m", "jointfusion_ros.cli"]
    r = subprocess.run(cmd + ["replay", str(room["bag"]), "--out", str(out), "--voxel-size", "0.02", "--min-weight",
                              "0.5", "--semantics", "topic", "--fusion", "tsdf", "--quiet"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    evals = []
    for mesh in (played["saved"] / "mesh.ply", out / "mesh.ply"):
        r = subprocess.run(cmd + ["eval", "--gt", str(room["gt"]), str(mesh), "--samples", "40000", "--out",
                                  str(tmp_path / f"{len(evals)}.json")], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        evals.append(json.loads((tmp_path / f"{len(evals)}.json").read_text()))
    assert evals[0]["geometry"]["fscore"] == pytest.approx(evals[1]["geometry"]["fscore"], abs=0.5)
    assert evals[0]["semantics"]["miou"] == pytest.approx(evals[1]["semantics"]["miou"], abs=0.5)


def test_the_node_labels_the_map_with_its_own_segmenter(tmp_path):
    """semantics:=net with the shipped light weights (and fusion:=v1, label_update:=vote): a
    generated test scene without label images comes out as a labelled mesh and point cloud, mostly
    with the right classes; the segmenter labels each frame on its own thread, beside integration."""
    from scipy.spatial import cKDTree

    from jointfusion_ros.data.bags import write_bag
    from jointfusion_ros.ros.encode import points_from_pointcloud2

    frames, gt = scene_frames(seed=100, n=10, size=128)
    bag = write_bag(tmp_path / "scene", frames)
    # the learned fusion (auto picks classic fusion on a CPU) and the label rule the others do not use
    params = dict(BASE, fusion="v1", queue_policy="all", semantics="net", label_update="vote")
    with _node_playing(tmp_path, params, bag, 1.0) as (_, node, listener):
        assert _wait_integrated(listener, 10), f"diagnostics: {listener.diagnostics}\n{node.stop()}"
        listener.points = None
        assert listener.spin_until(lambda: listener.points is not None and len(listener.markers) > 0, 20)
        assert node.alive() and listener.diagnostics["frames_dropped"] == "0"
    cloud = points_from_pointcloud2(listener.points)
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
    d, idx = cKDTree(gt.vertices).query(xyz)
    near = d < 0.03
    truth, label = gt.labels[idx[near]], cloud["label"][near]
    assert near.sum() > 1000 and (label > 0).mean() > 0.95
    agree = float(np.mean(truth == label))
    majority = max(float(np.mean(truth == c)) for c in np.unique(truth))
    assert agree > max(0.6, majority + 0.1), (agree, majority)  # beats labelling everything as the commonest class
    assert len(np.unique(label)) >= 3


def test_latest_policy_at_4x_drops_backlog_and_stays_up(room, tmp_path):
    fast = make_room_bag(tmp_path / "fast", n=24, size=128, period_ns=50_000_000, with_semantics=False)
    params = dict(BASE, voxel_size_m=0.01, queue_policy="latest", save_on_shutdown=True, output_dir=str(tmp_path / "o"))
    with _node_playing(tmp_path, params, fast, 4.0) as (_, node, listener):
        # (a frame the worker is integrating has left the queue but is not counted yet)
        assert listener.spin_until(lambda: int(listener.diagnostics.get("dropped_backlog", 0)) > 0
                                   and listener.diagnostics.get("queue_length") == "0"
                                   and int(listener.diagnostics.get("frames_integrated", 0)) > 0, 60), (
            f"{listener.diagnostics}\n{node.stop()}")  # the node's log says where a stalled frame is
        assert node.alive()
        integrated = int(listener.diagnostics["frames_integrated"])
        assert 0 < integrated < 24
        log = node.stop(sig=signal.SIGTERM)
    assert node.proc.returncode == 0
    assert "frames integrated" in log and (tmp_path / "o" / "map.npz").is_file()  # saved on SIGTERM
    assert "with tsdf (fusion auto)" in log  # the default on a CPU: projective classic fusion
    assert "mesh marker messages published" in log and "median stage ms: label" in log
    # the final count, not the diagnostics' one: frames still in the synchroniser or in the
    # worker's hands when the diagnostics were read are integrated before the node stops
    final = re.search(r"\[mapper\] (\d+) frames integrated", log)
    assert final and integrated <= int(final.group(1)) < 24, log
    latency = re.search(r"\[mapper\] median latency ms: ([0-9.]+) \(last (\d+) frames\)", log)
    assert latency and float(latency.group(1)) > 0 and 0 < int(latency.group(2)) <= int(final.group(1)), log
    # a saved map is loaded at start, and mapping goes on from it
    with np.load(tmp_path / "o" / "map.npz") as saved:
        blocks = saved["block_coords"].shape[0]
    assert blocks > 0
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs()
    params = dict(BASE, voxel_size_m=0.01, load_map_path=str(tmp_path / "o" / "map.npz"))
    with NodeProcess(domain, params, tmp_path / "node2.log"):
        assert listener.spin_until(lambda: listener.diagnostics.get("blocks_allocated") == str(blocks), 30)
        assert listener.spin_until(lambda: len(listener.markers) > 0, 30)  # its mesh is published
    listener.close()


def test_bad_input_is_counted_and_the_map_survives(tmp_path):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image

    from jointfusion_ros.core.transforms import quaternion_from_matrix
    from jointfusion_ros.data import analytic
    from jointfusion_ros.ros.encode import header, image_msg

    domain = random_domain()
    params = dict(BASE, queue_policy="all", sync_timeout_s=0.3, color_topic="/camera/color/image_raw")
    listener = Listener(domain)
    listener.subscribe_outputs()
    n = listener.node
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    pub_d = n.create_publisher(Image, "/camera/depth/image_raw", qos)
    pub_c = n.create_publisher(Image, "/camera/color/image_raw", qos)
    pub_i = n.create_publisher(CameraInfo, "/camera/depth/camera_info", qos)
    pub_p = n.create_publisher(PoseStamped, "/camera/pose", qos)
    scene = demo_room()
    K = analytic.pinhole(64, 64, 90.0)
    poses = analytic.orbit_poses(16, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)[:8]  # 0.43 m apart
    t0 = 1_700_000_000_000_000_000

    def pose_msg(T, stamp):
        m = PoseStamped(header=header(stamp, "map"))
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in T[:3, 3])
        q = quaternion_from_matrix(T[:3, :3])
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = (float(v) for v in q)
        return m

    def info_msg(stamp):
        m = CameraInfo(header=header(stamp, "cam"), width=64, height=64)
        m.k = [float(v) for v in K.reshape(-1)]
        return m

    with NodeProcess(domain, params, tmp_path / "node.log") as node:
        end = time.monotonic() + 10
        while pub_d.get_subscription_count() == 0 and time.monotonic() < end:
            listener.spin_until(lambda: False, 0.1)
        # depth without camera info: dropped once stamp time passes the timeout
        depth, _ = scene.render(K, poses[0], 64, 64)
        pub_p.publish(pose_msg(poses[0], t0))
        pub_d.publish(image_msg(depth, "32FC1", t0, "cam"))
        listener.spin_until(lambda: False, 0.3)
        pub_p.publish(pose_msg(poses[0], t0 + 500_000_000))
        assert listener.spin_until(lambda: int(listener.diagnostics.get("dropped_no_camera_info", 0)) == 1, 10)
        stamp = t0 + 1_000_000_000
        for i, T in enumerate(poses):
            stamp += 200_000_000
            depth, labels = scene.render(K, T, 64, 64)
            depth = depth.copy()
            depth[:5, :5] = np.nan  # invalid pixels
            depth[5:8, :5] = np.inf
            pub_i.publish(info_msg(stamp))
            pub_p.publish(pose_msg(T, stamp))
            pub_c.publish(image_msg(np.zeros((64, 64, 3), np.uint8), "rgb8", stamp, "cam"))
            pub_d.publish(image_msg(depth, "32FC1", stamp, "cam"))
            listener.spin_until(lambda: False, 0.15)
        # wrong encoding, mismatched sizes, out-of-order stamp, a pose far away
        pub_d.publish(image_msg(np.zeros((64, 64, 3), np.uint8), "rgb8", stamp + 10, "cam"))
        stamp += 200_000_000
        pub_p.publish(pose_msg(poses[0], stamp))
        pub_d.publish(image_msg(np.ones((32, 32), np.float32), "32FC1", stamp, "cam"))
        pub_d.publish(image_msg(np.ones((64, 64), np.float32), "32FC1", t0 + 1_200_000_000, "cam"))
        stamp += 200_000_000
        far = poses[0].copy()
        far[:3, 3] += [30.0, 0.0, 0.0]
        pub_p.publish(pose_msg(far, stamp))
        pub_d.publish(image_msg(np.ones((64, 64), np.float32), "32FC1", stamp, "cam"))
        stamp += 200_000_000
        # a colour image of another aspect ratio (not registered to the depth image): the frame goes
        # on without it
        pub_c.publish(image_msg(np.zeros((10, 16, 3), np.uint8), "rgb8", stamp, "cam"))
        pub_p.publish(pose_msg(poses[-1], stamp))  # (the last accepted pose: no jump)
        pub_d.publish(image_msg(scene.render(K, poses[-1], 64, 64)[0], "32FC1", stamp, "cam"))
        stamp += 200_000_000
        pub_p.publish(pose_msg(poses[1], stamp))  # pushes time on so pending frames resolve

        expected = {"bad_depth": 1, "size_mismatch": 1, "out_of_order": 1, "pose_jump": 1, "no_camera_info": 1}

        def settled():
            d = listener.diagnostics
            return all(int(d.get(f"dropped_{k}", 0)) == v for k, v in expected.items())

        assert listener.spin_until(settled, 30), str({k: v for k, v in listener.diagnostics.items() if "drop" in k or "integr" in k})
        assert node.alive()
        assert listener.spin_until(lambda: listener.diagnostics.get("frames_integrated") == "9"
                                   and listener.diagnostics.get("queue_length") == "0", 30), listener.diagnostics
        listener.spin_until(lambda: False, 1.0)
        assert listener.diagnostics["frames_integrated"] == "9"
        assert listener.diagnostics.get("errors_size_mismatch_color") == "1", listener.diagnostics
        assert int(listener.diagnostics["frames_dropped"]) == sum(expected.values())
        assert listener.spin_until(lambda: len(listener.markers) > 0, 10)
        from jointfusion_ros.ros.encode import mesh_from_markers

        verts = mesh_from_markers(listener.markers).reshape(-1, 3).astype(np.float64)
        assert np.percentile(np.abs(scene.sdf(verts)), 95) < 0.02  # the bad frames left no trace
        log = node.stop()
    listener.close()
    assert "Traceback" not in log and "frames integrated" in log


def test_help_and_bad_parameters_exit_cleanly(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.ros.node", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "voxel_size_m" in r.stdout and "save_map" in r.stdout
    domain = random_domain()
    node = NodeProcess(domain, {"voxel_size_m": -1.0}, tmp_path / "bad.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "mapper: error: bad parameter" in log and "Traceback" not in log
    node = NodeProcess(domain, {"label_update": "median"}, tmp_path / "bad_rule.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "label_update must be one of" in log and "Traceback" not in log
    node = NodeProcess(domain, {"load_map_path": str(tmp_path / "missing.npz")}, tmp_path / "bad2.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "map file not found" in log
    node = NodeProcess(domain, {"fusion": "v2", "checkpoint": str(tmp_path / "missing.safetensors")},
                       tmp_path / "bad3.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "fusion weights not found" in log and "Traceback" not in log
    node = NodeProcess(domain, {"semantics": "net", "seg_checkpoint": str(tmp_path / "missing.safetensors")},
                       tmp_path / "bad4.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "segmentation weights not found" in log and "Traceback" not in log
    node = NodeProcess(domain, {"semantics": "net", "seg_scales": "[1.0, 9.0]"}, tmp_path / "bad5.log")
    node.proc.wait(60)
    log = node.stop()
    assert node.proc.returncode == 1 and "segmentation scales must be" in log and "Traceback" not in log


def test_a_converted_dataset_bag_feeds_the_node(room, tmp_path):
    """`convert` output plays into the node: /tf (no tf2_msgs package here) is skipped with a line,
    the PoseStamped, images and camera info drive the mapper."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
    import dataset_fixtures as fx
    from ros_helpers import room_frames

    from jointfusion_ros.cli import main

    fx.write_scannet_export(tmp_path / "export", room_frames(n=12, size=96))
    assert main(["convert", "scannet", str(tmp_path / "export"), "--out", str(tmp_path / "bag"), "--hz", "5",
                 "--quiet"]) == 0
    domain = random_domain()
    listener = Listener(domain)
    listener.subscribe_outputs()
    params = dict(BASE, fusion="tsdf", queue_policy="all", semantics="none")
    try:
        with NodeProcess(domain, params, tmp_path / "node.log") as node:
            assert listener.spin_until(lambda: bool(listener.diagnostics), 30), f"node not discovered\n{node.stop()}"
            r = play(tmp_path / "bag", domain)
            assert r.returncode == 0, r.stderr
            assert "skipping /tf: its message type tf2_msgs/msg/TFMessage" in r.stderr
            assert _wait_integrated(listener, 12), f"diagnostics: {listener.diagnostics}\n{node.stop()}"
            assert node.alive()
    finally:
        listener.close()


def test_the_node_maps_image_transport_compressed_topics(tmp_path):
    """A bag recorded with image_transport's plugins (depth `compressedDepth`, colour JPEG, labels
    PNG): topic names ending in the transport subscribe to CompressedImage, and the map gets the
    true labels."""
    from jointfusion_ros.data.bags import write_bag
    from jointfusion_ros.ros.encode import points_from_pointcloud2
    from ros_helpers import room_frames

    bag = write_bag(tmp_path / "bag", room_frames(n=12, size=96), compression="jpeg")
    params = dict(BASE, fusion="tsdf", queue_policy="all", semantics="topic", sync_timeout_s=5.0,
                  depth_topic="/camera/depth/image_raw/compressedDepth",
                  color_topic="/camera/color/image_raw/compressed",
                  label_topic="/camera/semantic/image_raw/compressed")
    with _node_playing(tmp_path, params, bag, 1.0) as (domain, node, listener):
        assert _wait_integrated(listener, 12), f"diagnostics: {listener.diagnostics}\n{node.stop()}"
        assert listener.spin_until(lambda: listener.points is not None, 20)
        d = dict(listener.diagnostics)
        assert node.alive() and d["frames_dropped"] == "0", d
        assert not any(k.startswith(("errors_bad", "dropped_bad")) and v != "0" for k, v in d.items()), d
        cloud = points_from_pointcloud2(listener.points)
        xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
        assert len(cloud) > 1000 and np.mean(demo_room().label_at(xyz) == cloud["label"]) > 0.95
        log = node.stop()
    assert "Traceback" not in log
