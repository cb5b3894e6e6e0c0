"""What the `Integrator` keeps and passes around for one frame: its blocks and their dense table
(`FrameBlocks`), its ray samples (`FrameSamples`), the voxel arrays the kernels address
(`FrameStore`), and the work arrays kept across frames (`Accumulators`, `WorkBuffers`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from jointfusion_ros.core import kernel_runtime as kr
from jointfusion_ros.core.block_map import BlockMap
from jointfusion_ros.core.device_cache import FIELDS
from jointfusion_ros.core.geometry import Rays


@dataclass
class FrameBlocks:
    """A frame's blocks and the dense table over their bounding box.

    Attributes:
        lo: (3,) lowest block coordinate of the box.
        dims: (3,) box size in blocks.
        table: (prod(dims),) int32: the block's row in the frame, -1 where none. Projective
            fusion walks the rows and never reads the table: there it keeps the marks (1, else 0).
        lin: (R,) int64 table index of each row.
        coords: (R, 3) int64 block coordinates of the rows, in packed-key order.
        slots: (R,) int32 storage slots of the rows.
    """

    lo: tuple[int, int, int]
    dims: tuple[int, int, int]
    table: torch.Tensor
    lin: torch.Tensor
    coords: torch.Tensor
    slots: torch.Tensor

    @property
    def n_rows(self) -> int:
        return int(self.slots.shape[0])


class Accumulators:
    """Per-row accumulators, kept across frames (the apply pass zeroes what it used): (weight,
    weight x observation) and (weight x RGB, weight) interleaved per voxel, so that a corner
    update touches one cache line per pair, and the best label key."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.n_voxels = 0
        self.tensors: dict[str, torch.Tensor] = {}

    def get(self, n_voxels: int, color: bool, labels: bool) -> list:
        """Warp arrays (w, c, key) for `n_voxels` row voxels; unused ones are 1-element dummies."""
        wp = kr.warp_module()
        if n_voxels > self.n_voxels:
            self.tensors = {}
            self.n_voxels = max(n_voxels, 2 * self.n_voxels)
        dev = self.device
        make = {"w": lambda n: torch.zeros((n, 2), device=dev), "c": lambda n: torch.zeros((n, 4), device=dev),
                "key": lambda n: torch.full((n,), -1, dtype=torch.int64, device=dev)}
        got = {}
        for name, want in (("w", True), ("c", color), ("key", labels)):
            if want and name not in self.tensors:
                self.tensors[name] = make[name](self.n_voxels)
            got[name] = self.tensors[name] if want else make[name](1)
        return [wp.from_torch(got["w"], dtype=wp.vec2), wp.from_torch(got["c"], dtype=wp.vec4),
                wp.from_torch(got["key"])]

    def discard(self) -> None:
        """Forget the accumulators (after a failed frame, which may have left them non-zero)."""
        self.tensors = {}


class WorkBuffers:
    """Per-frame work arrays kept across frames, by name: a fresh large tensor costs a page fault
    (and the kernel's page zeroing) at the first touch of every page, frame after frame."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._tensors: dict[str, torch.Tensor] = {}

    def get(self, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        """An uninitialised (n,) tensor; valid until the next `get` of the same name."""
        t = self._tensors.get(name)
        if t is None or t.numel() < n or t.dtype != dtype:
            t = torch.empty(max(n, 1, 0 if t is None else 2 * t.numel()), dtype=dtype, device=self.device)
            self._tensors[name] = t
        return t[:n]


def block_shift(block_size: int) -> int:
    """log2 of the (power-of-two) block size: the kernels shift instead of dividing."""
    return block_size.bit_length() - 1


@dataclass
class FrameSamples:
    """A frame's ray samples as the kernels make them: sample `s` of ray `r` is
    `centres[r] + offsets[s] * dirs[r]` in voxel units (`geometry.sample_points_vox`)."""

    centres: torch.Tensor  # (N, 3) float32 measured points / voxel size
    dirs: torch.Tensor  # (N, 3) float32 unit directions
    offsets: torch.Tensor  # (T,) float32 offsets along the ray, voxels

    @staticmethod
    def of(rays: Rays, offsets: torch.Tensor, voxel_size_m: float) -> "FrameSamples":
        return FrameSamples((rays.points_W / voxel_size_m).contiguous(), rays.dirs_W.contiguous(), offsets)

    @property
    def n_rays(self) -> int:
        return int(self.centres.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.offsets.shape[0])

    @functools.cached_property
    def _views(self) -> list:
        wp = kr.warp_module()
        return [wp.from_torch(self.centres, dtype=wp.vec3), wp.from_torch(self.dirs, dtype=wp.vec3)]

    def args(self) -> list:
        """The kernels' arguments (centres, dirs, offsets, T); the Warp views are made once."""
        return [*self._views, self.offsets, self.n_samples]


@dataclass
class FrameStore:
    """The flat voxel arrays the kernels address by `row_slot[row] * B**3 + local`: the map's own
    storage when it lives on the compute device, the device cache's lines (`DeviceBlockCache`)
    when the map has one and the frame fits it, else device copies of the frame's blocks."""

    row_slot: torch.Tensor
    values: torch.Tensor
    weights: torch.Tensor
    colors: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor
    slots: torch.Tensor | None  # storage slots of copied rows (None: in place or cached)
    lines: torch.Tensor | None = None  # cache lines of the rows (None: not cached)

    @staticmethod
    def open(block_map: BlockMap, slots: torch.Tensor) -> "FrameStore":
        m = block_map
        cache = m.cache
        if cache is not None:
            lines = cache.acquire(m.host_fields(), slots)
            if lines is not None:
                return FrameStore(lines, **{name: cache.lines[name].view(-1) for name in FIELDS}, slots=None, lines=lines)
        if m.storage_device == m.compute_device and cache is None:
            return FrameStore(slots, **{name: getattr(m, name).view(-1) for name in FIELDS}, slots=None)
        dev = m.compute_device
        idx = slots.to(torch.int64).to(m.storage_device)
        rows = torch.arange(slots.shape[0], dtype=torch.int32, device=dev)
        copies = {name: getattr(m, name).index_select(0, idx).to(dev, non_blocking=True).reshape(-1) for name in FIELDS}
        return FrameStore(rows, **copies, slots=idx)

    def close(self, block_map: BlockMap) -> None:
        """Mark cached rows dirty, or write copied rows back to the map's storage."""
        m = block_map
        if self.lines is not None:
            m.cache.mark_dirty(self.lines)
            return
        if self.slots is None:
            return
        idx = self.slots
        for name in FIELDS:
            dst = getattr(m, name)
            if dst.shape[1] == 0:  # a field a geometry-only map lacks
                continue
            dst.index_copy_(0, idx, getattr(self, name).reshape((-1,) + tuple(dst.shape[1:])).to(m.storage_device))
        if m.cache is not None:  # a frame too large for the cache: its lines of these blocks are stale
            m.cache.drop(idx)
