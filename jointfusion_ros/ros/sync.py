"""Approximate-time assembly of frames from separately arriving inputs (no message_filters wheel
exists here). Pure Python, no ROS import: the node and the offline replay share it.

A depth image is the pivot of a frame. It needs the latest camera info and a pose whose stamp is
within the tolerance; colour, labels and confidence are matched the same way when their streams
are alive, and left out after the timeout otherwise. Offline (replay) time is stamp time, so a
bag gives the same frames at any rate; live (the node passes a clock) a depth image waits
`timeout` of wall-clock time from its arrival, so a burst of old stamps does not expire frames
whose matches are still in the executor's queue. Live, a message whose stamp jumps far from its
stream's timeline (a clock glitch, a day in the future) is rejected and counted instead of
blocking the stream for good; three consistent messages on a new timeline are taken as a real
jump (a restarted driver) and the stream follows them. Every dropped depth image is counted by
reason.
"""

from __future__ import annotations

import bisect
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from jointfusion_ros.core.frame import FrameArrays

STREAMS = ("pose", "color", "labels", "confidence")
LAGGING_POSE_WAIT = 5  # live: a depth image waits this many timeouts for a pose stream that lags behind it


class _Buffer:
    """Stamp-sorted bounded buffer of (stamp, payload)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.stamps: list[int] = []
        self.items: list[Any] = []
        self.last_seen_ns: int | None = None
        self.last_arrival_ns: int | None = None  # clock time of the last message (live)

    def add(self, stamp: int, payload: Any) -> None:
        i = bisect.bisect_right(self.stamps, stamp)
        self.stamps.insert(i, stamp)
        self.items.insert(i, payload)
        if len(self.stamps) > self.size:
            del self.stamps[0], self.items[0]
        self.last_seen_ns = stamp if self.last_seen_ns is None else max(self.last_seen_ns, stamp)

    def nearest(self, stamp: int) -> tuple[int, Any, bool] | None:
        """(stamp, payload, final) of the nearest entry; final when an entry at or after `stamp`
        exists (in-order arrival: nothing closer can come)."""
        if not self.stamps:
            return None
        i = bisect.bisect_left(self.stamps, stamp)
        cands = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        j = min(cands, key=lambda k: abs(self.stamps[k] - stamp))
        return self.stamps[j], self.items[j], self.stamps[-1] >= stamp


class StampGuard:
    """Rejects stamps that jump from their stream's timeline by more than `max_jump_ns` beyond the
    clock time that passed; `confirm` consistent outliers in a row start a new timeline."""

    def __init__(self, max_jump_ns: int, confirm: int = 3) -> None:
        self.max_jump_ns = int(max_jump_ns)
        self.confirm = int(confirm)
        self.last: tuple[int, int] | None = None  # (stamp, clock) of the last accepted message
        self.outliers: list[tuple[int, int]] = []

    def _consistent(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        return abs((b[0] - a[0]) - (b[1] - a[1])) <= self.max_jump_ns

    def accept(self, stamp: int, now: int) -> tuple[bool, bool]:
        """(accepted, a new timeline began)."""
        if self.max_jump_ns <= 0 or self.last is None or self._consistent(self.last, (stamp, now)):
            self.last, self.outliers = (stamp, now), []
            return True, False
        if self.outliers and not self._consistent(self.outliers[-1], (stamp, now)):
            self.outliers = []
        self.outliers.append((stamp, now))
        if len(self.outliers) >= self.confirm:
            self.last, self.outliers = (stamp, now), []
            return True, True
        return False, False

    def reset(self) -> None:
        self.last, self.outliers = None, []


class FrameSynchronizer:
    """Matches depth images with camera info, pose and optional images.

    Args:
        tolerance_ns: largest stamp difference to the depth image.
        timeout_ns: how long a depth image waits for its matches (stamp time offline, clock time
            from its arrival live).
        queue_size: buffered messages per input (the oldest go first).
        want: the optional streams to match ("color", "labels", "confidence").
        streams_known: the wanted streams exist (a bag lists its topics), so a depth image waits
            for them even before their first message; live, a stream not heard from yet is
            treated as absent and the frame goes on without it.
        clock: live operation: a monotonic clock in nanoseconds; timeouts count from arrival on it.
            None: stamp time (offline).
        max_stamp_jump_ns: live, reject messages whose stamp jumps more than this from their
            stream (0: off).
    """

    def __init__(self, tolerance_ns: int, timeout_ns: int, queue_size: int, want: tuple[str, ...] = (),
                 streams_known: bool = False, clock: Callable[[], int] | None = None,
                 max_stamp_jump_ns: int = 0) -> None:
        unknown = set(want) - set(STREAMS)
        if unknown:
            raise ValueError(f"unknown streams {sorted(unknown)}")
        self.tolerance_ns = int(tolerance_ns)
        self.timeout_ns = int(timeout_ns)
        self.queue_size = int(queue_size)
        self.want = tuple(want)
        self.buffers = {name: _Buffer(queue_size) for name in STREAMS}
        self.info: tuple[np.ndarray, int, int] | None = None
        self.pending: list[tuple[int, np.ndarray, int]] = []
        self.drops: Counter[str] = Counter()
        self.missing_optional: Counter[str] = Counter()
        self.last_emitted_ns: int | None = None
        self.now_ns = 0
        self.streams_known = bool(streams_known)
        self.clock = clock
        self.max_stamp_jump_ns = int(max_stamp_jump_ns)
        self.guards = {name: StampGuard(max_stamp_jump_ns) for name in ("depth",) + STREAMS}
        self.rejected: Counter[str] = Counter()  # non-depth messages with a stamp far from their stream
        # optional images of another size than the depth image: scaled to it (same aspect ratio), or
        # left out of their frame (another aspect ratio: not registered to the depth image)
        self.resized: Counter[str] = Counter()
        self.unregistered: Counter[str] = Counter()
        self.timeline_changes: Counter[str] = Counter()

    def reset(self) -> None:
        """Forget the stream timelines and the last emitted stamp (the node's `~/reset`), so that an
        earlier timeline (a restarted bag, a reset clock) is accepted again. Messages stamped after
        the last emitted frame and waiting depth images are kept: they are frames in flight, for the
        new map; older ones go (a stale later pose would make a new timeline's frames look hopeless)."""
        if self.last_emitted_ns is not None:
            for buf in self.buffers.values():
                n = bisect.bisect_right(buf.stamps, self.last_emitted_ns)
                del buf.stamps[:n], buf.items[:n]
        self.last_emitted_ns = None
        for guard in self.guards.values():
            guard.reset()

    def _guard(self, stream: str, stamp: int) -> bool:
        if self.clock is None or self.max_stamp_jump_ns <= 0:
            return True
        ok, new_timeline = self.guards[stream].accept(stamp, self.clock())
        if new_timeline:
            self.timeline_changes[stream] += 1
            if stream == "depth":  # the whole input restarted on another clock: start over
                self.drops["stamp_jump"] += len(self.pending)  # the old timeline's waiting frames
                self.pending.clear()
                self.last_emitted_ns = None
                self.now_ns = stamp
            else:
                buf = self.buffers[stream]
                buf.stamps.clear()
                buf.items.clear()
        return ok

    # ------------------------------------------------------------------ inputs
    def add_info(self, K: np.ndarray, width: int, height: int) -> None:
        self.info = (K, int(width), int(height))

    def add(self, stream: str, stamp: int, payload: Any) -> None:
        """Add a pose (4x4), colour, label or confidence image."""
        stamp = int(stamp)
        if not self._guard(stream, stamp):
            self.rejected[stream] += 1
            return
        buf = self.buffers[stream]
        buf.add(stamp, payload)
        if self.clock is not None:
            buf.last_arrival_ns = self.clock()
        self.now_ns = max(self.now_ns, stamp)

    def add_depth(self, stamp: int, depth_m: np.ndarray) -> None:
        stamp = int(stamp)
        if not self._guard("depth", stamp):
            self.drops["stamp_jump"] += 1
            return
        if self.last_emitted_ns is not None and stamp <= self.last_emitted_ns:
            self.drops["out_of_order"] += 1
            return
        arrival = self.clock() if self.clock is not None else stamp
        bisect.insort(self.pending, (stamp, depth_m, arrival), key=lambda x: x[0])
        while len(self.pending) > self.queue_size:
            old_stamp = self.pending.pop(0)[0]
            self.drops[self._waiting_for(old_stamp)] += 1
        self.now_ns = max(self.now_ns, stamp)

    def _waiting_for(self, stamp: int) -> str:
        """Why a depth image pushed out of a full queue had not been matched."""
        if self.info is None:
            return "no_camera_info"
        hit = self.buffers["pose"].nearest(stamp)
        if hit is None or abs(hit[0] - stamp) > self.tolerance_ns:
            return "no_pose"
        return "sync_overflow"

    # ------------------------------------------------------------------ matching
    def poll(self, flush: bool = False) -> list[FrameArrays]:
        """Frames that are complete (or, with `flush`, everything that can still be matched)."""
        out: list[FrameArrays] = []
        now = self.clock() if self.clock is not None else None
        while self.pending:
            stamp, depth, arrival = self.pending[0]
            if now is not None:
                expired = flush or now - arrival > self.timeout_ns
                overdue = flush or now - arrival > LAGGING_POSE_WAIT * self.timeout_ns
            else:
                expired = flush or self.now_ns - stamp > self.timeout_ns
                overdue = expired
            state, frame = self._match(stamp, depth, expired, overdue, arrival)
            if state == "wait":
                break
            self.pending.pop(0)
            if state == "drop":
                continue
            assert frame is not None
            if self.last_emitted_ns is not None and stamp <= self.last_emitted_ns:
                self.drops["out_of_order"] += 1
                continue
            self.last_emitted_ns = stamp
            out.append(frame)
        if out:
            self._prune(self.last_emitted_ns - self.tolerance_ns)
        return out

    def _prune(self, before_ns: int) -> None:
        """Forget messages that no later depth image can match (stamps before `before_ns`), keeping
        each stream's newest: a lossless queue holds only what is still to be matched."""
        for buf in self.buffers.values():
            n = min(bisect.bisect_left(buf.stamps, before_ns), len(buf.stamps) - 1)
            if n > 0:
                del buf.stamps[:n], buf.items[:n]

    def _match(self, stamp: int, depth: np.ndarray, expired: bool, overdue: bool,
               arrival: int) -> tuple[str, FrameArrays | None]:
        if self.info is None:
            if expired:
                self.drops["no_camera_info"] += 1
                return "drop", None
            return "wait", None
        K, width, height = self.info
        if depth.shape != (height, width):
            self.drops["size_mismatch"] += 1
            return "drop", None
        matched: dict[str, Any] = {}
        for name in ("pose",) + self.want:
            buf = self.buffers[name]
            hit = buf.nearest(stamp)
            ok = hit is not None and abs(hit[0] - stamp) <= self.tolerance_ns
            if ok and (hit[2] or expired):  # type: ignore[index]
                matched[name] = hit[1]  # type: ignore[index]
                continue
            hopeless = hit is not None and not ok and buf.stamps[-1] > stamp + self.tolerance_ns
            if buf.last_seen_ns is None:  # not heard from yet: wait for it only when it is known to exist
                alive = self.streams_known
            elif self.clock is not None and buf.last_arrival_ns is not None:
                # alive when the depth image came in: a stall of the whole process (a save, the
                # GIL, a busy machine) must not turn the messages still queued into drops
                alive = arrival - buf.last_arrival_ns <= 2 * self.timeout_ns
            else:
                alive = self.now_ns - buf.last_seen_ns <= 2 * self.timeout_ns
            if name == "pose":
                # live, a pose stream that is alive but has not reached this stamp yet is lagging
                # (its callback waited for a thread): wait for it up to LAGGING_POSE_WAIT timeouts
                lagging = (self.clock is not None and alive and buf.last_seen_ns is not None
                           and buf.last_seen_ns < stamp and not overdue)
                if hopeless or (expired and not lagging):
                    self.drops["no_pose"] += 1
                    return "drop", None
                return "wait", None
            if ok and not expired:
                return "wait", None
            if not hopeless and alive and not expired:
                return "wait", None
            self.missing_optional[name] += 1
        for name in ("color", "labels", "confidence"):
            img = matched.get(name)
            if img is not None and img.shape[:2] != depth.shape:
                fitted = fit_to_depth(img, depth.shape, nearest=name != "color")
                if fitted is None:
                    self.unregistered[name] += 1
                    matched.pop(name)
                else:
                    self.resized[name] += 1
                    matched[name] = fitted
        if "confidence" in matched and "labels" not in matched:
            matched.pop("confidence")
        return "ok", FrameArrays(
            stamp_ns=stamp,
            depth_m=depth,
            K=K,
            T_W_C=matched["pose"],
            rgb=matched.get("color"),
            labels=matched.get("labels"),
            confidence=matched.get("confidence"),
        )


def fit_to_depth(img: np.ndarray, shape: tuple[int, int], nearest: bool) -> np.ndarray | None:
    """An optional image of another size than the depth image, scaled to `shape` (H, W) when it
    has exactly the same aspect ratio (`w * H == h * W`: the same view at another resolution, as
    a segmenter run at half size); None otherwise: another camera's view, not registered to the
    depth image, so no pixel of it can be matched. (A RealSense's unaligned 1280x720 colour and
    848x480 depth differ by 0.6 % in aspect and in field of view: refused, not scaled.)

    Args:
        img: (h, w) or (h, w, C) colour, labels or confidence.
        nearest: nearest-neighbour scaling (labels, confidence), else area / linear (colour).
    """
    import cv2

    (h, w), (H, W) = img.shape[:2], shape
    if w * H != h * W:
        return None
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if w > W else cv2.INTER_LINEAR
    src = img.astype(np.int32) if img.dtype == np.int64 else img  # OpenCV has no int64
    out = cv2.resize(src, (W, H), interpolation=interp)
    return out.astype(img.dtype, copy=False)


class PoseJumpFilter:
    """Rejects a pose that jumps more than `max_jump_m` from the last accepted one within
    `window_ns` (a glitch of the pose source), so one bad pose cannot smear the map."""

    def __init__(self, max_jump_m: float, window_ns: int = 1_000_000_000) -> None:
        self.max_jump_m = float(max_jump_m)
        self.window_ns = int(window_ns)
        self._last: tuple[int, np.ndarray] | None = None

    def accept(self, stamp_ns: int, T_W_C: np.ndarray) -> bool:
        if self._last is not None and self.max_jump_m > 0:
            last_stamp, last_t = self._last
            if abs(stamp_ns - last_stamp) <= self.window_ns and np.linalg.norm(T_W_C[:3, 3] - last_t) > self.max_jump_m:
                return False
        self._last = (int(stamp_ns), np.asarray(T_W_C[:3, 3], dtype=np.float64).copy())
        return True

    def reset(self) -> None:
        self._last = None
