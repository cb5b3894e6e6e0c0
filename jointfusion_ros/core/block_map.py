"""A sparse map of voxel blocks allocated on demand.

Voxels live in cubic blocks of `block_size**3`. A block is addressed by its integer block
coordinate; a sorted table of packed 64-bit keys maps coordinates to storage slots (lookups are
one `torch.searchsorted`, on any device). Per voxel the map stores a TSDF value (metres), an
accumulated weight, a label id, a label score and an RGB colour.

Storage (`MapConfig.storage`): "host" keeps the volumes on the CPU (pinned when the compute
device is CUDA) and moves only the touched blocks per frame; "device" keeps them on the compute
device. Arithmetic is always float32 on the compute device (see `WorkingSet`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from jointfusion_ros.core.config import MapConfig
from jointfusion_ros.core.device_cache import FIELDS, DeviceBlockCache

_LOG = logging.getLogger(__name__)

_COORD_BITS = 21
_COORD_OFFSET = 1 << (_COORD_BITS - 1)
_COORD_MASK = (1 << _COORD_BITS) - 1


def pack_block_keys(coords: torch.Tensor) -> torch.Tensor:
    """Pack (M, 3) int64 block coordinates in [-2**20, 2**20) into (M,) int64 keys."""
    c = coords.to(torch.int64) + _COORD_OFFSET
    return (c[:, 0] << (2 * _COORD_BITS)) | (c[:, 1] << _COORD_BITS) | c[:, 2]


def unpack_block_keys(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of `pack_block_keys`: (M,) keys to (M, 3) int64 coordinates."""
    x = (keys >> (2 * _COORD_BITS)) & _COORD_MASK
    y = (keys >> _COORD_BITS) & _COORD_MASK
    z = keys & _COORD_MASK
    return torch.stack([x, y, z], dim=1) - _COORD_OFFSET


@dataclass
class WorkingSet:
    """Float32 copies of some blocks on the compute device; row i belongs to `slots[i]`.

    Shapes: values, weights, scores (M, V); labels (M, V) int64; colors (M, V, 3) float32,
    with V = block_size**3 and the voxel (i, j, k) of a block at `(i * B + j) * B + k`.
    """

    slots: torch.Tensor
    values: torch.Tensor
    weights: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor
    colors: torch.Tensor


@dataclass(frozen=True)
class AllocationResult:
    """Slots for requested blocks (-1 where the memory budget left none) and what it cost."""

    slots: torch.Tensor
    n_new: int
    n_evicted: int


