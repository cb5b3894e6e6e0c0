"""Shared fixtures. Every process that may start rclpy runs with localhost-only discovery and a
random ROS domain (set here for the test process and inherited by its children)."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig, MeshConfig  # noqa: E402
from jointfusion_ros.data import analytic  # noqa: E402
from jointfusion_ros.resources import load_label_map  # noqa: E402


@pytest.fixture(scope="session")
def label_map():
    return load_label_map()


def render_frames(scene, poses, width=64, height=64, hfov_deg=70.0, labels=True):
    """Noise-free frames of an analytic scene."""
    K = analytic.pinhole(width, height, hfov_deg)
    frames = []
    for i, T in enumerate(poses):
        depth, lab = scene.render(K, T, height, width)
        frames.append(Frame(depth, K, T, stamp_ns=i, labels=lab if labels else None))
    return frames


def make_mapper(label_map, voxel_size_m=0.02, truncation_m=0.08, min_weight=0.5, distance="ray",
                classic_mode="ray_splat", kernels="warp", classic_min_support=0, **map_kwargs):
    config = MapperConfig(
        map=MapConfig(voxel_size_m=voxel_size_m, truncation_m=truncation_m, **map_kwargs),
        integrator=IntegratorConfig(classic_distance=distance, classic_mode=classic_mode, kernels=kernels,
                                    classic_min_support=classic_min_support),
        mesh=MeshConfig(min_weight=min_weight),
    )
    return Mapper(config, label_map)


def boundary_edges(faces: np.ndarray) -> int:
    """Number of edges used by exactly one face."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum())
