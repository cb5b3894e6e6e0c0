"""Messages in, integrated frames out: the one dispatch path of the node and the offline replay.

`FrameDispatcher` decodes each message (duck-typed, so rclpy messages and rosbags' decoded
messages both work), hands it to the `FrameSynchronizer`, filters pose jumps, builds the
`Frame`, and integrates it through the `MappingPipeline`. Every message or frame it leaves out
is counted under one name, the same in the node's `/diagnostics` (`dropped_*`, `errors_*`) and
in replay's `metrics.json`, with a throttled log line. No ROS import: it runs without middleware.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

import numpy as np

from jointfusion_ros.core.frame import Frame, FrameArrays, FrameError, IntegrationResult
from jointfusion_ros.core.mapper import MapRangeError
from jointfusion_ros.pipeline import MappingPipeline
from jointfusion_ros.ros import decode
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter

SYNC_REASONS = {"no_pose": "no pose within sync_tolerance_s", "no_camera_info": "no camera info received",
                "size_mismatch": "image size differs from the camera info", "out_of_order": "stamp not after the "
                "last integrated frame", "sync_overflow": "synchroniser queue full", "stamp_jump": "stamp far "
                "from the depth stream (max_stamp_jump_s)"}
_IMAGE_DECODERS = {"color": decode.rgb_from_image, "labels": decode.labels_from_image,
                   "confidence": decode.confidence_from_image}


class FrameDispatcher:
    """Decode, synchronise, filter and integrate, with one drop accounting.

    Args:
        pipeline: the mapper (and segmenter) frames go to.
        sync: the synchroniser (live with a clock in the node, stamp-timed offline).
        pose_filter: the pose-jump filter.
        world_frame: the frame poses should be in (warned about once otherwise); None: not checked.
        warn: `warn(text)` for log lines, throttled here per reason (None: silent).
        throttle_s: at most one line per reason in this time.
        deferred: keep log lines until `flush_log()` instead of writing them at once. The node
            calls the dispatcher under its synchroniser lock and flushes after releasing it:
            rclpy's logger inspects the caller's source file on every line, which under GIL
            contention took up to a second and, inside the lock, stalled the pose callbacks
            long enough for waiting depth images to time out.
    """

    def __init__(self, pipeline: MappingPipeline, sync: FrameSynchronizer, pose_filter: PoseJumpFilter,
                 world_frame: str | None = None, warn: Callable[[str], None] | None = None,
                 throttle_s: float = 2.0, deferred: bool = False) -> None:
        self.pipeline = pipeline
        self.sync = sync
        self.pose_filter = pose_filter
        self.world_frame = world_frame.lstrip("/") if world_frame else None
        self.warn_fn = warn
        self.throttle_s = throttle_s
        self.deferred = deferred
        self._lines: list[str] = []
        self._lines_lock = threading.Lock()  # the node's worker threads note drops too
        self.drops: collections.Counter[str] = collections.Counter()  # lost frames, by reason
        self.errors: collections.Counter[str] = collections.Counter()  # messages left out, frames kept
        self.received: collections.Counter[str] = collections.Counter()
        self.integrated = 0
        self.camera_frame: str | None = None  # the first image's frame_id: all images should share it
        self._frame_warned: set[tuple[str, str]] = set()
        self._distortion_warned = False
        self._last_warn: dict[str, float] = {}

    # ------------------------------------------------------------------ accounting
    def warn(self, reason: str, text: str, count: int | None = None) -> None:
        """A log line for `reason`, at most one per `throttle_s`, with the running count."""
        now = time.monotonic()
        if self.warn_fn is None or now - self._last_warn.get(reason, -1e9) <= self.throttle_s:
            return
        self._last_warn[reason] = now
        n = self.drops[reason] + self.errors[reason] + self.sync.drops[reason] if count is None else count
        self._emit(f"{text} ({n} so far)")

    def _emit(self, line: str) -> None:
        if self.warn_fn is None:
            return
        if self.deferred:
            with self._lines_lock:
                self._lines.append(line)
        else:
            self.warn_fn(line)

    def flush_log(self) -> None:
        """Write the deferred log lines (call it outside any lock)."""
        with self._lines_lock:
            lines, self._lines = self._lines, []
        for line in lines:
            self.warn_fn(line)  # type: ignore[misc]

    def drop(self, reason: str, text: str) -> None:
        """A frame lost (thread-safe: the node's two worker threads both count)."""
        with self._lines_lock:
            self.drops[reason] += 1
        self.warn(reason, text)

    def ignore(self, reason: str, text: str) -> None:
        """A message left out (the frame it belonged to may still be integrated)."""
        self.errors[reason] += 1
        self.warn(reason, text)

    def all_drops(self) -> collections.Counter[str]:
        """Lost frames by reason: the dispatcher's and the synchroniser's."""
        return self.drops + self.sync.drops

    def all_errors(self) -> collections.Counter[str]:
        """Messages left out by reason, stamp jumps of the non-depth streams included."""
        return (self.errors + collections.Counter({f"stamp_jump_{k}": v for k, v in self.sync.rejected.items()})
                + collections.Counter({f"size_mismatch_{k}": v for k, v in self.sync.unregistered.items()}))

    def check_frame(self, stream: str, frame_id: str) -> None:
        """Warn once per stream and frame when a message's frame_id is not the one the map assumes
        (no TF here: a pose in `odom` is used as if it were in `world_frame`)."""
        frame_id = str(frame_id).lstrip("/")
        if stream == "pose":
            expected = self.world_frame
            if expected is None:
                return
        else:  # images and camera info: all in the depth image's frame
            expected = self.camera_frame = self.camera_frame or frame_id
        if frame_id != expected and (stream, frame_id) not in self._frame_warned:
            self._frame_warned.add((stream, frame_id))
            self.errors[f"frame_mismatch_{stream}"] += 1
            what = "world_frame" if stream == "pose" else "the depth image's frame"
            self._emit(f"{stream} messages are in frame {frame_id!r}, but {what} is {expected!r}: used as they "
                       "are (no transform between frames)")

    # ------------------------------------------------------------------ messages in
    # Each input has a `decode_*` step (no synchroniser state: the node runs it outside its lock)
    # and an `add_*` step; `depth(msg)` and the like do both.
    def decode_depth(self, msg: Any) -> tuple[int, np.ndarray] | None:
        """(stamp, depth) of a sensor_msgs/Image, or None (counted as `bad_depth`)."""
        self.received["depth"] += 1
        self.check_frame("depth", msg.header.frame_id)
        try:
            return decode.stamp_ns(msg.header), decode.depth_from_image(msg)
        except decode.ConversionError as exc:
            self.drop("bad_depth", f"dropped depth image: {exc}")
            return None

    def add_depth(self, decoded: tuple[int, np.ndarray]) -> None:
        self.sync.add_depth(*decoded)

    def depth(self, msg: Any) -> bool:
        """A depth image; False where it was dropped undecoded."""
        decoded = self.decode_depth(msg)
        if decoded is not None:
            self.add_depth(decoded)
        return decoded is not None

    def decode_camera_info(self, msg: Any) -> tuple[np.ndarray, int, int] | None:
        self.received["camera_info"] += 1
        self.check_frame("camera_info", msg.header.frame_id)
        try:
            decoded = decode.intrinsics_from_camera_info(msg)
        except decode.ConversionError as exc:
            self.ignore("bad_camera_info", f"ignored camera info: {exc}")
            return None
        model, largest = decode.distortion_of(msg)
        if largest == 0:
            return decoded
        # ROS shares one CameraInfo between image_raw and image_rect: with distortion, the images
        # are taken as rectified (the pinhole model the map assumes), whose intrinsics are P's,
        # as image_geometry and depth_image_proc take them
        P = decode.rectified_intrinsics(msg)
        if not self._distortion_warned:
            self._distortion_warned = True
            source = "P" if P is not None else "K (P is not a valid projection)"
            self._emit(f"camera info has lens distortion ({model or 'no model'}, largest |d| = {largest:.3g}): the "
                       f"images are taken as rectified, with the intrinsics of {source}; raw, distorted images must "
                       "be rectified first (image_proc)")
        return decoded if P is None else (P, decoded[1], decoded[2])

    def add_camera_info(self, decoded: tuple[np.ndarray, int, int]) -> None:
        self.sync.add_info(*decoded)

    def camera_info(self, msg: Any) -> None:
        decoded = self.decode_camera_info(msg)
        if decoded is not None:
            self.add_camera_info(decoded)

    def decode_pose(self, msg: Any, odometry: bool = False) -> tuple[int, np.ndarray] | None:
        """(stamp, T_W_C) of a geometry_msgs/PoseStamped (or, with `odometry`, a nav_msgs/Odometry)."""
        self.received["pose"] += 1
        self.check_frame("pose", msg.header.frame_id)
        try:
            return decode.stamp_ns(msg.header), decode.matrix_from_pose(msg.pose.pose if odometry else msg.pose)
        except decode.ConversionError as exc:
            self.ignore("bad_pose", f"ignored pose: {exc}")
            return None

    def add_pose(self, decoded: tuple[int, np.ndarray]) -> None:
        self.sync.add("pose", *decoded)

    def pose(self, msg: Any, odometry: bool = False) -> None:
        decoded = self.decode_pose(msg, odometry)
        if decoded is not None:
            self.add_pose(decoded)

    def pose_matrix(self, stamp_ns: int, T_W_C: np.ndarray) -> None:
        """A pose looked up elsewhere (replay's TF tree)."""
        self.received["pose"] += 1
        self.sync.add("pose", stamp_ns, T_W_C)

    def decode_image(self, stream: str, msg: Any) -> tuple[int, np.ndarray] | None:
        """(stamp, pixels) of a colour, label or confidence image; None (counted as `bad_<stream>`):
        the frame goes on without it."""
        self.received[stream] += 1
        self.check_frame(stream, msg.header.frame_id)
        try:
            return decode.stamp_ns(msg.header), _IMAGE_DECODERS[stream](msg)
        except decode.ConversionError as exc:
            self.ignore(f"bad_{stream}", f"ignored {stream} image: {exc}")
            return None

    def add_image(self, stream: str, decoded: tuple[int, np.ndarray]) -> None:
        self.sync.add(stream, *decoded)

    def image(self, stream: str, msg: Any) -> None:
        decoded = self.decode_image(stream, msg)
        if decoded is not None:
            self.add_image(stream, decoded)

    # ------------------------------------------------------------------ frames out
    def poll(self, flush: bool = False) -> list[FrameArrays]:
        """Frames the synchroniser completed and the pose filter accepts (new synchroniser drops are
        logged, throttled)."""
        before, rejected = dict(self.sync.drops), dict(self.sync.rejected)
        resized, unregistered = dict(self.sync.resized), dict(self.sync.unregistered)
        out = []
        for s in self.sync.poll(flush=flush):
            if self.pose_filter.accept(s.stamp_ns, s.T_W_C):
                out.append(s)
            else:
                self.drop("pose_jump", f"dropped frame: pose jumped more than {self.pose_filter.max_jump_m} m")
        for reason, n in self.sync.drops.items():
            if n > before.get(reason, 0):
                self.warn(reason, f"dropped depth image: {SYNC_REASONS.get(reason, reason)}", n)
        for stream, n in self.sync.rejected.items():
            if n > rejected.get(stream, 0):
                self.warn(f"rejected_{stream}", f"ignored a {stream} message stamped far from its stream "
                          "(max_stamp_jump_s)", n)
        for stream, n in self.sync.unregistered.items():
            if n > unregistered.get(stream, 0):
                self.warn(f"size_mismatch_{stream}", f"left the {stream} image out of its frame: its aspect ratio "
                          "is not the depth image's, so it is not registered to it (publish it registered to the "
                          "depth image, e.g. depth aligned to colour)", n)
        for stream, n in self.sync.resized.items():
            if n and not resized.get(stream):  # the first scaled image of the stream
                self._emit(f"{stream} images differ in size from the depth images (same aspect ratio): scaled to "
                           "the depth image's size")
        return out

    def frame_of(self, s: FrameArrays) -> Frame | None:
        """The checked frame, or None (counted) for a bad or empty one."""
        try:
            frame = s.to_frame()
        except FrameError as exc:
            self.drop("bad_frame", f"dropped frame: {exc}")
            return None
        if not (np.isfinite(s.depth_m) & (s.depth_m > 0)).any():
            self.drop("empty_depth", "dropped frame: no valid depth pixel (all zero or NaN)")
            return None
        return frame

    def label(self, s: FrameArrays, catch_all: bool = True) -> Frame | None:
        """The checked frame with the segmenter's labels; None (counted) when it is lost.

        `catch_all`: a segmenter failure is a counted drop (the node); else it is raised.
        """
        frame = self.frame_of(s)
        if frame is None:
            return None
        try:
            return self.pipeline.label(frame)
        except Exception as exc:
            if not catch_all:
                raise
            self.drop("integration_error", f"frame {s.stamp_ns} failed to be labelled: {exc}")
            return None

    def integrate_labelled(self, frame: Frame, lock: AbstractContextManager | None = None,
                           catch_all: bool = True) -> IntegrationResult | None:
        """Integrate a frame from `label` (the mapper under `lock`); None (counted) when it is lost.

        `catch_all`: any integration failure is a counted drop (the node: never lose the map or the
        node to one bad frame); else only a frame outside the map's range is.
        """
        try:
            result = self.pipeline.integrate(frame, lock)
        except MapRangeError as exc:
            self.drop("out_of_range", f"dropped frame: {exc}")
            return None
        except Exception as exc:
            if not catch_all:
                raise
            self.drop("integration_error", f"frame {frame.stamp_ns} failed to integrate: {exc}")
            return None
        self.integrated += 1
        return result

    def integrate(self, s: FrameArrays, lock: AbstractContextManager | None = None,
                  catch_all: bool = True) -> IntegrationResult | None:
        """`label`, then `integrate_labelled` (one thread; replay)."""
        frame = self.label(s, catch_all)
        return None if frame is None else self.integrate_labelled(frame, lock, catch_all)

    def reset(self) -> None:
        """Forget the synchroniser's timelines and the pose filter's last pose (`~/reset`)."""
        self.sync.reset()
        self.pose_filter.reset()


__all__ = ["FrameDispatcher", "SYNC_REASONS"]
