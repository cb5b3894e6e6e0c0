"""Marching cubes over the block map, chunk by chunk, without cracks at seams.

A mesh chunk spans `chunk_blocks**3` blocks and owns the cubes whose lowest corner lies in it;
it reads one extra voxel layer from its +x/+y/+z neighbours, so neighbouring chunks compute the
same seam vertices and the welded mesh is watertight where the map is observed. A cube is meshed
only where all 8 corners are observed with weight >= the outlier threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from skimage.measure import marching_cubes

from jointfusion_ros.core.block_map import BlockMap, pack_block_keys, unpack_block_keys
from jointfusion_ros.core.config import MeshConfig
from jointfusion_ros.core.labels import LabelMap

if TYPE_CHECKING:
    from jointfusion_ros.core.classic_layer import ClassicLayer

ChunkKey = tuple[int, int, int]
_CHUNK_BATCH = 64
# chunk meshes are welded at this fraction of a voxel (`Mapper.extract_mesh`, `SurfacePoints`): the
# copies two chunks compute of a vertex on their shared plane have the same bits
WELD_QUANTUM_VOX = 1e-3


@dataclass
class Mesh:
    """A triangle mesh in the world frame.

    Attributes:
        vertices: (V, 3) float32 metres.
        faces: (F, 3) int32 vertex indices.
        colors: (V, 3) uint8 RGB.
        labels: (V,) int64 class ids.
        confidence: (V,) float32 label confidence.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray

    @staticmethod
    def empty() -> "Mesh":
        return Mesh(
            np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.int32),
            np.zeros((0, 3), np.uint8),
            np.zeros(0, np.int64),
            np.zeros(0, np.float32),
        )

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @staticmethod
    def concatenate(meshes: list["Mesh"]) -> "Mesh":
        """Stack meshes (no welding)."""
        meshes = [m for m in meshes if m.n_vertices]
        if not meshes:
            return Mesh.empty()
        offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int32),
            np.concatenate([m.colors for m in meshes]),
            np.concatenate([m.labels for m in meshes]),
            np.concatenate([m.confidence for m in meshes]),
        )

    def welded(self, quantum_m: float) -> "Mesh":
        """Merge vertices closer than `quantum_m` (same rounded position); drop degenerate faces."""
        if self.n_vertices == 0:
            return self
        q = np.round(self.vertices.astype(np.float64) / quantum_m).astype(np.int64)
        lo = q.min(axis=0)
        span = q.max(axis=0) - lo + 1
        if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
            # one int64 key per position (ordered as the rows): a 1-D unique, 3x faster than rows
            q -= lo
            key = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
            _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        else:
            _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
        faces = inverse.reshape(-1)[self.faces]
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        return Mesh(
            self.vertices[first],
            faces[keep].astype(np.int32),
            self.colors[first],
            self.labels[first],
            self.confidence[first],
        )


@dataclass(frozen=True)
class _ChunkVolume:
    """Dense (C+1)**3 voxel arrays of one chunk (index [x, y, z])."""

    origin_vox: np.ndarray
    values: np.ndarray
    valid: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    colors: np.ndarray


# the volume of a chunk without a surface (no observed voxel on one side of zero): one unobserved
# voxel, which meshes to nothing
_NO_SURFACE = _ChunkVolume(np.zeros(3, np.int64), np.ones((1, 1, 1), np.float32), np.zeros((1, 1, 1), bool),
                           np.zeros((1, 1, 1), np.int16), np.zeros((1, 1, 1), np.float16),
                           np.zeros((1, 1, 1, 3), np.uint8))


