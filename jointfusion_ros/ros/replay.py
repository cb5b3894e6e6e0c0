"""Offline replay of a bag through the node's conversion, synchronisation and mapper code.

No ROS middleware: messages are read with rosbags and decoded by the same duck-typed
conversions as the node's callbacks; every frame is integrated, in log-time order, so the result
is deterministic.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from jointfusion_ros.core.frame import Frame, FrameError
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.data.bags import CAMERA_INFO, IMAGE, ODOMETRY, POSE, bag_topics, read_bag
from jointfusion_ros.outputs import RunStats
from jointfusion_ros.ros import decode
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter


class TopicError(ValueError):
    """The bag's topics do not determine the inputs (one line, lists the bag's topics)."""


@dataclass(frozen=True)
class ReplayTopics:
    depth: str
    info: str
    pose: str
    pose_type: str
    color: str | None = None
    labels: str | None = None
    confidence: str | None = None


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
                  pose: str | None = None, semantics: str = "none") -> ReplayTopics:
    """Topics by message type (images disambiguated by name) unless given."""
    types = bag_topics(bag)
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
    for given, role in ((depth, "depth"), (color, "rgb"), (info, "info"), (pose, "pose")):
        if given is not None and given not in types:
            raise TopicError(f"--{role}-topic {given} is not in the bag. Bag topics: {listing}")
    images = [t for t, ty in types.items() if ty == IMAGE]
    depth = depth or _pick("depth", images, types, ("depth",))
    if depth is None:
        raise TopicError(f"no depth image topic found; pass --depth-topic. Bag topics: {listing}")
    infos = [t for t, ty in types.items() if ty == CAMERA_INFO]
    if info is None:
        info = infos[0] if len(infos) == 1 else _pick("info", infos, types, ("depth",))
    if info is None:
        raise TopicError(f"no camera info topic found; pass --info-topic. Bag topics: {listing}")
    poses = [t for t, ty in types.items() if ty in (POSE, ODOMETRY)]
    if pose is None:
        if len(poses) != 1:
            raise TopicError(f"{'no' if not poses else 'several'} pose topics (PoseStamped or Odometry); "
                             f"pass --pose-topic. Bag topics: {listing}")
        pose = poses[0]
    if types[pose] not in (POSE, ODOMETRY):
        raise TopicError(f"{pose} is {types[pose]}, not a PoseStamped or Odometry")
    others = [t for t in images if t != depth]
    color = color or _pick("rgb", others, types, ("color", "colour", "rgb"))
    labels = confidence = None
    if semantics == "topic":
        labels = _pick("labels", others, types, ("semantic", "label"), exclude=("confidence",))
        confidence = _pick("confidence", others, types, ("confidence",))
        if labels is None:
            raise TopicError(f"--semantics topic needs a label image topic. Bag topics: {listing}")
    if semantics == "net" and color is None:
        raise TopicError(f"--semantics net needs a colour image topic; pass --rgb-topic. Bag topics: {listing}")
    return ReplayTopics(depth=depth, info=info, pose=pose, pose_type="odometry" if types[pose] == ODOMETRY else "pose",
                        color=color, labels=labels, confidence=confidence)


def replay(bag: str, mapper: Mapper, topics: ReplayTopics, tolerance_s: float = 0.02, max_pose_jump_m: float = 1.0,
           progress: bool = False, label_frame: Callable[[Frame], Frame] | None = None) -> RunStats:
    """Integrate every frame of the bag; returns per-frame results and drop counts.

    `label_frame` (e.g. `Segmenter.label_frame`) adds labels to each frame before integration.
    """
    from tqdm import tqdm

    want: tuple[str, ...] = ()
    if topics.color:
        want += ("color",)
    if topics.labels:
        want += ("labels",) + (("confidence",) if topics.confidence else ())
    # the bag lists its topics, so a first colour image that comes after its depth image is waited for
    sync = FrameSynchronizer(int(tolerance_s * 1e9), timeout_ns=10**18, queue_size=1 << 30, want=want,
                             streams_known=True)
    pose_filter = PoseJumpFilter(max_pose_jump_m)
    stats = RunStats()
    roles = {topics.depth: "depth", topics.info: "info", topics.pose: "pose"}
    for name in ("color", "labels", "confidence"):
        if getattr(topics, name):
            roles[getattr(topics, name)] = name
    convert = {"color": decode.rgb_from_image, "labels": decode.labels_from_image,
               "confidence": decode.confidence_from_image}
    bad = {"depth": 0}
    n_depth = sum(1 for _ in read_bag(bag, [topics.depth]))
    bar = tqdm(total=n_depth, desc="replay", unit="frame", disable=not progress)
    t0 = time.perf_counter()

    def integrate_ready(flush: bool = False) -> None:
        for s in sync.poll(flush=flush):
            if not pose_filter.accept(s.stamp_ns, s.T_W_C):
                stats.frames_dropped += 1
                continue
            try:
                frame = s.to_frame()
            except FrameError:
                stats.frames_dropped += 1
                continue
            if label_frame is not None:
                frame = label_frame(frame)
            stats.results.append(mapper.integrate(frame))

    for m in read_bag(bag, list(roles)):
        role = roles[m.topic]
        if role == "depth":
            bar.update(1)
        msg = m.decode()
        try:
            if role == "depth":
                sync.add_depth(decode.stamp_ns(msg.header), decode.depth_from_image(msg))
            elif role == "info":
                sync.add_info(*decode.intrinsics_from_camera_info(msg))
            elif role == "pose":
                pose = msg.pose.pose if topics.pose_type == "odometry" else msg.pose
                sync.add("pose", decode.stamp_ns(msg.header), decode.matrix_from_pose(pose))
            else:
                sync.add(role, decode.stamp_ns(msg.header), convert[role](msg))
        except decode.ConversionError:
            bad["depth"] += role == "depth"
            continue
        integrate_ready()
    # everything is in: match what is left (no more messages can arrive)
    sync.now_ns = 2**62
    integrate_ready(flush=True)
    bar.close()
    stats.wall_s = time.perf_counter() - t0
    dropped_in_sync = sum(sync.drops.values())
    stats.frames_dropped += dropped_in_sync + bad["depth"]
    return stats
