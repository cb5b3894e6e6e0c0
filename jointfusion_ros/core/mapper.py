"""The per-frame mapper: the step API shared by the ROS node and the offline commands."""

from __future__ import annotations

import dataclasses
import io
import zipfile
from pathlib import Path

import numpy as np
import torch

from jointfusion_ros.core.block_map import BlockMap, pack_block_keys
from jointfusion_ros.core.classic_layer import ClassicLayer
from jointfusion_ros.core.config import MapperConfig, MeshConfig
from jointfusion_ros.core.export import atomic_write_bytes
from jointfusion_ros.core.frame import Frame, IntegrationResult
from jointfusion_ros.core.fusion import Fusion, classic_fusion_of
from jointfusion_ros.core.integrator import Integrator
from jointfusion_ros.core.labels import LabelMap
from jointfusion_ros.core.mesh_layer import MeshJob, MeshLayer, MeshUpdate
from jointfusion_ros.core.meshing import WELD_QUANTUM_VOX, ChunkKey, ChunkMesher, Mesh
from jointfusion_ros.core.threads import release_openmp_workers

MAP_FORMAT_VERSION = 1


class MapFileError(RuntimeError):
    """A map file is missing, corrupt or incompatible."""


class MapRangeError(ValueError):
    """A frame that the map cannot hold (its camera is too far from the world origin)."""


def weld_chunks(chunks: dict[ChunkKey, Mesh], voxel_size_m: float) -> Mesh:
    """Chunk meshes as one mesh with the vertices that chunk borders duplicate merged."""
    return Mesh.concatenate([chunks[k] for k in sorted(chunks)]).welded(WELD_QUANTUM_VOX * voxel_size_m)