def majority_vote(labels: np.ndarray, valid: np.ndarray, radius: int) -> np.ndarray:
    """Each valid voxel takes the most frequent label (> 0) among the valid voxels of its
    (2 radius + 1)^3 neighbourhood inside the volume; ties keep the voxel's own label when it is
    among them, else the smaller id. A vote over labels, unlike a median over class ids (which
    can invent a class that lies between two others numerically).

    Args:
        labels: (X, Y, Z) int class ids; valid: (X, Y, Z) bool.
    """
    n_cls = int(labels.max()) + 1 if labels.size else 1
    shape = labels.shape
    n = labels.size
    voter = valid & (labels > 0)
    lab_p = np.pad(np.where(voter, labels, 0), radius)
    vot_p = np.pad(voter, radius)
    counts = np.zeros(n_cls * n, np.int32)
    cells = np.arange(n)
    r = range(2 * radius + 1)
    for dx in r:
        for dy in r:
            for dz in r:
                lab = lab_p[dx:dx + shape[0], dy:dy + shape[1], dz:dz + shape[2]].reshape(-1)
                vot = vot_p[dx:dx + shape[0], dy:dy + shape[1], dz:dz + shape[2]].reshape(-1)
                counts += np.bincount(lab[vot] * n + cells[vot], minlength=n_cls * n).astype(np.int32)
    counts = counts.reshape(n_cls, n)
    counts[0] = 0
    own = labels.reshape(-1)
    best = counts.argmax(axis=0)  # smallest id among the maxima
    top = counts[best, cells]
    keep_own = (own > 0) & (counts[np.clip(own, 0, n_cls - 1), cells] == top)
    voted = np.where(keep_own, own, best)
    out = np.where(valid.reshape(-1) & (top > 0), voted, own)
    return out.reshape(shape).astype(labels.dtype)


