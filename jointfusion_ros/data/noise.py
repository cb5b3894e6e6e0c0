"""Seeded, composable depth sensor noise models with presets.

Constants from the literature (each model names its source):
- Kinect / structured light (Nguyen, Izadi & Lovell 2012): axial sigma = 0.0012 + 0.0019 (z - 0.4)^2 m
  plus (0.0001 / sqrt(z)) theta^2 / (pi/2 - theta)^2 near grazing; lateral sigma = 0.8 + 0.035
  theta / (pi/2 - theta) pixels; disparity quantised to 1/8 pixel (f b / z).
- RoutedFusion: multiplicative Gaussian d + 0.005 d n, 1 % outlier pixels with + N(0, 0.01 m).
- Project choices (no canonical constants exist): time-of-flight-like noise growing with range and
  incidence, a multipath bias in concave corners, dropout at grazing angles, random holes,
  flying pixels at depth edges, outlier pixels.
- Surface-dependent errors (`SurfaceEffect`, the `material` preset): real sensors misread some
  materials in a consistent way, which no depth-only model captures. Glass transmits, so a window
  reads what lies behind it or nothing (Replica annotates its glass and mirror surfaces for this
  reason, `glass.sur`); specular metal and glossy ceramic lose returns; translucent and fabric
  surfaces read too far (subsurface scattering in structured light, the intensity-related
  distance error of time-of-flight, Lindner & Kolb 2006: several millimetres to centimetres).
  The generated scenes give materials per part at random, so the effects are keyed on the
  surface class, the class standing for its usual material; the magnitudes are project choices.

Every function takes and returns (H, W) float32 depth in metres with 0 = invalid, and draws its
randomness from the `numpy.random.Generator` it is given, so a seed fixes the result.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from jointfusion_ros.data.scenes import BATHTUB, BED, CURTAIN, FRIDGE, PICTURE, SINK, SOFA, TOILET, WINDOW

NOISE_PRESETS = ("clean", "kinect", "tof", "routedfusion", "harsh", "material")


def incidence_angles(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angle (radians) between the viewing ray and the surface normal from depth-image normals;
    NaN where a neighbour is invalid."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    theta = np.full((h, w), np.nan)
    if h < 3 or w < 3:
        return theta
    du = pts[1:-1, 2:] - pts[1:-1, :-2]
    dv = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    ray = pts[1:-1, 1:-1] / np.maximum(np.linalg.norm(pts[1:-1, 1:-1], axis=-1, keepdims=True), 1e-12)
    c = np.abs((n * ray).sum(-1))
    ok = (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0) & (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0) & (z[1:-1, 1:-1] > 0)
    theta[1:-1, 1:-1] = np.where(ok, np.arccos(np.clip(c, 0.0, 1.0)), np.nan)
    return theta


def kinect_axial_sigma(z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Nguyen et al. axial standard deviation in metres (theta in radians, clamped below 89 deg)."""
    t = np.clip(np.nan_to_num(theta, nan=0.0), 0.0, np.radians(89.0))
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + (0.0001 / np.sqrt(np.maximum(z, 1e-6))) * t**2 / (np.pi / 2 - t) ** 2


