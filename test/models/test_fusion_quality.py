"""The shipped v1 fusion weights on a plane under the harsh noise preset (the one they are
benchmarked on): the learned surface is flatter than that of the ray-splat classic fusion it
refines (its residual base). The projective classic default is flatter still here; closing that
gap is the learned-fusion issue's work (README, limitations)."""

import numpy as np
import pytest

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig, MeshConfig
from jointfusion_ros.data import analytic
from jointfusion_ros.data.noise import noise_preset
from jointfusion_ros.models.factory import make_fusion
from jointfusion_ros.resources import load_label_map

PLANE = analytic.AnalyticScene((analytic.Plane((0, 0, 0), (0, 0, 1), 2),))


def _frames(noise: str, n: int = 12, size: int = 64):
    K = analytic.pinhole(size, size, 70)
    rng = np.random.default_rng(0)
    model = noise_preset(noise)
    frames = []
    for i in range(n):
        a = 2 * np.pi * i / n
        T = analytic.look_at(np.array([0.3 * np.cos(a), 0.3 * np.sin(a), 1.2]), np.zeros(3), up=np.array([0.0, 1, 0]))
        depth, _ = PLANE.render(K, T, size, size)
        frames.append(Frame(model.apply(depth, K, rng), K, T, stamp_ns=i))
    return frames


def _plane_error(fusion: str, frames, classic_mode: str = "ray_splat") -> float:
    config = MapperConfig(map=MapConfig(voxel_size_m=0.01),
                          integrator=IntegratorConfig(fusion=fusion, classic_mode=classic_mode),
                          mesh=MeshConfig(min_weight=1.0))
    mapper = Mapper(config, load_label_map(), fusion=make_fusion(config))
    for f in frames:
        mapper.integrate(f)
    v = mapper.extract_mesh().vertices.astype(np.float64)
    v = v[np.hypot(v[:, 0], v[:, 1]) < 0.5]
    assert len(v) > 1000
    # flatness: spread about the best-fit plane (a constant offset of the surface is not unevenness)
    design = np.c_[v[:, 0], v[:, 1], np.ones(len(v))]
    coef, *_ = np.linalg.lstsq(design, v[:, 2], rcond=None)
    return float(np.std(v[:, 2] - design @ coef))


@pytest.mark.parametrize("noise", ["harsh"])
def test_learned_fusion_gives_a_flatter_plane_than_classic_fusion(noise):
    frames = _frames(noise)
    classic = _plane_error("tsdf", frames)
    learned = _plane_error("v1", frames)
    assert learned < classic, (learned, classic)
