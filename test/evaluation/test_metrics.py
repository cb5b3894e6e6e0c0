"""Metrics against hand-computed cases."""

import numpy as np
import pytest
import trimesh

from jointfusion_ros.evaluation.metrics import (
    closest_points_on_triangles,
    mesh_scores,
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
