"""The per-frame mapper: the step API shared by the ROS node and the offline commands."""

from __future__ import annotations

import dataclasses
import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from jointfusion_ros.core.block_map import BlockMap, pack_block_keys
from jointfusion_ros.core.config import MapperConfig, MeshConfig
from jointfusion_ros.core.export import atomic_write_bytes
from jointfusion_ros.core.frame import Frame, IntegrationResult
from jointfusion_ros.core.fusion import ClassicFusion, Fusion
from jointfusion_ros.core.integrator import Integrator
from jointfusion_ros.core.labels import LabelMap
from jointfusion_ros.core.meshing import ChunkKey, ChunkMesher, Mesh

MAP_FORMAT_VERSION = 1


class MapFileError(RuntimeError):
    """A map file is missing, corrupt or incompatible."""


@dataclass(frozen=True)
class MeshJob:
    """Chunk volumes copied for meshing outside a lock (see `Mapper.begin_mesh_refresh`)."""

    generation: int
    volumes: list
    removed: list[ChunkKey]
    seq: int  # order of the copies: a later job holds newer voxel data


@dataclass(frozen=True)
class MeshUpdate:
    """Chunks whose mesh changed since the last update, and chunks that became empty."""

    updated: dict[ChunkKey, Mesh]
    removed: list[ChunkKey]


