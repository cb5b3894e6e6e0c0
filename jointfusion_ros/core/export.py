"""Binary PLY export of meshes and point sets (DESIGN.md §4.2), and atomic file writes.

Written with numpy structured arrays: the exact property layout the contract fixes
(`x y z` float32, `red green blue` uchar, `label` ushort, `confidence` float32, faces as uchar
count + int32 indices) is a few lines here, and trimesh / Open3D read it back.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from jointfusion_ros.core.meshing import Mesh

_VERTEX_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("label", "<u2"),
        ("confidence", "<f4"),
    ]
)
_FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename (never a partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def ply_bytes(mesh: Mesh, with_faces: bool = True) -> bytes:
    """The binary little-endian PLY encoding of a mesh (or of its vertices alone)."""
    vertex = np.empty(mesh.n_vertices, dtype=_VERTEX_DTYPE)
    vertex["x"], vertex["y"], vertex["z"] = mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.vertices[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = mesh.colors[:, 0], mesh.colors[:, 1], mesh.colors[:, 2]
    vertex["label"] = np.clip(mesh.labels, 0, 65535)
    vertex["confidence"] = mesh.confidence
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment jointfusion_ros map, world frame, metres",
        f"element vertex {mesh.n_vertices}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property ushort label",
        "property float confidence",
    ]
    body = [vertex.tobytes()]
    if with_faces:
        face = np.empty(mesh.n_faces, dtype=_FACE_DTYPE)
        face["n"] = 3
        face["v"] = mesh.faces
        header += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices"]
        body.append(face.tobytes())
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + b"".join(body)


def write_ply(path: str | Path, mesh: Mesh, with_faces: bool = True) -> None:
    """Write `mesh.ply` (with faces) or `points.ply` (vertices only), atomically."""
    atomic_write_bytes(path, ply_bytes(mesh, with_faces))
