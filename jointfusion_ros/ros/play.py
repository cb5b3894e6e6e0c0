"""`jointfusion play`: publish a bag's messages over DDS with their original timing (x rate)."""

from __future__ import annotations

import importlib
import sys
import time
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from jointfusion_ros.data.bags import BagDamage, bag_topics, read_bag, require_finished


def message_class(msgtype: str) -> Any:
    """'sensor_msgs/msg/Image' -> the rclpy message class, or None where its package is not installed
    (e.g. tf2_msgs: no wheel of it exists here)."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        return None


def play(bag: str, rate: float = 1.0, loop: bool = False, wait_s: float = 2.0, max_loops: int | None = None,
         topics: list[str] | None = None, skip_corrupt: bool = False) -> int:
    """Publish the bag; returns the number of messages published. Loops re-stamp headers so
    stamps keep increasing. With `skip_corrupt`, damaged MCAP chunks are skipped and an unfinished
    recording is played up to its cut (`bags.read_bag`), and what was skipped is printed."""
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate}")
    if not skip_corrupt:
        require_finished(bag)  # before the node: its read would fail after discovery
    types = bag_topics(bag)
    if topics:
        missing = [t for t in topics if t not in types]
        if missing:
            raise ValueError(f"topics not in the bag: {', '.join(missing)}")
        types = {t: types[t] for t in topics}
    classes = {t: message_class(ty) for t, ty in types.items()}
    for t in [t for t, c in classes.items() if c is None]:
        print(f"jointfusion play: skipping {t}: its message type {types[t]} has no Python package here",
              file=sys.stderr)
        del classes[t], types[t]
    if not types:
        raise ValueError(f"{bag}: no topic of the bag has a message type installed here")
    node = Node("jointfusion_play")
    # every message reaches a reliable subscriber, however fast the bag is played (publish waits)
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
    pubs = {t: node.create_publisher(classes[t], t, qos) for t in types}
    # wait (at most wait_s) until every image topic that somebody subscribes to is matched:
    # first for any subscriber, then a moment for the others to finish discovery
    end = time.monotonic() + wait_s
    while time.monotonic() < end and not any(p.get_subscription_count() > 0 for p in pubs.values()):
        time.sleep(0.05)
    settle = min(end, time.monotonic() + 1.0)
    while time.monotonic() < settle:
        time.sleep(0.05)
    count = 0
    loop_index = 0
    offset_ns = 0
    try:
        while True:
            first_log: int | None = None
            last_log = 0
            start = time.monotonic()
            damage = BagDamage() if skip_corrupt else None
            for m in read_bag(bag, list(types), damage):
                if first_log is None:
                    first_log = m.log_time_ns
                last_log = m.log_time_ns
                due = start + (m.log_time_ns - first_log) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                payload: Any = m.raw
                if loop_index and offset_ns:
                    msg = deserialize_message(m.raw, classes[m.topic])
                    if hasattr(msg, "header"):
                        t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + offset_ns * loop_index
                        msg.header.stamp.sec, msg.header.stamp.nanosec = t // 1_000_000_000, t % 1_000_000_000
                    payload = serialize_message(msg)
                pubs[m.topic].publish(payload)
                count += 1
            if damage is not None and damage.chunks and loop_index == 0:
                print(f"jointfusion play: skipped {damage.chunks} damaged chunk(s) of {bag} (first: {damage.first})",
                      file=sys.stderr)
            loop_index += 1
            offset_ns = max(last_log - (first_log or 0), 1) + 100_000_000
            if not loop or (max_loops is not None and loop_index >= max_loops):
                break
    finally:
        # reliable delivery needs the writer alive until its readers have acknowledged: the last
        # frame's messages were lost when the player exited at once
        for pub in pubs.values():
            pub.wait_for_all_acked(Duration(seconds=5))
        node.destroy_node()
    return count


def main_play(bag: str, rate: float, loop: bool, wait_s: float, max_loops: int | None,
              skip_corrupt: bool = False) -> int:
    rclpy.init()
    try:
        n = play(bag, rate, loop, wait_s, max_loops, skip_corrupt=skip_corrupt)
        print(f"published {n} messages from {bag}")
    except KeyboardInterrupt:
        pass
    finally:
        rclpy.try_shutdown()
    return 0
