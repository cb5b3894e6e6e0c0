"""Ray casting culled by tile: the plain loop's hits, bit for bit, at a fraction of its work."""

import numpy as np
import pytest

from jointfusion_ros.data import analytic
from jointfusion_ros.data.appearance import Lighting
from jointfusion_ros.data.families import generate_family_scene
from jointfusion_ros.data.ray_bundle import RayBundle, first_hits, first_hits_reference, pixel_tiles


def _camera_rays(K, T, h, w):
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)) @ T[:3, :3].T


class _Counted:
    """A part that counts the rays it is asked to intersect."""

    def __init__(self, part, counter):
        self.part, self.counter = part, counter

    def intersect(self, o, d):
        self.counter[0] += d.shape[0]
        return self.part.intersect(o, d)

    def bounding_sphere(self):
        get = getattr(self.part, "bounding_sphere", None)
        return get() if get is not None else (None, np.inf)


@pytest.mark.parametrize("family", ["a", "b"])
def test_camera_and_shadow_rays_hit_what_the_plain_loop_hits(family):
    scene = generate_family_scene(family, 101, n_frames=12)
    parts = scene.geometry.primitives
    h, w = 60, 80
    K = analytic.pinhole(w, h, 90.0)
    lo, hi = scene.room.bounds
    light = (lo + hi) / 2 + np.array([0.0, 0.0, 0.3 * (hi[2] - lo[2])])
    for i in (0, 5, 11):
        T = scene.poses[i]
        dirs = _camera_rays(K, T, h, w)
        t, index = first_hits(parts, RayBundle.from_pixels(T[:3, 3], dirs, h, w))
        t_ref, index_ref = first_hits_reference(parts, T[:3, 3], dirs)
        assert np.array_equal(t, t_ref) and np.array_equal(index, index_ref)
        assert len(np.unique(index)) > 3  # several parts in view
        # shadow rays from a light to the surface points, tiled by their pixels
        points = T[:3, 3] + t[:, None] * dirs
        to_points = points - light
        sd = to_points / np.linalg.norm(to_points, axis=1, keepdims=True)
        s, si = first_hits(parts, RayBundle.from_tiles(light, sd, pixel_tiles(np.arange(h * w), w)))
        s_ref, si_ref = first_hits_reference(parts, light, sd)
        assert np.array_equal(s, s_ref) and np.array_equal(si, si_ref)
        assert (s < np.linalg.norm(to_points, axis=1) - 0.01).any()  # some points are in shadow


def test_rays_that_miss_an_origin_inside_a_part_and_ties_go_to_the_first_part():
    parts = (analytic.Sphere((0.0, 0.0, 3.0), 0.5, label=2), analytic.Sphere((0.0, 0.0, 3.0), 0.5, label=3),
             analytic.Sphere((0.0, 0.0, 0.0), 1.0, label=4),  # the origin is inside this one
             analytic.Sphere((2.0, 0.0, 6.0), 0.3, label=5), analytic.Plane((0.0, -1.5, 0.0), (0.0, 1.0, 0.0)))
    K = analytic.pinhole(64, 48, 120.0)
    for T in (np.eye(4), analytic.look_at(np.array([0.0, 0.0, 0.5]), np.array([1.0, 0.2, 6.0]))):
        dirs = _camera_rays(K, T, 48, 64)
        t, index = first_hits(parts, RayBundle.from_pixels(T[:3, 3], dirs, 48, 64))
        t_ref, index_ref = first_hits_reference(parts, T[:3, 3], dirs)
        assert np.array_equal(t, t_ref) and np.array_equal(index, index_ref)
    far = parts[3:]  # from outside everything, most rays miss both
    t, index = first_hits(far, RayBundle.from_pixels(np.zeros(3), _camera_rays(K, np.eye(4), 48, 64), 48, 64))
    assert np.isinf(t).sum() > 0 and (index[np.isinf(t)] == -1).all() and (index == 0).any()


def test_culling_leaves_a_small_share_of_the_plain_loops_work():
    scene = generate_family_scene("b", 100, n_frames=4)
    counter = [0]
    parts = tuple(_Counted(p, counter) for p in scene.geometry.primitives)
    h = w = 64
    T = scene.poses[1]
    dirs = _camera_rays(analytic.pinhole(w, h, 90.0), T, h, w)
    t, index = first_hits(parts, RayBundle.from_pixels(T[:3, 3], dirs, h, w))
    assert np.array_equal(index, first_hits_reference(scene.geometry.primitives, T[:3, 3], dirs)[1])
    plain = len(parts) * h * w
    assert counter[0] < 0.15 * plain, (counter[0], plain)


def _plain_first_hits(parts, bundle, chunk=512):
    """`first_hits` by the plain loop, on the bundle's rays in their input order."""
    dirs = np.empty_like(bundle.dirs)
    dirs[bundle.order] = bundle.dirs
    return first_hits_reference(parts, bundle.origin, dirs)


@pytest.mark.parametrize("family", ["a", "b"])
def test_a_render_with_cast_shadows_is_the_plain_loops_render(family, monkeypatch):
    from jointfusion_ros.data import appearance

    scene = generate_family_scene(family, 102, n_frames=6)
    K = analytic.pinhole(48, 40, 80.0)
    lo, hi = scene.room.bounds
    light = Lighting(tuple((lo + hi) / 2 + np.array([0.3, -0.2, 0.8 * (hi[2] - lo[2]) / 2])), 0.2, 1.1, shadows=True)
    fast = [scene.render(K, scene.poses[i], 40, 48, light) for i in (1, 3)]
    monkeypatch.setattr(analytic, "first_hits", _plain_first_hits)
    monkeypatch.setattr(appearance, "first_hits", _plain_first_hits)
    plain = [scene.render(K, scene.poses[i], 40, 48, light) for i in (1, 3)]
    for (d, rgb, lab), (d0, rgb0, lab0) in zip(fast, plain):
        assert np.array_equal(d, d0) and np.array_equal(rgb, rgb0) and np.array_equal(lab, lab0)
    # the shadows are there: the same render without them is brighter somewhere, nowhere darker
    unshadowed = scene.render(K, scene.poses[3], 40, 48, Lighting(light.light_W, 0.2, 1.1, shadows=False))[1]
    brighter = unshadowed.astype(int) - fast[1][1].astype(int)
    assert (brighter >= 0).all() and (brighter.max(axis=2) > 10).mean() > 0.02
