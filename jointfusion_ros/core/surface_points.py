"""The map's surface points (the `~/points` cloud): the welded chunk meshes' vertices, kept per
chunk between calls, so that a call costs in proportion to the chunks changed since the last one
and to the chunk borders, not to the whole map.

Welding (`Mesh.welded`) merges vertices that round to the same position. Two chunks produce the
same vertex only on the plane they share (both compute the grid edges lying in it, from the same
voxels, to the same bits), and two vertices of one chunk come that close only near a voxel corner
(an edge crossing at one end meets the crossings of the edges from that corner). So a vertex more
than `MARGIN_VOX` inside its chunk's box and more than `MARGIN_VOX` from every voxel corner has
no partner: it is a point of the cloud as it is. Only the rest (a few percent of the vertices)
are welded across the map on each call, as `Mesh.welded` would weld them, in the same order
(chunks by key, vertices in mesh order), so that each merged point keeps the same copy's
attributes. The cloud holds the same points as `points_of(weld_chunks(chunks, voxel_size_m))`;
only their order differs.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from jointfusion_ros.core.meshing import ChunkKey, Mesh

# a vertex closer than this (voxels) to its chunk's boundary or to a voxel corner may have a partner;
# 10x the welding quantum (1e-3 voxels), and well above float32's rounding of world positions
MARGIN_VOX = 0.01
WELD_QUANTUM_VOX = 1e-3  # as `weld_chunks`


@dataclass(frozen=True)
class _ChunkPoints:
    mesh: Mesh  # the chunk mesh the split was made from (identity marks a cache hit)
    alone: Mesh  # vertices without a possible partner: points as they are
    border: Mesh  # the others, welded across chunks on each call


def _points(mesh: Mesh, rows: np.ndarray) -> Mesh:
    return Mesh(mesh.vertices[rows], np.zeros((0, 3), np.int32), mesh.colors[rows], mesh.labels[rows],
                mesh.confidence[rows])


def split_chunk_vertices(key: ChunkKey, mesh: Mesh, chunk_voxels: int, voxel_size_m: float) -> tuple[Mesh, Mesh]:
    """A chunk mesh's vertices as (alone, border) point sets (see the module docstring).

    Args:
        key: the chunk's key; its box spans voxels `key * chunk_voxels` to `(key + 1) * chunk_voxels`.
        mesh: the chunk's mesh, vertices (V, 3) in metres.
    """
    local = mesh.vertices.astype(np.float64) / voxel_size_m - np.asarray(key, np.float64) * chunk_voxels
    near_border = ((local < MARGIN_VOX) | (local > chunk_voxels - MARGIN_VOX)).any(axis=1)
    near_corner = (np.abs(local - np.round(local)) < MARGIN_VOX).all(axis=1)
    border = near_border | near_corner
    return _points(mesh, np.flatnonzero(~border)), _points(mesh, np.flatnonzero(border))


class SurfacePoints:
    """The surface points of a map's chunk meshes, with each chunk's split kept between calls.

    Args:
        chunk_voxels: voxels per chunk edge (`ChunkMesher.chunk_voxels`).
        voxel_size_m: the map's voxel size.
    """

    def __init__(self, chunk_voxels: int, voxel_size_m: float) -> None:
        self.chunk_voxels = chunk_voxels
        self.voxel_size_m = voxel_size_m
        self._chunks: dict[ChunkKey, _ChunkPoints] = {}
        self._records: dict[ChunkKey, np.ndarray] = {}  # `records`' encoded alone points per chunk
        self._codec: Hashable = None
        self.splits = 0  # chunks split so far (the cache's misses)

    def _update(self, chunks: dict[ChunkKey, Mesh]) -> list[ChunkKey]:
        """Split the chunks new or changed since the last call; the keys in order."""
        kept: dict[ChunkKey, _ChunkPoints] = {}
        for key, mesh in chunks.items():
            cached = self._chunks.get(key)
            if cached is None or cached.mesh is not mesh:
                cached = _ChunkPoints(mesh, *split_chunk_vertices(key, mesh, self.chunk_voxels, self.voxel_size_m))
                self.splits += 1
                self._records.pop(key, None)
            kept[key] = cached
        self._chunks = kept  # chunks gone from the map leave the cache
        return sorted(kept)

    def _border(self, order: list[ChunkKey]) -> Mesh:
        return Mesh.concatenate([self._chunks[k].border for k in order]).welded(WELD_QUANTUM_VOX * self.voxel_size_m)

    def of(self, chunks: dict[ChunkKey, Mesh]) -> Mesh:
        """The points of these chunk meshes (a snapshot of `MeshLayer.chunks()`), welded."""
        order = self._update(chunks)
        return Mesh.concatenate([*(self._chunks[k].alone for k in order), self._border(order)])

    def records(self, chunks: dict[ChunkKey, Mesh], to_records: Callable[[Mesh], np.ndarray],
                codec: Hashable) -> list[np.ndarray]:
        """`to_records(self.of(chunks))` in parts (their concatenation is it, row for row), with
        each chunk's records of its points without a partner kept between calls: only the
        changed chunks and the welded border are encoded again. The parts are not concatenated
        here: a message's bytes are written from them in one copy (`cdr.pointcloud2_cdr`).

        Args:
            to_records: points -> (N,) records, row by row (a message's wire layout).
            codec: what `to_records` depends on (a map origin, say); another one drops the kept
                records.
        """
        if codec != self._codec:
            self._records, self._codec = {}, codec
        order = self._update(chunks)
        parts = []
        for key in order:
            rec = self._records.get(key)
            if rec is None:
                rec = self._records[key] = to_records(self._chunks[key].alone)
            parts.append(rec)
        parts.append(to_records(self._border(order)))
        return parts

    def clear(self) -> None:
        self._chunks, self._records = {}, {}
