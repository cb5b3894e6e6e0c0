"""The host side of the CPU's binned splat (`splat_kernels`): the bins' sizes from the marking's
counts (or counted here), their prefix sums and cursors, the filing pass where extraction did
not file, and the launch of `splat_blocks` over row ranges of about equal work.

Runs are side-by-side CPU launches (`kernel_runtime.launch_runs`). The marking, extraction and
the filing passes split the rays the same way (`Bins.ray_bounds`), which keeps every bin in
sample order (see `splat_kernels`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from jointfusion_ros.core import kernel_runtime as kr
from jointfusion_ros.core.frame_work import Accumulators, FrameBlocks, FrameSamples, FrameStore, WorkBuffers

INDEX_MAX = (1 << 31) - 1  # Warp indexes arrays with int32
# The runs of `splat_blocks` are balanced by (ray, row) entries plus this many per row (the
# row's apply pass over B**3 voxels costs about as much as 30 entries, measured at B = 8)
ROW_WORK = 30


def t_bits(n_int: int) -> int:
    """Bits of the sample index in a bin entry `(ray << t_bits) | sample`."""
    return max(1, (n_int - 1).bit_length())


def entries_fit(n_rays: int, n_int: int) -> bool:
    """Whether a frame's bin entries fit int32."""
    return (n_rays << t_bits(n_int)) <= INDEX_MAX


def ray_bounds(n_rays: int, runs: int, per_ray: int) -> list[int]:
    """The first work items of `runs` launches over contiguous rays of `per_ray` items each: the
    one split of the rays that the marking, extraction and the filing passes share."""
    return [n_rays * r // runs * per_ray for r in range(runs + 1)]


@dataclass
class Bins:
    """A frame's bins: runs over contiguous rays, the first `n_int` samples of each ray, one
    entry `(ray << t_bits) | sample` per ray reaching a row, `sample` its first there.

    Attributes:
        start: (R + 1,) int64 first entry of every row's bin.
        cursors: (runs, R) int32 where run r files its next entry of each row.
        entries: (start[-1],) int32 the bins, filled (`filled`) by extraction or by `BinnedSplat`.
        refused: whether the memory budget refused some of the frame's blocks (the splat then
            checks every sample's lowest corner's block).
    """

    runs: int
    n_int: int
    t_bits: int
    start: torch.Tensor
    cursors: torch.Tensor
    entries: torch.Tensor
    refused: bool
    filled: bool = False

    def ray_bounds(self, n_rays: int) -> list[int]:
        """The runs' first samples (of `n_int` per ray), the marking's runs of rays."""
        return ray_bounds(n_rays, self.runs, self.n_int)


class BinnedSplat:
    """Bins and splats one frame at a time (CPU only).

    Args:
        threads: side-by-side launches (runs).
        buffers: the integrator's work arrays (counts and entries live there).
    """

    def __init__(self, threads: int, buffers: WorkBuffers) -> None:
        self.threads = threads
        self._buffers = buffers
        self._kernels = kr.splat_kernels_module()
        self._scratch = Accumulators(torch.device("cpu"))  # one B**3 scratch block per run

    def runs(self, n_rays: int) -> int:
        """Side-by-side launches for a frame of `n_rays` rays."""
        return max(1, min(self.threads, n_rays))

    def discard(self) -> None:
        """Forget the scratch blocks (after a failed frame, which may have left them non-zero)."""
        self._scratch.discard()

    def bins(self, samples: FrameSamples, n_int: int, table_args: list, n_rows: int,
             counts: torch.Tensor | None, refused: bool) -> Bins:
        """The bins of the frame's first `n_int` samples per ray, from the (runs, rows) int32
        `counts` of the marking, or counted here (`counts` None); `refused` as in `Bins`."""
        runs, bits = self.runs(samples.n_rays), t_bits(n_int)
        if counts is None:
            counts = self._buffers.get("counts", runs * n_rows, torch.int32).zero_().view(runs, n_rows)
            kr.launch_runs(self._kernels.bin_samples, ray_bounds(samples.n_rays, runs, n_int), n_int,
                           [0, *self._geometry(samples, n_int, table_args, bits, n_rows), counts.view(-1),
                            counts.view(-1)])
        start = torch.zeros(n_rows + 1, dtype=torch.int64)
        torch.cumsum(counts.sum(0), 0, out=start[1:])
        n_entries = int(start[-1])
        if n_entries > INDEX_MAX:
            raise ValueError(f"a frame's splat has {n_entries} (ray, block) entries, more than the kernels index")
        cursors = (start[:-1] + counts.cumsum(0) - counts).to(torch.int32)  # run r files after runs < r
        return Bins(runs, n_int, bits, start, cursors, self._buffers.get("bins", max(1, n_entries), torch.int32),
                    refused)

    def splat(self, samples: FrameSamples, table_args: list, blocks: FrameBlocks, bins: Bins, splat_args: list,
              store: FrameStore, label_args: list, dirty_args: list) -> None:
        """File the bins unless extraction did, then splat and apply row by row.

        Args:
            table_args: the kernels' (block size, shift, lo, dims, table) of the frame.
            splat_args: `splat_blocks`' (obs, band, has_color, rgb, has_labels, label_key,
                has_scale, ray_scale).
            label_args: (max_weight, vote, score_max).
            dirty_args: (min_weight, near_m, row_changed).
        """
        rows = blocks.n_rows
        block_size = int(table_args[0])
        wp = kr.warp_module()
        if not bins.filled:
            kr.launch_runs(self._kernels.bin_samples, bins.ray_bounds(samples.n_rays), bins.n_int,
                           [1, *self._geometry(samples, bins.n_int, table_args, bins.t_bits, rows),
                            bins.cursors.view(-1), bins.entries])
            bins.filled = True
        work = bins.start + ROW_WORK * torch.arange(rows + 1, dtype=torch.int64)
        cuts = torch.searchsorted(work, torch.arange(1, bins.runs, dtype=torch.int64) * int(work[-1]) // bins.runs)
        row_bounds = [0, *(min(int(c), rows) for c in cuts), rows]
        row_lo = (blocks.coords * block_size).to(torch.int32).contiguous()  # rows' first voxels
        scratch = self._scratch.get(bins.runs * block_size ** 3, bool(splat_args[2]), bool(splat_args[4]))
        kr.launch_runs(self._kernels.splat_blocks, row_bounds, 1,
                       [bins.start.to(torch.int32), bins.entries, wp.from_torch(row_lo, dtype=wp.vec3i),
                        *samples.args(), bins.n_int, *table_args, bins.t_bits, int(bins.refused), *splat_args,
                        *scratch,
                        store.row_slot, store.values, store.weights, store.colors, store.labels, store.scores,
                        *label_args, *dirty_args])

    @staticmethod
    def _geometry(samples: FrameSamples, n_int: int, table_args: list, bits: int, n_rows: int) -> list:
        """`bin_samples`' arguments from the samples to the row count."""
        return [*samples.args(), n_int, *table_args, bits, n_rows]
