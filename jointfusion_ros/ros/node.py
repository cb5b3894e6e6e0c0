"""The `mapper` ROS 2 node: a thin adapter around `jointfusion_ros.core.Mapper`.

Callbacks convert a message, hand it to the synchroniser and return; a worker thread runs
`mapper.integrate(frame)`; timers publish what the mapper holds. DESIGN.md §4.3 is the interface.
"""

from __future__ import annotations

import collections
import signal
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from jointfusion_ros.core.frame import FrameArrays, FrameError
from jointfusion_ros.core.kernel_runtime import KernelError
from jointfusion_ros.core.mapper import Mapper, MapFileError, MapRangeError, points_of, weld_chunks
from jointfusion_ros.core.occupancy import occupancy_grid
from jointfusion_ros.models.checkpoint import CheckpointError
from jointfusion_ros.models.factory import make_fusion
from jointfusion_ros.models.segmenter import Segmenter
from jointfusion_ros.outputs import check_output_dir, write_outputs
from jointfusion_ros.resources import load_label_map
from jointfusion_ros.ros import decode, encode
from jointfusion_ros.ros.mesh_publisher import MeshPublisher
from jointfusion_ros.ros.params import PARAMS, coerce, help_text, unknown_names, validate
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     history=HistoryPolicy.KEEP_LAST)
# Mesh increments must not overwrite each other in a subscriber's queue: keep a deeper history
# (a late subscriber also gets a full resend as soon as the node sees it).
MESH_QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      history=HistoryPolicy.KEEP_LAST)


LOSSLESS_QUEUE = 1000  # synchroniser buffers with queue_policy all [messages per input]


class StartupError(RuntimeError):
    """The node cannot start with its parameters (one-line reason)."""