class BlockMap:
    """Sparse voxel-block storage with on-demand allocation and a block budget.

    Args:
        config: voxels, truncation, budget, device and storage.
        geometry_only: hold values and weights only (6 bytes a voxel with float16 values, against
            13): labels, scores and colours are (slots, 0) fields, read as 0 (`gather`,
            `read_voxels`, `all_voxels`) and never written; the integrator fuses depth only into
            such a map. The classic layer of a blend is one.
    """

    def __init__(self, config: MapConfig, geometry_only: bool = False) -> None:
        self.config = config
        self.geometry_only = geometry_only
        self.compute_device = torch.device(config.device)
        if self.compute_device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {config.device!r} requested but CUDA is not available")
        on_device = config.storage == "device"
        self.storage_device = self.compute_device if on_device else torch.device("cpu")
        self._pin = (not on_device) and self.compute_device.type == "cuda"
        self._value_dtype = torch.float16 if config.storage_dtype == "float16" else torch.float32
        # blocks count as changed (for meshing) only where an update can move the mesh: see dirty_rule
        self.dirty_min_weight = 0.0  # the mesh's outlier threshold (the Mapper sets it)
        self.dirty_near_m = 0.999 * config.truncation_m  # |tsdf| below: inside the band, not capped free space
        self.cache: DeviceBlockCache | None = None
        self.reset()
        if self.compute_device.type == "cuda" and not on_device and config.device_cache_blocks > 0:
            self.enable_device_cache(config.device_cache_blocks)

    def enable_device_cache(self, n_blocks: int) -> None:
        """Keep up to `n_blocks` blocks on the compute device between frames (`DeviceBlockCache`).

        Made by default for CUDA with host storage (`MapConfig.device_cache_blocks`). On a CPU map
        the cache runs the same bookkeeping with CPU lines; the tests use that.
        """
        self.cache = DeviceBlockCache(n_blocks, self.host_fields(), self.compute_device)

    def host_fields(self) -> dict[str, torch.Tensor]:
        """The storage tensors by name, as they are (without flushing the device cache): for the
        cache itself and for writes to blocks the cache cannot hold (new or freed slots)."""
        return {name: getattr(self, "_" + name) for name in FIELDS}

    def _synced(self, name: str) -> torch.Tensor:
        cache = self.cache
        if cache is not None and bool(cache.dirty.any()):
            cache.write_back(self.host_fields())
        return getattr(self, "_" + name)

    # The storage, current: reading one writes the device cache's dirty blocks back first.
    @property
    def values(self) -> torch.Tensor:
        """(slots, B^3) TSDF values [m] (storage dtype)."""
        return self._synced("values")

    @property
    def weights(self) -> torch.Tensor:
        """(slots, B^3) float32 weights."""
        return self._synced("weights")

    @property
    def labels(self) -> torch.Tensor:
        """(slots, B^3) int16 label ids."""
        return self._synced("labels")

    @property
    def scores(self) -> torch.Tensor:
        """(slots, B^3) label scores (storage dtype)."""
        return self._synced("scores")

    @property
    def colors(self) -> torch.Tensor:
        """(slots, B^3, 3) uint8 RGB."""
        return self._synced("colors")

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every block."""
        self._capacity = 0
        v = self.config.voxels_per_block
        a = 0 if self.geometry_only else v  # voxels per slot of the label, score and colour fields
        self._values = self._storage_empty((0, v), self._value_dtype)
        self._weights = self._storage_empty((0, v), torch.float32)
        self._labels = self._storage_empty((0, a), torch.int16)
        self._scores = self._storage_empty((0, a), self._value_dtype)
        self._colors = self._storage_empty((0, a, 3), torch.uint8)
        if self.cache is not None:
            self.cache.clear()
        dev = self.compute_device
        self.block_coords = torch.zeros((0, 3), dtype=torch.int64, device=dev)
        self.active = torch.zeros(0, dtype=torch.bool, device=dev)
        self.dirty = torch.zeros(0, dtype=torch.bool, device=dev)
        self._keys = torch.zeros(0, dtype=torch.int64, device=dev)
        self._key_slots = torch.zeros(0, dtype=torch.int64, device=dev)
        self._free = torch.zeros(0, dtype=torch.int64, device=dev)
        self.evicted_coords: list[torch.Tensor] = []
        if self.storage_device.type == "cpu" and not self._pin:
            self._reserve()

    def _reserve(self) -> None:
        """Unpinned host storage: take the whole budget's address space at once, so that the map
        never grows by copying. The operating system maps a page of it at its first write (a
        block's first allocation, `_init_slots`, as before); the pages never written cost no
        memory. Growing by doubling copied every block each time: 68 ms at 32k blocks on this
        project's CPU, about 0.5 s inside the node, one frame's stall and a transient second copy
        of the map. Pinned and device memory cannot be reserved so; there, and where the system
        refuses the reservation (a strict overcommit policy, a small address space), the
        storage grows by doubling."""
        try:
            self._grow(self.config.max_blocks)
        except RuntimeError as exc:  # torch's allocator: "can't allocate memory"
            _LOG.info("map storage grows on demand (reserving %d blocks failed: %s)", self.config.max_blocks,
                      str(exc).splitlines()[0] if str(exc) else type(exc).__name__)

    @property
    def capacity(self) -> int:
        """Slots the storage holds now (allocated or free), at most `max_blocks` once reserved."""
        return self._capacity

    def _storage_empty(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        return torch.empty(shape, dtype=dtype, device=self.storage_device, pin_memory=self._pin)

    @property
    def n_blocks(self) -> int:
        """Allocated blocks."""
        return int(self._keys.shape[0])

    @property
    def bytes_per_voxel(self) -> int:
        """Storage bytes per voxel: value, weight (float32), label (int16), score, RGB (value and
        weight only for a `geometry_only` map)."""
        value_bytes = 2 if self._value_dtype == torch.float16 else 4
        return value_bytes + 4 + (0 if self.geometry_only else 2 + value_bytes + 3)

    @property
    def storage_bytes(self) -> int:
        """Bytes held by the allocated blocks' voxels."""
        return self.n_blocks * self.config.voxels_per_block * self.bytes_per_voxel

    def active_slots(self) -> torch.Tensor:
        """(n_blocks,) slots of allocated blocks, in key order (deterministic)."""
        return self._key_slots.clone()

    # ------------------------------------------------------------------ lookup
    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Slots of (M, 3) block coordinates, -1 where not allocated."""
        if coords.ndim != 2 or coords.shape[1] != 3:
            raise ValueError(f"coords must have shape (M, 3), got {tuple(coords.shape)}")
        keys = pack_block_keys(coords.to(self.compute_device))
        if self._keys.numel() == 0 or keys.numel() == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self._keys, keys).clamp_max(self._keys.numel() - 1)
        found = self._keys[pos] == keys
        return torch.where(found, self._key_slots[pos], torch.full_like(keys, -1))

    # ------------------------------------------------------------------ allocation
    def allocate(self, coords: torch.Tensor, camera_W: torch.Tensor) -> AllocationResult:
        """Make sure the (M, 3) unique block coordinates are allocated.

        Past `max_blocks`, blocks not in the request and farthest from `camera_W` (3,) metres are
        evicted with a warning; if the request alone exceeds the budget, its blocks nearest to
        the camera are allocated and the rest get slot -1.
        """
        coords = coords.to(self.compute_device, torch.int64)
        slots = self.lookup(coords)
        missing = torch.nonzero(slots < 0, as_tuple=False).squeeze(1)
        n_missing = int(missing.numel())
        if n_missing == 0:
            return AllocationResult(slots, 0, 0)
        budget = self.config.max_blocks
        n_evicted = 0
        overflow = self.n_blocks + n_missing - budget
        if overflow > 0:
            n_evicted = self._evict_farthest(overflow, keep=slots[slots >= 0], camera_W=camera_W)
            room = budget - self.n_blocks
            if room < n_missing:
                centres = (coords[missing].to(torch.float32) + 0.5) * self.config.block_size_m
                dist = torch.linalg.norm(centres - camera_W.to(centres), dim=1)
                order = torch.argsort(dist, stable=True)
                _LOG.warning(
                    "memory budget of %d blocks: %d requested blocks not allocated",
                    budget,
                    n_missing - room,
                )
                missing = missing[order[:room]]
                n_missing = room
        new_slots = self._take_slots(n_missing)
        self._init_slots(new_slots)
        self.block_coords[new_slots] = coords[missing]
        self.active[new_slots] = True  # not dirty: an empty block changes no mesh
        slots[missing] = new_slots
        self._insert_keys(pack_block_keys(coords[missing]), new_slots)
        return AllocationResult(slots, n_missing, n_evicted)

    def _take_slots(self, n: int) -> torch.Tensor:
        if n > self._free.numel():
            self._grow(max(self._capacity * 2, self._capacity + n - int(self._free.numel()), 1024))
        taken, self._free = self._free[:n], self._free[n:]
        return taken

    def _grow(self, capacity: int) -> None:
        """Storage for `capacity` slots; all of it is allocated before any field changes, so an
        allocation failure leaves the map as it was."""
        old = self._capacity
        bigger = {name: self._storage_empty((capacity,) + tuple(getattr(self, "_" + name).shape[1:]),
                                            getattr(self, "_" + name).dtype) for name in FIELDS}
        for name, tensor in bigger.items():  # slots keep their numbers: the device cache's lines stay valid
            tensor[:old] = getattr(self, "_" + name)
            setattr(self, "_" + name, tensor)
        dev = self.compute_device
        pad = capacity - old
        self.block_coords = torch.cat([self.block_coords, torch.zeros((pad, 3), dtype=torch.int64, device=dev)])
        self.active = torch.cat([self.active, torch.zeros(pad, dtype=torch.bool, device=dev)])
        self.dirty = torch.cat([self.dirty, torch.zeros(pad, dtype=torch.bool, device=dev)])
        self._free = torch.cat([self._free, torch.arange(old, capacity, dtype=torch.int64, device=dev)])
        self._capacity = capacity

    def _init_slots(self, slots: torch.Tensor) -> None:
        # free slots are never cached (`remove` drops their lines): write the host copy directly
        idx = slots.to(self.storage_device)
        self._values.index_fill_(0, idx, self.config.truncation_m)
        for t in (self._weights, self._labels, self._scores, self._colors):
            _zero_rows(t, idx)

    def _insert_keys(self, keys: torch.Tensor, slots: torch.Tensor) -> None:
        """Merge new keys (absent from the table) into the sorted table: O(n) instead of a sort."""
        order = torch.argsort(keys)
        keys, slots = keys[order], slots[order]
        n_old, n_new = int(self._keys.numel()), int(keys.numel())
        at = torch.searchsorted(self._keys, keys) + torch.arange(n_new, device=keys.device)
        old_at = torch.ones(n_old + n_new, dtype=torch.bool, device=keys.device)
        old_at[at] = False
        merged_keys = torch.empty(n_old + n_new, dtype=torch.int64, device=keys.device)
        merged_slots = torch.empty_like(merged_keys)
        merged_keys[at], merged_slots[at] = keys, slots
        merged_keys[old_at], merged_slots[old_at] = self._keys, self._key_slots
        self._keys, self._key_slots = merged_keys, merged_slots

    def _evict_farthest(self, n: int, keep: torch.Tensor, camera_W: torch.Tensor) -> int:
        candidates = self._key_slots
        if keep.numel():
            protected = torch.zeros(self._capacity, dtype=torch.bool, device=self.compute_device)
            protected[keep] = True
            candidates = candidates[~protected[candidates]]
        n = min(n, int(candidates.numel()))
        if n == 0:
            return 0
        centres = (self.block_coords[candidates].to(torch.float32) + 0.5) * self.config.block_size_m
        dist = torch.linalg.norm(centres - camera_W.to(centres), dim=1)
        victims = candidates[torch.topk(dist, n).indices]
        self.remove(victims)
        _LOG.warning("memory budget of %d blocks reached: evicted %d blocks far from the camera",
                     self.config.max_blocks, n)
        return n

    def take_changed_blocks(self) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(dirty, evicted): the (M, 3) coordinates of active blocks changed since the last call,
        and those of blocks evicted since; both are cleared (the mesh layer's input)."""
        dirty = self.block_coords[torch.nonzero(self.dirty & self.active, as_tuple=False).squeeze(1)]
        evicted, self.evicted_coords = self.evicted_coords, []
        self.dirty[:] = False
        return dirty, evicted

    def mark_changed(self, slots: torch.Tensor) -> None:
        """Blocks at (M,) slots count as changed (for meshing)."""
        self.dirty[slots.to(self.dirty.device)] = True

    def dirty_rule(self, slots: torch.Tensor, values: torch.Tensor, weights: torch.Tensor, labels: torch.Tensor,
                   scores: torch.Tensor, colors: torch.Tensor) -> torch.Tensor:
        """Which of the blocks at (M,) slots an update to the given stored-dtype rows changes for the
        mesh (the eager twin of the kernels' `mesh_relevant`): a voxel whose weight crossed
        `dirty_min_weight`, or one at or above it with |tsdf| < `dirty_near_m` before or after
        whose value, label, score or colour changed. Free-space carving (capped values) and
        voxels below the outlier threshold re-mesh nothing.

        Args:
            slots: (M,) int64 slots; the other arguments are the new (M, B^3[, 3]) rows.

        Returns:
            (M,) bool.
        """
        idx = slots.to(self.storage_device)
        dev = values.device
        w_old, w_new = self.weights.index_select(0, idx).to(dev), weights
        v_old, v_new = self.values.index_select(0, idx).to(dev).float(), values.float()
        if self.geometry_only:  # no labels, scores or colours to change
            other = torch.zeros_like(w_new, dtype=torch.bool)
        else:
            other = ((self.labels.index_select(0, idx).to(dev) != labels)
                     | (self.scores.index_select(0, idx).to(dev) != scores)
                     | (self.colors.index_select(0, idx).to(dev) != colors).any(dim=-1))
        m = self.dirty_min_weight
        crossed = (w_old >= m) != (w_new >= m)
        near = (v_old.abs() < self.dirty_near_m) | (v_new.abs() < self.dirty_near_m)
        relevant = crossed | ((w_new >= m) & near & ((v_old != v_new) | other))
        return relevant.any(dim=1)

    def mark_all_changed(self) -> None:
        """Every active block counts as changed (to re-mesh all after a mesh configuration change)."""
        self.dirty |= self.active

    def remove(self, slots: torch.Tensor) -> None:
        """Free the given allocated slots (their coordinates go to `evicted_coords`)."""
        if slots.numel() == 0:
            return
        gone = torch.zeros(self._capacity, dtype=torch.bool, device=self.compute_device)
        gone[slots] = True
        keep = ~gone[self._key_slots]
        self._keys, self._key_slots = self._keys[keep], self._key_slots[keep]
        self.evicted_coords.append(self.block_coords[slots].clone())
        self.active[slots] = False
        self.dirty[slots] = False
        self._free = torch.cat([slots, self._free])  # written slots first: fresh pages stay unmapped
        if self.cache is not None:
            self.cache.drop(slots)

    # ------------------------------------------------------------------ transfer
    def gather(self, slots: torch.Tensor) -> WorkingSet:
        """Float32 copies of the blocks at (M,) slots on the compute device."""
        dev = self.compute_device
        idx = slots.to(self.storage_device)

        v = self.config.voxels_per_block

        def take(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
            if self.geometry_only and t.shape[1] == 0:  # a field this map does not hold: zeros
                return torch.zeros((idx.shape[0], v) + tuple(t.shape[2:]), dtype=dtype, device=dev)
            return t.index_select(0, idx).to(device=dev, dtype=dtype, non_blocking=True)

        return WorkingSet(
            slots=slots.to(dev),
            values=take(self.values, torch.float32),
            weights=take(self.weights, torch.float32),
            labels=take(self.labels, torch.int64),
            scores=take(self.scores, torch.float32),
            colors=take(self.colors, torch.float32),
        )

    def scatter(self, ws: WorkingSet) -> None:
        """Write a working set back to storage and mark its blocks dirty (for meshing)."""
        idx = ws.slots.to(self.storage_device)
        dev = self.storage_device

        new = [ws.values.to(self.values.dtype), ws.weights.to(self.weights.dtype),
               ws.labels.clamp(0, 32767).to(self.labels.dtype), ws.scores.to(self.scores.dtype),
               ws.colors.round().clamp(0, 255).to(self.colors.dtype)]
        changed = self.dirty_rule(ws.slots, *new)
        fields = (self.values, self.weights) if self.geometry_only else (self.values, self.weights, self.labels,
                                                                         self.scores, self.colors)
        for t, src in zip(fields, new):
            t.index_copy_(0, idx, src.to(dev))
        if self.cache is not None:  # the host copy is newer now
            self.cache.drop(ws.slots)
        self.mark_changed(ws.slots[changed])

    # ------------------------------------------------------------------ voxel access
    def read_voxels(self, voxels: torch.Tensor) -> "VoxelData":
        """Values at (N, 3) int64 voxel coordinates; unallocated voxels read (+trunc, 0, 0, 0)."""
        b = self.config.block_size
        voxels = voxels.to(self.compute_device, torch.int64)
        blocks = torch.div(voxels, b, rounding_mode="floor")
        local = voxels - blocks * b
        lin = (local[:, 0] * b + local[:, 1]) * b + local[:, 2]
        slots = self.lookup(blocks)
        found = slots >= 0
        s = slots.clamp_min(0).to(self.storage_device)
        li = lin.to(self.storage_device)

        def read(t: torch.Tensor, fill: float) -> torch.Tensor:
            if t.shape[0] == 0 or t.shape[1] == 0:  # no blocks, or a field a geometry-only map lacks
                return torch.full((voxels.shape[0],), fill, device=self.compute_device)
            v = t[s, li].to(self.compute_device, torch.float32)
            return torch.where(found, v, torch.full_like(v, fill))

        return VoxelData(
            coords=voxels,
            values=read(self.values, self.config.truncation_m),
            weights=read(self.weights, 0.0),
            labels=read(self.labels, 0.0).to(torch.int64),
            scores=read(self.scores, 0.0),
        )

    def all_voxels(self) -> "VoxelData":
        """Every voxel of every allocated block (in key order of the blocks)."""
        b = self.config.block_size
        slots = self.active_slots()
        dev = self.compute_device
        g = torch.arange(b, device=dev)
        local = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1).reshape(-1, 3)
        coords = (self.block_coords[slots][:, None, :] * b + local[None]).reshape(-1, 3)
        idx = slots.to(self.storage_device)

        def take(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
            if t.shape[1] == 0:  # a field a geometry-only map lacks: zeros
                return torch.zeros(coords.shape[0], dtype=dtype, device=dev)
            return t.index_select(0, idx).to(dev, dtype).reshape(-1)

        return VoxelData(coords=coords, values=take(self.values, torch.float32),
                         weights=take(self.weights, torch.float32), labels=take(self.labels, torch.int64),
                         scores=take(self.scores, torch.float32))


@dataclass(frozen=True)
class VoxelData:
    """Voxel coordinates (N, 3) int64 with their value (m), weight, label and score (N,)."""

    coords: torch.Tensor
    values: torch.Tensor
    weights: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor


def _zero_rows(t: torch.Tensor, idx: torch.Tensor) -> None:
    """Zero the slots `idx` of a (slots, ...) field, through an int64 view of its rows where their
    bytes allow it (torch fills uint8 rows one byte at a time: 1.2 against 0.16 ms for 1500
    colour blocks)."""
    rows = t.view(t.shape[0], -1)
    if rows.shape[1] == 0:  # a field a geometry-only map lacks
        return
    if rows.shape[1] * rows.element_size() % 8 == 0:
        rows = rows.view(torch.int64)
    rows.index_fill_(0, idx, 0)
