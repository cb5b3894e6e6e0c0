"""The CPU splat, binned by block: the ray-splat observation fused block by block, with the apply
pass in the same loop.

On CUDA, `kernels.splat_samples` + `kernels.apply_accumulators` scatter a frame's 8 corners per
sample into per-row accumulators (B**3 voxels per row, millions a frame) with atomics. On the
CPU that layout is slow: the accumulators do not stay in cache, and each of the side-by-side
launches must walk every sample to write only its own rows. Here the rays are sorted into
per-row bins first (a stable counting sort: `kernels.mark_blocks` counts the entries per block
while it marks, a prefix sum gives every run its cursors, `kernels.extract_samples` files the
entries while it reads; without extraction, or when the memory budget refused a block, the two
passes of `bin_samples` do it). A ray's samples reach a block in one run of consecutive samples
(their voxel coordinates are monotonic along the ray), so a row's bin holds one entry per ray
that reaches it, naming the ray's first sample there (`kernels.bin_segments`): about a quarter
of the entries of one per (sample, row), and the ray's data is read once per entry. Then
`splat_blocks` walks the rows: it splats each entry's samples into a scratch block of the
launch (B**3 voxels, in cache), applies it to the row's storage and leaves it clear.
Side-by-side launches take disjoint row ranges, so no work is done twice and no write collides.

Each row's bin lists its rays in order (every counting and filing run covers a contiguous,
ascending range of rays, and run r's entries follow run r - 1's) and each entry its samples in
order, so every voxel sums its samples in ray order: the same bits as `splat_samples` in one
launch, and as the eager reference. Conventions as in `jointfusion_ros.core.kernels`.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from jointfusion_ros.core.integration_parts import LABEL_TOUCH_MIN_WEIGHT
from jointfusion_ros.core.kernels import (axis_weight, bin_segments, last_layers, ray_weight, sample_cell,
                                          sample_point, table_row)
from jointfusion_ros.core.voxel_update import apply_voxel

wp.set_module_options({"enable_backward": False})


@wp.kernel
def bin_samples(first_item: int, n_items: int, per_thread: int, run: int, fill: int,
                centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.float32),
                n_window: int, n_int: int, block_size: int, shift: int, lo: wp.vec3i, dims: wp.vec3i,
                table: wp.array(dtype=wp.int32), t_bits: int, n_rows: int, counts: wp.array(dtype=wp.int32),
                bins: wp.array(dtype=wp.int32)):
    """Pass `fill` (0: count, 1: file) of the counting sort over samples `first_item` on, the
    first `n_int` of every ray (`counts` is (runs, rows); one launch per run, its threads
    starting at a ray's first sample). A row's bin holds one entry per ray reaching it,
    `(i << t_bits) | t` for ray i's first sample t there (`bin_segments`), which the splat
    unpacks without a division."""
    tid = wp.tid()
    first = first_item + tid * per_thread
    i = first / n_int
    t = first - i * n_int - 1
    prev_b0 = wp.vec3i(0)
    prev_e = wp.vec3i(-1)
    for k in range(per_thread):
        q = first + k
        t = t + 1
        if t == n_int:
            t = 0
            i = i + 1
        if t == 0:
            prev_e = wp.vec3i(-1)
        if q < n_items:
            b0, l0, f = sample_cell(sample_point(centres, dirs, offsets, i, t), block_size, shift)
            e = last_layers(l0, block_size)
            bin_segments((i << t_bits) | t, b0, e, prev_b0, prev_e, table, lo, dims, fill, n_rows, run, counts, bins)
            prev_b0 = b0
            prev_e = e


@wp.kernel
def splat_blocks(first_item: int, n_items: int, per_thread: int, run: int,
                 bin_start: wp.array(dtype=wp.int32), bins: wp.array(dtype=wp.int32),
                 row_lo: wp.array(dtype=wp.vec3i), centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.float32),
                 n_window: int, n_int: int, block_size: int, shift: int, lo: wp.vec3i, dims: wp.vec3i,
                 table: wp.array(dtype=wp.int32), t_bits: int, refused: int, obs: wp.array(dtype=wp.float32),
                 band: wp.array(dtype=wp.int32),
                 has_color: int, rgb: wp.array(dtype=wp.float32), has_labels: int,
                 label_key: wp.array(dtype=wp.int64), has_scale: int, ray_scale: wp.array(dtype=wp.float32),
                 acc_w: wp.array(dtype=wp.vec2), acc_c: wp.array(dtype=wp.vec4), acc_key: wp.array(dtype=wp.int64),
                 row_slot: wp.array(dtype=wp.int32), values: wp.array(dtype=Any),
                 weights: wp.array(dtype=wp.float32), colors: wp.array(dtype=wp.uint8),
                 labels: wp.array(dtype=wp.int16), scores: wp.array(dtype=Any), max_weight: float, vote: int,
                 score_max: float, min_weight: float, near_m: float, row_changed: wp.array(dtype=wp.int32)):
    """Splat and apply rows `first_item` on: for each of the row's entries, the ray's run of
    consecutive samples whose cells reach the row's block (the arithmetic of `splat_samples`),
    then `apply_voxel` on each voxel they reached. With `refused` 1 (the memory budget refused
    some of the frame's blocks) a sample whose lowest corner's block has no row is dropped, as in
    `splat_samples`; otherwise every sample's has one (the marking marked it). `acc_*` are the
    run's scratch block (B**3 voxels from `run * B**3`), clear on entry and left clear."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    s0 = run * nv
    first = first_item + tid * per_thread
    for k in range(per_thread):
        row = first + k
        if row < n_items:
            rl = row_lo[row]
            for e in range(bin_start[row], bin_start[row + 1]):
                packed = bins[e]
                i = packed >> t_bits
                centre = centres[i]
                d = dirs[i]
                ray_w = ray_weight(has_scale, ray_scale, i)
                # the ray's colour and label key, read once per entry (not per sample or corner)
                col = wp.vec4(0.0)
                key_i = wp.int64(-1)
                if has_color == 1:
                    col = wp.vec4(rgb[i * 3], rgb[i * 3 + 1], rgb[i * 3 + 2], 1.0)
                if has_labels == 1:
                    key_i = label_key[i]
                for t in range(packed & ((1 << t_bits) - 1), n_int):
                    p = centre + offsets[t] * d  # `sample_point`'s operations
                    b0, l0, f = sample_cell(p, block_size, shift)
                    v0 = l0 + b0 * block_size - rl  # the cell's lowest corner in this row's block
                    if v0[0] < -1 or v0[1] < -1 or v0[2] < -1 or v0[0] >= block_size or v0[1] >= block_size or (
                            v0[2] >= block_size):
                        break  # the ray has left the block (its samples reach it in one run)
                    dropped = int(0)
                    if refused == 1 and (v0[0] < 0 or v0[1] < 0 or v0[2] < 0):
                        if table_row(table, lo, dims, b0[0], b0[1], b0[2]) < 0:
                            dropped = 1  # its lowest corner's block was refused
                    if dropped == 0:
                        o = obs[i * n_int + t]
                        in_band = band[t]
                        # per axis: which of the cell's two corners (0: v0, 1: v0 + 1) lie in this
                        # block (local 0 ... B - 1), and their weights as `corner_weight` makes them
                        for cx in range(2):
                            lx = v0[0] + cx
                            if lx >= 0 and lx < block_size:
                                wx = axis_weight(f[0], cx)
                                for cy in range(2):
                                    ly = v0[1] + cy
                                    if ly >= 0 and ly < block_size:
                                        wxy = wx * axis_weight(f[1], cy)
                                        for cz in range(2):
                                            lz = v0[2] + cz
                                            if lz >= 0 and lz < block_size:
                                                a = s0 + (lx * block_size + ly) * block_size + lz
                                                cw = wxy * axis_weight(f[2], cz)  # corner_weight's (wx * wy) * wz
                                                sw = cw * ray_w
                                                if sw > 0.0:  # a zero weight adds nothing (nor leaves a key)
                                                    acc_w[a] = acc_w[a] + wp.vec2(sw, sw * o)
                                                    if in_band == 1:
                                                        if has_color == 1:
                                                            acc_c[a] = acc_c[a] + sw * col
                                                        if has_labels == 1 and cw > LABEL_TOUCH_MIN_WEIGHT:
                                                            acc_key[a] = wp.max(acc_key[a], key_i)
            base = int(row_slot[row]) * nv
            for v in range(nv):
                a = s0 + v
                acc = acc_w[a]
                if acc[0] > 0.0:
                    ac = wp.vec4(0.0)
                    if has_color == 1:
                        ac = acc_c[a]
                        acc_c[a] = wp.vec4(0.0)
                    key = wp.int64(-1)
                    if has_labels == 1:
                        key = acc_key[a]
                        acc_key[a] = wp.int64(-1)
                    if apply_voxel(base + v, acc, ac, key, values, weights, colors, labels, scores, max_weight, vote,
                                   score_max, has_color, has_labels, min_weight, near_m) == 1:
                        row_changed[row] = 1
                    acc_w[a] = wp.vec2(0.0)


for _dtype in (wp.float16, wp.float32):  # both storage dtypes, for ahead-of-time compilation
    _arr = wp.array(dtype=_dtype)
    wp.overload(splat_blocks, {"values": _arr, "scores": _arr})
