"""Datasets' ground-truth meshes as labelled meshes in our label map (`jointfusion convert-gt`).

- ScanNet `<scan>_vh_clean_2.labels.ply`: a vertex `label` (nyu40 id, any integer type), mapped by
  `config/labels/remap/nyu40_to_<map>.yaml`.
- Replica `habitat/mesh_semantic.ply` + `info_semantic.json`: quads with a per-face `object_id`
  (int32 or uint16); `id_to_label[object_id]` is the Replica class (negative: unlabelled), mapped by
  `config/labels/remap/replica_to_<map>.yaml`. Quads `[a, b, c, d]` become `[a, b, c]` and
  `[a, c, d]`. Labels live on faces: a vertex shared by faces of different labels is split, so every
  face's three vertices carry its label and `eval` (which samples points on faces and takes each
  face's label) scores per-face labels exactly.

Culling (`cull_to_views`) drops faces whose three vertices no camera sees (inside the image, in front of
the camera; no occlusion test), as NICE-SLAM's `cull_mesh.py` does, so recall is not charged for
geometry no frame observed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import yaml

from jointfusion_ros.core.export import triangulate_polygons
from jointfusion_ros.core.labels import LabelMap
from jointfusion_ros.core.meshing import Mesh
from jointfusion_ros.data.datasets.sequence import DatasetError


def load_remap(source: str, label_map: LabelMap, target_name: str, config_dir: Path) -> np.ndarray:
    """The lookup (max source id + 1,) int64 from a dataset's class ids into `label_map`.

    Reads `config_dir/labels/remap/<source>_to_<target_name>.yaml`; a row's target is a class name of
    the label map (or null: 0).
    """
    path = config_dir / "labels" / "remap" / f"{source}_to_{target_name}.yaml"
    if not path.is_file():
        raise DatasetError(f"no class table {path.name} for label map {target_name!r} (tables: "
                           + ", ".join(sorted(p.name for p in path.parent.glob("*.yaml"))) + ")")
    data = yaml.safe_load(path.read_text())
    by_name = {n: i for i, n in zip(label_map.ids, label_map.names)}
    rows = data.get("map") if isinstance(data, dict) else None
    if not rows:
        raise DatasetError(f"{path}: no 'map' rows")
    lookup = np.zeros(max(int(r[0]) for r in rows) + 1, np.int64)
    for src, _name, dst in rows:
        if dst is None:
            continue
        if dst not in by_name:
            raise DatasetError(f"{path}: target class {dst!r} is not in label map {target_name!r}")
        lookup[int(src)] = by_name[dst]
    return lookup


def _read_ply(path: Path):  # noqa: ANN202 - plyfile.PlyData
    from plyfile import PlyData, PlyParseError

    if not path.is_file():
        raise DatasetError(f"mesh file not found: {path}")
    try:
        return PlyData.read(str(path))
    except (PlyParseError, ValueError, OSError, EOFError, IndexError) as exc:
        raise DatasetError(f"{path}: not a readable PLY file ({exc.__class__.__name__}: {exc})") from None


def _vertices_faces(ply, path: Path) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:  # noqa: ANN001
    """(V, 3) float64 positions, faces as index arrays grouped by size, and the face order."""
    try:
        v = ply["vertex"]
        xyz = np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], 1).astype(np.float64)
        raw = ply["face"]["vertex_indices"]
    except (KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: needs vertex x, y, z and face vertex_indices ({exc})") from None
    if not np.isfinite(xyz).all():
        raise DatasetError(f"{path}: {int((~np.isfinite(xyz)).any(1).sum())} vertices are not finite")
    faces = [np.asarray(f, np.int64) for f in raw]
    return xyz, faces, np.arange(len(faces))


def triangulate(faces: list[np.ndarray], n_vertices: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """`triangulate_polygons`, with a one-line error naming the file."""
    try:
        return triangulate_polygons(faces, n_vertices)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None


def split_by_face_label(vertices: np.ndarray, triangles: np.ndarray, face_labels: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Duplicate vertices shared by faces of different labels.

    Returns:
        (V', 3) vertices, (T, 3) triangles, (V',) vertex labels with every triangle's vertices
        carrying that triangle's label.
    """
    pairs = np.stack([triangles.reshape(-1), np.repeat(face_labels, 3)], 1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return vertices[unique[:, 0]], inverse.reshape(-1, 3), unique[:, 1]


def labelled_mesh(vertices: np.ndarray, triangles: np.ndarray, vertex_labels: np.ndarray, label_map: LabelMap
                  ) -> Mesh:
    palette = label_map.palette()
    labels = np.asarray(vertex_labels, np.int64)
    return Mesh(vertices.astype(np.float32), triangles.astype(np.int32), palette[np.clip(labels, 0, len(palette) - 1)],
                labels, np.zeros(len(labels), np.float32))


def scannet_gt(labels_ply: str | Path, label_map: LabelMap, nyu40_lookup: np.ndarray) -> tuple[Mesh, dict]:
    """ScanNet's `_vh_clean_2.labels.ply` -> a mesh with vertex labels in the label map."""
    path = Path(labels_ply)
    ply = _read_ply(path)
    xyz, faces, _ = _vertices_faces(ply, path)
    names = ply["vertex"].data.dtype.names
    if "label" not in names:
        raise DatasetError(f"{path}: no vertex 'label' property (is it the _vh_clean_2.labels.ply file?)")
    raw = np.asarray(ply["vertex"]["label"])
    if raw.dtype.kind not in "iu":
        raise DatasetError(f"{path}: vertex 'label' is {raw.dtype}, expected an integer type")
    raw = raw.astype(np.int64)
    ok = (raw >= 0) & (raw < len(nyu40_lookup))
    labels = np.where(ok, nyu40_lookup[np.clip(raw, 0, len(nyu40_lookup) - 1)], 0)
    tri, _ = triangulate(faces, len(xyz), path)
    stats = {"vertices": len(xyz), "triangles": len(tri), "unknown_label_vertices": int((~ok).sum()),
             "labelled_vertices": int((labels > 0).sum())}
    return labelled_mesh(xyz, tri, labels, label_map), stats


def replica_gt(mesh_semantic: str | Path, info_semantic: str | Path, label_map: LabelMap,
               replica_lookup: np.ndarray) -> tuple[Mesh, dict]:
    """Replica's `mesh_semantic.ply` and `info_semantic.json` -> a mesh with per-face labels."""
    path, info_path = Path(mesh_semantic), Path(info_semantic)
    ply = _read_ply(path)
    xyz, faces, _ = _vertices_faces(ply, path)
    if "object_id" not in ply["face"].data.dtype.names:
        raise DatasetError(f"{path}: no face 'object_id' property (is it habitat/mesh_semantic.ply?)")
    object_id = np.asarray(ply["face"]["object_id"])
    if object_id.dtype.kind not in "iu":
        raise DatasetError(f"{path}: face 'object_id' is {object_id.dtype}, expected int or ushort")
    try:
        info = json.loads(info_path.read_text())
        id_to_label = np.asarray(info["id_to_label"], np.int64)
    except FileNotFoundError:
        raise DatasetError(f"info file not found: {info_path}") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{info_path}: not an info_semantic.json with an id_to_label list "
                           f"({exc.__class__.__name__}: {exc})") from None
    oid = object_id.astype(np.int64)
    known = (oid >= 0) & (oid < len(id_to_label))
    cls = np.where(known, id_to_label[np.clip(oid, 0, max(len(id_to_label) - 1, 0))], -1) if len(id_to_label) \
        else np.full(len(oid), -1)
    in_table = (cls >= 0) & (cls < len(replica_lookup))
    face_label = np.where(in_table, replica_lookup[np.clip(cls, 0, len(replica_lookup) - 1)], 0)
    tri, src = triangulate(faces, len(xyz), path)
    v, t, vl = split_by_face_label(xyz, tri, face_label[src])
    stats = {"vertices": len(v), "triangles": len(t), "source_faces": len(faces),
             "unlabelled_faces": int((cls < 0).sum()), "unknown_object_faces": int((~known).sum()),
             "labelled_triangles": int((face_label[src] > 0).sum())}
    return labelled_mesh(v, t, vl, label_map), stats


