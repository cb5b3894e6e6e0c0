"""The semantic update scheme: per voxel the most confident label, deterministic."""

import numpy as np
import torch

from jointfusion_ros.core import Frame, MapConfig, Mapper, MapperConfig
from jointfusion_ros.data import analytic

PLANE = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),))
K = analytic.pinhole(16, 16, 40.0)
T = analytic.look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))


def _mapper(label_map):
    return Mapper(MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, storage_dtype="float32")), label_map)


def _frame(label, conf):
    depth, _ = PLANE.render(K, T, 16, 16)
    return Frame(depth, K, T, labels=np.full((16, 16), label), confidence=np.full((16, 16), conf, np.float32))


def _surface_labels(mapper):
    vox = mapper.map.all_voxels()
    touched = vox.scores > 0
    return vox.labels[touched], vox.scores[touched]


def test_the_most_confident_label_wins_over_frames(label_map):
    m = _mapper(label_map)
    m.integrate(_frame(5, 0.6))
    labels, scores = _surface_labels(m)
    assert (labels == 5).all() and torch.allclose(scores, torch.tensor(0.6))
    m.integrate(_frame(7, 0.4))  # less confident: ignored, score stays
    labels, scores = _surface_labels(m)
    assert (labels == 5).all() and torch.allclose(scores, torch.tensor(0.6))
    m.integrate(_frame(9, 0.9))  # more confident: replaces
    labels, scores = _surface_labels(m)
    assert (labels == 9).all() and torch.allclose(scores, torch.tensor(0.9))
    m.integrate(_frame(3, 0.9))  # as confident as stored: the newer label takes over
    labels, _ = _surface_labels(m)
    assert (labels == 3).all()


def test_many_rays_on_one_voxel_highest_score_wins_whatever_the_order(label_map):
    depth, _ = PLANE.render(K, T, 16, 16)
    rng = np.random.default_rng(0)
    labels = rng.integers(1, 20, size=(16, 16))
    conf = rng.uniform(0.1, 0.9, size=(16, 16)).astype(np.float32)
    conf[8, 8] = 0.95
    results = []
    for flip in (False, True):
        m = _mapper(label_map)
        f = Frame(depth[::-1, ::-1].copy() if flip else depth, K, T @ np.diag([-1.0, -1.0, 1.0, 1.0]) if flip else T,
                  labels=labels[::-1, ::-1].copy() if flip else labels,
                  confidence=conf[::-1, ::-1].copy() if flip else conf)
        m.integrate(f)
        vox = m.map.all_voxels()
        order = torch.argsort(vox.coords[:, 0] * 100000 + vox.coords[:, 1] * 1000 + vox.coords[:, 2])
        results.append((vox.coords[order], vox.labels[order], vox.scores[order]))
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])
    assert torch.allclose(results[0][2], results[1][2])
    # the voxels the most confident pixel touches carry its label and score
    best = torch.isclose(results[0][2], torch.tensor(0.95))
    assert best.sum() >= 8
    assert (results[0][1][best] == int(labels[8, 8])).all()


def test_equal_scores_break_ties_by_the_smaller_id(label_map):
    depth, _ = PLANE.render(K, T, 16, 16)
    labels = np.where(np.arange(16)[None, :] % 2 == 0, 4, 11).repeat(16, axis=0)
    m = _mapper(label_map)
    m.integrate(Frame(depth, K, T, labels=labels, confidence=np.full((16, 16), 0.5, np.float32)))
    lab, _ = _surface_labels(m)
    assert set(lab.unique().tolist()) <= {4, 11} and (lab == 4).sum() > (lab == 11).sum()


def test_frames_without_labels_leave_the_labels_alone(label_map):
    m = _mapper(label_map)
    m.integrate(_frame(5, 0.6))
    depth, _ = PLANE.render(K, T, 16, 16)
    m.integrate(Frame(depth, K, T))
    labels, scores = _surface_labels(m)
    assert (labels == 5).all() and torch.allclose(scores, torch.tensor(0.6))
