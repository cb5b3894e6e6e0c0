"""Appearance randomisation for rendered scenes: procedural textures, lighting with cast shadows,
and camera effects (exposure, white balance, motion blur, JPEG, sensor noise).

A segmentation network trained on one look learns the look. These draw materials, lights and
camera effects across wide ranges so that colour carries little of a class: the network has to
use shape, height and context. Depth is not touched here (its noise stays the presets of
`jointfusion_ros.data.noise`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from jointfusion_ros.data.ray_bundle import RayBundle, first_hits

# texture kinds beyond family A's (wood, fabric, paint, tiles, metal)
EXTRA_KINDS = ("stripes", "checks", "noise", "image", "grain")


@dataclass(frozen=True)
class Lighting:
    """One point light with ambient fill; diffuse shading, optional hard shadows.

    Attributes:
        light_W: (3,) light position in the world (metres).
        ambient: fraction of the light reaching every surface (0-1).
        intensity: diffuse gain.
        shadows: cast shadows (one shadow ray per pixel from the light).
    """

    light_W: tuple[float, float, float]
    ambient: float = 0.35
    intensity: float = 0.9
    shadows: bool = True


def random_lighting(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> Lighting:
    """A light somewhere under the ceiling of the box (lo, hi), with random strength."""
    pos = (float(rng.uniform(lo[0] + 0.3, hi[0] - 0.3)), float(rng.uniform(lo[1] + 0.3, hi[1] - 0.3)),
           float(hi[2] - rng.uniform(0.05, 0.4)))
    return Lighting(pos, float(rng.uniform(0.15, 0.6)), float(rng.uniform(0.6, 1.3)), bool(rng.random() < 0.8))


def shading(lighting: Lighting, geometry, points_W: np.ndarray, normals_W: np.ndarray,  # noqa: ANN001
            view_W: np.ndarray, tile_of_point: np.ndarray | None = None) -> np.ndarray:
    """(N,) brightness of surface points under `lighting`.

    Args:
        geometry: the scene's `AnalyticScene` (for the shadow rays).
        points_W: (N, 3) surface points; normals_W: (N, 3) their unit normals; view_W: (N, 3)
            unit vectors from the points to the camera (normals are flipped to face it).
        tile_of_point: (N,) tile id of each point (`ray_bundle.pixel_tiles` of its pixel): the
            shadow rays are culled by tile (`ray_bundle.first_hits`, the same result); None:
            every 64 points in order form a tile.
    """
    L = np.asarray(lighting.light_W, float)
    n = np.where((np.einsum("ij,ij->i", normals_W, view_W) < 0)[:, None], -normals_W, normals_W)
    to_light = L - points_W
    dist = np.linalg.norm(to_light, axis=1)
    to_light /= np.maximum(dist, 1e-9)[:, None]
    diffuse = np.clip(np.einsum("ij,ij->i", n, to_light), 0.0, 1.0) / (1.0 + 0.05 * dist**2)
    if lighting.shadows and points_W.shape[0]:
        d = -to_light
        tiles = np.arange(d.shape[0]) // 64 if tile_of_point is None else tile_of_point
        ts, _ = first_hits(geometry.primitives, RayBundle.from_tiles(L, d, tiles))
        diffuse = np.where(ts < dist - 0.01, 0.0, diffuse)
    return lighting.ambient + (1.0 - lighting.ambient) * lighting.intensity * diffuse


def extra_texture(kind: str, base: np.ndarray, s: np.ndarray, seed: int) -> np.ndarray:
    """(N, 3) colours of a texture kind at (N, 2) texture coordinates `s` (in units of its scale).

    `seed` fixes the random content of "noise" and "image" textures (one per material).
    """
    if kind == "stripes":
        f = 0.65 + 0.35 * (np.floor(s[:, 0] * 8) % 2)
        return base[None] * f[:, None]
    if kind == "checks":
        alt = np.asarray(base)[::-1]
        pick = ((np.floor(s[:, 0] * 4) + np.floor(s[:, 1] * 4)) % 2)[:, None]
        return pick * base[None] + (1 - pick) * alt[None]
    rng = np.random.default_rng(seed)
    if kind == "grain":
        f = 0.75 + 0.25 * np.sin(2 * np.pi * (s[:, 1] * 14 + 1.5 * np.sin(s[:, 0] * 2.3 + seed)))
        return base[None] * f[:, None]
    # smooth random fields: sums of a few random plane waves (value noise without tables)
    k = rng.normal(0, 6 if kind == "noise" else 2.5, (6, 2))
    ph = rng.uniform(0, 2 * math.pi, 6)
    waves = np.cos(s @ k.T + ph)  # (N, 6)
    if kind == "noise":
        f = 0.8 + 0.2 * waves.mean(axis=1) * 2
        return base[None] * np.clip(f, 0.4, 1.2)[:, None]
    # "image": several colours blended by the random field, like a photograph's content
    palette = rng.uniform(0.05, 0.95, (3, 3))
    w = np.exp(2.5 * np.stack([waves[:, 0] + waves[:, 1], waves[:, 2] + waves[:, 3], waves[:, 4] + waves[:, 5]], 1))
    w /= w.sum(axis=1, keepdims=True)
    return w @ palette


def camera_effects(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A rendered (H, W, 3) uint8 image as a cheap camera might give it: exposure, white balance,
    gamma, motion blur, sensor noise and JPEG artefacts, each drawn at random."""
    img = rgb.astype(np.float32) / 255.0
    img = img * rng.uniform(0.6, 1.5) * rng.uniform(0.8, 1.2, 3)[None, None]  # exposure, white balance
    img = np.clip(img, 0, 1) ** rng.uniform(0.8, 1.25)
    if rng.random() < 0.3:  # linear motion blur of 3-7 pixels in a random direction
        k = int(rng.integers(3, 8))
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2] = 1.0 / k
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        kernel /= max(float(kernel.sum()), 1e-6)
        img = cv2.filter2D(img, -1, kernel)
    if rng.random() < 0.7:
        img = img + rng.normal(0, rng.uniform(0.005, 0.04), img.shape).astype(np.float32)
    out = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 90))])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out
