"""Procedural indoor scenes: rooms (rectangles and L-shapes) with doors, windows, pictures and
furniture of the ScanNet-20 classes built from parametric parts, randomised materials, and
hand-held camera trajectories. A seed fixes a scene.

Parts are oriented boxes, vertical cylinders and spheres with exact signed distances, so the
ground truth (SDF, class of the nearest surface, a labelled mesh) is exact up to the meshing step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jointfusion_ros.data.analytic import AnalyticScene, Box, Sphere, look_at
from jointfusion_ros.data.appearance import EXTRA_KINDS, Lighting, extra_texture, shading
from jointfusion_ros.data.point_chunks import PointChunks
from jointfusion_ros.data.ray_bundle import bounding_sphere, pixel_tiles

# ScanNet-20 ids (config/labels/scannet20.yaml); kept as data next to the part recipes below.
WALL, FLOOR, CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF = 1, 2, 3, 4, 5, 6, 7, 8, 9, 10
PICTURE, COUNTER, DESK, CURTAIN, FRIDGE, SHOWER_CURTAIN, TOILET, SINK, BATHTUB, OTHER = range(11, 21)
THIN_M = 0.05


def _near_sphere(o: np.ndarray, d: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the unit rays (o + t d, t > 0) that pass within `radius` of `centre`."""
    oc = centre - o
    tca = d @ oc
    d2 = oc @ oc - tca**2
    return np.nonzero((d2 <= radius * radius) & (tca + radius > 0))[0]


@dataclass(frozen=True)
class OrientedBox:
    """A solid box rotated by `yaw` (radians) about the vertical axis through its centre."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    yaw: float = 0.0
    label: int = 1
    material: int = 0

    def _local(self, p: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        q = p - np.asarray(self.centre)
        return np.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]], axis=-1)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(self._local(p)) - np.asarray(self.half_extents)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        box = Box((0.0, 0.0, 0.0), self.half_extents)
        cand = _near_sphere(o, d, np.asarray(self.centre), float(np.linalg.norm(self.half_extents)))
        out = np.full(d.shape[0], np.inf)
        if cand.size:
            out[cand] = box.intersect(rot @ (o - np.asarray(self.centre)), d[cand] @ rot.T)
        return out

    def normal(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) outward unit normals at surface points: the face whose plane is nearest."""
        q = self._local(p)
        axis = np.argmax(np.abs(q) - np.asarray(self.half_extents), axis=1)
        n_local = np.zeros_like(q)
        rows = np.arange(q.shape[0])
        n_local[rows, axis] = np.sign(q[rows, axis])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.stack([c * n_local[:, 0] - s * n_local[:, 1], s * n_local[:, 0] + c * n_local[:, 1],
                         n_local[:, 2]], axis=1)

    @property
    def thickness(self) -> float:
        return 2 * min(self.half_extents)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.centre), float(np.linalg.norm(self.half_extents))