def points_of(mesh: Mesh) -> Mesh:
    """A mesh's vertices (colour, label, confidence) as a point set."""
    return Mesh(mesh.vertices, np.zeros((0, 3), np.int32), mesh.colors, mesh.labels, mesh.confidence)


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
            fusion = classic_fusion_of(config)
        self.config = config
        self.label_map = label_map
        self._far_warned = False
        self.fusion = fusion
        share = config.integrator.classic_blend
        blended = share > 0 and not fusion.projective and fusion.needs_extraction  # classic fusion ignores it
        separate = blended and config.integrator.classic_blend_layer == "separate"
        # `shared`: the projective pass into the learned map, each observation of the share
        self.blend_fusion = classic_fusion_of(config, "projective", share) if blended and not separate else None
        self.classic_layer = ClassicLayer(config, share) if separate else None
        self.map = BlockMap(config.map)
        self.map.dirty_min_weight = config.mesh.min_weight
        self.integrator = Integrator(self.map, config.integrator)
        self.mesh = MeshLayer(ChunkMesher(self.map, config.mesh, label_map, self.classic_layer))
        self._update_version = 0
        self.n_frames = 0

    @property
    def storage_bytes(self) -> int:
        """Bytes of voxel storage allocated: the map's and the classic layer's."""
        layer = 0 if self.classic_layer is None else self.classic_layer.map.storage_bytes
        return self.map.storage_bytes + layer

    @property
    def fusion_semantics(self) -> bool:
        """Whether the fusion network takes the frame's labels as an input."""
        net = getattr(self.fusion, "net", None)
        cfg = getattr(net, "config", None)
        return getattr(cfg, "semantics", "none") != "none"

    # ------------------------------------------------------------------ step API
    @property
    def origin_m(self) -> np.ndarray:
        """(3,) float64 world position of the map origin; map coordinates are world minus it."""
        return np.asarray(self.config.map.origin_m, dtype=np.float64)

    @property
    def has_origin(self) -> bool:
        """Whether the map origin is away from the world origin (outputs then add it back)."""
        return bool(np.any(self.origin_m != 0.0))

    @property
    def coordinate_limits_m(self) -> tuple[float, float]:
        """(precision, range) limits on coordinates relative to the map origin [m].

        Block keys hold ±2**20 blocks per axis; world coordinates are float32, whose step exceeds a
        sixteenth of a voxel beyond `voxel_size_m * 2**19` (5.2 km at 1 cm), so the map loses detail
        there long before the keys run out.
        """
        cfg = self.config
        block_m = cfg.map.voxel_size_m * cfg.map.block_size
        reach = cfg.integrator.max_depth_m + cfg.map.truncation_m + block_m
        return cfg.map.voxel_size_m * 2.0**19, (2**20 - 2) * block_m - reach

    def integrate(self, frame: Frame) -> IntegrationResult:
        """Fuse one frame (geometry, colour and, when the frame has labels, semantics).

        Raises:
            MapRangeError: the camera is so far from the world origin that the frame's blocks fall
                outside the block key range (and float32 coordinates are useless there anyway).
        """
        if self.has_origin:  # in float64, before anything rounds to float32
            T_M_C = frame.T_W_C.clone()
            T_M_C[:3, 3] -= torch.as_tensor(self.origin_m, dtype=T_M_C.dtype, device=T_M_C.device)
            frame = dataclasses.replace(frame, T_W_C=T_M_C)
        t = frame.T_W_C[:3, 3].detach().cpu().double()
        distance = float(t.abs().max())
        precision_m, range_m = self.coordinate_limits_m
        where = "map origin (map_origin_m)" if self.has_origin else "world origin"
        if distance > range_m:
            raise MapRangeError(f"camera at {distance / 1000:.1f} km from the {where}, beyond the map's "
                                f"{range_m / 1000:.1f} km; set map_origin_m near the robot's area")
        if distance > precision_m and not self._far_warned:
            self._far_warned = True
            import logging

            logging.getLogger("jointfusion").warning(
                "camera at %.1f km from the %s: float32 coordinates lose detail beyond %.1f km at %.3g m "
                "voxels; set map_origin_m near the robot's area", distance / 1000, where, precision_m / 1000,
                self.config.map.voxel_size_m)
        result = self.integrator.integrate(frame, self.fusion)
        if self.blend_fusion is not None:  # geometry only: labels and colour stay the network's
            result = result.with_blend(self.integrator.integrate(frame.depth_only(), self.blend_fusion))
        elif self.classic_layer is not None:
            blend, changed = self.classic_layer.integrate(frame)
            slots = self.map.lookup(changed)
            self.map.mark_changed(slots[slots >= 0])  # the blend moved there: mesh those blocks again
            result = result.with_blend(blend)
        self.n_frames += 1
        # no OpenMP workers left spinning for ~10 ms after the frame's last PyTorch operation, on
        # the core that the segmenter, the outputs (or another program) would run on
        release_openmp_workers()
        return result

    @property
    def mesher(self) -> ChunkMesher:
        return self.mesh.mesher

    def begin_mesh_refresh(self) -> MeshJob:
        """Take the chunks touched since the last refresh and copy their voxel data.

        With `finish_mesh_refresh` this splits `refresh_mesh` so that a caller holding a lock
        around the mapper can run the marching cubes (`self.mesh.build(job)`) without it, while
        frames keep being integrated.
        """
        return self.mesh.copy_dirty(self.map)

    def finish_mesh_refresh(self, job: MeshJob, meshes: dict[ChunkKey, Mesh]) -> int:
        """Install the meshes of a job (see `MeshLayer.install`); returns the mesh version."""
        return self.mesh.install(job, meshes).version

    def refresh_mesh(self) -> int:
        """Re-mesh the chunks touched since the last refresh; returns the mesh version."""
        job = self.mesh.copy_dirty(self.map)
        return self.mesh.install(job, self.mesh.build(job)).version

    def mesh_changes_since(self, version: int, refresh: bool = True) -> tuple[MeshUpdate, int]:
        """Chunks changed or emptied after `version` (0 = everything), and the current version.

        Each consumer (a marker publisher, say) keeps its own version, so several consumers can
        follow the mesh incrementally without taking updates from each other. With
        `refresh=False` the chunks are not re-meshed first.
        """
        current = self.refresh_mesh() if refresh else self.mesh.version
        return self.mesh.changes_since(version), current

    def update_mesh(self) -> MeshUpdate:
        """The chunks changed since the previous `update_mesh` call (incremental publishing)."""
        update, self._update_version = self.mesh_changes_since(self._update_version)
        return update

    def chunk_meshes(self) -> dict[ChunkKey, Mesh]:
        """The current mesh of every non-empty chunk (after bringing it up to date)."""
        self.refresh_mesh()
        return self.mesh.chunks()

    def extract_mesh(self, refresh: bool = True) -> Mesh:
        """The whole map as one welded mesh, world frame (without re-meshing: `refresh=False`)."""
        chunks = self.chunk_meshes() if refresh else self.mesh.chunks()
        return weld_chunks(chunks, self.config.map.voxel_size_m)

    def extract_points(self, refresh: bool = True) -> Mesh:
        """Surface points (the welded mesh vertices) with colour, label and confidence."""
        return points_of(self.extract_mesh(refresh))

    def set_mesh_config(self, mesh_config: MeshConfig) -> None:
        """Change the outlier threshold, colour mode or chunk size; the next update re-meshes all."""
        self.config = dataclasses.replace(self.config, mesh=mesh_config)
        self.map.dirty_min_weight = mesh_config.min_weight
        self.mesh.clear(ChunkMesher(self.map, mesh_config, self.label_map, self.classic_layer))
        self.map.mark_all_changed()

    def reset(self) -> None:
        """Forget the whole map."""
        self.map.reset()
        if self.classic_layer is not None:
            self.classic_layer.reset()
        self.mesh.clear()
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
            origin_m=self.origin_m,
            n_frames=np.int64(self.n_frames),
            block_coords=m.block_coords[slots].cpu().numpy().astype(np.int32),
            values=m.values.index_select(0, idx).cpu().numpy(),
            weights=m.weights.index_select(0, idx).cpu().numpy(),
            labels=m.labels.index_select(0, idx).cpu().numpy(),
            scores=m.scores.index_select(0, idx).cpu().numpy(),
            colors=m.colors.index_select(0, idx).cpu().numpy(),
            **self._classic_layer_arrays(),
        )
        atomic_write_bytes(path, buf.getvalue())

    def _classic_layer_arrays(self) -> dict[str, np.ndarray]:
        """The classic layer's blocks, values and weights for `save` (none without a layer)."""
        if self.classic_layer is None:
            return {}
        c = self.classic_layer.map
        slots = c.active_slots()
        idx = slots.to(c.storage_device)
        return {"classic_block_coords": c.block_coords[slots].cpu().numpy().astype(np.int32),
                "classic_values": c.values.index_select(0, idx).cpu().numpy(),
                "classic_weights": c.weights.index_select(0, idx).cpu().numpy()}

    def load(self, path: str | Path) -> None:
        """Replace the map by one saved with `save`; raises `MapFileError` on a bad file."""
        path = Path(path)
        if not path.is_file():
            raise MapFileError(f"map file not found: {path}")
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):  # a .npy gives one array
                raise MapFileError(f"{path}: not a map file (a single .npy array, not the .npz that save writes)")
            with data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise MapFileError(f"{path}: not a readable map file ({exc})") from None
        self._restore(path, arrays)

    def _checked_classic_layer(self, path: Path, a: dict[str, np.ndarray]
                               ) -> tuple[torch.Tensor, np.ndarray, np.ndarray] | None:
        """The file's classic layer (`classic_blend_layer: separate`) as (coordinates, values,
        weights), checked; None where the file has none (a map of a mapper without the layer:
        the layer starts empty). A mapper without the layer ignores a file's."""
        keys = ("classic_block_coords", "classic_values", "classic_weights")
        present = [k for k in keys if k in a]
        if not present:
            return None
        if len(present) != len(keys):
            raise MapFileError(f"{path}: an incomplete classic layer (has {', '.join(present)})")
        n = a["classic_block_coords"].shape[0] if a["classic_block_coords"].ndim == 2 else -1
        v = self.config.map.voxels_per_block
        for key, shape, kinds in (("classic_block_coords", (n, 3), "iu"), ("classic_values", (n, v), "f"),
                                  ("classic_weights", (n, v), "f")):
            if a[key].shape != shape or a[key].dtype.kind not in kinds:
                raise MapFileError(f"{path}: {key} has shape {a[key].shape} and dtype {a[key].dtype}, expected {shape}")
        if n > self.config.map.max_blocks:
            raise MapFileError(f"{path}: the classic layer's {n} blocks exceed the memory budget")
        if not (np.isfinite(a["classic_values"]).all() and np.isfinite(a["classic_weights"]).all()):
            raise MapFileError(f"{path}: the classic layer's values or weights are not finite")
        if n and a["classic_weights"].min() < 0:
            raise MapFileError(f"{path}: negative weights in the classic layer")
        coords = self._unique_block_coords(path, a["classic_block_coords"], " in the classic layer")
        return coords, a["classic_values"], a["classic_weights"]

    def _unique_block_coords(self, path: Path, block_coords: np.ndarray, where: str = "") -> torch.Tensor:
        """A map file's (n, 3) block coordinates as int64 on the compute device; MapFileError
        where one repeats."""
        coords = torch.from_numpy(block_coords.astype(np.int64)).to(self.map.compute_device)
        if torch.unique(pack_block_keys(coords)).shape[0] != coords.shape[0]:
            raise MapFileError(f"{path}: duplicate block coordinates{where}")
        return coords

    def _restore(self, path: Path, a: dict[str, np.ndarray]) -> None:
        cfg = self.config.map
        required = ("format_version", "voxel_size_m", "truncation_m", "block_size", "block_coords",
                    "values", "weights", "labels", "scores", "colors")
        missing = [k for k in required if k not in a]
        if missing:
            raise MapFileError(f"{path}: not a map file (missing {', '.join(missing)})")
        for key in ("format_version", "voxel_size_m", "truncation_m", "block_size", "n_frames"):
            if key in a and (a[key].size != 1 or a[key].dtype.kind not in "iuf"):
                raise MapFileError(f"{path}: {key} must be one number, got an array of shape {a[key].shape}")
        for key, kinds in (("block_coords", "iu"), ("labels", "iu"), ("colors", "iu"), ("values", "f"),
                           ("weights", "f"), ("scores", "f")):
            if a[key].dtype.kind not in kinds:
                raise MapFileError(f"{path}: {key} has dtype {a[key].dtype}")
        if int(a["format_version"]) != MAP_FORMAT_VERSION:
            raise MapFileError(f"{path}: map format {int(a['format_version'])}, expected {MAP_FORMAT_VERSION}")
        for key, ours in (("voxel_size_m", cfg.voxel_size_m), ("truncation_m", cfg.truncation_m),
                          ("block_size", cfg.block_size)):
            if not np.isclose(float(a[key]), ours):
                raise MapFileError(f"{path}: {key} is {float(a[key])}, but the mapper uses {ours}")
        origin = a.get("origin_m", np.zeros(3))  # maps written before the origin existed: the world origin
        if origin.shape != (3,) or origin.dtype.kind != "f" or not np.isfinite(origin).all():
            raise MapFileError(f"{path}: origin_m must be three finite numbers, got {origin!r}")
        if not np.array_equal(origin.astype(np.float64), self.origin_m):
            raise MapFileError(f"{path}: the map's origin is {origin.tolist()}, but the mapper uses "
                               f"{self.origin_m.tolist()} (map_origin_m)")
        n, v = a["block_coords"].shape[0], cfg.voxels_per_block
        shapes = {"block_coords": (n, 3), "values": (n, v), "weights": (n, v), "labels": (n, v),
                  "scores": (n, v), "colors": (n, v, 3)}
        for key, shape in shapes.items():
            if a[key].shape != shape:
                raise MapFileError(f"{path}: {key} has shape {a[key].shape}, expected {shape}")
        if n > cfg.max_blocks:
            raise MapFileError(f"{path}: {n} blocks exceed the memory budget of {cfg.max_blocks}")
        if not (np.isfinite(a["values"]).all() and np.isfinite(a["weights"]).all() and np.isfinite(a["scores"]).all()):
            raise MapFileError(f"{path}: map values, weights or scores are not finite")
        if n and (a["weights"].min() < 0 or a["scores"].min() < 0):
            raise MapFileError(f"{path}: negative weights or label scores")
        if n and (a["colors"].min() < 0 or a["colors"].max() > 255):
            raise MapFileError(f"{path}: colours outside 0..255")
        known = np.asarray(self.label_map.ids)
        if n and not np.isin(np.unique(a["labels"]), known).all():
            bad = np.setdiff1d(np.unique(a["labels"]), known)
            raise MapFileError(f"{path}: labels {bad[:5].tolist()} are not in the label map (ids {known.min()}.."
                               f"{known.max()})")
        coords = self._unique_block_coords(path, a["block_coords"])
        classic = self._checked_classic_layer(path, a)
        self.reset()  # only now: a bad file leaves the map as it was
        alloc = self.map.allocate(coords, torch.zeros(3))
        m, idx = self.map, alloc.slots.to(self.map.storage_device)
        m.values.index_copy_(0, idx, torch.from_numpy(a["values"]).to(m.values.dtype).to(m.storage_device))
        m.weights.index_copy_(0, idx, torch.from_numpy(a["weights"]).to(torch.float32).to(m.storage_device))
        m.labels.index_copy_(0, idx, torch.from_numpy(a["labels"]).to(torch.int16).to(m.storage_device))
        m.scores.index_copy_(0, idx, torch.from_numpy(a["scores"]).to(m.scores.dtype).to(m.storage_device))
        m.colors.index_copy_(0, idx, torch.from_numpy(a["colors"]).to(torch.uint8).to(m.storage_device))
        m.mark_all_changed()  # allocation leaves blocks clean: the loaded ones all need meshing
        if classic is not None and self.classic_layer is not None:
            c_coords, c_values, c_weights = classic
            c = self.classic_layer.map
            c_idx = c.allocate(c_coords, torch.zeros(3)).slots.to(c.storage_device)
            c.values.index_copy_(0, c_idx, torch.from_numpy(c_values).to(c.values.dtype).to(c.storage_device))
            c.weights.index_copy_(0, c_idx, torch.from_numpy(c_weights).to(torch.float32).to(c.storage_device))
            c.take_changed_blocks()
        self.n_frames = int(a.get("n_frames", 0))
