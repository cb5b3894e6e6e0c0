"""The semantic update scheme: per voxel the most confident label, deterministic."""

import numpy as np
import torch

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig
from jointfusion_ros.data import analytic

PLANE = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),))
K = analytic.pinhole(16, 16, 40.0)
T = analytic.look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))


def _mapper(label_map, classic_mode="projective"):
    return Mapper(MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, storage_dtype="float32"),
                               integrator=IntegratorConfig(classic_mode=classic_mode)), label_map)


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
        m = _mapper(label_map, "ray_splat")  # many rays splat onto each voxel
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


def test_majority_vote_cleans_salt_noise_and_is_a_vote_not_a_median():
    from jointfusion_ros.core.meshing import majority_vote

    rng = np.random.default_rng(0)
    labels = np.full((12, 12, 12), 3, np.int64)
    labels[:, :, 6:] = 7
    clean = labels.copy()
    noisy = labels.copy()
    flip = rng.random(labels.shape) < 0.1
    noisy[flip] = rng.integers(1, 21, flip.sum())
    valid = np.ones(labels.shape, bool)
    voted = majority_vote(noisy, valid, 1)
    inner = (slice(1, -1), slice(1, -1), slice(1, 11))
    assert np.mean(voted[inner] == clean[inner]) > 0.99 and np.mean(noisy[inner] == clean[inner]) < 0.95
    # neighbours 1, 1, 1, 9, 9: a median of ids over a mixed patch can yield a class absent from it; the vote
    # yields the most frequent class present
    line = np.array([[[1, 1, 9, 9, 5]]])
    out = majority_vote(line, np.ones(line.shape, bool), 1)
    assert set(out.reshape(-1)) <= {1, 9, 5} and out[0, 0, 1] == 1
    # invalid voxels neither vote nor change; radius 0 is the identity
    valid[0] = False
    assert np.array_equal(majority_vote(noisy, valid, 1)[0], noisy[0])


def test_label_vote_at_meshing_cleans_noisy_labels_on_a_plane(label_map):
    import dataclasses

    rng = np.random.default_rng(3)
    m = _mapper(label_map, "ray_splat")  # ray samples spread the label noise (projective averages less)
    Kb = analytic.pinhole(48, 48, 60.0)
    depth, _ = PLANE.render(Kb, T, 48, 48)
    labels = np.where(rng.random((48, 48)) < 0.2, rng.integers(3, 21, (48, 48)), 2)
    conf = rng.uniform(0.5, 1.0, (48, 48)).astype(np.float32)
    m.integrate(Frame(depth, Kb, T, labels=labels, confidence=conf))
    m.set_mesh_config(dataclasses.replace(m.config.mesh, min_weight=0.1))
    raw = np.mean(m.extract_mesh().labels == 2)
    m.set_mesh_config(dataclasses.replace(m.config.mesh, label_vote_radius=1))
    voted = np.mean(m.extract_mesh().labels == 2)
    assert raw < 0.9 and voted > 0.95 and voted > raw + 0.05, (raw, voted)
