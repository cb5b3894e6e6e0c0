"""Reading labelled meshes (ours and ground truth) for evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jointfusion_ros.core.export import triangulate_polygons
from jointfusion_ros.core.meshing import Mesh


class MeshFileError(ValueError):
    """A mesh file that cannot be read."""


def read_labelled_ply(path: str | Path) -> Mesh:
    """A PLY mesh or point set (`points.ply`: vertices only) with optional per-vertex colour,
    `label` and `confidence` properties. Polygon faces are split into triangles (fans).

    Raises:
        MeshFileError: missing or unreadable file, no x/y/z, non-finite vertices, bad face indices.
    """
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"mesh file not found: {path}")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        names = v.data.dtype.names or ()
        xyz = np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], 1).astype(np.float32)
    except (PlyParseError, ValueError, KeyError, OSError, EOFError, IndexError) as exc:
        raise MeshFileError(f"{path}: not a readable PLY mesh with vertex x, y, z "
                            f"({exc.__class__.__name__}: {exc})") from None
    n = len(xyz)
    bad = ~np.isfinite(xyz).all(1)
    if bad.any():
        raise MeshFileError(f"{path}: {int(bad.sum())} of {n} vertices are not finite (NaN or inf)")
    faces = np.zeros((0, 3), np.int32)
    if "face" in ply and len(ply["face"].data):
        try:
            raw = ply["face"]["vertex_indices"]
        except (KeyError, ValueError):
            raise MeshFileError(f"{path}: faces without vertex_indices") from None
        try:
            faces = triangulate_polygons([np.asarray(f) for f in raw], n)[0].astype(np.int32)
        except ValueError as exc:
            raise MeshFileError(f"{path}: {exc}") from None
    labels = np.asarray(v["label"], np.int64) if "label" in names else np.zeros(n, np.int64)
    conf = np.asarray(v["confidence"], np.float32) if "confidence" in names else np.zeros(n, np.float32)
    colors = np.zeros((n, 3), np.uint8)
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([np.asarray(v[c]) for c in ("red", "green", "blue")], 1).astype(np.uint8)
    return Mesh(xyz, faces, colors, labels, conf)