@dataclass(frozen=True)
class Cylinder:
    """A solid vertical cylinder from z0 to z1."""

    centre_xy: tuple[float, float]
    z0: float
    z1: float
    radius: float
    label: int = 1
    material: int = 0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        dr = np.linalg.norm(p[..., :2] - np.asarray(self.centre_xy), axis=-1) - self.radius
        dz = np.maximum(self.z0 - p[..., 2], p[..., 2] - self.z1)
        return np.minimum(np.maximum(dr, dz), 0.0) + np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        centre = np.array([*self.centre_xy, (self.z0 + self.z1) / 2])
        cand = _near_sphere(o, d, centre, math.hypot(self.radius, (self.z1 - self.z0) / 2))
        out = np.full(d.shape[0], np.inf)
        if cand.size:
            out[cand] = self._intersect(o, d[cand])
        return out

    def _intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o[:2] - np.asarray(self.centre_xy)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (d[:, :2] @ oc)
        c = oc @ oc - self.radius**2
        disc = b * b - 4 * a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            t_side = np.where((disc >= 0) & (a > 1e-12), (-b - sq) / (2 * a), np.inf)
            z_side = o[2] + t_side * d[:, 2]
            t_side = np.where((t_side > 0) & (z_side >= self.z0) & (z_side <= self.z1), t_side, np.inf)
            best = t_side
            for zc in (self.z0, self.z1):
                t = (zc - o[2]) / d[:, 2]
                xy = o[:2] + t[:, None] * d[:, :2]
                inside = np.linalg.norm(xy - np.asarray(self.centre_xy), axis=1) <= self.radius
                best = np.minimum(best, np.where((t > 0) & inside & np.isfinite(t), t, np.inf))
        return best

    def normal(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) outward unit normals at surface points (side or cap, whichever is nearer)."""
        rel = p[:, :2] - np.asarray(self.centre_xy)
        r = np.linalg.norm(rel, axis=1)
        dr = np.abs(r - self.radius)
        dz = np.minimum(np.abs(p[:, 2] - self.z0), np.abs(p[:, 2] - self.z1))
        side = np.concatenate([rel / np.maximum(r, 1e-12)[:, None], np.zeros((p.shape[0], 1))], axis=1)
        cap_sign = np.where(np.abs(p[:, 2] - self.z1) < np.abs(p[:, 2] - self.z0), 1.0, -1.0)
        cap = np.zeros_like(p)
        cap[:, 2] = cap_sign
        return np.where((dr <= dz)[:, None], side, cap)

    @property
    def thickness(self) -> float:
        return 2 * self.radius

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.array([*self.centre_xy, (self.z0 + self.z1) / 2]), math.hypot(self.radius, (self.z1 - self.z0) / 2)


@dataclass(frozen=True)
class Room:
    """Free space = a union of axis-aligned boxes (one: a rectangle, two: an L); solid outside."""

    boxes: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]  # (lo, hi)
    label: int = WALL
    material: int = 0

    def _box_sdfs(self, p: np.ndarray) -> np.ndarray:
        out = []
        for lo, hi in self.boxes:
            c, h = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
            q = np.abs(p - c) - h
            out.append(np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0))
        return np.stack(out)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return -self._box_sdfs(p).min(axis=0)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        # Each box is one interval [t_near, t_far] along every ray; a ray leaves the room where it
        # leaves the last box it is inside of (at most one hop per box for a union of boxes).
        n = d.shape[0]
        spans = []
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            for lo, hi in self.boxes:
                ta, tb = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
                t_near = np.nan_to_num(np.minimum(ta, tb), nan=-np.inf).max(axis=1)
                t_far = np.nan_to_num(np.maximum(ta, tb), nan=np.inf).min(axis=1)
                spans.append((t_near, t_far))
        t = np.zeros(n)
        alive = np.ones(n, bool)
        for _ in range(len(self.boxes) + 1):
            exits = np.full(n, -np.inf)
            probe = t + 1e-6
            for t_near, t_far in spans:
                inside = (probe >= t_near - 1e-9) & (probe <= t_far + 1e-9)
                exits = np.where(inside & alive, np.maximum(exits, t_far), exits)
            moved = alive & (exits > t + 1e-9)
            t = np.where(moved, exits, t)
            alive = moved
            if not alive.any():
                break
        return np.where(t > 0, t, np.inf)

    def normal(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals pointing into the room at points on its walls, floor or ceiling."""
        best_d = np.full(p.shape[0], np.inf)
        out = np.zeros_like(p)
        rows = np.arange(p.shape[0])
        for lo, hi in self.boxes:
            c, h = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
            q = np.abs(p - c) - h
            axis = np.argmax(q, axis=1)
            d = np.abs(q[rows, axis])
            n = np.zeros_like(p)
            n[rows, axis] = -np.sign(p[rows, axis] - c[axis])
            closer = d < best_d
            out[closer] = n[closer]
            best_d = np.minimum(best_d, d)
        return out

    @property
    def thickness(self) -> float:
        return math.inf

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.min([b[0] for b in self.boxes], axis=0)
        hi = np.max([b[1] for b in self.boxes], axis=0)
        return np.asarray(lo, float), np.asarray(hi, float)