class Mapper:
    """Joint geometric and semantic mapping, one frame at a time.

    Args:
        config: map, integrator and mesh settings.
        label_map: the label space (colours for meshes in label mode).
        fusion: the fusion strategy; classic TSDF fusion when None (then
            `config.integrator.fusion` must be "tsdf").
    """

    def __init__(self, config: MapperConfig, label_map: LabelMap, fusion: Fusion | None = None) -> None:
        if fusion is None:
            if config.integrator.fusion != "tsdf":
                raise ValueError(
                    f"fusion {config.integrator.fusion!r} needs a network; pass fusion=NetworkFusion(...)"
                )
            icfg, mcfg = config.integrator, config.map
            fusion = ClassicFusion(mcfg.voxel_size_m, mcfg.truncation_m, icfg.classic_front_m, icfg.classic_back_m,
                                   icfg.classic_distance, icfg.classic_mode)
        self.config = config
        self.label_map = label_map
        self.fusion = fusion
        self.map = BlockMap(config.map)
        self.integrator = Integrator(self.map, config.integrator)
        self.mesher = ChunkMesher(self.map, config.mesh, label_map)
        self._chunk_meshes: dict[ChunkKey, Mesh] = {}
        self._pending_removed: list[ChunkKey] = []
        self._mesh_version = 0
        self._chunk_version: dict[ChunkKey, int] = {}
        self._removed_version: dict[ChunkKey, int] = {}
        self._update_version = 0
        self._generation = 0
        self._job_seq = 0
        self._chunk_seq: dict[ChunkKey, int] = {}  # the job whose mesh (or removal) of a chunk is installed
        self.n_frames = 0

    @property
    def fusion_semantics(self) -> bool:
        """Whether the fusion network takes the frame's labels as an input."""
        net = getattr(self.fusion, "net", None)
        cfg = getattr(net, "config", None)
        return getattr(cfg, "semantics", "none") != "none"

    # ------------------------------------------------------------------ step API
    def integrate(self, frame: Frame) -> IntegrationResult:
        """Fuse one frame (geometry, colour and, when the frame has labels, semantics)."""
        result = self.integrator.integrate(frame, self.fusion)
        self.n_frames += 1
        return result

    def begin_mesh_refresh(self) -> MeshJob:
        """Take the chunks touched since the last refresh and copy their voxel data.

        With `finish_mesh_refresh` this splits `refresh_mesh` so that a caller holding a lock
        around the mapper can run the marching cubes (`self.mesher.mesh_volumes(job.volumes)`)
        without it, while frames keep being integrated.
        """
        dirty_slots = torch.nonzero(self.map.dirty & self.map.active, as_tuple=False).squeeze(1)
        coords = [self.map.block_coords[dirty_slots]] + self.map.evicted_coords
        self.map.evicted_coords = []
        self.map.dirty[:] = False
        chunks = self.mesher.chunks_of_blocks(torch.cat(coords))
        removed = list(self._pending_removed)
        self._pending_removed = []
        self._job_seq += 1
        return MeshJob(self._generation, self.mesher.volumes(chunks), removed, self._job_seq)

    def finish_mesh_refresh(self, job: MeshJob, meshes: dict[ChunkKey, Mesh]) -> int:
        """Install the meshes of a job; returns the mesh version. A job from before a `reset`,
        `load` or mesh-config change is dropped, and so is a chunk that a later job (one that
        copied newer voxel data, from another thread) has already installed: two refreshes may
        run at once and finish in either order."""
        if job.generation != self._generation or (not meshes and not job.removed):
            return self._mesh_version
        newer = {k for k in (*meshes, *job.removed) if self._chunk_seq.get(k, -1) > job.seq}
        meshes = {k: m for k, m in meshes.items() if k not in newer}
        self._chunk_seq.update(dict.fromkeys((*meshes, *(set(job.removed) - newer)), job.seq))
        self._mesh_version += 1
        removed = set(job.removed) - newer
        for key, mesh in meshes.items():
            if mesh.n_faces:
                self._chunk_meshes[key] = mesh
                self._chunk_version[key] = self._mesh_version
                removed.discard(key)
            elif self._chunk_meshes.pop(key, None) is not None:
                removed.add(key)
        for key in removed:
            self._chunk_version.pop(key, None)
            self._removed_version[key] = self._mesh_version
        return self._mesh_version

    def refresh_mesh(self) -> int:
        """Re-mesh the chunks touched since the last refresh; returns the mesh version."""
        job = self.begin_mesh_refresh()
        return self.finish_mesh_refresh(job, self.mesher.mesh_volumes(job.volumes))

    def mesh_changes_since(self, version: int, refresh: bool = True) -> tuple[MeshUpdate, int]:
        """Chunks changed or emptied after `version` (0 = everything), and the current version.

        Each consumer (a marker publisher, say) keeps its own version, so several consumers can
        follow the mesh incrementally without taking updates from each other. With
        `refresh=False` the chunks are not re-meshed first.
        """
        current = self.refresh_mesh() if refresh else self._mesh_version
        updated = {k: self._chunk_meshes[k] for k, v in self._chunk_version.items() if v > version}
        removed = sorted(k for k, v in self._removed_version.items() if v > version and k not in self._chunk_meshes)
        return MeshUpdate(updated, removed if version > 0 else []), current

    def update_mesh(self) -> MeshUpdate:
        """The chunks changed since the previous `update_mesh` call (incremental publishing)."""
        update, self._update_version = self.mesh_changes_since(self._update_version)
        return update

    def chunk_meshes(self) -> dict[ChunkKey, Mesh]:
        """The current mesh of every non-empty chunk (after bringing it up to date)."""
        self.refresh_mesh()
        return dict(self._chunk_meshes)

    def extract_mesh(self, refresh: bool = True) -> Mesh:
        """The whole map as one welded mesh, world frame (without re-meshing: `refresh=False`)."""
        chunks = self.chunk_meshes() if refresh else dict(self._chunk_meshes)
        mesh = Mesh.concatenate([chunks[k] for k in sorted(chunks)])
        return mesh.welded(1e-3 * self.config.map.voxel_size_m)

    def extract_points(self, refresh: bool = True) -> Mesh:
        """Surface points (the welded mesh vertices) with colour, label and confidence."""
        mesh = self.extract_mesh(refresh)
        return Mesh(mesh.vertices, np.zeros((0, 3), np.int32), mesh.colors, mesh.labels, mesh.confidence)

    def set_mesh_config(self, mesh_config: MeshConfig) -> None:
        """Change the outlier threshold, colour mode or chunk size; the next update re-meshes all."""
        self.config = dataclasses.replace(self.config, mesh=mesh_config)
        self.mesher = ChunkMesher(self.map, mesh_config, self.label_map)
        self._generation += 1
        removed = list(self._chunk_meshes)
        self._chunk_meshes = {}
        self._pending_removed.extend(removed)
        self.map.dirty |= self.map.active

    def reset(self) -> None:
        """Forget the whole map."""
        self.map.reset()
        self._generation += 1
        self._pending_removed.extend(self._chunk_meshes)
        self._chunk_meshes = {}
        self.n_frames = 0

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write the map to an `.npz` file (no pickle), atomically."""
        m = self.map
        slots = m.active_slots()
        idx = slots.to(m.storage_device)
        cfg = self.config.map
        buf = io.BytesIO()
        np.savez(
            buf,
            format_version=np.int64(MAP_FORMAT_VERSION),
            voxel_size_m=np.float64(cfg.voxel_size_m),
            truncation_m=np.float64(cfg.truncation_m),
            block_size=np.int64(cfg.block_size),
            n_frames=np.int64(self.n_frames),
            block_coords=m.block_coords[slots].cpu().numpy().astype(np.int32),
            values=m.values.index_select(0, idx).cpu().numpy(),
            weights=m.weights.index_select(0, idx).cpu().numpy(),
            labels=m.labels.index_select(0, idx).cpu().numpy(),
            scores=m.scores.index_select(0, idx).cpu().numpy(),
            colors=m.colors.index_select(0, idx).cpu().numpy(),
        )
        atomic_write_bytes(path, buf.getvalue())

    def load(self, path: str | Path) -> None:
        """Replace the map by one saved with `save`; raises `MapFileError` on a bad file."""
        path = Path(path)
        if not path.is_file():
            raise MapFileError(f"map file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise MapFileError(f"{path}: not a readable map file ({exc})") from None
        self._restore(path, arrays)

    def _restore(self, path: Path, a: dict[str, np.ndarray]) -> None:
        cfg = self.config.map
        required = ("format_version", "voxel_size_m", "truncation_m", "block_size", "block_coords",
                    "values", "weights", "labels", "scores", "colors")
        missing = [k for k in required if k not in a]
        if missing:
            raise MapFileError(f"{path}: not a map file (missing {', '.join(missing)})")
        if int(a["format_version"]) != MAP_FORMAT_VERSION:
            raise MapFileError(f"{path}: map format {int(a['format_version'])}, expected {MAP_FORMAT_VERSION}")
        for key, ours in (("voxel_size_m", cfg.voxel_size_m), ("truncation_m", cfg.truncation_m),
                          ("block_size", cfg.block_size)):
            if not np.isclose(float(a[key]), ours):
                raise MapFileError(f"{path}: {key} is {float(a[key])}, but the mapper uses {ours}")
        n, v = a["block_coords"].shape[0], cfg.voxels_per_block
        shapes = {"block_coords": (n, 3), "values": (n, v), "weights": (n, v), "labels": (n, v),
                  "scores": (n, v), "colors": (n, v, 3)}
        for key, shape in shapes.items():
            if a[key].shape != shape:
                raise MapFileError(f"{path}: {key} has shape {a[key].shape}, expected {shape}")
        if n > cfg.max_blocks:
            raise MapFileError(f"{path}: {n} blocks exceed the memory budget of {cfg.max_blocks}")
        if not (np.isfinite(a["values"]).all() and np.isfinite(a["weights"]).all()):
            raise MapFileError(f"{path}: map values are not finite")
        self.reset()
        coords = torch.from_numpy(a["block_coords"].astype(np.int64)).to(self.map.compute_device)
        if torch.unique(pack_block_keys(coords)).shape[0] != n:
            raise MapFileError(f"{path}: duplicate block coordinates")
        alloc = self.map.allocate(coords, torch.zeros(3))
        m, idx = self.map, alloc.slots.to(self.map.storage_device)
        m.values.index_copy_(0, idx, torch.from_numpy(a["values"]).to(m.values.dtype).to(m.storage_device))
        m.weights.index_copy_(0, idx, torch.from_numpy(a["weights"]).to(torch.float32).to(m.storage_device))
        m.labels.index_copy_(0, idx, torch.from_numpy(a["labels"]).to(torch.int16).to(m.storage_device))
        m.scores.index_copy_(0, idx, torch.from_numpy(a["scores"]).to(m.scores.dtype).to(m.storage_device))
        m.colors.index_copy_(0, idx, torch.from_numpy(a["colors"]).to(torch.uint8).to(m.storage_device))
        self.n_frames = int(a.get("n_frames", 0))
