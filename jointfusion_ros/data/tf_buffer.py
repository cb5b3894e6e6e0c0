"""A small TF buffer for offline bags: the transform tree of `/tf` and `/tf_static`, chain lookups
with interpolation between stamps.

The live node takes PoseStamped/Odometry (there is no tf2 wheel on these machines); `replay
--pose-source tf` reads a bag's whole TF stream first and looks up `T_world_camera` at each depth
stamp. Semantics follow tf2: `TransformStamped(header.frame_id=parent, child_frame_id=child)` is the
pose of the child in the parent (`T_parent_child`); a frame has one parent; dynamic links are
interpolated (linear translation, slerp rotation) and never extrapolated beyond `tolerance_ns`;
static links hold at every time.
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class TfError(LookupError):
    """A transform that the buffer cannot give (one line: which frames, which stamp, why)."""


class TfTimeError(TfError):
    """The frames are connected, but a link of the chain has no sample near the stamp."""


@dataclass
class _Link:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    quaternions: list[np.ndarray] = field(default_factory=list)  # (x, y, z, w)
    _sorted: bool = True

    def add(self, stamp_ns: int, t: np.ndarray, q_xyzw: np.ndarray) -> None:
        if self.static:  # the latest static transform wins, as in tf2
            self.stamps, self.translations, self.quaternions = [0], [t], [q_xyzw]
            return
        if self.stamps and stamp_ns < self.stamps[-1]:
            self._sorted = False
        self.stamps.append(stamp_ns)
        self.translations.append(t)
        self.quaternions.append(q_xyzw)

    def _sort(self) -> None:
        if self._sorted:
            return
        order = np.argsort(np.asarray(self.stamps), kind="stable")
        self.stamps = [self.stamps[i] for i in order]
        self.translations = [self.translations[i] for i in order]
        self.quaternions = [self.quaternions[i] for i in order]
        self._sorted = True

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """T_parent_child (4, 4) at the stamp, or None outside the link's time range."""
        self._sort()
        if self.static or len(self.stamps) == 1:
            if not self.static and abs(stamp_ns - self.stamps[0]) > tolerance_ns:
                return None
            return _matrix(self.translations[0], self.quaternions[0])
        i = bisect_left(self.stamps, stamp_ns)
        if i == 0 or i == len(self.stamps):
            j = 0 if i == 0 else len(self.stamps) - 1
            if abs(stamp_ns - self.stamps[j]) > tolerance_ns:
                return None
            return _matrix(self.translations[j], self.quaternions[j])
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        if t1 == t0:
            return _matrix(self.translations[i], self.quaternions[i])
        a = (stamp_ns - t0) / (t1 - t0)
        t = (1.0 - a) * self.translations[i - 1] + a * self.translations[i]
        rot = Slerp([0.0, 1.0], Rotation.from_quat([self.quaternions[i - 1], self.quaternions[i]]))([a])[0]
        T = np.eye(4)
        T[:3, :3] = rot.as_matrix()
        T[:3, 3] = t
        return T


def _matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:3, 3] = t
    return T


class TfBuffer:
    """The transform tree of a bag, queried with `lookup(target, source, stamp)`.

    Args:
        tolerance_ns: how far before the first or after the last stamp of a dynamic link a lookup
            may use that end sample (tf2 allows 0; a small tolerance keeps frames whose depth image
            is stamped a few milliseconds outside the TF stream).
    """

    def __init__(self, tolerance_ns: int = 20_000_000) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self._links: dict[str, _Link] = {}
        self.n_rejected = 0  # transforms that were not finite or not unit quaternions

    def add(self, parent: str, child: str, stamp_ns: int, translation: np.ndarray, q_xyzw: np.ndarray,
            static: bool = False) -> None:
        """Insert `T_parent_child` at a stamp. Non-finite values and zero quaternions are counted
        in `n_rejected` and skipped; a child that changes parent is an error, as tf2's tree has one."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        t = np.asarray(translation, np.float64).reshape(3)
        q = np.asarray(q_xyzw, np.float64).reshape(4)
        norm = float(np.linalg.norm(q))
        if not (np.isfinite(t).all() and np.isfinite(q).all()) or norm < 1e-6 or not parent or not child \
                or parent == child:
            self.n_rejected += 1
            return
        link = self._links.get(child)
        if link is None:
            link = self._links[child] = _Link(parent, static)
        elif link.parent != parent:
            raise TfError(f"frame {child!r} has two parents in the TF stream: {link.parent!r} and {parent!r}")
        link.add(int(stamp_ns), t, q / norm)

    def add_message(self, msg: object, static: bool = False) -> None:
        """Insert every transform of a tf2_msgs/TFMessage (any object with the same fields)."""
        for ts in msg.transforms:
            tr, rot = ts.transform.translation, ts.transform.rotation
            stamp = int(ts.header.stamp.sec) * 1_000_000_000 + int(ts.header.stamp.nanosec)
            self.add(ts.header.frame_id, ts.child_frame_id, stamp, np.array([tr.x, tr.y, tr.z]),
                     np.array([rot.x, rot.y, rot.z, rot.w]), static=static)

    @property
    def frames(self) -> set[str]:
        return set(self._links) | {link.parent for link in self._links.values()}

    def root_of(self, frame: str) -> str:
        frame = frame.lstrip("/")
        seen = {frame}
        while frame in self._links:
            frame = self._links[frame].parent
            if frame in seen:
                raise TfError(f"the TF tree has a loop through {frame!r}")
            seen.add(frame)
        return frame

    def _chain(self, frame: str) -> list[str]:
        """[frame, parent, grandparent, ..., root]."""
        chain = [frame]
        while chain[-1] in self._links:
            chain.append(self._links[chain[-1]].parent)
            if len(chain) > len(self._links) + 1:
                raise TfError(f"the TF tree has a loop through {frame!r}")
        return chain

    def can_connect(self, target: str, source: str) -> bool:
        """Whether the two frames are in one tree (at some time)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        return bool(set(self._chain(target)) & set(self._chain(source)))

    def _to_ancestor(self, chain: list[str], ancestor: str, stamp_ns: int) -> np.ndarray:
        """T_ancestor_frame along `chain` (which starts at the frame and contains `ancestor`)."""
        T = np.eye(4)
        for child in chain[: chain.index(ancestor)]:
            link = self._links[child]
            T_p_c = link.at(stamp_ns, self.tolerance_ns)
            if T_p_c is None:
                first, last = link.stamps[0], link.stamps[-1]
                raise TfTimeError(f"no transform {link.parent} -> {child} at {stamp_ns * 1e-9:.3f} s "
                              f"(the link has stamps {first * 1e-9:.3f} .. {last * 1e-9:.3f} s)")
            T = T_p_c @ T
        return T

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """T_target_source (4, 4): maps points in `source` coordinates to `target` coordinates.

        Raises:
            TfTimeError: a link on the chain has no sample near the stamp.
            TfError: the frames are unknown or not connected.
        """
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        known = self.frames
        for f in (target, source):
            if f not in known:
                raise TfError(f"frame {f!r} is not in the TF stream (frames: {', '.join(sorted(known)) or 'none'})")
        up_t, up_s = self._chain(target), self._chain(source)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise TfError(f"no TF chain from {target!r} to {source!r}: they are in different trees, rooted at "
                          f"{up_t[-1]!r} and {up_s[-1]!r}")
        T_common_source = self._to_ancestor(up_s, common, stamp_ns)
        T_common_target = self._to_ancestor(up_t, common, stamp_ns)
        return np.linalg.inv(T_common_target) @ T_common_source
