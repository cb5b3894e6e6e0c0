"""Geometry and semantics metrics (DESIGN.md §4.4), nearest neighbours with scipy's KD-tree."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_TAUS_M = (0.01, 0.02, 0.05)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform area-weighted samples on a triangle mesh.

    Returns:
        points: (n, 3) float64; face_index: (n,) the triangle of each sample.
    """
    if faces.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    tri = vertices[faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, tri[face]), face


@dataclass(frozen=True)
class GeometryScores:
    """Per threshold tau: precision, recall, F (percent); plus mean distances (m)."""

    taus_m: tuple[float, ...]
    precision: tuple[float, ...]
    recall: tuple[float, ...]
    fscore: tuple[float, ...]
    accuracy_m: float
    completion_m: float
    completion_ratio: float

    def to_dict(self) -> dict:
        return {
            "taus_m": list(self.taus_m),
            "precision": list(self.precision),
            "recall": list(self.recall),
            "fscore": list(self.fscore),
            "accuracy_m": self.accuracy_m,
            "completion_m": self.completion_m,
            "completion_ratio_5cm": self.completion_ratio,
        }


def geometry_scores(pred_points: np.ndarray, gt_points: np.ndarray, taus_m: tuple[float, ...] = DEFAULT_TAUS_M) -> GeometryScores:
    """Tanks-and-Temples style precision / recall / F at each tau (both point sets on surfaces)."""
    if len(pred_points) == 0 or len(gt_points) == 0:
        z = tuple(0.0 for _ in taus_m)
        return GeometryScores(tuple(taus_m), z, z, z, float("inf"), float("inf"), 0.0)
    d_pred, _ = cKDTree(gt_points).query(pred_points)
    d_gt, _ = cKDTree(pred_points).query(gt_points)
    prec, rec, f = [], [], []
    for tau in taus_m:
        p = 100.0 * float(np.mean(d_pred < tau))
        r = 100.0 * float(np.mean(d_gt < tau))
        prec.append(p)
        rec.append(r)
        f.append(2 * p * r / (p + r) if p + r > 0 else 0.0)
    return GeometryScores(tuple(taus_m), tuple(prec), tuple(rec), tuple(f), float(d_pred.mean()),
                          float(d_gt.mean()), float(np.mean(d_gt < 0.05)))


@dataclass(frozen=True)
class SemanticScores:
    """Per-class IoU (percent, None for classes absent from both) and their mean."""

    class_ids: tuple[int, ...]
    iou: tuple[float | None, ...]
    miou: float

    def to_dict(self, names: tuple[str, ...] | None = None) -> dict:
        keys = names if names is not None else tuple(str(i) for i in self.class_ids)
        return {"per_class_iou": dict(zip(keys, self.iou)), "miou": self.miou}


def semantic_scores(gt_points: np.ndarray, gt_labels: np.ndarray, pred_points: np.ndarray, pred_labels: np.ndarray,
                    class_ids: tuple[int, ...], max_dist_m: float = 0.05) -> SemanticScores:
    """IoU on ground-truth surface points, each labelled by its nearest predicted vertex (none
    within `max_dist_m` counts as a miss); class 0 is ignored."""
    if len(pred_points):
        d, idx = cKDTree(pred_points).query(gt_points)
        pred = np.where(d <= max_dist_m, pred_labels[idx], -1)
    else:
        pred = np.full(len(gt_points), -1)
    keep = gt_labels != 0
    gt, pred = gt_labels[keep], pred[keep]
    ious: list[float | None] = []
    for c in class_ids:
        if c == 0:
            ious.append(None)
            continue
        inter = np.sum((gt == c) & (pred == c))
        union = np.sum((gt == c) | (pred == c))
        ious.append(100.0 * inter / union if np.any(gt == c) else None)
    valid = [v for v in ious if v is not None]
    return SemanticScores(tuple(class_ids), tuple(ious), float(np.mean(valid)) if valid else 0.0)
