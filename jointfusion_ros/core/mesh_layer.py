"""The mesh as a layer of the map (as nvblox keeps it): per-chunk meshes and one version counter.

A refresh is three steps, so that a caller holding a lock around the map holds it only to copy and
to install, never during marching cubes:

    job = layer.copy_dirty(block_map)   # under the lock: take the changed blocks, copy their chunks
    meshes = layer.build(job)           # no lock: marching cubes on the copies
    delta = layer.install(job, meshes)  # under the lock: the chunks that changed, the new version

Consumers (a marker publisher, a file writer) follow the mesh incrementally with
`changes_since(version)`, each with its own version. `clear()` (a map reset, a new mesh
configuration) removes every chunk; a job copied before it is discarded when it is installed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

from jointfusion_ros.core.block_map import BlockMap
from jointfusion_ros.core.meshing import ChunkKey, ChunkMesher, Mesh


@dataclass(frozen=True)
class MeshJob:
    """Chunk volumes copied for meshing outside a lock."""

    generation: int
    volumes: list
    removed: list[ChunkKey]
    seq: int  # order of the copies: a later job holds newer voxel data


@dataclass(frozen=True)
class MeshUpdate:
    """Chunks whose mesh changed after a version, and chunks that became empty or were removed."""

    updated: dict[ChunkKey, Mesh]
    removed: list[ChunkKey]


@dataclass(frozen=True)
class MeshDelta:
    """What one `install` changed, and the version it made."""

    updated: tuple[ChunkKey, ...] = ()
    removed: tuple[ChunkKey, ...] = ()
    version: int = 0


@dataclass
class MeshLayer:
    """Per-chunk meshes of a `BlockMap`, with versions for incremental consumers."""

    mesher: ChunkMesher
    _meshes: dict[ChunkKey, Mesh] = field(default_factory=dict)
    _version: int = 0
    _chunk_version: dict[ChunkKey, int] = field(default_factory=dict)  # version that installed each mesh
    _removed_version: dict[ChunkKey, int] = field(default_factory=dict)  # version that removed each chunk
    _pending_removed: list[ChunkKey] = field(default_factory=list)  # removed by clear(), not yet installed
    _generation: int = 0
    _job_seq: int = 0
    _chunk_seq: dict[ChunkKey, int] = field(default_factory=dict)  # the job whose result of a chunk is installed
    _backlog: dict[ChunkKey, None] = field(default_factory=dict)  # changed chunks not yet copied, oldest first

    @property
    def version(self) -> int:
        return self._version

    def chunks(self) -> dict[ChunkKey, Mesh]:
        """The installed mesh of every non-empty chunk (a shallow copy)."""
        return dict(self._meshes)

    @property
    def backlog(self) -> int:
        """Chunks changed but left for a later refresh by a `max_chunks` limit."""
        return len(self._backlog)

    def copy_dirty(self, block_map: BlockMap, max_chunks: int | None = None) -> MeshJob:
        """Take the map's changed and evicted blocks and copy the voxel data of their chunks.

        Args:
            max_chunks: copy at most this many chunks, those changed longest ago first; the rest
                wait in the backlog for the next refreshes (a bound on each refresh's marching
                cubes, so that meshing cannot take the cores from integration). None: all.
        """
        dirty, evicted = block_map.take_changed_blocks()
        for key in self.mesher.chunks_of_blocks(torch.cat([dirty, *evicted])):
            self._backlog.setdefault(key)  # (an ordered set: a chunk waiting keeps its place)
        if max_chunks is None or max_chunks >= len(self._backlog):
            chunks, self._backlog = list(self._backlog), {}
        else:
            chunks = list(itertools.islice(self._backlog, max(1, max_chunks)))
            for key in chunks:
                del self._backlog[key]
        removed, self._pending_removed = self._pending_removed, []
        self._job_seq += 1
        return MeshJob(self._generation, self.mesher.volumes(chunks), removed, self._job_seq)

    def build(self, job: MeshJob) -> dict[ChunkKey, Mesh]:
        """Marching cubes over the job's copies (touches neither the map nor the layer)."""
        return self.mesher.mesh_volumes(job.volumes)

    def install(self, job: MeshJob, meshes: dict[ChunkKey, Mesh]) -> MeshDelta:
        """Install a job's meshes. A job from before `clear` is dropped, and so is a chunk that a
        later job (which copied newer voxel data) has already installed: two refreshes may run at
        once and finish in either order."""
        if job.generation != self._generation or (not meshes and not job.removed):
            return MeshDelta(version=self._version)
        newer = {k for k in (*meshes, *job.removed) if self._chunk_seq.get(k, -1) > job.seq}
        meshes = {k: m for k, m in meshes.items() if k not in newer}
        self._chunk_seq.update(dict.fromkeys((*meshes, *(set(job.removed) - newer)), job.seq))
        self._version += 1
        removed = set(job.removed) - newer
        updated = []
        for key, mesh in meshes.items():
            if mesh.n_faces:
                self._meshes[key] = mesh
                self._chunk_version[key] = self._version
                removed.discard(key)
                updated.append(key)
            elif self._meshes.pop(key, None) is not None:
                removed.add(key)
        for key in removed:
            self._chunk_version.pop(key, None)
            self._removed_version[key] = self._version
        return MeshDelta(tuple(sorted(updated)), tuple(sorted(removed)), self._version)

    def changes_since(self, version: int) -> MeshUpdate:
        """Chunks installed after `version` (0: every chunk) and chunks removed after it."""
        updated = {k: self._meshes[k] for k, v in self._chunk_version.items() if v > version}
        removed = sorted(k for k, v in self._removed_version.items() if v > version and k not in self._meshes)
        return MeshUpdate(updated, removed if version > 0 else [])

    def clear(self, mesher: ChunkMesher | None = None) -> None:
        """Remove every chunk (they go out as removed with the next install) and, optionally, mesh
        with another configuration from now on. Jobs copied before are discarded."""
        if mesher is not None:
            self.mesher = mesher
        self._generation += 1
        self._backlog = {}  # (a cleared map marks every block it keeps as changed)
        self._pending_removed.extend(self._meshes)
        self._meshes = {}
        self._chunk_version = {}  # (a stale entry here made changes_since raise KeyError)
