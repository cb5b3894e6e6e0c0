"""The `mapper` ROS 2 node: a thin adapter around `jointfusion_ros.core.Mapper`.

Callbacks convert a message, hand it to the synchroniser and return; two worker threads form a
pipeline, one labelling frame N + 1 (the frame's checks, the segmenter) while the other runs
`mapper.integrate(frame)` on frame N; timers publish what the mapper holds. DESIGN.md §4.3 is the
interface.
"""

from __future__ import annotations

import collections
import dataclasses
import signal
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from jointfusion_ros.core.frame import Frame, FrameArrays
from jointfusion_ros.core.occupancy import occupancy_grid_from, occupancy_snapshot
from jointfusion_ros.core.surface_points import SurfacePoints
from jointfusion_ros.outputs import check_output_dir, write_outputs
from jointfusion_ros.pipeline import PipelineError, build_pipeline
from jointfusion_ros.ros import encode
from jointfusion_ros.ros.dispatch import FrameDispatcher
from jointfusion_ros.ros.mesh_publisher import MeshPublisher
from jointfusion_ros.ros.params import PARAMS, NodeParams, coerce, help_text, unknown_names, validate
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     history=HistoryPolicy.KEEP_LAST)
# Mesh increments must not overwrite each other in a subscriber's queue: keep a deeper history
# (a late subscriber also gets a full resend as soon as the node sees it).
MESH_QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      history=HistoryPolicy.KEEP_LAST)


# a frame's stages in the diagnostics (`stage_ms_<name>`, medians): segmenting, waiting for the
# mapper lock, then `StageTimings` (`blend`: the classic pass of `classic_blend`, 0 without one)
STAGES = ("label", "lock_wait", "prepare", "allocate", "extract", "fuse", "integrate", "blend")
LOSSLESS_QUEUE = 1000  # synchroniser buffers with queue_policy all [messages per input]


def image_type(topic: str) -> type:
    """The message type of an image topic: sensor_msgs/CompressedImage where the name ends in one
    of image_transport's transports (`.../compressed`, `.../compressedDepth`), else Image."""
    return CompressedImage if topic.rstrip("/").rsplit("/", 1)[-1] in ("compressed", "compressedDepth") else Image


