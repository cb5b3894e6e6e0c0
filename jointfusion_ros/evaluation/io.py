"""Reading labelled meshes (ours and ground truth) for evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from jointfusion_ros.core.meshing import Mesh


class MeshFileError(ValueError):
    """A mesh file that cannot be read."""


def read_labelled_ply(path: str | Path) -> Mesh:
    """A PLY mesh (or point set) with optional per-vertex `label` and `confidence` properties."""
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types on bad files
        raise MeshFileError(f"{path}: not a readable PLY mesh ({exc.__class__.__name__}: {exc})") from None
    vertices = np.asarray(loaded.vertices, dtype=np.float32)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int32).reshape(-1, 3)
    raw = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = raw.dtype.names if raw is not None and raw.dtype.names else ()
    n = len(vertices)
    labels = np.asarray(raw["label"], np.int64) if "label" in names else np.zeros(n, np.int64)
    conf = np.asarray(raw["confidence"], np.float32) if "confidence" in names else np.zeros(n, np.float32)
    colors = np.zeros((n, 3), np.uint8)
    vc = getattr(getattr(loaded, "visual", None), "vertex_colors", None)
    if vc is not None and len(vc) == n:
        colors = np.asarray(vc)[:, :3].astype(np.uint8)
    return Mesh(vertices, faces, colors, labels, conf)
