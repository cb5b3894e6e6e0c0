"""Analytic scenes (planes, spheres, boxes, rooms) with exact depth, labels and signed distance.

Used by tests and by the demo: rendering is vectorised ray-primitive intersection in numpy, culled
by pixel tile (`ray_bundle`), and the signed distance is exact per primitive (positive in free
space).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jointfusion_ros.data.ray_bundle import RayBundle, first_hits


@dataclass(frozen=True)
class Plane:
    """The half-space behind `normal` through `point` is solid; `normal` points to free space."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    label: int = 1
    material: int = 0

    def _n(self) -> np.ndarray:
        n = np.asarray(self.normal, np.float64)
        return n / np.linalg.norm(n)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return (p - np.asarray(self.point)) @ self._n()

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        n = self._n()
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((np.asarray(self.point) - o) @ n) / denom
        return np.where((denom < -1e-12) & (t > 0), t, np.inf)


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float
    label: int = 1
    material: int = 0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - np.asarray(self.centre), axis=-1) - self.radius

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o - np.asarray(self.centre)
        b = d @ oc if oc.ndim == 1 else np.einsum("ij,ij->i", d, oc)
        c = oc @ oc - self.radius**2
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = -b - sq, -b + sq
        t = np.where(t0 > 0, t0, t1)
        return np.where((disc >= 0) & (t > 0), t, np.inf)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.centre), self.radius


