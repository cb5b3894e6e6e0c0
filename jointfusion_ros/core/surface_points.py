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

from dataclasses import dataclass

import numpy as np

from jointfusion_ros.core.meshing import WELD_QUANTUM_VOX, ChunkKey, Mesh

# a vertex closer than this (voxels) to its chunk's boundary or to a voxel corner may have a partner;
# 10x the welding quantum (WELD_QUANTUM_VOX), and well above float32's rounding of world positions
MARGIN_VOX = 0.01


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
        self.splits = 0  # chunks split so far (the cache's misses)

    def of(self, chunks: dict[ChunkKey, Mesh]) -> Mesh:
        """The points of these chunk meshes (a snapshot of `MeshLayer.chunks()`), welded."""
        kept: dict[ChunkKey, _ChunkPoints] = {}
        for key, mesh in chunks.items():
            cached = self._chunks.get(key)
            if cached is None or cached.mesh is not mesh:
                cached = _ChunkPoints(mesh, *split_chunk_vertices(key, mesh, self.chunk_voxels, self.voxel_size_m))
                self.splits += 1
            kept[key] = cached
        self._chunks = kept  # chunks gone from the map leave the cache
        order = sorted(kept)
        border = Mesh.concatenate([kept[k].border for k in order]).welded(WELD_QUANTUM_VOX * self.voxel_size_m)
        return Mesh.concatenate([*(kept[k].alone for k in order), border])

    def clear(self) -> None:
        self._chunks = {}
