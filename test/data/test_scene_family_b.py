"""Scene family B (the second generator) and the appearance randomisation shared by both."""

import numpy as np
import pytest

from jointfusion_ros.data.analytic import AnalyticScene, pinhole
from jointfusion_ros.data.appearance import Lighting, camera_effects, extra_texture, shading
from jointfusion_ros.data.families import FAMILIES, generate_family_scene
from jointfusion_ros.data.scene_family_b import CLUTTER
from jointfusion_ros.data.scenes import (BOOKSHELF, CABINET, DOOR, FLOOR, PICTURE, SOFA, WALL, WINDOW, Cylinder,
                                         OrientedBox, Room, generate_scene)
from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.resources import load_label_map


@pytest.fixture(scope="module")
def scenes_b():
    return [generate_family_scene("b", seed, n_frames=20) for seed in range(8)]


def test_family_b_is_deterministic_and_not_family_a(scenes_b):
    again = generate_family_scene("b", 3, n_frames=20)
    assert again.geometry.primitives == scenes_b[3].geometry.primitives
    assert all(np.array_equal(a, b) for a, b in zip(again.poses, scenes_b[3].poses))
    assert again.family == "b" and again.lighting is not None
    a = generate_scene(3, n_frames=20)
    assert a.family == "a" and a.lighting is None and a.geometry.primitives != again.geometry.primitives
    assert FAMILIES == ("a", "b")
    with pytest.raises(ValueError, match="family must be one of"):
        generate_family_scene("c", 0)


def test_family_b_builds_the_classes_from_many_parts(scenes_b):
    labels = {}
    for s in scenes_b:
        for p in s.geometry.primitives:
            labels[p.label] = labels.get(p.label, 0) + 1
    # rich part grammars: books fill shelves, sofas have cushions, doors frames and handles
    for cls, at_least in ((BOOKSHELF, 30), (SOFA, 10), (CABINET, 10), (DOOR, 5), (WINDOW, 10), (PICTURE, 10)):
        assert labels.get(cls, 0) >= at_least, (cls, labels)
    assert labels.get(CLUTTER, 0) > 0  # class-0 clutter
    assert set(labels) <= set(range(21))


def test_family_b_parts_stand_on_the_floor_and_the_camera_in_free_space(scenes_b):
    for s in scenes_b:
        for p in s.geometry.primitives[2:]:  # after the room and the floor slab
            if isinstance(p, OrientedBox):
                bottom = p.centre[2] - p.half_extents[2]
            elif isinstance(p, Cylinder):
                bottom = p.z0
            else:
                bottom = p.centre[2] - p.radius
            assert bottom >= -1e-9
        eyes = np.stack([T[:3, 3] for T in s.poses])
        assert s.geometry.sdf(eyes).min() > 0.1


def test_family_b_renders_closed_rooms_with_labels_and_exact_ground_truth(scenes_b):
    s = scenes_b[1]
    K = pinhole(64, 48, 90.0)
    depth, rgb, labels = s.render(K, s.poses[5], 48, 64)
    assert (depth > 0).mean() > 0.99 and rgb.dtype == np.uint8 and rgb.std() > 5
    assert {WALL, FLOOR} <= set(np.unique(labels).tolist())
    gt = scene_gt_mesh(s, 0.05, load_label_map().palette())
    assert len(gt.vertices) > 1000 and set(np.unique(gt.labels)) <= set(range(21))


def test_shadows_darken_what_the_light_cannot_see():
    room = Room((((-2.0, -2.0, -0.1), (2.0, 2.0, 2.5)),), WALL, 0)
    floor = OrientedBox((0.0, 0.0, -0.05), (3.0, 3.0, 0.05), 0.0, FLOOR, 0)
    blocker = OrientedBox((0.0, 0.0, 1.0), (0.3, 0.3, 0.05), 0.0, 7, 0)
    geo = AnalyticScene((room, floor, blocker))
    pts = np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0]])  # under the blocker, and in the open
    n = np.array([[0.0, 0.0, 1.0]] * 2)
    view = np.array([[0.0, 0.0, 1.0]] * 2)
    lit = Lighting((0.0, 0.0, 2.3), ambient=0.2, intensity=1.0, shadows=True)
    b = shading(lit, geo, pts, n, view)
    assert b[0] == pytest.approx(0.2) and b[1] > 0.5
    b = shading(Lighting((0.0, 0.0, 2.3), 0.2, 1.0, shadows=False), geo, pts, n, view)
    assert b[0] > 0.5


def test_textures_and_camera_effects_stay_images():
    rng = np.random.default_rng(0)
    s = rng.uniform(-3, 3, (500, 2))
    base = np.array([0.2, 0.5, 0.8])
    for kind in ("stripes", "checks", "noise", "image", "grain"):
        c = extra_texture(kind, base, s, 7)
        assert c.shape == (500, 3) and np.isfinite(c).all() and c.std() > 0.01
    np.testing.assert_array_equal(extra_texture("image", base, s, 7), extra_texture("image", base, s, 7))
    img = (rng.uniform(0, 255, (40, 50, 3))).astype(np.uint8)
    out = camera_effects(img, rng)
    assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)


@pytest.mark.parametrize("family,seed", [("a", 100), ("b", 100)])
def test_fast_ground_truth_equals_the_per_point_reference(family, seed):
    """`sdf_volume` (separable boxes, per-part sub-grids) equals `sdf_clipped` on every grid point,
    and the mesh's labels and thin flags equal `label_at` / `thin_part` evaluated on all parts."""
    from jointfusion_ros.data.scene_truth import sdf_volume

    s = generate_family_scene(family, seed, n_frames=2)
    lo, hi = s.room.bounds
    axes = [np.arange(lo[i] - 0.1, hi[i] + 0.1, 0.06) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    ref = s.sdf_clipped(grid, 0.18).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    np.testing.assert_allclose(sdf_volume(s, axes, 0.18), ref, atol=1e-6)
    gt = scene_gt_mesh(s, 0.05, load_label_map().palette())
    v = gt.vertices.astype(np.float64)  # (the float32 vertices: ties may break otherwise)
    part = s.nearest_part(v, 0.1)
    labels = np.array([p.label for p in s.geometry.primitives])
    np.testing.assert_array_equal(labels[part], s.geometry.label_at(v))
    np.testing.assert_array_equal(s.part_thickness[part] < 0.05, s.thin_part(v))
    assert np.mean(gt.labels == s.geometry.label_at(v)) > 0.999