@dataclass(frozen=True)
class Box:
    """An axis-aligned solid box; with `inside_out` the box is a room (solid outside)."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    label: int = 1
    inside_out: bool = False
    material: int = 0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(p - np.asarray(self.centre)) - np.asarray(self.half_extents)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        d = outside + inside
        return -d if self.inside_out else d

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        lo = np.asarray(self.centre) - np.asarray(self.half_extents)
        hi = np.asarray(self.centre) + np.asarray(self.half_extents)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            ta, tb = (lo - o) * inv, (hi - o) * inv
        ta = np.nan_to_num(ta, nan=-np.inf)
        tb = np.nan_to_num(tb, nan=np.inf)
        t_near = np.minimum(ta, tb).max(axis=-1)
        t_far = np.maximum(ta, tb).min(axis=-1)
        hit = t_far >= np.maximum(t_near, 0.0)
        if self.inside_out:
            return np.where(hit & (t_far > 0), t_far, np.inf)
        return np.where(hit & (t_near > 0), t_near, np.inf)


Primitive = Plane | Sphere | Box


@dataclass(frozen=True)
class AnalyticScene:
    """A union of solid primitives."""

    primitives: tuple[Primitive, ...] = field(default_factory=tuple)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (...) signed distance in metres, positive in free space."""
        return np.min(np.stack([p.sdf(points) for p in self.primitives]), axis=0)

    def label_at(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (...) label of the nearest primitive surface."""
        d = np.stack([np.abs(p.sdf(points)) for p in self.primitives])
        labels = np.array([p.label for p in self.primitives])
        return labels[np.argmin(d, axis=0)]

    def hit(self, K: np.ndarray, T_W_C: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Z-depth (H, W) float32 metres (0 = no hit) and the index (H, W) of the primitive hit
        (-1 = none)."""
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        x = (u - K[0, 2]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
        dirs_C = np.stack([x, y, np.ones_like(x)], axis=-1).reshape(-1, 3)
        norm = np.linalg.norm(dirs_C, axis=1, keepdims=True)
        dirs_W = (dirs_C / norm) @ T_W_C[:3, :3].T
        t, index = first_hits(self.primitives, RayBundle.from_pixels(T_W_C[:3, 3], dirs_W, height, width))
        hit = np.isfinite(t)
        depth = np.where(hit, t / norm[:, 0], 0.0)
        return depth.reshape(height, width).astype(np.float32), index.reshape(height, width)

    def render(self, K: np.ndarray, T_W_C: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Z-depth (H, W) float32 metres (0 = no hit) and labels (H, W) int64 (0 = none)."""
        depth, index = self.hit(K, T_W_C, height, width)
        labels = np.array([p.label for p in self.primitives] + [0])[index]
        return depth, labels.astype(np.int64)

    def normals(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) unit outward normals (SDF gradient) at points near the surface."""
        eps = 1e-4
        grad = np.stack([(self.sdf(points + eps * e) - self.sdf(points - eps * e)) for e in np.eye(3)], axis=1)
        return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)

    def render_rgb(self, K: np.ndarray, T_W_C: np.ndarray, depth: np.ndarray, labels: np.ndarray,
                   palette: np.ndarray) -> np.ndarray:
        """A shaded (H, W, 3) uint8 image: label colour times a head-light Lambert term."""
        h, w = depth.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        z = depth.astype(np.float64)
        pts_C = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1).reshape(-1, 3)
        pts_W = pts_C @ T_W_C[:3, :3].T + T_W_C[:3, 3]
        n = self.normals(pts_W)
        view = T_W_C[:3, 3] - pts_W
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        shade = 0.35 + 0.65 * np.abs(np.einsum("ij,ij->i", n, view))
        base = palette[np.clip(labels.reshape(-1), 0, len(palette) - 1)].astype(np.float64)
        rgb = np.where((z.reshape(-1) > 0)[:, None], base * shade[:, None], 0.0)
        return np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w, 3)

    def sample_surface(self, n: int, bounds_lo: np.ndarray, bounds_hi: np.ndarray, band_m: float, seed: int = 0) -> np.ndarray:
        """Points within `band_m` of the surface inside the bounds, projected onto it (m, 3)."""
        rng = np.random.default_rng(seed)
        pts = rng.uniform(bounds_lo, bounds_hi, size=(n * 20, 3))
        d = self.sdf(pts)
        pts = pts[np.abs(d) < band_m][:n]
        for _ in range(5):
            eps = 1e-5
            grad = np.stack(
                [(self.sdf(pts + eps * e) - self.sdf(pts - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1
            )
            grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
            pts = pts - self.sdf(pts)[:, None] * grad
        return pts


def ground_truth_mesh(scene: AnalyticScene, lo: np.ndarray, hi: np.ndarray, step_m: float, palette: np.ndarray):
    """The scene surface inside [lo, hi] by marching cubes of the exact SDF, with labels.

    Returns a `jointfusion_ros.core.meshing.Mesh` (vertex labels from the nearest primitive).
    """
    from skimage.measure import marching_cubes

    from jointfusion_ros.core.meshing import Mesh

    axes = [np.arange(lo[i], hi[i] + step_m / 2, step_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    sdf = scene.sdf(grid.reshape(-1, 3)).reshape(grid.shape[:3]).astype(np.float32)
    verts, faces, _, _ = marching_cubes(sdf, 0.0, spacing=(step_m,) * 3)
    verts = verts + np.asarray(lo)
    labels = scene.label_at(verts.astype(np.float64))
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), palette[np.clip(labels, 0, len(palette) - 1)],
                labels.astype(np.int64), np.ones(len(verts), np.float32))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_W_C of an optical-frame camera (x right, y down, z forward) at `eye` looking at `target`."""
    z = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def pinhole(width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
    """Square-pixel intrinsics with the principal point at the image centre."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def demo_room() -> AnalyticScene:
    """A 4 x 3 x 2.5 m room with a table-like box, a sphere and a cabinet (ScanNet-20 ids)."""
    return AnalyticScene(
        (
            Box((0.0, 0.0, 1.2), (2.0, 1.5, 1.3), label=1, inside_out=True),  # walls and ceiling
            Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),  # floor
            Box((0.6, 0.3, 0.375), (0.5, 0.35, 0.375), label=7),  # table
            Sphere((-0.8, -0.5, 0.4), 0.4, label=20),  # otherfurniture
            Box((-1.7, 1.0, 0.6), (0.3, 0.5, 0.6), label=3),  # cabinet
        )
    )


def orbit_poses(n: int, centre: np.ndarray, radius: float, height: float, target_z: float) -> list[np.ndarray]:
    """`n` camera poses on a circle around `centre`, looking at its middle."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), height])
        poses.append(look_at(eye, np.array([centre[0], centre[1], target_z])))
    return poses