def cull_to_views(mesh: Mesh, views: Iterable[tuple[np.ndarray, np.ndarray, int, int]]) -> tuple[Mesh, int]:
    """Drop the faces whose three vertices lie outside every view's image.

    Args:
        views: (K (3, 3), T_W_C (4, 4), width, height) per camera.

    Returns:
        (the culled mesh with unused vertices removed, number of faces removed).
    """
    seen = np.zeros(len(mesh.vertices), bool)
    p_w = mesh.vertices.astype(np.float64)
    for K, T_W_C, w, h in views:
        T_C_W = np.linalg.inv(T_W_C)
        p = p_w @ T_C_W[:3, :3].T + T_C_W[:3, 3]
        z = p[:, 2]
        front = z > 1e-6
        u = np.where(front, K[0, 0] * p[:, 0] / np.where(front, z, 1) + K[0, 2], -1)
        v = np.where(front, K[1, 1] * p[:, 1] / np.where(front, z, 1) + K[1, 2], -1)
        seen |= front & (u > 0) & (u < w) & (v > 0) & (v < h)
    keep = seen[mesh.faces].any(1)
    faces = mesh.faces[keep]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    culled = Mesh(mesh.vertices[used], remap[faces].astype(np.int32), mesh.colors[used], mesh.labels[used],
                  mesh.confidence[used])
    return culled, int((~keep).sum())