class ChunkMesher:
    """Meshes chunks of a `BlockMap` (blended with a `ClassicLayer`'s values and weights where
    `classic` is given)."""

    def __init__(self, block_map: BlockMap, config: MeshConfig, label_map: LabelMap,
                 classic: ClassicLayer | None = None) -> None:
        self.map = block_map
        self.classic = classic
        self.config = config
        self.label_map = label_map
        self._palette = label_map.palette()
        self._index = self._volume_index()

    @property
    def chunk_voxels(self) -> int:
        return self.config.chunk_blocks * self.map.config.block_size

    def chunks_of_blocks(self, block_coords: torch.Tensor) -> list[ChunkKey]:
        """Chunks whose meshes depend on the given (M, 3) blocks (their own and the -1 side)."""
        if block_coords.numel() == 0:
            return []
        cb = self.config.chunk_blocks
        shifts = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)],
                              dtype=torch.int64, device=block_coords.device)
        near = (block_coords[:, None, :] - shifts[None]).reshape(-1, 3)
        keys = torch.unique(pack_block_keys(torch.div(near, cb, rounding_mode="floor")))
        chunks = unpack_block_keys(keys)
        return [tuple(int(v) for v in c) for c in chunks.cpu().tolist()]

    def volumes(self, chunks: list[ChunkKey]) -> list[tuple[ChunkKey, "_ChunkVolume"]]:
        """Copies of the voxel data the chunks' meshes need (fast; the part that reads the map)."""
        out = []
        for start in range(0, len(chunks), _CHUNK_BATCH):
            batch = chunks[start : start + _CHUNK_BATCH]
            out.extend(zip(batch, self._volumes(batch)))
        return out

    def mesh_volumes(self, volumes: list[tuple[ChunkKey, "_ChunkVolume"]]) -> dict[ChunkKey, Mesh]:
        """Marching cubes over copied chunk volumes (slow; needs no access to the map)."""
        return {key: self._mesh_volume(volume) for key, volume in volumes}

    # ------------------------------------------------------------------ internals
    def _volume_index(self) -> tuple[torch.Tensor, torch.Tensor]:
        """For each voxel of a chunk's (C+1)**3 volume (x-major), the index of its block among the
        chunk's (cb+1)**3 neighbourhood and its block-local index (x-major, as the storage)."""
        b, cb = self.map.config.block_size, self.config.chunk_blocks
        n, c = cb + 1, cb * b + 1
        x = torch.arange(c, dtype=torch.int64, device=self.map.storage_device)
        gx, gy, gz = torch.meshgrid(x, x, x, indexing="ij")
        rel = ((gx // b) * n + gy // b) * n + gz // b
        local = ((gx % b) * b + gy % b) * b + gz % b
        return rel.reshape(-1), local.reshape(-1)

    def _volumes(self, chunks: list[ChunkKey]) -> list[_ChunkVolume]:
        b = self.map.config.block_size
        cb = self.config.chunk_blocks
        n = cb + 1
        c = cb * b + 1
        dev = self.map.compute_device
        chunk_t = torch.tensor(chunks, dtype=torch.int64, device=dev)
        rel = torch.tensor([[x, y, z] for x in range(n) for y in range(n) for z in range(n)],
                           dtype=torch.int64, device=dev)
        coords = (chunk_t[:, None, :] * cb + rel[None]).reshape(-1, 3)
        k = len(chunks)
        # only the voxels a chunk's volume holds: its own blocks and one layer of its neighbours
        # (a third of the 27 blocks' voxels), gathered straight into volume order; every field
        # in its stored dtype (a float32 copy of labels and colours cost more than the gather),
        # voxels of missing blocks filled in place
        rel_of, local_of = self._index

        def voxels_of(block_map: BlockMap) -> tuple[torch.Tensor, torch.Tensor]:
            """The volumes' (k, c**3) flat storage indices in `block_map` and where its block is missing."""
            slots = block_map.lookup(coords).reshape(k, n**3).to(block_map.storage_device)
            per_voxel = slots.index_select(1, rel_of)  # (k, c**3): each voxel's slot, -1 where missing
            missing_of = per_voxel < 0
            return per_voxel.clamp_min_(0).mul_(block_map.config.voxels_per_block).add_(local_of), missing_of

        flat, missing = voxels_of(self.map)

        def take_t(t: torch.Tensor, fill: float, dtype: torch.dtype | None, at: torch.Tensor,
                   gone: torch.Tensor) -> torch.Tensor:
            data = t.reshape((-1,) + tuple(t.shape[2:])).index_select(0, at.reshape(-1))
            if dtype is not None:
                data = data.to(dtype)
            return data.masked_fill_(gone.reshape((-1,) + (1,) * (data.ndim - 1)), fill)

        trunc = self.map.config.truncation_m
        values_t = take_t(self.map.values, trunc, torch.float32, flat, missing)
        weights_t = take_t(self.map.weights, 0.0, None, flat, missing)
        if self.classic is not None:  # the blend, on the learned map's blocks only
            layer = self.classic.map
            at, gone = voxels_of(layer)
            cv = take_t(layer.values, trunc, torch.float32, at, gone)
            cw = take_t(layer.weights, 0.0, None, at, gone | missing)
            values_t, weights_t = self.classic.blend_voxels(values_t, weights_t, cv, cw)
        # a voxel exactly on the surface (projective fusion of axis-aligned planes gives exact
        # zeros) counts as outside: otherwise a zero layer on a chunk face is a crossing for
        # neither chunk and the surface there is lost
        values_t[values_t == 0.0] = 1e-6 * trunc
        valid_t = ((weights_t > 0) & (weights_t >= self.config.min_weight)).reshape(k, -1)
        # a chunk without both signs among its observed voxels has no surface: the rest of its
        # fields are not gathered (most chunks of a map are free space or behind surfaces)
        vk = values_t.reshape(k, -1)
        meshable = ((vk < 0) & valid_t).any(dim=1) & ((vk > 0) & valid_t).any(dim=1)
        keep = torch.nonzero(meshable, as_tuple=True)[0]
        out: list[_ChunkVolume] = [_NO_SURFACE] * k
        if keep.numel() == 0:
            return out
        flat, missing = flat.index_select(0, keep), missing.index_select(0, keep)
        m = keep.numel()

        def take(t: torch.Tensor, fill: float) -> np.ndarray:
            data = take_t(t, fill, None, flat, missing)
            return data.cpu().numpy().reshape((m, c, c, c) + tuple(data.shape[1:]))

        values = vk.index_select(0, keep).cpu().numpy().reshape(m, c, c, c)
        valid = valid_t.index_select(0, keep).cpu().numpy().reshape(m, c, c, c)
        labels, scores, colors = take(self.map.labels, 0), take(self.map.scores, 0.0), take(self.map.colors, 0)
        for j, i in enumerate(keep.tolist()):
            out[i] = _ChunkVolume(np.asarray(chunks[i], np.int64) * cb * b, values[j], valid[j], labels[j], scores[j],
                                  colors[j])
        return out

    def _mesh_volume(self, vol: _ChunkVolume) -> Mesh:
        v = vol.valid
        cube = v[:-1, :-1, :-1] & v[1:, :-1, :-1] & v[:-1, 1:, :-1] & v[:-1, :-1, 1:]
        cube &= v[1:, 1:, :-1] & v[1:, :-1, 1:] & v[:-1, 1:, 1:] & v[1:, 1:, 1:]
        if not cube.any():
            return Mesh.empty()
        used = np.zeros_like(v)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    used[dx : dx + cube.shape[0], dy : dy + cube.shape[1], dz : dz + cube.shape[2]] |= cube
        vals_used = vol.values[used]
        if not ((vals_used < 0).any() and (vals_used > 0).any()):
            return Mesh.empty()
        # skimage evaluates the cube [i, i+1] where mask[i+1] is set (checked in the tests)
        mask = np.zeros_like(v)
        mask[1:, 1:, 1:] = cube
        try:
            verts, faces, _, _ = marching_cubes(vol.values, level=0.0, mask=mask, allow_degenerate=False)
        except RuntimeError:  # no crossing inside the masked cubes
            return Mesh.empty()
        if faces.shape[0] == 0:
            return Mesh.empty()
        # (the copies hold the stored dtypes: labels int16, scores float16, colours uint8)
        vol = _ChunkVolume(vol.origin_vox, vol.values, vol.valid, vol.labels.astype(np.int64),
                           vol.scores.astype(np.float32), vol.colors)
        if self.config.label_vote_radius > 0:
            vol = _ChunkVolume(vol.origin_vox, vol.values, vol.valid,
                               majority_vote(vol.labels, vol.valid, self.config.label_vote_radius), vol.scores,
                               vol.colors)
        by_label = self.config.color_mode == "label"
        labels, confidence, rgb = self._vertex_attributes(vol, verts, with_rgb=not by_label)
        colors = self._palette[np.clip(labels, 0, len(self._palette) - 1)] if by_label else rgb
        vs = self.map.config.voxel_size_m
        world = ((verts.astype(np.float64) + vol.origin_vox) * vs).astype(np.float32)
        return Mesh(world, faces.astype(np.int32), colors.astype(np.uint8), labels, confidence)

    def _vertex_attributes(self, vol: _ChunkVolume, verts: np.ndarray, with_rgb: bool = True
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Per vertex: majority label of the 8 surrounding voxels, its mean score, trilinear RGB
        (None without `with_rgb`: label colours need none)."""
        c = vol.values.shape[0] - 1
        base = np.clip(np.floor(verts).astype(np.int64), 0, c - 1)
        frac = np.clip(verts - base, 0.0, 1.0)
        offs = np.array([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
        idx = base[:, None, :] + offs[None]  # (V, 8, 3)
        ix, iy, iz = idx[..., 0], idx[..., 1], idx[..., 2]
        valid = vol.valid[ix, iy, iz]
        lab = vol.labels[ix, iy, iz]
        score = vol.scores[ix, iy, iz]
        voter = valid & (lab > 0)
        # how many voting corners share each corner's label: per-vertex class counts (a bincount
        # over vertex x class), read back at each corner's label
        rows = np.arange(verts.shape[0])
        n_cls = int(lab.max()) + 1 if lab.size else 1
        cell = rows[:, None] * n_cls + lab
        per_class = np.bincount(cell[voter], minlength=verts.shape[0] * n_cls)
        counts = per_class[cell].astype(np.float64)
        key = np.where(voter, counts + 0.5 * np.clip(score, 0.0, 1.0), -1.0)
        best = key.argmax(axis=1)
        labels = np.where(voter.any(axis=1), lab[rows, best], 0).astype(np.int64)
        winners = voter & (lab == labels[:, None])
        confidence = np.where(
            winners.any(axis=1), (score * winners).sum(axis=1) / np.maximum(winners.sum(axis=1), 1), 0.0
        ).astype(np.float32)
        if not with_rgb:
            return labels, confidence, None
        w_axis = np.where(offs[None].astype(bool), frac[:, None, :], 1.0 - frac[:, None, :]).prod(axis=2)
        w_axis = w_axis * valid
        rgb = (vol.colors[ix, iy, iz] * w_axis[..., None]).sum(axis=1) / np.maximum(w_axis.sum(axis=1), 1e-9)[:, None]
        return labels, confidence, np.clip(np.round(rgb), 0, 255).astype(np.uint8)