class MapperNode(Node):
    """Subscribes to depth, colour, camera info and pose; publishes the semantic map."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("mapper", **kwargs)
        # dynamic typing: a wrong type is our one-line error, not rclpy's traceback
        for p in PARAMS:
            self.declare_parameter(p.name, p.default, ParameterDescriptor(description=p.description, read_only=p.read_only,
                                                                          dynamic_typing=True))
        for name in unknown_names(getattr(self, "_parameter_overrides", {})):
            self.get_logger().warning(f"unknown parameter {name}: ignored")
        self.p = coerce({p.name: self.get_parameter(p.name).value for p in PARAMS})
        try:
            config = validate(self.p)
            check_output_dir(self.p["output_dir"])
        except (ValueError, TypeError, RuntimeError) as exc:  # torch.device raises RuntimeError
            raise StartupError(f"bad parameter: {exc}") from None
        try:
            label_map = load_label_map(str(self.p["label_map"]))
            fusion = make_fusion(config, str(self.p["checkpoint"]) or None)
            self.segmenter = None
            if self.p["semantics"] == "net":
                if not self.p["color_topic"]:
                    raise StartupError("semantics net needs a colour image: set color_topic")
                self.segmenter = Segmenter(source=str(self.p["seg_checkpoint"]) or "light", device=config.map.device,
                                           flip=bool(self.p["seg_flip"]))
            self.mapper = Mapper(config, label_map, fusion=fusion)
            self.mapper.integrator.warm_up()  # compile or load the kernels now, not on the first frame
            if self.mapper.fusion_semantics and self.p["semantics"] == "none":
                self.get_logger().warning(f"fusion {config.integrator.fusion} takes a semantic input, but semantics is "
                                          "none: it sees every pixel as unlabeled")
            if self.p["load_map_path"]:
                self.mapper.load(self.p["load_map_path"])
                self.get_logger().info(f"continuing from {self.p['load_map_path']} ({self.mapper.map.n_blocks} blocks)")
        except (MapFileError, CheckpointError, KernelError, FileNotFoundError, ValueError, RuntimeError) as exc:
            raise StartupError(str(exc)) from None

        self.lock = threading.Lock()  # guards the mapper
        self.sync_lock = threading.Lock()
        want = ("color",) if self.p["color_topic"] else ()
        if self.p["semantics"] == "topic":
            want += ("labels", "confidence") if self.p["confidence_topic"] else ("labels",)
        # lossless: a burst may bring one stream far ahead of the others (poses decode faster than
        # depth images); buffers keep only what is still to be matched
        queue = int(self.p["queue_size"]) if self.p["queue_policy"] == "latest" else max(int(self.p["queue_size"]),
                                                                                        LOSSLESS_QUEUE)
        self.sync = FrameSynchronizer(int(self.p["sync_tolerance_s"] * 1e9), int(self.p["sync_timeout_s"] * 1e9),
                                      queue, want, clock=time.monotonic_ns,
                                      max_stamp_jump_ns=int(self.p["max_stamp_jump_s"] * 1e9))
        self.pose_filter = PoseJumpFilter(float(self.p["max_pose_jump_m"]))
        self.drops: collections.Counter[str] = collections.Counter()
        self.errors: collections.Counter[str] = collections.Counter()
        self.received: collections.Counter[str] = collections.Counter()
        self.started_wall = time.monotonic()
        self.work: collections.deque[tuple[FrameArrays, float]] = collections.deque()
        self.work_cv = threading.Condition()
        self.stop = threading.Event()
        self.receipt_wall: dict[int, float] = {}
        self.integrated = 0
        self.frame_times: collections.deque[float] = collections.deque(maxlen=50)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=50)
        self.last_warn: dict[str, float] = {}
        self.camera_frame: str | None = None  # the first image's frame_id: all images should share it
        self.frame_warned: set[tuple[str, str]] = set()

        # one group per input and per output: a burst of depth images never starves the pose
        # stream (each callback runs in order with itself), a slow mesh update never the others
        services = MutuallyExclusiveCallbackGroup()
        if self.p["input_qos"] == "sensor":
            qos = qos_profile_sensor_data
        elif self.p["queue_policy"] == "all":  # the lossless recipe: DDS keeps every message until it is taken
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
        else:
            qos = QoSProfile(depth=max(10, int(self.p["queue_size"])), reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(Image, self.p["depth_topic"], self._on_depth, qos, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(CameraInfo, self.p["info_topic"], self._on_info, qos, callback_group=MutuallyExclusiveCallbackGroup())
        if self.p["pose_type"] == "odometry":
            self.create_subscription(Odometry, self.p["pose_topic"], self._on_odometry, qos, callback_group=MutuallyExclusiveCallbackGroup())
        else:
            self.create_subscription(PoseStamped, self.p["pose_topic"], self._on_pose, qos, callback_group=MutuallyExclusiveCallbackGroup())
        if "color" in want:
            self.create_subscription(Image, self.p["color_topic"], self._image_cb("color", decode.rgb_from_image), qos,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if "labels" in want:
            self.create_subscription(Image, self.p["label_topic"], self._image_cb("labels", decode.labels_from_image),
                                     qos, callback_group=MutuallyExclusiveCallbackGroup())
        if "confidence" in want:
            self.create_subscription(Image, self.p["confidence_topic"],
                                     self._image_cb("confidence", decode.confidence_from_image), qos,
                                     callback_group=MutuallyExclusiveCallbackGroup())

        self.mesh_pub = self.create_publisher(MarkerArray, "~/mesh", MESH_QOS)
        self.mesh_stream = MeshPublisher(self.mesh_pub, self.p["world_frame"])
        self.points_pub = self.create_publisher(PointCloud2, "~/points", LATCHED)
        self.occupancy_pub = self.create_publisher(OccupancyGrid, "~/occupancy", LATCHED)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        for rate, fn in ((self.p["mesh_rate_hz"], self._publish_mesh), (self.p["points_rate_hz"], self._publish_points),
                         (self.p["occupancy_rate_hz"], self._publish_occupancy),
                         (self.p["diagnostics_rate_hz"], self._publish_diagnostics)):
            if rate > 0:
                self.create_timer(1.0 / rate, self._guarded(fn), callback_group=MutuallyExclusiveCallbackGroup())
        # frames waiting for a message that never comes time out on the wall clock even when no
        # further message arrives (else the last frame of a stream could wait, uncounted, forever)
        self.create_timer(0.2, self._guarded(self._expire_pending), callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(Trigger, "~/save_map", self._on_save, callback_group=services)
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=services)
        self.create_service(Trigger, "~/resend_mesh", self._on_resend, callback_group=services)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.worker = threading.Thread(target=self._work_loop, name="jointfusion-integrate", daemon=True)
        self.worker.start()
        self.get_logger().info(
            f"mapping {self.p['depth_topic']} + {self.p['pose_topic']} at {config.map.voxel_size_m * 100:.1f} cm voxels "
            f"on {config.map.device} ({self.p['queue_policy']} policy)")

    # ------------------------------------------------------------------ inputs
    def _warn(self, reason: str, text: str, count: int | None = None) -> None:
        now = time.monotonic()
        if now - self.last_warn.get(reason, -1e9) > 2.0:
            self.last_warn[reason] = now
            n = self.drops[reason] + self.errors[reason] if count is None else count
            self.get_logger().warning(f"{text} ({n} so far)")

    def _drop(self, reason: str, text: str) -> None:
        self.drops[reason] += 1
        self._warn(reason, text)

    def _ignore(self, reason: str, text: str) -> None:
        """A message left out (the frame it belonged to may still be integrated)."""
        self.errors[reason] += 1
        self._warn(reason, text)

    SYNC_REASONS = {"no_pose": "no pose within sync_tolerance_s", "no_camera_info": "no camera info received",
                    "size_mismatch": "image size differs from the camera info", "out_of_order": "stamp not after the "
                    "last integrated frame", "sync_overflow": "synchroniser queue full", "stamp_jump": "stamp far "
                    "from the depth stream (max_stamp_jump_s)"}

    def _expire_pending(self) -> None:
        with self.sync_lock:
            if self.sync.pending:
                self._poll_sync()

    def _poll_sync(self) -> None:
        """Match what can be matched (under sync_lock) and log new synchroniser drops, throttled."""
        before = dict(self.sync.drops)
        rejected = dict(self.sync.rejected)
        self._enqueue(self.sync.poll())
        for reason, n in self.sync.drops.items():
            if n > before.get(reason, 0):
                self._warn(reason, f"dropped depth image: {self.SYNC_REASONS.get(reason, reason)}", n)
        for stream, n in self.sync.rejected.items():
            if n > rejected.get(stream, 0):
                self._warn(f"rejected_{stream}", f"ignored a {stream} message stamped far from its stream "
                           "(max_stamp_jump_s)", n)

    def _check_frame(self, stream: str, frame_id: str, expected: str | None) -> None:
        """Warn once per stream and frame when a message's frame_id is not the one the map assumes
        (the node does no TF: a pose in `odom` is used as if it were in `world_frame`)."""
        frame_id = frame_id.lstrip("/")
        if expected is None:  # images: all in the depth image's frame
            expected = self.camera_frame = self.camera_frame or frame_id
        if frame_id != expected and (stream, frame_id) not in self.frame_warned:
            self.frame_warned.add((stream, frame_id))
            self.errors[f"frame_mismatch_{stream}"] += 1
            what = "world_frame" if stream == "pose" else "the depth image's frame"
            self.get_logger().warning(f"{stream} messages are in frame {frame_id!r}, but {what} is {expected!r}: used "
                                      "as they are (the node does not transform between frames)")

    def _on_depth(self, msg: Image) -> None:
        self.received["depth"] += 1
        self._check_frame("depth", msg.header.frame_id, None)
        try:
            depth = decode.depth_from_image(msg)
            stamp = decode.stamp_ns(msg.header)
        except decode.ConversionError as exc:
            self._drop("bad_depth", f"dropped depth image: {exc}")
            return
        self.receipt_wall[stamp] = time.monotonic()
        if len(self.receipt_wall) > 1000:
            self.receipt_wall.pop(next(iter(self.receipt_wall)))
        with self.sync_lock:
            self.sync.add_depth(stamp, depth)
            self._poll_sync()

    def _on_info(self, msg: CameraInfo) -> None:
        self.received["camera_info"] += 1
        self._check_frame("camera_info", msg.header.frame_id, None)
        try:
            K, w, h = decode.intrinsics_from_camera_info(msg)
        except decode.ConversionError as exc:
            self._ignore("bad_camera_info", f"ignored camera info: {exc}")
            return
        with self.sync_lock:
            self.sync.add_info(K, w, h)
            self._poll_sync()

    def _add_pose(self, stamp: int, pose: Any) -> None:
        self.received["pose"] += 1
        try:
            T = decode.matrix_from_pose(pose)
        except decode.ConversionError as exc:
            self._ignore("bad_pose", f"ignored pose: {exc}")
            return
        with self.sync_lock:
            self.sync.add("pose", stamp, T)
            self._poll_sync()

    def _on_pose(self, msg: PoseStamped) -> None:
        self._check_frame("pose", msg.header.frame_id, self.p["world_frame"].lstrip("/"))
        self._add_pose(decode.stamp_ns(msg.header), msg.pose)

    def _on_odometry(self, msg: Odometry) -> None:
        self._check_frame("pose", msg.header.frame_id, self.p["world_frame"].lstrip("/"))
        self._add_pose(decode.stamp_ns(msg.header), msg.pose.pose)

    def _image_cb(self, stream: str, convert: Callable[[Any], Any]) -> Callable[[Image], None]:
        def callback(msg: Image) -> None:
            self.received[stream] += 1
            self._check_frame(stream, msg.header.frame_id, None)
            try:
                pixels = convert(msg)
            except decode.ConversionError as exc:  # the frame goes on without it: not a dropped frame
                self._ignore(f"bad_{stream}", f"ignored {stream} image: {exc}")
                return
            with self.sync_lock:
                self.sync.add(stream, decode.stamp_ns(msg.header), pixels)
                self._poll_sync()

        return callback

    def _enqueue(self, frames: list[FrameArrays]) -> None:
        for s in frames:
            if not self.pose_filter.accept(s.stamp_ns, s.T_W_C):
                self._drop("pose_jump", f"dropped frame: pose jumped more than {self.p['max_pose_jump_m']} m")
                continue
            with self.work_cv:
                if self.p["queue_policy"] == "latest" and self.work:
                    self.drops["backlog"] += len(self.work)
                    self.work.clear()
                elif len(self.work) >= 10000:
                    self.work.popleft()
                    self.drops["backlog"] += 1
                self.work.append((s, self.receipt_wall.pop(s.stamp_ns, time.monotonic())))
                self.work_cv.notify()

    # ------------------------------------------------------------------ worker
    def _work_loop(self) -> None:
        while not self.stop.is_set():
            with self.work_cv:
                while not self.work and not self.stop.is_set():
                    self.work_cv.wait(timeout=0.2)
                if self.stop.is_set():
                    return
                s, received = self.work.popleft()
            try:
                frame = s.to_frame()
            except FrameError as exc:
                self._drop("bad_frame", f"dropped frame: {exc}")
                continue
            valid = np.isfinite(s.depth_m) & (s.depth_m > 0)
            if not valid.any():
                self._drop("empty_depth", "dropped frame: no valid depth pixel (all zero or NaN)")
                continue
            t0 = time.monotonic()
            try:
                if self.segmenter is not None:
                    frame = self.segmenter.label_frame(frame)  # outside the lock: publishers keep going
                with self.lock:
                    self.mapper.integrate(frame)
            except MapRangeError as exc:
                self._drop("out_of_range", f"dropped frame: {exc}")
                continue
            except Exception as exc:  # never lose the map or the node to one bad frame
                self._drop("integration_error", f"frame {s.stamp_ns} failed to integrate: {exc}")
                continue
            done = time.monotonic()
            self.integrated += 1
            self.frame_times.append(done - t0)
            self.latencies_ms.append((done - received) * 1000.0)

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until the work queue is empty (used at shutdown)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self.work_cv:
                if not self.work:
                    return True
            time.sleep(0.02)
        return False

    # ------------------------------------------------------------------ outputs
    def _guarded(self, fn: Callable[[], None]) -> Callable[[], None]:
        """A timer callback that logs its failures instead of ending the node (and is quiet once
        the context is shutting down)."""

        def run() -> None:
            try:
                fn()
            except Exception as exc:
                if self.context.ok():
                    self.errors[fn.__name__] += 1
                    self._warn(fn.__name__, f"{fn.__name__} failed: {exc}")

        return run

    def _stamp(self) -> int:
        return self.get_clock().now().nanoseconds

    def _publish_mesh(self) -> None:
        self.mesh_stream.frame_id = self.p["world_frame"]
        self.mesh_stream.publish(self.mapper, self.lock, self._stamp())

    def _publish_points(self) -> None:
        if self.mapper.n_frames == 0:
            return
        self.mesh_stream.refresh(self.mapper, self.lock)
        with self.lock:  # a snapshot of the chunk meshes; welding runs outside the lock
            chunks = self.mapper.mesh.chunks()
        points = points_of(weld_chunks(chunks, self.mapper.config.map.voxel_size_m))
        self.points_pub.publish(encode.pointcloud2_msg(points, self._stamp(), self.p["world_frame"]))

    def _publish_occupancy(self) -> None:
        with self.lock:
            if self.mapper.n_frames == 0:
                return
            grid = occupancy_grid(self.mapper.map, self.p["occupancy_resolution_m"], self.p["occupancy_z_min_m"],
                                  self.p["occupancy_z_max_m"], self.mapper.config.mesh.min_weight)
        if grid.cells.size:
            self.occupancy_pub.publish(encode.occupancy_msg(grid, self._stamp(), self.p["world_frame"]))

    def all_drops(self) -> collections.Counter[str]:
        with self.sync_lock:
            return self.drops + self.sync.drops

    def _publish_diagnostics(self) -> None:
        elapsed = max(time.monotonic() - self.started_wall, 1e-6)
        drops = self.all_drops()
        fps = 1.0 / statistics.mean(self.frame_times) if self.frame_times else 0.0
        values = {
            "frames_integrated": self.integrated,
            "processing_fps": f"{fps:.2f}",
            "latency_ms_median": f"{statistics.median(self.latencies_ms):.1f}" if self.latencies_ms else "nan",
            "frames_dropped": sum(drops.values()),
            "blocks_allocated": self.mapper.map.n_blocks,
            "map_bytes": self.mapper.map.storage_bytes,
            "queue_length": len(self.work),
        }
        values.update({f"dropped_{k}": v for k, v in sorted(drops.items())})
        values.update({f"errors_{k}": v for k, v in sorted(self.errors.items())})
        with self.sync_lock:
            values.update({f"errors_stamp_jump_{k}": v for k, v in sorted(self.sync.rejected.items())})
        values.update({f"rate_hz_{k}": f"{v / elapsed:.2f}" for k, v in sorted(self.received.items())})
        status = DiagnosticStatus(name="jointfusion_ros: mapper", hardware_id=str(self.mapper.map.compute_device),
                                  level=DiagnosticStatus.WARN if drops else DiagnosticStatus.OK,
                                  message=f"{self.integrated} frames, {sum(drops.values())} dropped")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    # ------------------------------------------------------------------ services and parameters
    def save(self) -> Path:
        out = Path(self.p["output_dir"])
        with self.lock:
            write_outputs(self.mapper, out)
        return out

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            out = self.save()
            response.success, response.message = True, f"saved to {out.resolve()}"
        except OSError as exc:
            response.success, response.message = False, f"save failed: {exc}"
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self.lock:
            self.mapper.reset()
        with self.sync_lock:
            self.sync.reset()
        self.pose_filter.reset()
        response.success, response.message = True, "map cleared"
        return response

    def _on_resend(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.mesh_stream.request_resend()
        response.success, response.message = True, "the whole mesh goes out with the next update"
        return response

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        new = dict(self.p)
        for prm in params:
            if prm.name in new:
                new[prm.name] = prm.value
        new = coerce(new)
        try:
            mesh = validate(new).mesh
            if new["output_dir"] != self.p["output_dir"]:
                check_output_dir(new["output_dir"])
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if mesh != self.mapper.config.mesh:
            with self.lock:
                self.mapper.set_mesh_config(mesh)
        with self.sync_lock:
            self.sync.tolerance_ns = int(new["sync_tolerance_s"] * 1e9)
            self.sync.timeout_ns = int(new["sync_timeout_s"] * 1e9)
        self.pose_filter.max_jump_m = float(new["max_pose_jump_m"])
        self.p = new
        return SetParametersResult(successful=True)

    def shutdown(self) -> None:
        """Finish queued frames, stop the worker, save when asked to."""
        self.wait_idle(5.0)
        self.stop.set()
        with self.work_cv:
            self.work_cv.notify_all()
        self.worker.join(timeout=10.0)
        drops = self.all_drops()
        print(f"[mapper] {self.integrated} frames integrated, {sum(drops.values())} dropped "
              f"({', '.join(f'{k}: {v}' for k, v in sorted(drops.items())) or 'none'})", file=sys.stderr)
        if self.p["save_on_shutdown"]:
            out = self.save()
            print(f"[mapper] map saved to {out.resolve()}", file=sys.stderr)


def _wants_help(argv: list[str]) -> bool:
    user = argv[1:]
    if "--ros-args" in user:
        user = user[: user.index("--ros-args")]
    return "-h" in user or "--help" in user


def main(args: list[str] | None = None) -> int:
    argv = sys.argv if args is None else args
    if _wants_help(argv):
        print(help_text())
        return 0
    rclpy.init(args=argv)
    node: MapperNode | None = None
    executor: MultiThreadedExecutor | None = None
    code = 0
    try:
        node = MapperNode()
        executor = MultiThreadedExecutor(num_threads=6)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        print(f"mapper: error: {exc}", file=sys.stderr)
        code = 1
    finally:
        # a second SIGINT / SIGTERM while the queue drains and the map is saved must not lose it
        def _shutting_down(signum: int, _frame: object) -> None:
            print(f"[mapper] {signal.Signals(signum).name} again: already shutting down, finishing the save",
                  file=sys.stderr)

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _shutting_down)
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            try:
                node.shutdown()
            except OSError as exc:
                print(f"mapper: error: could not save the map: {exc}", file=sys.stderr)
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

__all__ = ["MapperNode", "main"]
