"""Metrics against hand-computed cases."""

import numpy as np
import pytest
import trimesh

from jointfusion_ros.evaluation.metrics import (
    closest_points_on_triangles,
    mesh_scores,
    nearest_triangles,
    plane_flatness,
    point_mesh_distance,
    semantic_scores,
)


def _plane(n=40, size=1.0, z=0.0):
    xs = np.linspace(0, size, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def test_closest_point_on_triangle_matches_brute_force():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(200, 3, 3))
    p = rng.normal(size=(200, 3)) * 2
    q = closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = u + v <= 1
    bary = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], 1)
    dense = np.einsum("kb,nbd->nkd", bary, tri)
    brute = np.linalg.norm(dense - p[:, None], axis=-1).min(axis=1)
    exact = np.linalg.norm(q - p, axis=1)
    assert np.all(exact <= brute + 1e-9) and np.allclose(exact, brute, atol=0.02)


def test_point_mesh_distance_on_a_sphere():
    m = trimesh.creation.icosphere(3)
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    d = point_mesh_distance(dirs * 1.05, np.asarray(m.vertices), np.asarray(m.faces))
    # the faceted sphere lies inside the unit sphere by at most its sagitta (~5 mm)
    assert np.all(d >= 0.05 - 1e-9) and np.all(d < 0.056)
    # the k nearest centroids hold the nearest face: the same as searching every face
    d_all = point_mesh_distance(dirs * 1.05, np.asarray(m.vertices), np.asarray(m.faces), k=len(m.faces))
    assert np.array_equal(d, d_all)


def test_fscore_hand_cases():
    v, f = _plane()
    same = mesh_scores(v, f, v, f, n_samples=20000)
    assert same.fscore == pytest.approx((100.0, 100.0, 100.0))
    shifted = v + np.array([0, 0, 0.02], np.float32)
    s = mesh_scores(shifted, f, v, f, n_samples=20000, taus_m=(0.01, 0.05))
    assert s.fscore[0] == 0.0 and s.fscore[1] == 100.0
    assert s.accuracy_m == pytest.approx(0.02, abs=1e-4)
    half_v, half_f = _plane(size=0.5)
    h = mesh_scores(half_v, half_f, v, f, n_samples=40000, taus_m=(0.01,))
    assert h.precision[0] == 100.0 and h.recall[0] == pytest.approx(25.0 + 2.0, abs=2.5)  # a quarter of the area


def test_semantic_iou_toy_labelling():
    gt = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [10, 0, 0]], float)
    gt_lab = np.array([1, 1, 2, 2, 0, 2])
    pred = gt[:5] + 0.001
    pred_lab = np.array([1, 2, 2, 2, 1])
    s = semantic_scores(gt, gt_lab, pred, pred_lab, (0, 1, 2, 3))
    # class 1: gt {0,1}, pred {0} -> 1/2; class 2: gt {2,3,5}, pred {1,2,3}, point 5 has no vertex
    # within 5 cm (a miss) -> inter 2, union 4; class 3 absent; the class-0 point is ignored
    assert s.iou[1] == pytest.approx(50.0) and s.iou[2] == pytest.approx(50.0)
    assert s.iou[0] is None and s.iou[3] is None and s.miou == pytest.approx(50.0)


def test_thin_structure_recall_counts_only_thin_parts():
    from jointfusion_ros.evaluation.metrics import thin_recall

    a_v, a_f = _plane(20, size=0.5)
    b_v, b_f = _plane(20, size=0.5, z=1.0)
    gt_v = np.concatenate([a_v, b_v])
    gt_f = np.concatenate([a_f, b_f + len(a_v)])
    thin = np.concatenate([np.ones(len(a_v), bool), np.zeros(len(b_v), bool)])
    assert thin_recall(a_v, a_f, gt_v, gt_f, thin, n_samples=5000) == 100.0
    assert thin_recall(b_v, b_f, gt_v, gt_f, thin, n_samples=5000) == 0.0
    assert np.isnan(thin_recall(a_v, a_f, gt_v, gt_f, np.zeros(len(gt_v), bool), n_samples=1000))


