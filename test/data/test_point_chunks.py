"""Points near a sphere found chunk by chunk: the same points as testing every one, so the same TSDF."""

import numpy as np

from jointfusion_ros.data.families import generate_family_scene
from jointfusion_ros.data.point_chunks import PointChunks
from jointfusion_ros.data.ray_bundle import bounding_sphere


def _plain(points, c, radius):
    return np.nonzero(np.einsum("ij,ij->i", points - c, points - c) <= radius ** 2)[0]


def test_the_points_within_a_sphere_are_those_of_the_plain_test():
    rng = np.random.default_rng(3)
    # ray-like runs of points (the fusion target's order) and scattered ones, and a length that
    # leaves the last chunk partly filled
    runs = (rng.uniform(-2, 2, (300, 1, 3)) + np.linspace(0, 0.1, 9)[None, :, None] * rng.normal(size=(300, 1, 3)))
    points = np.concatenate([runs.reshape(-1, 3), rng.uniform(-3, 3, (1013, 3))])
    chunks = PointChunks(points)
    for _ in range(200):
        c, radius = rng.uniform(-3, 3, 3), float(rng.uniform(0.0, 1.5))
        assert np.array_equal(chunks.within(c, radius), _plain(points, c, radius))
    on = points[17]  # a point exactly on the sphere counts, as in the plain test
    c = on + np.array([0.3, 0.0, 0.0])
    assert 17 in chunks.within(c, float(np.linalg.norm(on - c)))
    assert chunks.within(np.zeros(3), 0.0).size == _plain(points, np.zeros(3), 0.0).size
    assert PointChunks(np.zeros((0, 3))).within(np.zeros(3), 1.0).size == 0


def test_the_training_tsdf_and_the_nearest_parts_are_the_plain_loops():
    scene = generate_family_scene("b", 101, n_frames=4)
    rng = np.random.default_rng(0)
    lo, hi = scene.room.bounds
    points = np.concatenate([rng.uniform(lo, hi, (5000, 3)),  # near the parts' surfaces too
                             np.concatenate([np.asarray(bounding_sphere(p)[0]) + rng.normal(0, 0.2, (20, 3))
                                             for p in scene.geometry.primitives[1:]])])
    margin = 0.05
    plain = np.clip(scene.room.sdf(points), -margin, margin)
    for p in scene.geometry.primitives[1:]:
        c, r = bounding_sphere(p)
        if c is None:
            plain = np.minimum(plain, p.sdf(points))
            continue
        near = _plain(points, c, r + margin)
        plain[near] = np.minimum(plain[near], p.sdf(points[near]))
    plain = np.clip(plain, -margin, margin)
    assert np.array_equal(scene.sdf_clipped(points, margin), plain)
    assert (np.abs(plain) < margin).mean() > 0.05  # the points do reach surfaces
    near_surface = points[np.abs(plain) < 0.02]
    assert np.array_equal(scene.nearest_part(near_surface, 0.02),
                          np.argmin(np.stack([np.abs(p.sdf(near_surface)) for p in scene.geometry.primitives]), 0))