@dataclasses.dataclass(frozen=True)
class _Labelled:
    """A frame the label stage handed to the integration stage."""

    frame: Frame
    received: float  # time.monotonic() when its depth image arrived
    label_s: float  # what labelling took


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
        try:
            self.p: NodeParams = validate(coerce({p.name: self.get_parameter(p.name).value for p in PARAMS}))
            config = self.p.mapper_config()
            check_output_dir(self.p.output_dir)
        except (ValueError, TypeError, RuntimeError) as exc:  # torch.device raises RuntimeError
            raise StartupError(f"bad parameter: {exc}") from None
        try:
            if self.p.semantics == "net" and not self.p.color_topic:
                raise StartupError("semantics net needs a colour image: set color_topic")
            self.pipeline = build_pipeline(config, self.p.label_map, self.p.checkpoint, self.p.semantics,
                                           self.p.seg_checkpoint, self.p.seg_flip, self.p.load_map_path, warm_up=True,
                                           seg_scales=self.p.seg_scales)
        except (PipelineError, RuntimeError) as exc:
            raise StartupError(str(exc)) from None
        self.mapper = self.pipeline.mapper

        self.lock = threading.Lock()  # guards the mapper
        self.sync_lock = threading.Lock()
        want = ("color",) if self.p.color_topic else ()
        if self.p.semantics == "topic":
            want += ("labels", "confidence") if self.p.confidence_topic else ("labels",)
        # lossless: a burst may bring one stream far ahead of the others (poses decode faster than
        # depth images); buffers keep only what is still to be matched
        queue = self.p.queue_size if self.p.queue_policy == "latest" else max(self.p.queue_size, LOSSLESS_QUEUE)
        sync = FrameSynchronizer(int(self.p.sync_tolerance_s * 1e9), int(self.p.sync_timeout_s * 1e9), queue, want,
                                 clock=time.monotonic_ns, max_stamp_jump_ns=int(self.p.max_stamp_jump_s * 1e9))
        # the dispatch path replay shares: decoding, synchronisation, drop accounting, integration
        self.dispatch = FrameDispatcher(self.pipeline, sync, PoseJumpFilter(self.p.max_pose_jump_m),
                                        world_frame=self.p.world_frame, warn=self.get_logger().warning, deferred=True)
        self.sync = sync
        self.started_wall = time.monotonic()
        # two stages on two threads: one labels frame N + 1 (decoding checks, the segmenter) while
        # the other integrates frame N; with the latest policy each queue keeps only its newest
        self.work: collections.deque[tuple[FrameArrays, float]] = collections.deque()
        self.labelled: collections.deque[_Labelled] = collections.deque()
        self.busy = {"label": False, "integrate": False}  # a frame taken from a queue, not handed on yet
        self.work_cv = threading.Condition()  # guards both queues and `busy`
        self.stop = threading.Event()
        self.receipt_wall: dict[int, float] = {}
        self.frame_times: collections.deque[float] = collections.deque(maxlen=50)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=50)
        self.stage_ms: collections.deque[tuple[float, ...]] = collections.deque(maxlen=50)  # see STAGES
        self.output_cpu_s: dict[str, float] = {}  # CPU seconds of each timer callback (meshing, points, ...)
        self.worst_ms = {"frame_ms_max": 0.0, "lock_wait_ms_max": 0.0}  # over the whole run (the shutdown line)

        # one group per input and per output: a burst of depth images never starves the pose
        # stream (each callback runs in order with itself), a slow mesh update never the others
        services = MutuallyExclusiveCallbackGroup()
        if self.p.input_qos == "sensor":
            qos = qos_profile_sensor_data
        elif self.p.queue_policy == "all":  # the lossless recipe: DDS keeps every message until it is taken
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
        else:
            qos = QoSProfile(depth=max(10, self.p.queue_size), reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(image_type(self.p.depth_topic), self.p.depth_topic, self._on_depth, qos,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(CameraInfo, self.p.info_topic, self._on_info, qos, callback_group=MutuallyExclusiveCallbackGroup())
        if self.p.pose_type == "odometry":
            self.create_subscription(Odometry, self.p.pose_topic, self._on_odometry, qos, callback_group=MutuallyExclusiveCallbackGroup())
        else:
            self.create_subscription(PoseStamped, self.p.pose_topic, self._on_pose, qos, callback_group=MutuallyExclusiveCallbackGroup())
        if "color" in want:
            self.create_subscription(image_type(self.p.color_topic), self.p.color_topic, self._image_cb("color"), qos,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if "labels" in want:
            self.create_subscription(image_type(self.p.label_topic), self.p.label_topic, self._image_cb("labels"),
                                     qos, callback_group=MutuallyExclusiveCallbackGroup())
        if "confidence" in want:
            self.create_subscription(Image, self.p.confidence_topic,
                                     self._image_cb("confidence"), qos,
                                     callback_group=MutuallyExclusiveCallbackGroup())

        self.mesh_pub = self.create_publisher(MarkerArray, "~/mesh", MESH_QOS)
        self.mesh_stream = MeshPublisher(self.mesh_pub, self.p.world_frame, self.p.mesh_budget_ms)
        self.surface_points = SurfacePoints(self.mapper.mesh.mesher.chunk_voxels, self.mapper.config.map.voxel_size_m)
        self.points_pub = self.create_publisher(PointCloud2, "~/points", LATCHED)
        self.occupancy_pub = self.create_publisher(OccupancyGrid, "~/occupancy", LATCHED)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # the map outputs (meshing, welding, the grid) take turns on one thread: on a small CPU they
        # then leave more to integration, and never all the executor's threads to themselves
        outputs, housekeeping = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        for rate, fn, group in ((self.p.mesh_rate_hz, self._publish_mesh, outputs),
                                (self.p.points_rate_hz, self._publish_points, outputs),
                                (self.p.occupancy_rate_hz, self._publish_occupancy, outputs),
                                (self.p.diagnostics_rate_hz, self._publish_diagnostics, housekeeping)):
            if rate > 0:
                self.create_timer(1.0 / rate, self._guarded(fn), callback_group=group)
        # frames waiting for a message that never comes time out on the wall clock even when no
        # further message arrives (else the last frame of a stream could wait, uncounted, forever)
        self.create_timer(0.2, self._guarded(self._expire_pending), callback_group=housekeeping)
        self.create_service(Trigger, "~/save_map", self._on_save, callback_group=services)
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=services)
        self.create_service(Trigger, "~/resend_mesh", self._on_resend, callback_group=services)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.workers = [threading.Thread(target=self._label_loop, name="jointfusion-label", daemon=True),
                        threading.Thread(target=self._work_loop, name="jointfusion-integrate", daemon=True)]
        for worker in self.workers:
            worker.start()
        precision = getattr(self.mapper.fusion, "precision", None)
        fusion = config.integrator.fusion + (" (fusion auto)" if self.p.fusion == "auto" else "")
        network = "" if precision is None else f", network in {str(precision).replace('torch.', '')}"
        self.get_logger().info(
            f"mapping {self.p.depth_topic} + {self.p.pose_topic} at {config.map.voxel_size_m * 100:.1f} cm voxels "
            f"on {config.map.device} with {fusion} ({self.p.queue_policy} policy{network})")

    # ------------------------------------------------------------------ inputs
    @property
    def integrated(self) -> int:
        return self.dispatch.integrated

    def _expire_pending(self) -> None:
        with self.sync_lock:
            if self.sync.pending:
                self._enqueue(self.dispatch.poll())
        self._flush_log()

    def _flush_log(self) -> None:
        """Log what the dispatcher noted, outside the synchroniser lock (see FrameDispatcher)."""
        self.dispatch.flush_log()

    def _on_depth(self, msg: Image) -> None:
        received = time.monotonic()
        decoded = self.dispatch.decode_depth(msg)  # outside the lock: callbacks decode side by side
        if decoded is not None:
            with self.sync_lock:
                self.receipt_wall[decoded[0]] = received
                if len(self.receipt_wall) > 1000:
                    self.receipt_wall.pop(next(iter(self.receipt_wall)))
                self.dispatch.add_depth(decoded)
                self._enqueue(self.dispatch.poll())
        self._flush_log()

    def _on_info(self, msg: CameraInfo) -> None:
        self._add(self.dispatch.add_camera_info, self.dispatch.decode_camera_info(msg))

    def _on_pose(self, msg: PoseStamped) -> None:
        self._add(self.dispatch.add_pose, self.dispatch.decode_pose(msg))

    def _on_odometry(self, msg: Odometry) -> None:
        self._add(self.dispatch.add_pose, self.dispatch.decode_pose(msg, odometry=True))

    def _image_cb(self, stream: str) -> Callable[[Image], None]:
        def callback(msg: Image) -> None:
            self._add(lambda d: self.dispatch.add_image(stream, d), self.dispatch.decode_image(stream, msg))

        return callback

    def _add(self, add: Callable[[Any], None], decoded: Any) -> None:
        """A decoded message into the synchroniser (under its lock), then what it completes."""
        if decoded is not None:
            with self.sync_lock:
                add(decoded)
                self._enqueue(self.dispatch.poll())
        self._flush_log()

    def _enqueue(self, frames: list[FrameArrays]) -> None:
        for s in frames:
            with self.work_cv:
                if self.p.queue_policy == "latest" and self.work:
                    self.dispatch.drops["backlog"] += len(self.work)
                    self.work.clear()
                elif len(self.work) >= 10000:
                    self.work.popleft()
                    self.dispatch.drops["backlog"] += 1
                self.work.append((s, self.receipt_wall.pop(s.stamp_ns, time.monotonic())))
                self.work_cv.notify_all()

    # ------------------------------------------------------------------ workers
    def _take(self, queue: collections.deque, stage: str) -> Any:
        """The next item of `queue` (waiting for one), or None once the node stops."""
        with self.work_cv:
            while not queue and not self.stop.is_set():
                self.work_cv.wait(timeout=0.2)
            if self.stop.is_set():
                return None
            self.busy[stage] = True
            return queue.popleft()

    def _done(self, stage: str) -> None:
        with self.work_cv:
            self.busy[stage] = False
            self.work_cv.notify_all()

    def _label_loop(self) -> None:
        while (item := self._take(self.work, "label")) is not None:
            s, received = item
            try:
                t0 = time.monotonic()
                frame = self.dispatch.label(s)  # failures are counted drops
                label_s = time.monotonic() - t0
                if frame is None:
                    self._flush_log()
                    continue
                with self.work_cv:
                    if self.p.queue_policy == "latest" and self.labelled:
                        self.dispatch.drops["backlog"] += len(self.labelled)
                        self.labelled.clear()
                    self.labelled.append(_Labelled(frame, received, label_s))
            except Exception as exc:  # never lose the stage (and with it every later frame) to one frame
                self.dispatch.drop("integration_error", f"frame {s.stamp_ns} failed before integration: {exc}")
                self._flush_log()
            finally:
                self._done("label")

    def _work_loop(self) -> None:
        # integration's PyTorch operations on this thread alone (the map kernels still run on two):
        # the labelling stage runs beside it on the other core, and a team of two would spin
        # against it or, once released before each kernel launch (`core/threads.py`), wait for
        # its new worker to be scheduled there
        torch.set_num_threads(1)
        while (item := self._take(self.labelled, "integrate")) is not None:
            try:
                t0 = time.monotonic()
                result = self.dispatch.integrate_labelled(item.frame, self.lock)
                if result is None:  # dropped and counted
                    self._flush_log()
                    continue
                done = time.monotonic()
                t = result.timings
                self.stage_ms.append((item.label_s * 1000.0, self.pipeline.last_lock_wait_ms, t.prepare_ms,
                                      t.allocate_ms, t.extract_ms, t.fuse_ms, t.integrate_ms, t.blend_ms))
                # the pipeline's pace: its slower stage
                self.frame_times.append(max(done - t0, item.label_s))
                worst = self.worst_ms
                worst["frame_ms_max"] = max(worst["frame_ms_max"], 1000.0 * self.frame_times[-1])
                worst["lock_wait_ms_max"] = max(worst["lock_wait_ms_max"], self.pipeline.last_lock_wait_ms)
                self.latencies_ms.append((done - item.received) * 1000.0)
            finally:
                self._done("integrate")

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until both queues are empty and no frame is in flight (used at shutdown)."""
        end = time.monotonic() + timeout_s
        with self.work_cv:
            while self.work or self.labelled or any(self.busy.values()):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self.work_cv.wait(timeout=min(left, 0.05))
        return True

    # ------------------------------------------------------------------ outputs
    def _guarded(self, fn: Callable[[], None]) -> Callable[[], None]:
        """A timer callback that logs its failures instead of ending the node (and is quiet once
        the context is shutting down)."""

        def run() -> None:
            try:
                # the outputs' torch operations (meshing, welding) on this executor thread alone:
                # no OpenMP team of its own to slow down the integration thread's (see core/threads.py)
                torch.set_num_threads(1)
                t0 = time.thread_time()
                try:
                    fn()
                finally:  # the CPU each output takes from integration (`output_cpu_s_<name>`)
                    name = fn.__name__.removeprefix("_publish_").removeprefix("_")
                    self.output_cpu_s[name] = self.output_cpu_s.get(name, 0.0) + time.thread_time() - t0
            except Exception as exc:
                if self.context.ok():
                    self.dispatch.ignore(fn.__name__, f"{fn.__name__} failed: {exc}")
                    self._flush_log()

        return run

    def _stamp(self) -> int:
        return self.get_clock().now().nanoseconds

    def _publish_mesh(self) -> None:
        self.mesh_stream.frame_id = self.p.world_frame
        self.mesh_stream.publish(self.mapper, self.lock, self._stamp())

    def _publish_points(self) -> None:
        if self.mapper.n_frames == 0 or self.points_pub.get_subscription_count() == 0:
            return  # nobody to read it: no welding, no 40-odd MB message (a subscriber gets one next tick)
        self.mesh_stream.refresh(self.mapper, self.lock)
        with self.lock:  # a snapshot of the chunk meshes; welding runs outside the lock
            chunks = self.mapper.mesh.chunks()
            chunk_voxels = self.mapper.mesh.mesher.chunk_voxels
        if chunk_voxels != self.surface_points.chunk_voxels:  # a new mesh configuration
            self.surface_points = SurfacePoints(chunk_voxels, self.mapper.config.map.voxel_size_m)
        # the welded mesh's vertices, each chunk's split kept from the last publish
        points = self.surface_points.of(chunks)
        self.points_pub.publish(encode.pointcloud2_msg(points, self._stamp(), self.p.world_frame,
                                                       self.mapper.origin_m))

    def _publish_occupancy(self) -> None:
        if self.occupancy_pub.get_subscription_count() == 0:
            return
        oz = float(self.mapper.origin_m[2])  # the band is in world heights, the map relative to its origin
        with self.lock:  # a copy of the band's blocks; the grid is computed outside the lock
            if self.mapper.n_frames == 0:
                return
            snap = occupancy_snapshot(self.mapper.map, self.p.occupancy_z_min_m - oz, self.p.occupancy_z_max_m - oz,
                                      self.mapper.classic_layer)
            min_weight = self.mapper.config.mesh.min_weight
        grid = occupancy_grid_from(snap, self.p.occupancy_resolution_m, min_weight)
        if grid.cells.size:
            self.occupancy_pub.publish(encode.occupancy_msg(grid, self._stamp(), self.p.world_frame,
                                                            self.mapper.origin_m))

    def all_drops(self) -> collections.Counter[str]:
        with self.sync_lock:
            return self.dispatch.all_drops()

    def _stalls(self) -> dict[str, str]:
        """The slowest of the last 50 frames (its pace, as `processing_fps` counts it) and the
        longest wait for the mapper lock among them: the stalls a median hides."""
        lock_wait = [row[STAGES.index("lock_wait")] for row in self.stage_ms]
        return {"frame_ms_max": f"{1000.0 * max(self.frame_times, default=0.0):.1f}",
                "lock_wait_ms_max": f"{max(lock_wait, default=0.0):.1f}"}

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
            "map_bytes": self.mapper.storage_bytes,
            "queue_length": len(self.work) + len(self.labelled),
            "mesh_backlog_chunks": self.mapper.mesh.backlog,
        }
        cache = self.mapper.map.cache
        if cache is not None:  # CUDA with host storage: the device block cache
            values["device_cache_hit_rate"] = f"{cache.stats.hit_rate:.3f}"
            values["device_cache_written_back"] = cache.stats.written_back
        if self.stage_ms:  # medians over the last 50 frames: where a frame's time goes
            columns = list(zip(*self.stage_ms))
            values.update({f"stage_ms_{name}": f"{statistics.median(c):.1f}" for name, c in zip(STAGES, columns)})
            values.update(self._stalls())
        values.update({f"output_cpu_s_{k}": f"{v:.2f}" for k, v in sorted(dict(self.output_cpu_s).items())})
        values.update({f"dropped_{k}": v for k, v in sorted(drops.items())})
        with self.sync_lock:
            values.update({f"errors_{k}": v for k, v in sorted(self.dispatch.all_errors().items())})
            received = dict(self.dispatch.received)
        values.update({f"rate_hz_{k}": f"{v / elapsed:.2f}" for k, v in sorted(received.items())})
        status = DiagnosticStatus(name="jointfusion_ros: mapper", hardware_id=str(self.mapper.map.compute_device),
                                  level=DiagnosticStatus.WARN if drops else DiagnosticStatus.OK,
                                  message=f"{self.integrated} frames, {sum(drops.values())} dropped")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    # ------------------------------------------------------------------ services and parameters
    def save(self) -> Path:
        out = Path(self.p.output_dir)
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
        self.pipeline.reset_segmenter()
        with self.sync_lock:
            self.dispatch.reset()
        response.success, response.message = True, "map cleared"
        return response

    def _on_resend(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.mesh_stream.request_resend()
        response.success, response.message = True, "the whole mesh goes out with the next update"
        return response

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        values = dataclasses.asdict(self.p)
        for prm in params:
            if prm.name in values:
                values[prm.name] = prm.value
        try:
            new = validate(coerce(values))
            mesh = new.mapper_config().mesh
            if new.output_dir != self.p.output_dir:
                check_output_dir(new.output_dir)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if mesh != self.mapper.config.mesh:
            with self.lock:
                self.mapper.set_mesh_config(mesh)
        with self.sync_lock:
            self.sync.tolerance_ns = int(new.sync_tolerance_s * 1e9)
            self.sync.timeout_ns = int(new.sync_timeout_s * 1e9)
            self.dispatch.pose_filter.max_jump_m = new.max_pose_jump_m
            self.dispatch.world_frame = new.world_frame.lstrip("/")
        self.p = new
        return SetParametersResult(successful=True)

    def shutdown(self) -> None:
        """Finish queued frames, stop the worker, save when asked to."""
        self.wait_idle(5.0)
        self.stop.set()
        with self.work_cv:
            self.work_cv.notify_all()
        for worker in self.workers:
            worker.join(timeout=10.0)
        drops = self.all_drops()
        print(f"[mapper] {self.integrated} frames integrated, {sum(drops.values())} dropped "
              f"({', '.join(f'{k}: {v}' for k, v in sorted(drops.items())) or 'none'})", file=sys.stderr)
        print(f"[mapper] {self.mesh_stream.messages} mesh marker messages published", file=sys.stderr)
        if self.stage_ms:  # where the last 50 frames' time went, as /diagnostics reports it
            columns = list(zip(*self.stage_ms))
            print("[mapper] median stage ms: " + ", ".join(f"{name} {statistics.median(c):.1f}"
                                                         for name, c in zip(STAGES, columns)), file=sys.stderr)
            print("[mapper] stalls ms (whole run): " + ", ".join(f"{k} {v:.1f}" for k, v in self.worst_ms.items()),
                  file=sys.stderr)
        if self.output_cpu_s:
            cpu = ", ".join(f"{k} {v:.2f}" for k, v in sorted(dict(self.output_cpu_s).items()))
            print(f"[mapper] output CPU s: {cpu}", file=sys.stderr)
        if self.latencies_ms:  # receipt of a frame to the end of its integration
            print(f"[mapper] median latency ms: {statistics.median(self.latencies_ms):.1f} "
                  f"(last {len(self.latencies_ms)} frames)", file=sys.stderr)
        if self.p.save_on_shutdown:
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
        # the slow map outputs share one callback group (see __init__), so they hold at most one of
        # these threads and the input callbacks always find one free
        executor = MultiThreadedExecutor(num_threads=6)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        print(f"mapper: error: {exc}", file=sys.stderr)
        code = 1
    except RuntimeError:  # rclpy's RCLError
        # SIGINT shut the context down while the executor was building its wait set (rcl:
        # "the given context is not valid", a race of rclpy's signal handler): a normal stop
        if rclpy.ok():
            raise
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
