"""A device-resident cache of host-stored blocks, least recently used out (`storage: host` on CUDA).

With host storage the map's voxels live in (pinned) host memory, and a CUDA frame needs its few
thousand blocks on the device. Consecutive frames share most of their blocks (250-2000 new ones
of 5-6.6k touched per frame, measured on the test scenes), so the cache keeps recently used
blocks in device "lines" and copies only the misses host -> device; a line is written back to
the host when it is evicted dirty, or when a host reader (meshing, saving, the occupancy grid, the
eager path) asks for the storage (`BlockMap` flushes through `write_back` first).

The cache is device-agnostic: on a CPU-only machine the same code runs with CPU "lines" (the
tests drive it that way), so that its bookkeeping is tested where CI runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

FIELDS = ("values", "weights", "colors", "labels", "scores")


@dataclass
class CacheStats:
    """Counters since the cache was made (or cleared): blocks found, copied in, written back."""

    hits: int = 0
    misses: int = 0
    written_back: int = 0
    evicted: int = 0

    @property
    def hit_rate(self) -> float:
        n = self.hits + self.misses
        return self.hits / n if n else 0.0


class DeviceBlockCache:
    """Device copies of host blocks in `n_lines` lines, evicting the least recently used.

    Args:
        n_lines: blocks the cache holds.
        host: the host storage tensors by field name (`FIELDS`), each (slots, B^3[, 3]); only
            their row shape and dtype are used here.
        device: where the lines live (the compute device).
    """

    def __init__(self, n_lines: int, host: dict[str, torch.Tensor], device: torch.device) -> None:
        if n_lines < 1:
            raise ValueError(f"a device cache needs at least one line, got {n_lines}")
        self.n_lines = n_lines
        self.device = torch.device(device)
        self.lines = {name: torch.empty((n_lines,) + tuple(host[name].shape[1:]), dtype=host[name].dtype,
                                        device=self.device) for name in FIELDS}
        self.stats = CacheStats()
        self._pin = self.device.type == "cuda"
        self.clear()

    def clear(self) -> None:
        """Forget every line (without writing anything back)."""
        self.line_slot = torch.full((self.n_lines,), -1, dtype=torch.int64)  # host slot held by each line
        self.slot_line = torch.full((0,), -1, dtype=torch.int64)  # line of each host slot, -1 if none
        self.last_used = torch.zeros(self.n_lines, dtype=torch.int64)
        self.dirty = torch.zeros(self.n_lines, dtype=torch.bool)
        self.tick = 0
        self.stats = CacheStats()

    @property
    def n_dirty(self) -> int:
        return int(self.dirty.sum())

    def _track(self, n_slots: int) -> None:
        if self.slot_line.shape[0] < n_slots:
            grown = torch.full((n_slots,), -1, dtype=torch.int64)
            grown[: self.slot_line.shape[0]] = self.slot_line
            self.slot_line = grown

    def acquire(self, host: dict[str, torch.Tensor], slots: torch.Tensor) -> torch.Tensor | None:
        """Lines holding the (M,) unique host `slots` (copying the misses in), as (M,) int32 on
        the device; None when M exceeds the cache (the caller copies the frame instead).

        Evicted dirty lines are written back to `host` first. The returned lines count as used
        now; they are not written back until `mark_dirty` marks them and they are flushed or
        evicted.
        """
        slots = slots.to("cpu", torch.int64)
        m = int(slots.shape[0])
        if m > self.n_lines:
            return None
        self.tick += 1
        self._track(int(host["values"].shape[0]))
        lines = self.slot_line[slots]
        miss = torch.nonzero(lines < 0, as_tuple=True)[0]
        n_miss = int(miss.shape[0])
        self.stats.hits += m - n_miss
        self.stats.misses += n_miss
        if n_miss:
            free = torch.nonzero(self.line_slot < 0, as_tuple=True)[0]
            if free.shape[0] < n_miss:
                busy = torch.zeros(self.n_lines, dtype=torch.bool)
                busy[lines[lines >= 0]] = True  # lines this frame uses are not evicted
                candidates = torch.nonzero((self.line_slot >= 0) & ~busy, as_tuple=True)[0]
                need = n_miss - int(free.shape[0])
                order = torch.argsort(self.last_used[candidates], stable=True)
                victims = candidates[order[:need]]
                self._write_back_lines(host, victims[self.dirty[victims]])
                self.slot_line[self.line_slot[victims]] = -1
                self.line_slot[victims] = -1
                self.stats.evicted += int(victims.shape[0])
                free = torch.sort(torch.cat([free, victims])).values
            new = free[:n_miss]
            src = slots[miss]
            dev_new = new.to(self.device)
            for name in FIELDS:
                rows = host[name].index_select(0, src)
                if self._pin:
                    rows = rows.pin_memory()
                self.lines[name].index_copy_(0, dev_new, rows.to(self.device, non_blocking=True))
            self.line_slot[new] = src
            self.slot_line[src] = new
            self.dirty[new] = False
            lines[miss] = new
        self.last_used[lines] = self.tick
        return lines.to(self.device, torch.int32)

    def mark_dirty(self, lines: torch.Tensor) -> None:
        """The (M,) lines were written on the device (the host copy is stale until a write-back)."""
        self.dirty[lines.to("cpu", torch.int64)] = True

    def write_back(self, host: dict[str, torch.Tensor]) -> int:
        """Copy every dirty line to `host` (the lines stay cached, clean); returns how many."""
        dirty = torch.nonzero(self.dirty, as_tuple=True)[0]
        self._write_back_lines(host, dirty)
        return int(dirty.shape[0])

    def _write_back_lines(self, host: dict[str, torch.Tensor], lines: torch.Tensor) -> None:
        if lines.numel() == 0:
            return
        dst = self.line_slot[lines]
        idx = lines.to(self.device)
        for name in FIELDS:
            host[name].index_copy_(0, dst, self.lines[name].index_select(0, idx).to("cpu"))
        self.dirty[lines] = False
        self.stats.written_back += int(lines.shape[0])

    def drop(self, slots: torch.Tensor) -> None:
        """Forget the lines of (M,) host slots without writing them back (freed or overwritten
        on the host)."""
        slots = slots.to("cpu", torch.int64)
        slots = slots[slots < self.slot_line.shape[0]]
        lines = self.slot_line[slots]
        lines = lines[lines >= 0]
        self.line_slot[lines] = -1
        self.dirty[lines] = False
        self.slot_line[slots] = -1


__all__ = ["FIELDS", "CacheStats", "DeviceBlockCache"]
