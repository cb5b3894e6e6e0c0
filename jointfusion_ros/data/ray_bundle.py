"""Ray casting against many parts at once: rays from one origin, grouped in tiles, culled per tile.

The plain loop (`first_hits_reference`) intersects every part with every ray: P x N work. Family
B's rooms have over a thousand parts (books, handles, mullions), and a 128x128 render with
shadows made about 3700 `intersect` calls over 16 384 rays each, most of the training time of the
segmenter (its renders took 3-8x longer than the network's step).

Here the rays are grouped into tiles (8x8 pixels for a camera, the lit pixels' tiles for shadow
rays from a light), and each tile gets a bounding cone: its mean direction and the largest angle
of its rays to it. A part with a bounding sphere (centre c, radius r) is intersected only with the
rays of the tiles whose cone meets the sphere's cone seen from the origin (half-angle asin(r / L),
L = |c - o|). A ray that hits the part enters its bounding sphere in front of the origin, so it
lies in that cone: culling drops only rays that miss, and each remaining ray's intersection is
the same arithmetic as in the plain loop. The hits, and the index of the first part hit (ties to
the first part, as `np.argmin`), are the plain loop's (tests compare them bit for bit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TILE_PX = 8  # a camera's tiles: TILE_PX x TILE_PX pixels
CONE_SLACK_RAD = 1e-6  # added to every cone test, against rounding in the angles


def bounding_sphere(part) -> tuple[np.ndarray | None, float]:  # noqa: ANN001
    """Centre and radius of a sphere holding a finite part; (None, inf) for an unbounded one (a
    room, a plane) or one without `bounding_sphere`."""
    get = getattr(part, "bounding_sphere", None)
    if get is None:
        return None, math.inf
    return get()


def pixel_tiles(pixel_index: np.ndarray, width: int) -> np.ndarray:
    """(N,) tile id of each raster pixel index of an image `width` pixels wide (`TILE_PX` tiles)."""
    v, u = np.divmod(pixel_index, width)
    return (v // TILE_PX) * ((width + TILE_PX - 1) // TILE_PX) + u // TILE_PX


@dataclass(frozen=True)
class RayBundle:
    """Unit rays from one origin, stored tile by tile, with each tile's bounding cone.

    Attributes:
        origin: (3,) float64 origin of every ray.
        dirs: (N, 3) float64 unit directions, in tile order (`order[k]` is ray k's input index).
        order: (N,) int64 input index of each stored ray.
        tile_start: (T + 1,) int64 first stored ray of each tile.
        axes: (T, 3) float64 unit mean direction of each tile.
        half_angle: (T,) float64 largest angle between a tile's rays and its axis (radians).
    """

    origin: np.ndarray
    dirs: np.ndarray
    order: np.ndarray
    tile_start: np.ndarray
    axes: np.ndarray
    half_angle: np.ndarray

    @staticmethod
    def from_tiles(origin: np.ndarray, dirs: np.ndarray, tile_of_ray: np.ndarray) -> "RayBundle":
        """Group (N, 3) unit `dirs` from `origin` by their (N,) tile ids (any integers)."""
        if dirs.ndim != 2 or dirs.shape[1] != 3 or tile_of_ray.shape != (dirs.shape[0],):
            raise ValueError(f"expected (N, 3) directions and (N,) tile ids, got {dirs.shape} and {tile_of_ray.shape}")
        order = np.argsort(tile_of_ray, kind="stable")
        tiles, start = np.unique(tile_of_ray[order], return_index=True)
        tile_start = np.append(start, dirs.shape[0]).astype(np.int64)
        d = dirs[order]
        if d.shape[0] == 0:
            return RayBundle(np.asarray(origin, np.float64), d, order, tile_start, np.zeros((0, 3)), np.zeros(0))
        sums = np.add.reduceat(d, start, axis=0)
        norm = np.linalg.norm(sums, axis=1, keepdims=True)
        axes = np.where(norm > 1e-12, sums / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
        tile_of_stored = np.repeat(np.arange(tiles.shape[0]), np.diff(tile_start))
        cos = np.clip(np.einsum("ij,ij->i", d, axes[tile_of_stored]), -1.0, 1.0)
        half = np.maximum.reduceat(np.arccos(cos), start)
        half = np.where(norm[:, 0] > 1e-12, half, math.pi)  # rays in opposite directions: no cone
        return RayBundle(np.asarray(origin, np.float64), d, order, tile_start, axes, half)

    @staticmethod
    def from_pixels(origin: np.ndarray, dirs: np.ndarray, height: int, width: int) -> "RayBundle":
        """Rays through every pixel of an (height, width) image in raster order, (height * width,
        3) `dirs`, tiled `TILE_PX` x `TILE_PX`."""
        if dirs.shape[0] != height * width:
            raise ValueError(f"expected {height} x {width} rays, got {dirs.shape[0]}")
        return RayBundle.from_tiles(origin, dirs, pixel_tiles(np.arange(height * width), width))

    @property
    def n(self) -> int:
        return int(self.dirs.shape[0])

    def tiles_meeting(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(P, T) bool: whether tile t's cone may meet sphere p (centres (P, 3), radii (P,))."""
        oc = centres - self.origin
        dist = np.linalg.norm(oc, axis=1)
        inside = dist <= radii  # the origin in the sphere: every ray
        alpha = np.arcsin(np.clip(radii / np.maximum(dist, 1e-300), 0.0, 1.0))
        cos_beta = np.clip((oc / np.maximum(dist, 1e-300)[:, None]) @ self.axes.T, -1.0, 1.0)
        reach = np.minimum(alpha[:, None] + self.half_angle[None, :] + CONE_SLACK_RAD, math.pi)
        return inside[:, None] | (np.arccos(cos_beta) <= reach)

    def rays_of_tiles(self, tiles: np.ndarray) -> np.ndarray:
        """Stored indices of the rays of `tiles` (ascending tile ids), ascending."""
        starts = self.tile_start[tiles]
        return concatenated_ranges(starts, self.tile_start[tiles + 1] - starts)


def concatenated_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """`np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths)])`, without the loop."""
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return (offsets + np.arange(int(lengths.sum()))).astype(np.int64)


def first_hits(parts, bundle: RayBundle, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """The nearest hit of every ray: (N,) distance along the ray (inf for none) and (N,) index of
    the part hit (-1 for none), in the bundle's input order; what `first_hits_reference` gives.

    Args:
        parts: the parts, each with `intersect(o, d) -> (n,) t` (inf where missed).
        bundle: the rays.
        chunk: parts whose cones are tested against the tiles at once (bounds the (P, T) table).
    """
    n = bundle.n
    best = np.full(n, np.inf)
    index = np.full(n, -1, np.int64)
    if n == 0:
        return best, index
    every_ray = np.arange(n)
    spheres = [bounding_sphere(p) for p in parts]
    for first in range(0, len(parts), chunk):
        group = range(first, min(first + chunk, len(parts)))
        bounded = [i for i in group if spheres[i][0] is not None]
        meets = dict(zip(bounded, bundle.tiles_meeting(np.array([spheres[i][0] for i in bounded]),
                                                       np.array([spheres[i][1] for i in bounded])))) if bounded else {}
        for i in group:
            if spheres[i][0] is None:  # unbounded (a room, a plane): every ray
                rays = every_ray
            else:
                tiles = np.nonzero(meets[i])[0]
                if tiles.size == 0:
                    continue
                rays = bundle.rays_of_tiles(tiles)
            t = parts[i].intersect(bundle.origin, bundle.dirs[rays])
            closer = t < best[rays]
            best[rays[closer]], index[rays[closer]] = t[closer], i
    out_t, out_i = np.empty(n), np.empty(n, np.int64)
    out_t[bundle.order], out_i[bundle.order] = best, index
    return out_t, out_i


def first_hits_reference(parts, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """The plain loop: every part against every ray (`first_hits`' reference, for tests)."""
    ts = np.stack([p.intersect(origin, dirs) for p in parts])
    best = np.argmin(ts, axis=0)
    t = ts[best, np.arange(ts.shape[1])]
    return t, np.where(np.isfinite(t), best, -1)
