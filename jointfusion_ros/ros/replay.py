"""Offline replay of a bag through the node's conversion, synchronisation and mapper code.

No ROS middleware: messages are read with rosbags and decoded by the same duck-typed
conversions as the node's callbacks; every frame is integrated, in log-time order, so the result
is deterministic.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.data.bags import (CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, ODOMETRY, POSE, TF_MESSAGE, BagDamage,
                                       BagError, bag_message_count, bag_topics, read_bag)
from jointfusion_ros.data.tf_buffer import TfBuffer, TfError, TfTimeError
from jointfusion_ros.outputs import RunStats
from jointfusion_ros.pipeline import MappingPipeline
from jointfusion_ros.ros import decode
from jointfusion_ros.ros.dispatch import FrameDispatcher
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter

_LOG = logging.getLogger("jointfusion")


class TopicError(ValueError):
    """The bag's topics do not determine the inputs (one line, lists the bag's topics)."""


@dataclass(frozen=True)
class ReplayTopics:
    depth: str
    info: str
    pose: str | None
    pose_type: str  # "pose", "odometry" or "tf"
    color: str | None = None
    labels: str | None = None
    confidence: str | None = None
    world_frame: str | None = None  # tf: the fixed frame (default: the root of the camera's TF tree)
    camera_frame: str | None = None  # tf: the camera's optical frame (default: the depth image's frame_id)


def _pick(role: str, candidates: list[str], all_topics: dict[str, str], keywords: tuple[str, ...],
          exclude: tuple[str, ...] = ()) -> str | None:
    named = [t for t in candidates if any(k in t.lower() for k in keywords) and not any(x in t.lower() for x in exclude)]
    if len(named) == 1:
        return named[0]
    if len(named) > 1:
        listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(all_topics.items()))
        raise TopicError(f"several {role} topics ({', '.join(named)}); pass --{role}-topic. Bag topics: {listing}")
    return None


def detect_topics(bag: str, depth: str | None = None, color: str | None = None, info: str | None = None,
                  pose: str | None = None, semantics: str = "none", pose_source: str = "auto",
                  world_frame: str | None = None, camera_frame: str | None = None) -> ReplayTopics:
    """Topics by message type (images disambiguated by name) unless given. Images are
    sensor_msgs/Image, or CompressedImage (image_transport's `compressed` and `compressedDepth`)
    for a role with no raw topic.

    `pose_source`: "topic" (a PoseStamped or Odometry topic), "tf" (the bag's /tf and /tf_static),
    or "auto": a pose topic when the bag has one, else TF when it has /tf.
    """
    types = bag_topics(bag)
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
    for given, role in ((depth, "depth"), (color, "rgb"), (info, "info"), (pose, "pose")):
        if given is not None and given not in types:
            raise TopicError(f"--{role}-topic {given} is not in the bag. Bag topics: {listing}")
    # raw images first; image_transport's CompressedImage topics where a role has no raw one
    raw = [t for t, ty in types.items() if ty == IMAGE]
    packed = [t for t, ty in types.items() if ty == COMPRESSED_IMAGE]

    def pick_image(role: str, pools: tuple[list[str], ...], keywords: tuple[str, ...],
                   exclude: tuple[str, ...] = ()) -> str | None:
        for pool in pools:
            found = _pick(role, [t for t in pool if t != depth], types, keywords, exclude)
            if found is not None:
                return found
        return None

    if depth is None:
        depth = pick_image("depth", (raw, [t for t in packed if t.endswith("/compressedDepth")], packed), ("depth",))
    if depth is None:
        raise TopicError(f"no depth image topic found; pass --depth-topic. Bag topics: {listing}")
    infos = [t for t, ty in types.items() if ty == CAMERA_INFO]
    if info is None:
        info = infos[0] if len(infos) == 1 else _pick("info", infos, types, ("depth",))
    if info is None:
        raise TopicError(f"no camera info topic found; pass --info-topic. Bag topics: {listing}")
    poses = [t for t, ty in types.items() if ty in (POSE, ODOMETRY)]
    has_tf = types.get("/tf") == TF_MESSAGE
    if pose_source not in ("auto", "topic", "tf"):
        raise TopicError(f"--pose-source must be auto, topic or tf, got {pose_source!r}")
    if pose_source == "auto":
        pose_source = "topic" if (pose is not None or poses or not has_tf) else "tf"
    if pose_source == "tf":
        if not has_tf:
            raise TopicError(f"--pose-source tf needs a /tf topic (tf2_msgs/TFMessage). Bag topics: {listing}")
        pose = None
    elif pose is None:
        if len(poses) != 1:
            raise TopicError(f"{'no' if not poses else 'several'} pose topics (PoseStamped or Odometry) and no /tf; "
                             f"pass --pose-topic. Bag topics: {listing}")
        pose = poses[0]
    if pose is not None and types[pose] not in (POSE, ODOMETRY):
        raise TopicError(f"{pose} is {types[pose]}, not a PoseStamped or Odometry")
    flat = [t for t in packed if not t.endswith("/compressedDepth")]  # compressedDepth carries depth only
    color = color or pick_image("rgb", (raw, flat), ("color", "colour", "rgb"))
    labels = confidence = None
    if semantics == "topic":
        labels = pick_image("labels", (raw, flat), ("semantic", "label"), exclude=("confidence",))
        confidence = pick_image("confidence", (raw,), ("confidence",))
        if labels is None:
            raise TopicError(f"--semantics topic needs a label image topic. Bag topics: {listing}")
    if semantics == "net" and color is None:
        raise TopicError(f"--semantics net needs a colour image topic; pass --rgb-topic. Bag topics: {listing}")
    pose_type = "tf" if pose is None else ("odometry" if types[pose] == ODOMETRY else "pose")
    return ReplayTopics(depth=depth, info=info, pose=pose, pose_type=pose_type, color=color, labels=labels,
                        confidence=confidence, world_frame=world_frame, camera_frame=camera_frame)


def tf_buffer_of_bag(bag: str, tolerance_ns: int, skip_corrupt: bool = False) -> TfBuffer:
    """Every transform of the bag's /tf and /tf_static (with `skip_corrupt`, of the chunks that
    read: the frames' own read counts the damage)."""
    buffer = TfBuffer(tolerance_ns=tolerance_ns)
    types = bag_topics(bag)
    tf_topics = [t for t in ("/tf", "/tf_static") if types.get(t) == TF_MESSAGE]
    for m in read_bag(bag, tf_topics, BagDamage() if skip_corrupt else None):
        try:
            msg = m.decode()
        except Exception as exc:  # rosbags raises several types on undecodable CDR
            raise BagError(f"{bag}: undecodable {m.topic} message at log time {m.log_time_ns * 1e-9:.3f} s "
                           f"({exc.__class__.__name__})") from None
        buffer.add_message(msg, static=m.topic == "/tf_static")
    return buffer


class _TfPoses:
    """Camera poses from the bag's TF tree, looked up at depth stamps."""

    def __init__(self, bag: str, topics: ReplayTopics, tolerance_ns: int, skip_corrupt: bool = False) -> None:
        try:
            self.buffer = tf_buffer_of_bag(bag, tolerance_ns, skip_corrupt)
        except TfError as exc:
            raise TopicError(f"{bag}: {exc}") from None
        self.topics = topics
        self.failures = 0
        self.first_failure = ""

    def lookup(self, camera_frame_id: str, stamp_ns: int) -> np.ndarray | None:
        """T_world_camera at the stamp, or None (counted) where a link has no sample near it.

        Raises:
            TopicError: unknown frames or a broken chain (an error for the whole bag, not a drop).
        """
        camera = (self.topics.camera_frame or camera_frame_id).lstrip("/")
        if not camera:
            raise TopicError("the depth images have no frame_id; pass --camera-frame")
        world = (self.topics.world_frame or self.buffer.root_of(camera)).lstrip("/")
        try:
            return self.buffer.lookup(world, camera, stamp_ns)
        except TfTimeError as exc:
            self.failures += 1
            self.first_failure = self.first_failure or str(exc)
            return None
        except TfError as exc:
            raise TopicError(f"{exc} (world frame {world!r}, camera frame {camera!r}; --world-frame, "
                             "--camera-frame)") from None


def _dispatch_bag(bag: str, topics: ReplayTopics, dispatch: FrameDispatcher, progress: bool = False,
                  skip_corrupt: bool = False) -> Iterator[FrameArrays]:
    """Feed the bag's messages, in log-time order, to `dispatch`; yields the frames it completes.

    Raises:
        BagError: an undecodable message or a damaged chunk (unless `skip_corrupt`: skipped, counted
            as `dispatch.errors["corrupt_message"]` and `["corrupt_chunk"]`).
    """
    from tqdm import tqdm

    roles = {topics.depth: "depth", topics.info: "info"}
    if topics.pose is not None:
        roles[topics.pose] = "pose"
    for name in ("color", "labels", "confidence"):
        if getattr(topics, name):
            roles[getattr(topics, name)] = name
    tf_poses = _TfPoses(bag, topics, dispatch.sync.tolerance_ns, skip_corrupt) if topics.pose_type == "tf" else None
    damage = BagDamage() if skip_corrupt else None
    bar = tqdm(total=bag_message_count(bag, topics.depth) if progress else None, desc="replay", unit="frame",
               disable=not progress)
    for m in read_bag(bag, list(roles), damage):
        role = roles[m.topic]
        if role == "depth":
            bar.update(1)
        try:
            msg = m.decode()
        except Exception as exc:  # rosbags raises several types on undecodable CDR
            where = f"{m.topic} message ({m.msgtype}) at log time {m.log_time_ns * 1e-9:.3f} s"
            if not skip_corrupt:
                raise BagError(f"{bag}: undecodable {where} ({exc.__class__.__name__}); --skip-corrupt skips such "
                               "messages") from None
            dispatch.ignore("corrupt_message", f"skipped undecodable {where}")
            continue
        if role == "depth":
            if tf_poses is not None:
                try:
                    stamp = decode.stamp_ns(msg.header)
                except decode.ConversionError:
                    stamp = None
                T = None if stamp is None else tf_poses.lookup(str(msg.header.frame_id), stamp)
                if T is None and stamp is not None:
                    dispatch.drop("no_tf_pose", f"dropped depth image: no TF pose ({tf_poses.first_failure})")
                    continue
                if T is not None:
                    dispatch.pose_matrix(stamp, T)
            dispatch.depth(msg)
        elif role == "info":
            dispatch.camera_info(msg)
        elif role == "pose":
            dispatch.pose(msg, odometry=topics.pose_type == "odometry")
        else:
            dispatch.image(role, msg)
        yield from dispatch.poll()
    # everything is in: match what is left (no more messages can arrive)
    dispatch.sync.now_ns = 2**62
    yield from dispatch.poll(flush=True)
    bar.close()
    if damage is not None and damage.chunks:
        dispatch.errors["corrupt_chunk"] += damage.chunks
        _LOG.warning("skipped %d damaged chunk(s) of %s (first: %s)", damage.chunks, bag, damage.first)


def _dispatcher(pipeline: MappingPipeline, topics: ReplayTopics, tolerance_s: float,
                max_pose_jump_m: float) -> FrameDispatcher:
    want: tuple[str, ...] = ()
    if topics.color:
        want += ("color",)
    if topics.labels:
        want += ("labels",) + (("confidence",) if topics.confidence else ())
    # the bag lists its topics, so a first colour image that comes after its depth image is waited for
    sync = FrameSynchronizer(int(tolerance_s * 1e9), timeout_ns=10**18, queue_size=1 << 30, want=want,
                             streams_known=True)
    return FrameDispatcher(pipeline, sync, PoseJumpFilter(max_pose_jump_m), world_frame=None,
                           warn=_LOG.warning)


def replay(bag: str, pipeline: MappingPipeline | Mapper, topics: ReplayTopics, tolerance_s: float = 0.02,
           max_pose_jump_m: float = 1.0, progress: bool = False, skip_corrupt: bool = False) -> RunStats:
    """Integrate every frame of the bag through the node's dispatch path (`FrameDispatcher`: the
    same decoding, synchronisation and drop accounting); returns per-frame results and drops by
    reason. A bare `Mapper` is wrapped in a pipeline without segmenter."""
    if isinstance(pipeline, Mapper):
        pipeline = MappingPipeline(pipeline)
    dispatch = _dispatcher(pipeline, topics, tolerance_s, max_pose_jump_m)
    stats = RunStats()
    t0 = time.perf_counter()
    # one thread, frame after frame: with the bag read and labelled on a second thread beside the
    # network (tried in session 12), one CI run's map differed from another's for the same bag
    for s in _dispatch_bag(bag, topics, dispatch, progress, skip_corrupt):
        result = dispatch.integrate(s, catch_all=False)  # offline, a failure is a bug to see, not a drop
        if result is not None:
            stats.results.append(result)
    stats.wall_s = time.perf_counter() - t0
    stats.drops = dispatch.all_drops()
    stats.errors = dispatch.all_errors()
    stats.frames_dropped = sum(stats.drops.values())
    return stats


def camera_views(bag: str, topics: ReplayTopics, tolerance_s: float = 0.02) -> Iterator[tuple[np.ndarray, np.ndarray,
                                                                                            int, int]]:
    """(K, T_W_C, width, height) of every frame of the bag (for culling ground truth to what was seen)."""
    dispatch = _dispatcher(MappingPipeline(None), topics, tolerance_s, max_pose_jump_m=float("inf"))  # no mapping
    dispatch.warn_fn = None
    for s in _dispatch_bag(bag, topics, dispatch):
        h, w = s.depth_m.shape[-2:]
        yield np.asarray(s.K, np.float64), np.asarray(s.T_W_C, np.float64), int(w), int(h)
