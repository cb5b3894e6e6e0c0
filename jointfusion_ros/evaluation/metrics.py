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


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point to each p (..., 3) on the triangle (a, b, c) (..., 3) (Ericson, RTCD 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v_in, w_in = vb * denom, vc * denom
        out = a + ab * v_in[..., None] + ac * w_in[..., None]  # inside the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    # edges (later assignments take precedence in the order of the regions' tests)
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    out = np.where(on_bc[..., None], b + (c - b) * np.nan_to_num(t_bc)[..., None], out)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out = np.where(on_ac[..., None], a + ac * np.nan_to_num(t_ac)[..., None], out)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out = np.where(on_ab[..., None], a + ab * np.nan_to_num(t_ab)[..., None], out)
    # vertices
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    return out


def nearest_triangles(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 16,
                      chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point (N, 3) to a triangle mesh and the index of the nearest triangle:
    exact over the k triangles with the nearest centroids (the nearest triangle is among them
    unless triangles are far larger than the distances of interest).

    Returns:
        (N,) distances; (N,) int64 triangle indices (-1 for a mesh without faces).
    """
    if faces.shape[0] == 0:
        d = cKDTree(vertices).query(points)[0] if len(vertices) else np.full(len(points), np.inf)
        return d, np.full(len(points), -1, np.int64)
    v = vertices.astype(np.float64)
    tri = v[faces]
    tree = cKDTree(tri.mean(axis=1))
    k = min(k, faces.shape[0])
    out = np.empty(len(points))
    nearest = np.empty(len(points), np.int64)
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk].astype(np.float64)
        _, idx = tree.query(p, k=k)
        idx = idx.reshape(len(p), k)
        t = tri[idx]
        q = closest_points_on_triangles(p[:, None, :], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        d = np.linalg.norm(q - p[:, None, :], axis=-1)
        best = d.argmin(axis=1)
        rows = np.arange(len(p))
        out[start : start + chunk] = d[rows, best]
        nearest[start : start + chunk] = idx[rows, best]
    return out, nearest


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 16,
                        chunk: int = 65536) -> np.ndarray:
    """Distance from each point (N, 3) to a triangle mesh (`nearest_triangles`' distances)."""
    return nearest_triangles(points, vertices, faces, k, chunk)[0]


@dataclass(frozen=True)
class PlaneFlatness:
    """How flat a predicted surface is on the ground truth's planes.

    Attributes:
        sigma_mm: the robust spread of the predicted samples about each plane: 1.4826 times the
            median absolute deviation from each plane's median offset (a surface shifted as a
            whole is not uneven; the factor makes it the standard deviation of Gaussian noise),
            pooled over the planes. Outliers within the inlier distance barely move it.
        rms_mm: the root mean square about each plane's mean offset, pooled: the same with its
            tails (noisy patches, surfaces a few cm off) counted in full.
        n_points: samples that count.
        n_planes: planes with at least `min_points` of them.
    """

    sigma_mm: float
    rms_mm: float
    n_points: int
    n_planes: int


def plane_flatness(points: np.ndarray, nearest_face: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray,
                   plane_faces: np.ndarray, inlier_m: float = 0.03, min_points: int = 100,
                   axis_tol: float = 1e-3) -> PlaneFlatness:
    """The spread of predicted surface samples about the axis-aligned ground-truth planes they
    lie on (the generated rooms' walls and floors).

    A sample counts when its nearest ground-truth triangle (`nearest_face`) is one of
    `plane_faces` whose normal is within `axis_tol` (1 - |n_axis|) of a coordinate axis, and it
    lies within `inlier_m` of that triangle's plane (farther samples are precision errors, not
    unevenness). Triangles are grouped into planes by axis and coordinate (to 1 mm), so a wall's
    triangles form one plane.

    Args:
        points: (N, 3) predicted surface samples.
        nearest_face: (N,) their nearest ground-truth triangles (`nearest_triangles`; -1: none).
        gt_vertices, gt_faces: (V, 3), (F, 3) the ground-truth mesh.
        plane_faces: (F,) bool, the triangles of planar parts (e.g. walls and floors).

    Returns:
        The pooled spreads in mm (nan when no plane has `min_points` samples).
    """
    if points.shape[0] != nearest_face.shape[0] or plane_faces.shape[0] != gt_faces.shape[0]:
        raise ValueError(f"{points.shape[0]} samples with {nearest_face.shape[0]} nearest faces, "
                         f"{gt_faces.shape[0]} faces with {plane_faces.shape[0]} flags")
    none = PlaneFlatness(float("nan"), float("nan"), 0, 0)
    tri = gt_vertices[gt_faces].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    axis = np.abs(normal).argmax(axis=1)
    on_axis = plane_faces & (np.abs(normal).max(axis=1) > 1.0 - axis_tol)
    coord = tri[np.arange(len(tri)), :, axis].mean(axis=1)
    ok = nearest_face >= 0
    f = np.where(ok, nearest_face, 0)
    ok &= on_axis[f]
    offset = points[np.arange(len(points)), axis[f]] - coord[f]
    ok &= np.abs(offset) < inlier_m
    if not ok.any():
        return none
    key = axis[f[ok]] * (1 << 40) + np.round(coord[f[ok]] * 1000.0).astype(np.int64)
    _, plane_of, counts = np.unique(key, return_inverse=True, return_counts=True)
    big = counts >= min_points
    if not big.any():
        return none
    keep = big[plane_of]
    off, plane_of = offset[ok][keep], plane_of[keep]
    order = np.argsort(plane_of, kind="stable")  # each plane's offsets together, for its median
    bounds = np.r_[0, np.cumsum(np.bincount(plane_of, minlength=len(counts)))]
    median = np.zeros(len(counts))
    for p in np.flatnonzero(big):
        median[p] = np.median(off[order[bounds[p]:bounds[p + 1]]])
    mean = np.bincount(plane_of, weights=off, minlength=len(counts)) / np.maximum(counts, 1)
    sigma = 1.4826 * float(np.median(np.abs(off - median[plane_of])))
    rms = float(np.sqrt(np.mean((off - mean[plane_of]) ** 2)))
    return PlaneFlatness(1000.0 * sigma, 1000.0 * rms, int(keep.sum()), int(big.sum()))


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


def geometry_scores(d_pred: np.ndarray, d_gt: np.ndarray, taus_m: tuple[float, ...] = DEFAULT_TAUS_M) -> GeometryScores:
    """Tanks-and-Temples style precision / recall / F at each tau.

    Args:
        d_pred: (N,) distances of predicted surface samples to the ground-truth surface.
        d_gt: (M,) distances of ground-truth surface samples to the predicted surface.
    """
    if len(d_pred) == 0 or len(d_gt) == 0:
        z = tuple(0.0 for _ in taus_m)
        return GeometryScores(tuple(taus_m), z, z, z, float("inf"), float("inf"), 0.0)
    prec, rec, f = [], [], []
    for tau in taus_m:
        p = 100.0 * float(np.mean(d_pred < tau))
        r = 100.0 * float(np.mean(d_gt < tau))
        prec.append(p)
        rec.append(r)
        f.append(2 * p * r / (p + r) if p + r > 0 else 0.0)
    return GeometryScores(tuple(taus_m), tuple(prec), tuple(rec), tuple(f), float(d_pred.mean()),
                          float(d_gt.mean()), float(np.mean(d_gt < 0.05)))


def thin_recall(pred_vertices: np.ndarray, pred_faces: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray,
                gt_thin: np.ndarray, tau_m: float = 0.01, n_samples: int = 200000, seed: int = 0) -> float:
    """Recall (percent) at `tau_m` restricted to ground-truth surface samples on thin parts
    (`gt_thin`: (V,) bool per ground-truth vertex; a face is thin when all its vertices are)."""
    gt_pts, face = sample_surface(gt_vertices, gt_faces, n_samples, seed)
    thin = gt_thin[gt_faces[face]].all(axis=1)
    if not thin.any():
        return float("nan")
    d = point_mesh_distance(gt_pts[thin], pred_vertices, pred_faces)
    return 100.0 * float(np.mean(d < tau_m))


@dataclass(frozen=True)
class MeshDistances:
    """Surface samples of both meshes and their distances to the other mesh (metres)."""

    pred_points: np.ndarray
    pred_faces: np.ndarray  # (N,) the predicted triangle of each sample (-1 for point sets)
    d_pred: np.ndarray
    gt_points: np.ndarray
    d_gt: np.ndarray
    pred_gt_faces: np.ndarray | None = None  # (N,) the ground-truth triangle nearest each predicted sample


def mesh_distances(pred_vertices: np.ndarray, pred_faces: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray,
                   n_samples: int = 200000, seed: int = 0, gt_points: np.ndarray | None = None) -> MeshDistances:
    """Uniform surface samples of each mesh (the predicted one may be a point set without
    faces), measured to the other's surface. `gt_points` (M, 3): ground-truth samples drawn once
    by the caller (e.g. to mask or label them), instead of drawing `n_samples` here."""
    gt_pts = sample_surface(gt_vertices, gt_faces, n_samples, seed)[0] if gt_points is None else gt_points
    if pred_faces.shape[0]:
        pred_pts, pred_face = sample_surface(pred_vertices, pred_faces, n_samples, seed + 1)
    else:
        pred_pts, pred_face = pred_vertices.astype(np.float64), np.full(len(pred_vertices), -1)
    if len(pred_pts) == 0:
        return MeshDistances(pred_pts, pred_face, np.zeros(0), gt_pts, np.full(len(gt_pts), np.inf),
                             np.zeros(0, np.int64))
    d_pred, nearest = nearest_triangles(pred_pts, gt_vertices, gt_faces)
    return MeshDistances(pred_pts, pred_face, d_pred, gt_pts, point_mesh_distance(gt_pts, pred_vertices, pred_faces),
                         nearest)


def mesh_scores(pred_vertices: np.ndarray, pred_faces: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray,
                n_samples: int = 200000, taus_m: tuple[float, ...] = DEFAULT_TAUS_M, seed: int = 0) -> GeometryScores:
    """F-score of a predicted mesh (or point set, without faces) against a ground-truth mesh."""
    d = mesh_distances(pred_vertices, pred_faces, gt_vertices, gt_faces, n_samples, seed)
    if len(d.d_pred) == 0:
        return geometry_scores(np.zeros(0), np.zeros(0), taus_m)
    return geometry_scores(d.d_pred, d.d_gt, taus_m)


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
