"""Helpers for the bag and DDS tests: synthetic bags, the node as a process, a listener."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from jointfusion_ros.core.export import write_ply
from jointfusion_ros.data import analytic
from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.data.bags import write_bag
from jointfusion_ros.resources import load_label_map

ROOM_LO = np.array([-2.05, -1.55, -0.05])
ROOM_HI = np.array([2.05, 1.55, 2.55])


def room_frames(n=16, size=96, period_ns=200_000_000, with_semantics=True):
    scene = analytic.demo_room()
    K = analytic.pinhole(size, size, 90.0)
    palette = load_label_map().palette()
    out = []
    for i, T in enumerate(analytic.orbit_poses(n, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)):
        depth, labels = scene.render(K, T, size, size)
        rgb = scene.render_rgb(K, T, depth, labels, palette)
        conf = np.full(depth.shape, 0.9, np.float32) if with_semantics else None
        out.append(FrameArrays(1_700_000_000_000_000_000 + i * period_ns, depth, K, T, rgb,
                            labels if with_semantics else None, conf))
    return out


def scene_frames(seed=100, n=10, size=128, period_ns=200_000_000):
    """Colour, depth and pose (no labels) of a generated test scene, with its exact mesh."""
    from jointfusion_ros.data.scene_truth import scene_gt_mesh
    from jointfusion_ros.data.scenes import generate_scene

    scene = generate_scene(seed, n_frames=n)
    K = analytic.pinhole(size, size, 90.0)
    out = []
    for i, T in enumerate(scene.poses):
        depth, rgb, _ = scene.render(K, T, size, size)
        out.append(FrameArrays(1_700_000_000_000_000_000 + i * period_ns, depth, K, T, rgb, None, None))
    return out, scene_gt_mesh(scene, 0.02, load_label_map().palette())


def make_room_bag(path: Path, storage="mcap", depth_encoding="16UC1", **kw) -> Path:
    return write_bag(path, room_frames(**kw), storage=storage, depth_encoding=depth_encoding)


def rewrite_bag(src: Path, dst: Path, edit) -> Path:  # noqa: ANN001
    """The bag's messages again, each raw CDR payload replaced by `edit(index_on_topic, message)`
    (a `BagMessage`; return its `raw` to keep it). Chunk checksums are written as our bags have."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin

    from jointfusion_ros.data.bags import TYPESTORE, add_chunk_crcs, read_bag

    conns: dict[str, object] = {}
    seen: dict[str, int] = {}
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for m in read_bag(src):
            if m.topic not in conns:
                conns[m.topic] = writer.add_connection(m.topic, m.msgtype, typestore=TYPESTORE)
            i = seen[m.topic] = seen.get(m.topic, -1) + 1
            writer.write(conns[m.topic], m.log_time_ns, edit(i, m))
    for f in dst.glob("*.mcap"):
        add_chunk_crcs(f)
    return dst


def room_gt_mesh(path: Path) -> Path:
    mesh = analytic.ground_truth_mesh(analytic.demo_room(), ROOM_LO, ROOM_HI, 0.02, load_label_map().palette())
    write_ply(path, mesh)
    return path


def ros_env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain), AMENT_PREFIX_PATH=sys.prefix,
               PYTHONUNBUFFERED="1")
    return env


def random_domain() -> int:
    return random.SystemRandom().randint(1, 100)


class NodeProcess:
    """The mapper node in its own process (started as `python -m`, stopped with SIGINT)."""

    def __init__(self, domain: int, params: dict[str, object], log_path: Path) -> None:
        args = [sys.executable, "-m", "jointfusion_ros.ros.node", "--ros-args"]
        for k, v in params.items():
            val = str(v).lower() if isinstance(v, bool) else str(v)
            args += ["-p", f"{k}:={val}"]
        self.log_path = log_path
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen(args, env=ros_env(domain), stdout=self._log, stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout=30.0, sig=signal.SIGINT) -> str:
        if self.alive():
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.log_path.read_text()

    def __enter__(self) -> "NodeProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def play(bag: Path, domain: int, rate=1.0, wait=10.0, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "play", str(bag), "--rate", str(rate),
                           "--wait", str(wait)], env=ros_env(domain), capture_output=True, text=True, timeout=timeout)


class Listener:
    """An rclpy context in the test process, subscribed to the node's outputs."""

    def __init__(self, domain: int, name="listener") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.domain = domain
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.markers: dict[int, object] = {}
        self.mesh_msgs = 0
        self.points = None
        self.occupancy = None
        self.diagnostics: dict[str, str] = {}

    def subscribe_outputs(self, outputs: tuple[str, ...] = ("mesh", "points", "occupancy")) -> None:
        """/diagnostics and the node's `outputs` (of mesh, points, occupancy)."""
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import OccupancyGrid
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import Marker, MarkerArray

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

        def on_mesh(msg):
            self.mesh_msgs += 1
            for m in msg.markers:
                if m.action == Marker.DELETE:
                    self.markers.pop(m.id, None)
                else:
                    self.markers[m.id] = m

        def on_points(msg):
            self.points = msg

        def on_occupancy(msg):
            self.occupancy = msg

        def on_diag(msg):
            for st in msg.status:
                if st.name.startswith("jointfusion_ros"):
                    self.diagnostics = {kv.key: kv.value for kv in st.values}

        mesh_qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        if "mesh" in outputs:
            self.node.create_subscription(MarkerArray, "/mapper/mesh", on_mesh, mesh_qos)
        if "points" in outputs:
            self.node.create_subscription(PointCloud2, "/mapper/points", on_points, latched)
        if "occupancy" in outputs:
            self.node.create_subscription(OccupancyGrid, "/mapper/occupancy", on_occupancy, latched)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)

    def spin_until(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.1)
            if predicate():
                return True
        return False

    def trigger(self, service: str, timeout_s=30.0):
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, service)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise TimeoutError(f"service {service} not available")
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, timeout_s)
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


class Publisher:
    """Reliable publishers of depth, camera info and pose in the listener's context (raw CDR)."""

    def __init__(self, listener: Listener) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image

        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
        n = listener.node
        self.listener = listener
        self.depth = n.create_publisher(Image, "/camera/depth/image_raw", qos)
        self.info = n.create_publisher(CameraInfo, "/camera/depth/camera_info", qos)
        self.pose = n.create_publisher(PoseStamped, "/camera/pose", qos)

    def wait_matched(self, timeout_s: float = 15.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and min(p.get_subscription_count() for p in (self.depth, self.info, self.pose)) == 0:
            self.listener.spin_until(lambda: False, 0.1)

    def frame(self, f, depth_stamp=None, pose_stamp=None, pose_frame="map") -> None:  # noqa: ANN001
        from jointfusion_ros.data.bags import TYPESTORE, camera_info, image, pose_stamped

        h, w = f.depth_m.shape
        d = np.clip(np.round(np.nan_to_num(f.depth_m) * 1000), 0, 65535).astype(np.uint16)
        ds = f.stamp_ns if depth_stamp is None else depth_stamp
        ps = f.stamp_ns if pose_stamp is None else pose_stamp
        ser = TYPESTORE.serialize_cdr
        self.info.publish(ser(camera_info(f.K, w, h, ds, "cam"), "sensor_msgs/msg/CameraInfo").tobytes())
        self.pose.publish(ser(pose_stamped(f.T_W_C, ps, pose_frame), "geometry_msgs/msg/PoseStamped").tobytes())
        self.depth.publish(ser(image(d, "16UC1", ds, "cam"), "sensor_msgs/msg/Image").tobytes())
