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
_VERTEX_DTYPE_F64 = np.dtype([(name, "<f8" if name in "xyz" else dt) for name, dt in _VERTEX_DTYPE.descr])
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


def ply_bytes(mesh: Mesh, with_faces: bool = True, origin_m: np.ndarray | None = None) -> bytes:
    """The binary little-endian PLY encoding of a mesh (or of its vertices alone).

    With a map origin away from zero (`origin_m`, (3,) float64), vertices (map coordinates) are
    moved back to world coordinates and written as doubles, which keep millimetres at 1000 km.
    """
    far = origin_m is not None and bool(np.any(np.asarray(origin_m) != 0.0))
    vertex = np.empty(mesh.n_vertices, dtype=_VERTEX_DTYPE_F64 if far else _VERTEX_DTYPE)
    xyz = mesh.vertices.astype(np.float64) + np.asarray(origin_m, dtype=np.float64) if far else mesh.vertices
    vertex["x"], vertex["y"], vertex["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = mesh.colors[:, 0], mesh.colors[:, 1], mesh.colors[:, 2]
    vertex["label"] = np.clip(mesh.labels, 0, 65535)
    vertex["confidence"] = mesh.confidence
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment jointfusion_ros map, world frame, metres",
        f"element vertex {mesh.n_vertices}",
        *(f"property {'double' if far else 'float'} {axis}" for axis in "xyz"),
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


def write_ply(path: str | Path, mesh: Mesh, with_faces: bool = True, origin_m: np.ndarray | None = None) -> None:
    """Write `mesh.ply` (with faces) or `points.ply` (vertices only), atomically (see `ply_bytes`)."""
    atomic_write_bytes(path, ply_bytes(mesh, with_faces, origin_m))


def triangulate_polygons(faces: list[np.ndarray], n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """A PLY file's polygon faces as (T, 3) int64 triangles (fans: a quad [a, b, c, d] gives
    [a, b, c] and [a, c, d]), in face order, and the (T,) index of each triangle's face.

    Raises:
        ValueError: an index outside the `n_vertices` vertices.
    """
    lengths = np.fromiter((len(f) for f in faces), np.int64, len(faces))
    tris, src = [], []
    for n in np.unique(lengths):
        if n < 3:
            continue
        ks = np.nonzero(lengths == n)[0]
        block = np.stack([faces[k] for k in ks]).astype(np.int64)  # (F_n, n)
        for j in range(1, n - 1):
            tris.append(block[:, [0, j, j + 1]])
            src.append(ks)
    if not tris:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    order = np.argsort(np.concatenate(src), kind="stable")
    triangles, source = np.concatenate(tris)[order], np.concatenate(src)[order]
    if triangles.min() < 0 or triangles.max() >= n_vertices:
        raise ValueError(f"face indices outside the {n_vertices} vertices")
    return triangles, source