def _valid(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def add_axial(depth: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = depth + sigma * rng.standard_normal(depth.shape)
    return np.where(_valid(depth), np.maximum(out, 0.0), 0.0).astype(np.float32)


def add_lateral(depth: np.ndarray, sigma_px: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shift each pixel's sample position by N(0, sigma_px^2) (nearest-neighbour resampling)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    s = np.nan_to_num(sigma_px, nan=0.8).astype(np.float32)
    mu = u + s * rng.standard_normal((h, w)).astype(np.float32)
    mv = v + s * rng.standard_normal((h, w)).astype(np.float32)
    return cv2.remap(depth.astype(np.float32), mu, mv, interpolation=cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_REPLICATE)


def quantise_disparity(depth: np.ndarray, focal_px: float, baseline_m: float, step_px: float = 0.125) -> np.ndarray:
    """Round the disparity f b / z to multiples of `step_px` and convert back."""
    valid = _valid(depth)
    disp = np.where(valid, focal_px * baseline_m / np.where(valid, depth, 1.0), 0.0)
    q = np.round(disp / step_px) * step_px
    return np.where(valid & (q > 0), focal_px * baseline_m / np.where(q > 0, q, 1.0), 0.0).astype(np.float32)


def multipath_bias(depth: np.ndarray, strength: float, radius_px: int) -> np.ndarray:
    """Concave corners read too far: add `strength` x how far a pixel lies behind its local mean."""
    valid = _valid(depth)
    k = 2 * radius_px + 1
    z = np.where(valid, depth, 0.0).astype(np.float32)
    num = cv2.blur(z, (k, k))
    den = cv2.blur(valid.astype(np.float32), (k, k))
    mean = np.where(den > 0, num / np.maximum(den, 1e-6), z)
    return np.where(valid, depth + strength * np.maximum(depth - mean, 0.0), 0.0).astype(np.float32)


def grazing_dropout(depth: np.ndarray, theta: np.ndarray, max_angle_deg: float) -> np.ndarray:
    return np.where(np.nan_to_num(theta, nan=0.0) > np.radians(max_angle_deg), 0.0, depth).astype(np.float32)


def random_holes(depth: np.ndarray, fraction: float, max_radius_px: int, rng: np.random.Generator) -> np.ndarray:
    """Blob-shaped holes covering about `fraction` of the image."""
    h, w = depth.shape
    mask = np.zeros((h, w), np.uint8)
    target = fraction * h * w
    while mask.sum() < target:
        r = int(rng.integers(1, max_radius_px + 1))
        cv2.circle(mask, (int(rng.integers(0, w)), int(rng.integers(0, h))), r, 1, -1)
    return np.where(mask > 0, 0.0, depth).astype(np.float32)


def flying_pixels(depth: np.ndarray, rel_jump: float, probability: float, rng: np.random.Generator) -> np.ndarray:
    """At depth edges (relative jump > rel_jump to a 4-neighbour), replace pixels with a random
    blend of the two sides, as mixed returns do."""
    valid = _valid(depth)
    z = np.where(valid, depth, 0.0)
    out = z.copy()
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        nb = np.roll(z, (dy, dx), axis=(0, 1))
        edge = valid & (nb > 0) & (np.abs(nb - z) > rel_jump * z) & (rng.random(z.shape) < probability)
        alpha = rng.random(z.shape)
        out = np.where(edge, alpha * z + (1 - alpha) * nb, out)
    return out.astype(np.float32)


def outlier_pixels(depth: np.ndarray, fraction: float, scale_m: float, rng: np.random.Generator) -> np.ndarray:
    valid = _valid(depth)
    hit = valid & (rng.random(depth.shape) < fraction)
    noisy = np.maximum(depth + scale_m * rng.standard_normal(depth.shape), 0.0)
    return np.where(hit, noisy, depth).astype(np.float32)


@dataclass(frozen=True)
class SurfaceEffect:
    """How a sensor misreads the surfaces of one class.

    Attributes:
        label: the class id the effect applies to.
        bias_m: the range reads this much too far (along the viewing ray).
        sigma_m: extra axial noise, standard deviation in metres.
        dropout: fraction of the class's pixels with no return.
    """

    label: int
    bias_m: float = 0.0
    sigma_m: float = 0.0
    dropout: float = 0.0


def surface_effects(depth: np.ndarray, labels: np.ndarray, K: np.ndarray, effects: tuple[SurfaceEffect, ...],
                    rng: np.random.Generator) -> np.ndarray:
    """Apply each class's effect to the pixels of that class in (H, W) `labels`."""
    if labels.shape != depth.shape:
        raise ValueError(f"labels {labels.shape} do not match depth {depth.shape}")
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # depth per metre of range along each pixel's ray
    z_per_range = 1.0 / np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    out = depth.astype(np.float64)
    valid = _valid(depth)
    for e in effects:
        sel = valid & (labels == e.label)
        if not sel.any():
            continue
        z = out[sel] + e.bias_m * z_per_range[sel]
        if e.sigma_m > 0:
            z = z + e.sigma_m * rng.standard_normal(z.shape)
        if e.dropout > 0:
            z = np.where(rng.random(z.shape) < e.dropout, 0.0, z)
        out[sel] = np.maximum(z, 0.0)
    return out.astype(np.float32)


# The classes whose usual material misleads a depth sensor, and how (project choices; see the
# module docstring)
MATERIAL_EFFECTS = (
    SurfaceEffect(WINDOW, bias_m=0.03, sigma_m=0.005, dropout=0.4),   # window: glass, reads the wall behind
    SurfaceEffect(PICTURE, bias_m=0.01, dropout=0.2),                 # picture: glass-covered, specular
    SurfaceEffect(CURTAIN, bias_m=0.015, sigma_m=0.006),              # curtain: translucent fabric
    SurfaceEffect(BED, bias_m=0.008, sigma_m=0.003),                  # bed: fabric
    SurfaceEffect(SOFA, bias_m=0.008, sigma_m=0.003),                 # sofa: fabric
    SurfaceEffect(FRIDGE, sigma_m=0.008, dropout=0.2),                # refrigerator: specular metal
    SurfaceEffect(TOILET, bias_m=0.005, dropout=0.2),                 # toilet: glossy ceramic
    SurfaceEffect(SINK, bias_m=0.005, dropout=0.2),                   # sink: glossy ceramic
    SurfaceEffect(BATHTUB, bias_m=0.005, dropout=0.2),                # bathtub: glossy ceramic
)


@dataclass(frozen=True)
class NoiseModel:
    """A composition of the effects above; zero / None switches an effect off.

    Attributes are in metres, pixels and degrees as named; `baseline_m` and `focal_px` (None =
    the image's fx) set the disparity quantisation of structured light, and `focal_px` also
    scales the lateral noise (given in sensor pixels) to the rendered image's pixels.
    """

    kinect_axial: bool = False
    kinect_lateral: bool = False
    disparity_step_px: float = 0.0
    baseline_m: float = 0.075
    focal_px: float | None = None
    multiplicative_sigma: float = 0.0
    tof_sigma_m: float = 0.0
    tof_sigma_per_m2: float = 0.0
    multipath_strength: float = 0.0
    multipath_radius_px: int = 4
    grazing_max_deg: float | None = None
    hole_fraction: float = 0.0
    hole_max_radius_px: int = 4
    flying_rel_jump: float = 0.05
    flying_probability: float = 0.0
    outlier_fraction: float = 0.0
    outlier_scale_m: float = 0.01
    surface: tuple[SurfaceEffect, ...] = ()

    @property
    def needs_labels(self) -> bool:
        """Whether `apply` needs the label image (the model has surface effects)."""
        return bool(self.surface)

    def apply(self, depth_m: np.ndarray, K: np.ndarray, rng: np.random.Generator,
              labels: np.ndarray | None = None) -> np.ndarray:
        """Noisy copy of (H, W) depth; K (3, 3) gives the focal length and the normals.

        `labels` (H, W) integer class ids are required when the model has surface effects and
        ignored otherwise. The surface effects act first, on the pixels the labels describe.
        """
        depth = np.where(_valid(depth_m), depth_m, 0.0).astype(np.float32)
        if self.surface:
            if labels is None:
                raise ValueError("this noise model has surface effects: it needs the label image")
            depth = surface_effects(depth, np.asarray(labels), K, self.surface, rng)
        theta = incidence_angles(depth, K)
        if self.kinect_lateral:
            t = np.clip(np.nan_to_num(theta, nan=0.0), 0.0, np.radians(89.0))
            # Nguyen's lateral sigma is in sensor pixels; an image rendered at another focal
            # length sees it scaled by fx / focal_px
            px_scale = 1.0 if self.focal_px is None else float(K[0, 0]) / self.focal_px
            depth = add_lateral(depth, px_scale * (0.8 + 0.035 * t / (np.pi / 2 - t)), rng)
        if self.multipath_strength > 0:
            depth = multipath_bias(depth, self.multipath_strength, self.multipath_radius_px)
        if self.kinect_axial:
            depth = add_axial(depth, kinect_axial_sigma(depth, theta), rng)
        if self.tof_sigma_m > 0 or self.tof_sigma_per_m2 > 0:
            cos = np.maximum(np.cos(np.nan_to_num(theta, nan=0.0)), 0.2)
            depth = add_axial(depth, (self.tof_sigma_m + self.tof_sigma_per_m2 * depth**2) / cos, rng)
        if self.multiplicative_sigma > 0:
            depth = add_axial(depth, self.multiplicative_sigma * depth, rng)
        if self.disparity_step_px > 0:
            f = float(K[0, 0]) if self.focal_px is None else self.focal_px
            depth = quantise_disparity(depth, f, self.baseline_m, self.disparity_step_px)
        if self.flying_probability > 0:
            depth = flying_pixels(depth, self.flying_rel_jump, self.flying_probability, rng)
        if self.outlier_fraction > 0:
            depth = outlier_pixels(depth, self.outlier_fraction, self.outlier_scale_m, rng)
        if self.grazing_max_deg is not None:
            depth = grazing_dropout(depth, theta, self.grazing_max_deg)
        if self.hole_fraction > 0:
            depth = random_holes(depth, self.hole_fraction, self.hole_max_radius_px, rng)
        return depth


def noise_preset(name: str) -> NoiseModel:
    """clean | kinect | tof | routedfusion | harsh (harsh enough that classic TSDF fusion suffers) | material
    (tof plus the surface effects of `MATERIAL_EFFECTS`; needs the label image)."""
    presets = {
        "clean": NoiseModel(),
        # disparity is quantised at the sensor's native focal length (Kinect v1 IR camera: 580 px),
        # whatever the resolution the image is rendered at
        "kinect": NoiseModel(kinect_axial=True, kinect_lateral=True, disparity_step_px=0.125, focal_px=580.0,
                             grazing_max_deg=80.0, flying_probability=0.3),
        "tof": NoiseModel(tof_sigma_m=0.002, tof_sigma_per_m2=0.0015, multipath_strength=1.0, grazing_max_deg=82.0,
                          flying_probability=0.5),
        "routedfusion": NoiseModel(multiplicative_sigma=0.005, outlier_fraction=0.01, outlier_scale_m=0.01),
        "harsh": NoiseModel(tof_sigma_m=0.005, tof_sigma_per_m2=0.004, multipath_strength=2.0, grazing_max_deg=75.0,
                            hole_fraction=0.03, flying_probability=0.8, outlier_fraction=0.02, outlier_scale_m=0.1),
    }
    # the tof preset plus the surface effects of the classes' usual materials
    presets["material"] = dataclasses.replace(presets["tof"], surface=MATERIAL_EFFECTS)
    if name not in presets:
        raise ValueError(f"unknown noise preset {name!r} (one of {', '.join(NOISE_PRESETS)})")
    return presets[name]


__all__ = ["MATERIAL_EFFECTS", "NOISE_PRESETS", "NoiseModel", "SurfaceEffect", "noise_preset", "surface_effects"]