def _box_room():
    """A closed 2 x 2 x 2 m box (its six faces planes on the axes) with a 0.4 m cube on its floor."""
    room = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    cube = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    cube.apply_translation((0.3, 0.2, -0.8))
    mesh = trimesh.util.concatenate([room, cube])
    planar = np.r_[np.ones(len(room.faces), bool), np.zeros(len(cube.faces), bool)]
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), planar


def test_nearest_triangles_names_the_triangle_whose_distance_it_gives():
    v, f, _ = _box_room()
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.95, 0.95, size=(2000, 3))
    d, face = nearest_triangles(p, v, f)
    assert np.allclose(d, point_mesh_distance(p, v, f))
    tri = v[f[face]]
    q = closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    assert np.allclose(np.linalg.norm(q - p, axis=1), d)
    # on an empty mesh: no triangle
    d0, face0 = nearest_triangles(p[:5], v, f[:0])
    assert np.all(face0 == -1) and np.all(np.isfinite(d0))


def test_plane_flatness_measures_unevenness_about_each_plane_not_offsets():
    v, f, planar = _box_room()
    rng = np.random.default_rng(4)
    n = 20000
    # samples on the floor (z = -1) and on a wall (x = 1), each shifted as a whole, with 2 mm of noise
    floor = np.c_[rng.uniform(-0.9, 0.9, (n, 2)), np.full(n, -1.0 + 0.004)]
    wall = np.c_[np.full(n, 1.0 - 0.007), rng.uniform(-0.9, 0.9, (n, 2))]
    pts = np.r_[floor, wall]
    pts[:, 2] += np.r_[rng.normal(0, 0.002, n), np.zeros(n)]
    pts[:, 0] += np.r_[np.zeros(n), rng.normal(0, 0.002, n)]
    _, face = nearest_triangles(pts, v, f)
    flat = plane_flatness(pts, face, v, f, planar)
    assert flat.n_planes == 2 and 0.95 * 2 * n < flat.n_points <= 2 * n  # less what lies on the cube's base
    assert flat.sigma_mm == pytest.approx(2.0, rel=0.05) and flat.rms_mm == pytest.approx(2.0, rel=0.05)
    # the cube's faces are not planes of the room: samples on its top do not count
    top = np.c_[rng.uniform(0.15, 0.45, (500, 1)), rng.uniform(0.05, 0.35, (500, 1)), np.full(500, -0.6)]
    both = np.r_[pts, top]
    _, face_b = nearest_triangles(both, v, f)
    assert plane_flatness(both, face_b, v, f, planar).n_points == flat.n_points
    # samples farther than the inlier distance are precision errors, not unevenness
    far = np.r_[pts, np.c_[rng.uniform(-0.9, 0.9, (200, 2)), np.full(200, -0.9)]]
    _, face_f = nearest_triangles(far, v, f)
    assert plane_flatness(far, face_f, v, f, planar) == flat
    # a tail of samples 1-3 cm off the floor: the robust spread barely moves, the RMS does
    tail = np.r_[pts, np.c_[rng.uniform(-0.9, 0.9, (2000, 2)), -1.0 + 0.004 + rng.uniform(0.01, 0.025, 2000)]]
    _, face_t = nearest_triangles(tail, v, f)
    with_tail = plane_flatness(tail, face_t, v, f, planar)
    assert with_tail.sigma_mm < 1.15 * flat.sigma_mm and with_tail.rms_mm > 2 * flat.rms_mm
    # bumpier planes read as less flat (sqrt(2**2 + 4**2) = 4.5 mm)
    bumpy = pts.copy()
    bumpy[:n, 2] += rng.normal(0, 0.004, n)
    bumpy[n:, 0] += rng.normal(0, 0.004, n)
    _, face_u = nearest_triangles(bumpy, v, f)
    assert plane_flatness(bumpy, face_u, v, f, planar).sigma_mm == pytest.approx(4.47, rel=0.05)
    # nothing on a plane: nan; mismatched shapes: a clear error
    assert np.isnan(plane_flatness(top, nearest_triangles(top, v, f)[1], v, f, planar).sigma_mm)
    with pytest.raises(ValueError, match="nearest faces"):
        plane_flatness(pts, face[:-1], v, f, planar)