@dataclass(frozen=True)
class Material:
    kind: str  # wood | fabric | paint | tiles | metal, or one of appearance.EXTRA_KINDS
    color: tuple[float, float, float]
    scale_m: float


@dataclass(frozen=True)
class IndoorScene:
    """A generated scene: the geometry, per-part materials, the trajectory poses and (optionally)
    a light; without one, surfaces are shaded by their angle to the view (family A's look)."""

    seed: int
    geometry: AnalyticScene
    materials: tuple[Material, ...]
    poses: tuple[np.ndarray, ...]
    lighting: Lighting | None = None
    family: str = "a"

    @property
    def room(self) -> Room:
        return self.geometry.primitives[0]  # type: ignore[return-value]

    @property
    def part_thickness(self) -> np.ndarray:
        """(P,) thickness of each part in metres (inf for the room)."""
        return np.array([getattr(p, "thickness", math.inf) for p in self.geometry.primitives])

    def thin_part(self, points: np.ndarray) -> np.ndarray:
        """Whether the nearest part of each point is thinner than 5 cm (every part evaluated at
        every point: the reference for `nearest_part`)."""
        d = np.stack([np.abs(p.sdf(points)) for p in self.geometry.primitives])
        return self.part_thickness[np.argmin(d, axis=0)] < THIN_M

    def nearest_part(self, points: np.ndarray, within_m: float) -> np.ndarray:
        """(N, 3) points -> (N,) index of the part whose surface is nearest (`np.argmin` of the
        parts' |SDF|, ties to the first part), for points within `within_m` of the surface (mesh
        vertices): parts are evaluated only near their bounding spheres."""
        prims = self.geometry.primitives
        best = np.abs(prims[0].sdf(points))
        index = np.zeros(points.shape[0], np.int64)
        chunks = PointChunks(points)
        for i, p in enumerate(prims[1:], start=1):
            c, r = bounding_sphere(p)
            if c is None:
                near = np.arange(points.shape[0])
            else:
                near = chunks.within(c, r + within_m)
            if near.size:
                d = np.abs(p.sdf(points[near]))
                closer = d < best[near]
                best[near[closer]] = d[closer]
                index[near[closer]] = i
        return index

    def sdf_clipped(self, points: np.ndarray, margin_m: float) -> np.ndarray:
        """(N, 3) points -> (N,) signed distance clipped to [-margin_m, margin_m] (a TSDF).

        Exact within the margin; parts are evaluated only for points near their bounding
        spheres, which makes this much faster than `geometry.sdf` on large point sets.
        """
        sdf = np.clip(self.room.sdf(points), -margin_m, margin_m)
        chunks = PointChunks(points)
        for p in self.geometry.primitives[1:]:
            c, r = bounding_sphere(p)
            if c is None:
                sdf = np.minimum(sdf, p.sdf(points))
                continue
            near = chunks.within(c, r + margin_m)
            if near.size:
                sdf[near] = np.minimum(sdf[near], p.sdf(points[near]))
        return np.clip(sdf, -margin_m, margin_m)

    def render(self, K: np.ndarray, T_W_C: np.ndarray, height: int, width: int, lighting: Lighting | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth (H, W) float32 m, RGB (H, W, 3) uint8, labels (H, W) int64.

        `lighting` replaces the scene's own light for this render (appearance randomisation).
        """
        light = lighting if lighting is not None else self.lighting
        depth, index = self.geometry.hit(K, T_W_C, height, width)
        prims = self.geometry.primitives
        labels = np.array([p.label for p in prims] + [0])[index]
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        z = depth.astype(np.float64)
        pts_C = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
        pts = pts_C @ T_W_C[:3, :3].T + T_W_C[:3, 3]
        idx = index.reshape(-1)
        rgb = np.zeros((idx.size, 3))
        view = T_W_C[:3, 3] - pts
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        visible = np.unique(idx[idx >= 0])
        selections = [idx == i for i in visible]
        normals = np.zeros_like(pts)
        for i, sel in zip(visible, selections):
            normals[sel] = _surface_normals(prims[i], pts[sel])
        if light is not None:  # one pass of shadow rays for every lit pixel, culled by pixel tile
            lit = np.nonzero(idx >= 0)[0]
            shade_all = np.zeros(idx.size)
            shade_all[lit] = shading(light, self.geometry, pts[lit], normals[lit], view[lit], pixel_tiles(lit, width))
        for i, sel in zip(visible, selections):
            p, n = pts[sel], normals[sel]
            shade = 0.3 + 0.7 * np.abs(np.einsum("ij,ij->i", n, view[sel])) if light is None else shade_all[sel]
            rgb[sel] = _texture(self.materials[prims[i].material], p, n) * shade[:, None]
        return depth, np.clip(rgb * 255, 0, 255).astype(np.uint8).reshape(height, width, 3), labels.astype(np.int64)


def _surface_normals(prim, p: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Unit normals of one primitive at points on its surface: analytic where the primitive
    knows them, else central differences of its SDF."""
    if hasattr(prim, "normal"):
        return prim.normal(p)
    eps = 1e-4
    n = np.stack([prim.sdf(p + eps * e) - prim.sdf(p - eps * e) for e in np.eye(3)], 1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _texture(m: Material, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    base = np.asarray(m.color)
    # texture coordinates on the plane most facing the normal
    axis = np.argmax(np.abs(n), axis=1)
    uv = np.where((axis == 0)[:, None], p[:, [1, 2]], np.where((axis == 1)[:, None], p[:, [0, 2]], p[:, [0, 1]]))
    s = uv / m.scale_m
    if m.kind == "wood":
        f = 0.8 + 0.2 * np.sin(2 * np.pi * (s[:, 0] * 6 + 0.6 * np.sin(s[:, 1] * 3)))
    elif m.kind == "fabric":
        f = 0.85 + 0.15 * ((np.floor(s[:, 0] * 20) + np.floor(s[:, 1] * 20)) % 2)
    elif m.kind == "tiles":
        frac = s - np.floor(s)
        f = np.where((frac < 0.04).any(axis=1), 0.55, 1.0)
    elif m.kind == "metal":
        f = 0.9 + 0.1 * np.cos(2 * np.pi * s[:, 1] * 8)
    elif m.kind in EXTRA_KINDS:
        return extra_texture(m.kind, base, s, int(1e6 * m.color[0] + 1e3 * m.color[1]))
    else:  # paint
        f = 0.96 + 0.04 * np.sin(s[:, 0] * 13.1 + s[:, 1] * 7.7)
    return base[None, :] * f[:, None]


# ---------------------------------------------------------------------- generation
def _materials(rng: np.random.Generator, n: int) -> tuple[Material, ...]:
    kinds = ("wood", "fabric", "paint", "tiles", "metal")
    return tuple(Material(str(rng.choice(kinds)), tuple(rng.uniform(0.2, 0.95, 3)), float(rng.uniform(0.2, 0.6)))
                 for _ in range(n))


def random_materials(rng: np.random.Generator, n: int) -> tuple[Material, ...]:
    """n materials drawn across every texture kind and the whole colour range (appearance
    randomisation; family B's own draw)."""
    kinds = ("wood", "fabric", "paint", "tiles", "metal") + EXTRA_KINDS
    return tuple(Material(str(rng.choice(kinds)), tuple(rng.uniform(0.03, 1.0, 3)), float(rng.uniform(0.1, 0.9)))
                 for _ in range(n))


def _furniture(kind: str, x: float, y: float, yaw: float, rng: np.random.Generator, mat) -> list:  # noqa: ANN001
    """Parts of one piece at (x, y) on the floor; `mat()` draws a material id."""
    c, s = math.cos(yaw), math.sin(yaw)

    def at(dx: float, dy: float) -> tuple[float, float]:
        return x + c * dx - s * dy, y + s * dx + c * dy

    def box(dx, dy, z0, z1, hx, hy, label, m):  # noqa: ANN001, ANN202
        px, py = at(dx, dy)
        return OrientedBox((px, py, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2), yaw, label, m)

    parts: list = []
    if kind in ("table", "desk"):
        w, d, h = rng.uniform(0.5, 0.8), rng.uniform(0.35, 0.5), rng.uniform(0.7, 0.78)
        label, m, leg = (TABLE if kind == "table" else DESK), mat(), rng.uniform(0.015, 0.025)
        parts.append(box(0, 0, h - 0.03, h, w, d, label, m))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(box(sx * (w - 0.05), sy * (d - 0.05), 0, h - 0.03, leg, leg, label, m))
        if kind == "desk":
            parts.append(box(w * 0.5, 0, h - 0.2, h - 0.03, w * 0.35, d * 0.9, DESK, mat()))
    elif kind == "chair":
        w, h, leg, m = rng.uniform(0.2, 0.25), rng.uniform(0.42, 0.48), 0.015, mat()
        parts.append(box(0, 0, h - 0.04, h, w, w, CHAIR, m))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(box(sx * (w - 0.03), sy * (w - 0.03), 0, h - 0.04, leg, leg, CHAIR, m))
        parts.append(box(0, -w + 0.015, h, h + rng.uniform(0.35, 0.45), w, 0.015, CHAIR, m))
    elif kind == "bookshelf":
        w, d, h, m = rng.uniform(0.35, 0.5), 0.15, rng.uniform(1.2, 1.9), mat()
        for sx in (-1, 1):
            parts.append(box(sx * (w - 0.01), 0, 0, h, 0.01, d, BOOKSHELF, m))
        for z in np.linspace(0.02, h - 0.02, int(rng.integers(4, 6))):
            parts.append(box(0, 0, z - 0.01, z + 0.01, w - 0.02, d, BOOKSHELF, m))
    elif kind in ("cabinet", "fridge", "counter"):
        w, d = rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.32)
        h = {"cabinet": rng.uniform(0.6, 1.1), "fridge": rng.uniform(1.6, 1.9), "counter": 0.9}[kind]
        label = {"cabinet": CABINET, "fridge": FRIDGE, "counter": COUNTER}[kind]
        parts.append(box(0, 0, 0, h, w, d, label, mat()))
        if kind == "counter":
            parts.append(box(0, 0.02, h, h + 0.04, w + 0.02, d + 0.03, COUNTER, mat()))
    elif kind == "bed":
        w, d, m = rng.uniform(0.45, 0.8), rng.uniform(0.95, 1.05), mat()
        parts += [box(0, 0, 0, 0.3, w, d, BED, m), box(0, 0, 0.3, 0.5, w - 0.02, d - 0.02, BED, mat()),
                  box(0, -d + 0.03, 0, 1.0, w, 0.03, BED, m)]
    elif kind == "sofa":
        w, d, m = rng.uniform(0.7, 1.0), rng.uniform(0.4, 0.45), mat()
        parts += [box(0, 0, 0, 0.42, w, d, SOFA, m), box(0, -d + 0.1, 0.42, 0.85, w, 0.1, SOFA, m)]
        for sx in (-1, 1):
            parts.append(box(sx * (w - 0.08), 0.05, 0.42, 0.62, 0.08, d - 0.05, SOFA, m))
    elif kind == "toilet":
        m = mat()
        parts += [box(0, 0.05, 0, 0.4, 0.18, 0.25, TOILET, m), box(0, -0.2, 0.4, 0.75, 0.2, 0.09, TOILET, m)]
    elif kind == "sink":
        m = mat()
        parts += [box(0, 0, 0, 0.8, 0.08, 0.08, SINK, m), box(0, 0, 0.8, 0.88, 0.28, 0.22, SINK, m)]
    elif kind == "bathtub":
        w, d, h, t, m = 0.75, 0.36, 0.55, 0.04, mat()
        parts += [box(0, 0, 0, 0.06, w, d, BATHTUB, m), box(0, d - t, 0, h, w, t, BATHTUB, m),
                  box(0, -d + t, 0, h, w, t, BATHTUB, m), box(w - t, 0, 0, h, t, d, BATHTUB, m),
                  box(-w + t, 0, 0, h, t, d, BATHTUB, m)]
    elif kind == "lamp":
        h, m = rng.uniform(1.3, 1.7), mat()
        parts += [Cylinder((x, y), 0.0, 0.03, 0.15, OTHER, m), Cylinder((x, y), 0.03, h, 0.012, OTHER, m),
                  Sphere((x, y, h + 0.1), 0.12, OTHER, mat())]
    else:
        raise ValueError(f"unknown furniture kind {kind!r}")
    return parts


FLOOR_KINDS = ("table", "desk", "chair", "bookshelf", "cabinet", "fridge", "counter", "bed", "sofa", "toilet",
               "sink", "bathtub", "lamp")
_FOOTPRINT = {"table": 0.85, "desk": 0.85, "chair": 0.3, "bookshelf": 0.55, "cabinet": 0.55, "fridge": 0.55,
              "counter": 0.55, "bed": 1.1, "sofa": 1.05, "toilet": 0.35, "sink": 0.35, "bathtub": 0.8, "lamp": 0.2}


def generate_scene(seed: int, n_frames: int = 100, n_objects: tuple[int, int] = (6, 12)) -> IndoorScene:
    """A random room with furniture and a camera trajectory; the same seed gives the same scene."""
    rng = np.random.default_rng(seed)
    lx, ly, hz = rng.uniform(3.5, 6.0), rng.uniform(3.0, 5.0), rng.uniform(2.4, 3.0)
    # the room's boxes reach below the floor slab, so the floor is hit first
    boxes = [((0.0, 0.0, -0.1), (lx, ly, hz))]
    if rng.random() < 0.5:  # an L: a second wing along +x
        wy = rng.uniform(1.6, ly * 0.7)
        boxes.append(((lx - 0.01, 0.0, -0.1), (lx + rng.uniform(1.5, 2.5), wy, hz)))
    room = Room(tuple(boxes), WALL, 0)
    n_mat = 48
    materials = _materials(rng, n_mat)
    mat = lambda: int(rng.integers(1, n_mat))  # noqa: E731
    lo, hi = room.bounds  # the floor slab covers every wing of the room
    parts: list = [room, OrientedBox(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, -0.05),
                                     ((hi[0] - lo[0]) / 2 + 1.0, (hi[1] - lo[1]) / 2 + 1.0, 0.05), 0.0, FLOOR, mat())]
    # wall objects on the long walls of the first box (y = 0 and y = ly): door, windows, pictures, curtain
    placed: list[tuple[float, float, float]] = []  # (x, y, radius) footprints
    for wall_y, sign in ((0.0, 1.0), (ly, -1.0)):
        xs = np.linspace(0.6, lx - 0.6, 4)
        slot = 0.45 * (xs[1] - xs[0])  # wall objects never reach into the next slot
        kinds = rng.permutation(["door", "window", "picture", "curtain"])
        for x, kind in zip(xs, kinds):
            t = 0.02 if kind != "curtain" else 0.025
            yc = wall_y + sign * t
            if kind == "door":
                parts.append(OrientedBox((x, yc, 1.0), (min(0.45, slot), t, 1.0), 0.0, DOOR, mat()))
                placed.append((x, wall_y + sign * 0.6, 0.7))
            elif kind == "window":
                parts.append(OrientedBox((x, yc, 1.45), (min(0.5, slot), t, 0.55), 0.0, WINDOW, mat()))
            elif kind == "picture":
                parts.append(OrientedBox((x, yc, rng.uniform(1.3, 1.7)), (min(rng.uniform(0.15, 0.4), slot), t, 0.2),
                                         0.0, PICTURE, mat()))
            else:
                parts.append(OrientedBox((x, yc, hz / 2 - 0.1), (min(0.4, slot), t, hz / 2 - 0.15), 0.0, CURTAIN,
                                         mat()))
                placed.append((x, wall_y + sign * 0.2, 0.45))
    free = [(b[0][0] + 0.2, b[0][1] + 0.2, b[1][0] - 0.2, b[1][1] - 0.2) for b in boxes]
    n_obj = int(rng.integers(n_objects[0], n_objects[1] + 1))
    for _ in range(n_obj * 20):
        if len(placed) >= n_obj + 2:
            break
        kind = str(rng.choice(FLOOR_KINDS))
        r = _FOOTPRINT[kind]
        lo_x, lo_y, hi_x, hi_y = free[int(rng.integers(len(free)))]
        if hi_x - lo_x <= 2 * r or hi_y - lo_y <= 2 * r:
            continue
        x, y = rng.uniform(lo_x + r, hi_x - r), rng.uniform(lo_y + r, hi_y - r)
        if any(math.hypot(x - px, y - py) < r + pr for px, py, pr in placed):
            continue
        yaw = float(rng.uniform(0, 2 * math.pi)) if kind in ("table", "chair", "lamp", "desk") else \
            float(rng.integers(0, 4)) * math.pi / 2
        parts += _furniture(kind, x, y, yaw, rng, mat)
        placed.append((x, y, r))
    geometry = AnalyticScene(tuple(parts))
    poses = _trajectory(rng, geometry, boxes, hz, n_frames)
    return IndoorScene(seed, geometry, materials, tuple(poses))


def _trajectory(rng: np.random.Generator, geometry: AnalyticScene, boxes, hz: float, n: int) -> list[np.ndarray]:  # noqa: ANN001
    """A smooth hand-held path: Catmull-Rom through free waypoints, looking at a moving target."""
    def free_point(height: tuple[float, float], clearance: float) -> np.ndarray:
        for _ in range(2000):
            lo, hi = boxes[int(rng.integers(len(boxes)))]
            if hi[0] - lo[0] < 1.2 or hi[1] - lo[1] < 1.2:
                continue
            p = np.array([rng.uniform(lo[0] + 0.5, hi[0] - 0.5), rng.uniform(lo[1] + 0.5, hi[1] - 0.5),
                          rng.uniform(*height)])
            if geometry.sdf(p[None])[0] > clearance:
                return p
        raise RuntimeError("no free space for the camera")

    def spline(ctrl: np.ndarray, t: np.ndarray) -> np.ndarray:
        pts = np.concatenate([ctrl[:1], ctrl, ctrl[-1:]])
        seg = np.minimum((t * (len(ctrl) - 1)).astype(int), len(ctrl) - 2)
        u = (t * (len(ctrl) - 1) - seg)[:, None]
        p0, p1, p2, p3 = pts[seg], pts[seg + 1], pts[seg + 2], pts[seg + 3]
        return 0.5 * (2 * p1 + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3)

    def walk(k: int) -> np.ndarray:
        """k waypoints, each 0.5-1 m from the last (a hand-held pace of ~0.3 m/s at 25 frames
        per segment and 10 frames/s)."""
        pts = [free_point((1.1, min(1.7, hz - 0.4)), 0.45)]
        while len(pts) < k:
            for _ in range(200):
                a = rng.uniform(0, 2 * math.pi)
                step = rng.uniform(0.5, 1.0)
                p = pts[-1] + np.array([step * math.cos(a), step * math.sin(a), rng.uniform(-0.15, 0.15)])
                p[2] = np.clip(p[2], 1.1, min(1.7, hz - 0.4))
                if geometry.sdf(p[None])[0] > 0.45:
                    pts.append(p)
                    break
            else:
                pts.append(free_point((1.1, min(1.7, hz - 0.4)), 0.45))
        return np.stack(pts)

    k = max(2, math.ceil(n / 25) + 1)
    t = np.linspace(0, 1, n)
    for _ in range(50):  # retry until the whole path keeps 15 cm from every surface
        eyes = walk(k)
        eye = spline(eyes, t)
        if geometry.sdf(eye).min() > 0.15:
            break
    targets = np.stack([free_point((0.3, 1.2), 0.0) for _ in range(k)])

    eye = eye + rng.normal(0, 0.003, (n, 3))
    target = spline(targets, t) + rng.normal(0, 0.01, (n, 3))
    return [look_at(e, g if np.linalg.norm(g - e) > 0.3 else e + np.array([1.0, 0.0, -0.3])) for e, g in zip(eye, target)]
