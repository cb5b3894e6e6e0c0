"""The `~/mesh` marker stream: incremental chunk updates, stable marker ids, full resends for
late subscribers. The mesh itself lives in the core's `MeshLayer`; this is its ROS consumer."""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.ros import cdr, encode

# The CPU time per chunk assumed before the first measurement: about three times what a refresh
# costs on this project's 2-core CPU (0.23-0.3 ms a chunk), so that the first refresh of a map
# already holding thousands of chunks keeps to the budget too (taking them all held the mapper
# lock for 0.8 s in the node, and frames were dropped behind it).
PRIOR_MS_PER_CHUNK = 1.0


class MeshPublisher:
    """Publishes the chunks changed since the last publish as one MarkerArray (raw CDR).

    Args:
        publisher: an rclpy publisher of visualization_msgs/MarkerArray.
        frame_id: the markers' frame.
        budget_ms: CPU time one refresh may spend copying chunks and on their marching cubes (0:
            unbounded). The chunks it can afford, from the measured cost per chunk (before the
            first measurement `PRIOR_MS_PER_CHUNK`), go first (changed longest ago first); the
            rest stay in the mesh layer's backlog for the next refreshes.
    """

    def __init__(self, publisher: Any, frame_id: str, budget_ms: float = 0.0) -> None:
        self.publisher = publisher
        self.frame_id = frame_id
        self.budget_ms = float(budget_ms)
        self.ms_per_chunk = 0.0  # measured CPU time per chunk (moving average; 0: not yet known)
        self.marker_ids = encode.MarkerIds()
        self.subscribers = 0
        self.version = 0  # the mesh version this stream has published
        self.full_resend = False
        self.messages = 0  # MarkerArray messages published

    def request_resend(self) -> None:
        self.full_resend = True

    def chunk_limit(self) -> int | None:
        """How many chunks the next refresh may mesh within the budget (None: all)."""
        if self.budget_ms <= 0:
            return None
        per_chunk = self.ms_per_chunk if self.ms_per_chunk > 0 else PRIOR_MS_PER_CHUNK
        return max(1, int(self.budget_ms / per_chunk))

    def refresh(self, mapper: Mapper, lock: threading.Lock) -> None:
        """Re-mesh touched chunks (within the budget), holding the mapper lock only to copy and to
        install."""
        t0 = time.thread_time()  # CPU time (copy and marching cubes): what the refresh takes from integration
        limit = self.chunk_limit()
        with lock:
            job = mapper.mesh.copy_dirty(mapper.map, limit)
        meshes = mapper.mesh.build(job)
        # measured over 8 chunks or more, or over all a small budget affords
        if len(job.volumes) >= (8 if limit is None else min(8, limit)):
            per = (time.thread_time() - t0) * 1000.0 / len(job.volumes)
            self.ms_per_chunk = per if self.ms_per_chunk <= 0 else 0.7 * self.ms_per_chunk + 0.3 * per
        with lock:
            mapper.mesh.install(job, meshes)

    def publish(self, mapper: Mapper, lock: threading.Lock, stamp_ns: int) -> int:
        """Refresh and publish; returns the number of chunks sent (updated + removed). With no
        subscriber it does neither (the changed chunks wait in the mesh layer's backlog): the
        next subscriber gets the whole mesh from the first publish after it is matched on (over
        several publishes where the backlog exceeds the refresh budget)."""
        subs = self.publisher.get_subscription_count()
        if subs == 0:
            self.subscribers = 0
            return 0
        resend = self.full_resend or subs > self.subscribers
        self.subscribers, self.full_resend = subs, False
        self.refresh(mapper, lock)
        with lock:
            layer = mapper.mesh
            version = layer.version
            update = layer.changes_since(0 if resend else self.version)
            if resend and self.version > 0:  # also clear chunks the new subscriber never saw removed
                update = dataclasses.replace(update, removed=layer.changes_since(self.version).removed)
        self.version = version
        if not update.updated and not update.removed:
            return 0
        for key in list(update.updated) + list(update.removed):
            self.marker_ids.get(key)
        raw = cdr.mesh_marker_array_cdr(update.updated, update.removed, self.marker_ids.known(), stamp_ns,
                                        self.frame_id, origin_m=tuple(mapper.origin_m))
        self.publisher.publish(raw)
        self.messages += 1
        return len(update.updated) + len(update.removed)
