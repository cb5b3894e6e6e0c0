"""Compiled kernels of the map core, written once for the CPU and CUDA with NVIDIA Warp.

Every kernel walks a flat range of work items, `first_item + tid * per_thread + k` for
`k < per_thread`, below `n_items`. On the CPU (Warp's CPU backend runs one thread at a time) a thread takes one ray's samples
or a run of voxels, so the loop overhead is paid once per ray; on CUDA a thread takes one item.
The launch helpers in `jointfusion_ros.core.kernel_runtime` choose `per_thread`. The kernels that read the
frame's images (support filter, rays, projective integration) are in `projective_kernels`; the
per-voxel update that every apply pass shares (running averages, label rule) in `voxel_update`.

Block sizes are powers of two (`MapConfig` checks it): the kernels shift where they would divide,
which keeps the per-voxel loops free of integer division (tens of cycles each).

Storage is addressed as in `BlockMap`: one flat array per field, voxel `(i, j, k)` of the block in
slot `s` at `s * B**3 + (i * B + j) * B + k`. A frame's blocks are found through a dense int32
table over the frame's block bounding box (`table[(x * dy + y) * dz + z]` = the block's row in the
frame, -1 for none); `row_slot[row]` is the block's storage slot. Per-frame accumulators are
indexed by row, `row * B**3 + local`, and the apply pass zeroes what it consumed, so they are
never cleared as a whole. That splat (`splat_samples`, `apply_accumulators`) is CUDA's; on the
CPU the splat runs binned by block (`splat_kernels`), with its bins counted by `mark_blocks`
and filled by `extract_samples`.

The arithmetic follows the eager reference (`jointfusion_ros.core.eager`) operation for
operation, in the same summation order on the CPU (one thread per ray, rays in order), so CPU
results are bit-identical to it where the reference sums in order (integration, colour, labels);
extraction sums 8 corners in a fixed order where the reference uses torch's reduction (equal
within float32 rounding). On CUDA the atomics sum in another order.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from jointfusion_ros.core.integration_parts import LABEL_TOUCH_MIN_WEIGHT
from jointfusion_ros.core.voxel_update import apply_voxel

wp.set_module_options({"enable_backward": False})


@wp.func
def table_row(table: wp.array(dtype=wp.int32), lo: wp.vec3i, dims: wp.vec3i, bx: int, by: int, bz: int) -> int:
    """Row of block (bx, by, bz) in the frame's dense table, -1 outside it or where it has none."""
    rx = bx - lo[0]
    ry = by - lo[1]
    rz = bz - lo[2]
    if rx < 0 or ry < 0 or rz < 0 or rx >= dims[0] or ry >= dims[1] or rz >= dims[2]:
        return -1
    return int(table[(rx * dims[1] + ry) * dims[2] + rz])


@wp.func
def sample_point(centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.float32),
                 ray: int, s: int) -> wp.vec3:
    """Sample s of a ray in voxel units: `centres[ray] + offsets[s] * dirs[ray]` (the float32
    operations of `geometry.sample_points_vox`)."""
    return centres[ray] + offsets[s] * dirs[ray]


@wp.func
def axis_weight(f: float, c: int) -> float:
    """Trilinear weight along one axis of the cell's corner c (0: the lower, 1: the upper) for
    the fractional position f: 1 - f or f."""
    if c == 1:
        return f
    return 1.0 - f


@wp.func
def corner_weight(c: int, fx: float, fy: float, fz: float) -> float:
    """Trilinear weight of corner c = (dx, dy, dz) bits (dz fastest): (wx * wy) * wz."""
    return (axis_weight(fx, (c >> 2) & 1) * axis_weight(fy, (c >> 1) & 1)) * axis_weight(fz, c & 1)


@wp.func
def block_of(v: wp.vec3i, shift: int) -> wp.vec3i:
    """Block coordinate of voxel v (floor division by the block size 2**shift)."""
    return wp.vec3i(v[0] >> shift, v[1] >> shift, v[2] >> shift)


@wp.func
def sample_cell(p: wp.vec3, block_size: int, shift: int):
    """The trilinear cell of a sample: the block of its lowest corner voxel, that voxel's (i, j, k)
    in the block, and the fractional position in the cell (p - floor(p))."""
    base = wp.vec3(wp.floor(p[0]), wp.floor(p[1]), wp.floor(p[2]))
    v0 = wp.vec3i(int(base[0]), int(base[1]), int(base[2]))
    b0 = block_of(v0, shift)
    return b0, v0 - b0 * block_size, p - base


@wp.func
def local_ijk(local: int, block_size: int, shift: int) -> wp.vec3i:
    """(i, j, k) of a block's voxel index `(i * B + j) * B + k`."""
    return wp.vec3i(local >> (2 * shift), (local >> shift) & (block_size - 1), local & (block_size - 1))


@wp.func
def corner_local(local0: wp.vec3i, block_size: int, c: int) -> int:
    """Local index of corner c when all 8 corners lie in the block of `local0`."""
    return ((local0[0] + ((c >> 2) & 1)) * block_size + local0[1] + ((c >> 1) & 1)) * block_size + local0[2] + (c & 1)


@wp.func
def wrap_local(local: int, block_size: int):
    """A corner's local coordinate along one axis and its block offset (0, or 1 where it lies in
    the +1 neighbour: `local` is then `block_size`)."""
    if local == block_size:
        return 0, 1
    return local, 0


@wp.func
def corner_index(table: wp.array(dtype=wp.int32), lo: wp.vec3i, dims: wp.vec3i, block_size: int,
                 block0: wp.vec3i, local0: wp.vec3i, c: int) -> wp.vec2i:
    """(row, local voxel index) of corner c of the cube whose lowest voxel lies at `local0` in
    block `block0`; row -1 where the frame has no block. A corner is in the same block or, from
    the block's last voxel layer, in the +1 neighbour (`wrap_local`), so no division is needed."""
    lx, dx = wrap_local(local0[0] + ((c >> 2) & 1), block_size)
    ly, dy = wrap_local(local0[1] + ((c >> 1) & 1), block_size)
    lz, dz = wrap_local(local0[2] + (c & 1), block_size)
    return wp.vec2i(table_row(table, lo, dims, block0[0] + dx, block0[1] + dy, block0[2] + dz),
                    (lx * block_size + ly) * block_size + lz)


CornerBases = wp.types.vector(length=8, dtype=wp.int32)


@wp.func
def corner_bases(table: wp.array(dtype=wp.int32), lo: wp.vec3i, dims: wp.vec3i, row_slot: wp.array(dtype=wp.int32),
                 nv: int, b0: wp.vec3i, base0: int, ex: int, ey: int, ez: int) -> CornerBases:
    """Storage offsets (`slot * B**3`) of the blocks holding a cell's corners, indexed by their
    block offset `(dx * 2 + dy) * 2 + dz` from block `b0` (offset `base0`); a cell on the block's
    last layer along the axes with `e*` 1 reaches the neighbours there. -1 where the frame has no
    block (and for offsets the cell does not reach). Each neighbour is looked up once, where the
    corner-by-corner `corner_index` looked it up for every corner in it."""
    out = CornerBases(-1)
    out[0] = base0
    for n in range(1, 8):
        dx = (n >> 2) & 1
        dy = (n >> 1) & 1
        dz = n & 1
        if dx <= ex and dy <= ey and dz <= ez:
            row = table_row(table, lo, dims, b0[0] + dx, b0[1] + dy, b0[2] + dz)
            if row >= 0:
                out[n] = int(row_slot[row]) * nv
    return out


@wp.func
def touched_before(b: wp.vec3i, prev_b0: wp.vec3i, prev_e: wp.vec3i) -> int:
    """1 where block b holds a corner of the ray's previous sample's cell (its lowest corner's
    block `prev_b0`, its last-layer flags `prev_e`; `prev_e` (-1, -1, -1) for no previous sample)."""
    d = b - prev_b0
    if d[0] >= 0 and d[0] <= prev_e[0] and d[1] >= 0 and d[1] <= prev_e[1] and d[2] >= 0 and d[2] <= prev_e[2]:
        return 1
    return 0


@wp.func
def same_cell_blocks(b0: wp.vec3i, e: wp.vec3i, prev_b0: wp.vec3i, prev_e: wp.vec3i) -> int:
    """1 where a sample's cell (lowest corner's block `b0`, last-layer flags `e`) reaches the same
    blocks as the ray's previous sample's (`prev_b0`, `prev_e`): most samples, none new to bin."""
    if b0[0] == prev_b0[0] and b0[1] == prev_b0[1] and b0[2] == prev_b0[2] and e[0] == prev_e[0] and (
            e[1] == prev_e[1] and e[2] == prev_e[2]):
        return 1
    return 0


@wp.func
def bin_segments(entry: int, b0: wp.vec3i, e: wp.vec3i, prev_b0: wp.vec3i, prev_e: wp.vec3i,
                 table: wp.array(dtype=wp.int32), lo: wp.vec3i, dims: wp.vec3i, fill: int, n_rows: int, run: int,
                 counts: wp.array(dtype=wp.int32), bins: wp.array(dtype=wp.int32)):
    """The binned splat's counting sort (`splat_kernels`) for one sample, whose cell's lowest
    corner lies in block `b0`, on the block's last voxel layer along the axes with `e` 1: count
    (`fill` 0) or file (`fill` 1: `counts` then holds run `run`'s cursors) `entry` in the bin of
    every row holding one of its corners that the ray's previous sample's cell (`prev_b0`,
    `prev_e`) did not reach. A ray's samples touch each block in one run of consecutive samples
    (their voxel coordinates are monotonic along the ray), so a row gets one entry per ray: its
    first sample there."""
    if same_cell_blocks(b0, e, prev_b0, prev_e) == 1:
        return
    for dx in range(e[0] + 1):
        for dy in range(e[1] + 1):
            for dz in range(e[2] + 1):
                b = wp.vec3i(b0[0] + dx, b0[1] + dy, b0[2] + dz)
                if touched_before(b, prev_b0, prev_e) == 0:
                    row = table_row(table, lo, dims, b[0], b[1], b[2])
                    if row >= 0:
                        c = run * n_rows + row
                        if fill == 1:
                            bins[counts[c]] = entry
                        counts[c] = counts[c] + 1


@wp.func
def ray_weight(has_scale: int, ray_scale: wp.array(dtype=wp.float32), ray: int) -> float:
    """The factor of ray `ray`'s splat weights: 1 (`has_scale` 0, unit weights keep their bits as
    x * 1.0 == x), `ray_scale[ray]` (1, one per ray: "density") or `ray_scale[0]` (2, one for the
    frame: "frame")."""
    if has_scale == 1:
        return ray_scale[ray]
    if has_scale == 2:
        return ray_scale[0]
    return 1.0


@wp.func
def last_layer(local: int, block_size: int) -> int:
    """1 where local coordinate `local` is on the block's last voxel layer (a cell's +1 corner is in
    the neighbour block), else 0."""
    if local == block_size - 1:
        return 1
    return 0


@wp.func
def last_layers(l0: wp.vec3i, block_size: int) -> wp.vec3i:
    """`last_layer` along each axis of a cell's lowest corner `l0`."""
    return wp.vec3i(last_layer(l0[0], block_size), last_layer(l0[1], block_size), last_layer(l0[2], block_size))


@wp.func
def mark(table: wp.array(dtype=wp.int32), idx: int):
    """Set `table[idx]` to 1, writing only where it is not yet: consecutive samples mark the same
    few entries, and threads side by side that write a shared cache line stall each other."""
    if table[idx] == 0:
        table[idx] = 1


@wp.kernel
def mark_blocks(first_item: int, n_items: int, per_thread: int, run: int, centres: wp.array(dtype=wp.vec3),
                dirs: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.float32), n_samples: int, apron: int,
                block_size: int, shift: int, lo: wp.vec3i, dims: wp.vec3i, table: wp.array(dtype=wp.int32),
                n_count: int, n_table: int, counts: wp.array(dtype=wp.int32)):
    """Mark (1) every block that holds a trilinear corner of a sample point, or with `apron` 0
    the block of the sample's own voxel. Sample `q` is `centres[r] + offsets[s] * dirs[r]` for
    ray `r = q / n_samples`, `s = q % n_samples` (voxel units; the same float32 operations as
    `geometry.sample_points_vox`, so the same points, without building them).

    With `n_count` > 0 (the CPU's binned splat, `splat_kernels`; one launch per `run` over
    contiguous rays) it also counts the bins' entries of the first `n_count` samples of every ray
    into `counts[run * n_table + entry]`: one per ray and block holding a corner of one of them
    (`bin_segments`), keyed by table entry until the blocks have rows."""
    tid = wp.tid()
    q0 = first_item + tid * per_thread
    ray = q0 / n_samples  # one division per thread; the loop steps to the next ray
    s = q0 - ray * n_samples
    prev_b0 = wp.vec3i(0)
    prev_e = wp.vec3i(-1)  # the previous sample's cell (`touched_before`); none before a ray's first
    for k in range(per_thread):
        q = q0 + k
        if s == n_samples:
            ray += 1
            s = 0
        if s == 0:
            prev_e = wp.vec3i(-1)
        if q < n_items:
            p = sample_point(centres, dirs, offsets, ray, s)
            s += 1
            v0 = wp.vec3i(int(wp.floor(p[0])), int(wp.floor(p[1])), int(wp.floor(p[2])))
            b0 = block_of(v0, shift)
            l0 = v0 - b0 * block_size  # the voxel's (i, j, k) in its block
            edge = l0 + wp.vec3i(1, 1, 1)  # == block_size on the last layer
            r = b0 - lo
            e0 = (r[0] * dims[1] + r[1]) * dims[2] + r[2]
            el = last_layers(l0, block_size)
            # counted: a sample of the splat (s is already the next sample's index) whose cell may
            # reach a block the previous sample's did not (`bin_segments`)
            counted = n_count > 0 and s <= n_count and same_cell_blocks(b0, el, prev_b0, prev_e) == 0
            mark(table, e0)
            if counted and touched_before(b0, prev_b0, prev_e) == 0:
                counts[run * n_table + e0] = counts[run * n_table + e0] + 1
            if apron == 1 and (edge[0] == block_size or edge[1] == block_size or edge[2] == block_size):
                for c in range(1, 8):  # constant: unrolled (9.3 ms; a loop over the last-layer axes, 11.0)
                    dx = (c >> 2) & 1
                    dy = (c >> 1) & 1
                    dz = c & 1
                    if (dx == 0 or edge[0] == block_size) and (dy == 0 or edge[1] == block_size) and (
                            dz == 0 or edge[2] == block_size):
                        e = ((r[0] + dx) * dims[1] + r[1] + dy) * dims[2] + r[2] + dz
                        mark(table, e)
                        if counted and touched_before(wp.vec3i(b0[0] + dx, b0[1] + dy, b0[2] + dz), prev_b0,
                                                      prev_e) == 0:
                            counts[run * n_table + e] = counts[run * n_table + e] + 1
            prev_b0 = b0
            prev_e = el


@wp.kernel
def extract_samples(first_item: int, n_items: int, per_thread: int, run: int, centres: wp.array(dtype=wp.vec3),
                    dirs: wp.array(dtype=wp.vec3), offsets: wp.array(dtype=wp.float32), n_samples: int,
                    block_size: int, shift: int, lo: wp.vec3i, dims: wp.vec3i, table: wp.array(dtype=wp.int32),
                    row_slot: wp.array(dtype=wp.int32), values: wp.array(dtype=Any),
                    weights: wp.array(dtype=wp.float32), truncation_m: float,
                    out_pixel: wp.array(dtype=wp.int32), out_values: wp.array(dtype=wp.float32),
                    out_weights: wp.array(dtype=wp.float32), n_int: int, t_bits: int, n_rows: int, cursors: wp.array(dtype=wp.int32),
                    bins: wp.array(dtype=wp.int32)):
    """Trilinear TSDF value and weight at every sample (`centres[r] + offsets[s] * dirs[r]`, as
    in `mark_blocks`), written to the network's (H * W, T) images at `out_pixel[r] * T + s`;
    unobserved corners read (+trunc, 0).

    With `n_rows` > 0 (the CPU's binned splat, one launch per `run` over the rays of the
    marking's runs, whose threads start at a ray's first sample) it also files the first `n_int`
    samples of every ray into their rows' bins (`bin_segments`, with run `run`'s cursors; entries
    `(ray << t_bits) | s`, s the ray's first sample in the row's block), as `splat_kernels.
    bin_samples` would, without redoing the geometry."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    q0 = first_item + tid * per_thread
    ray = q0 / n_samples  # one division per thread; the loop steps to the next ray
    s = q0 - ray * n_samples
    prev_b0 = wp.vec3i(0)
    prev_e = wp.vec3i(-1)  # the previous sample's cell (`touched_before`); none before a ray's first
    for k in range(per_thread):
        q = q0 + k
        if s == n_samples:
            ray += 1
            s = 0
        if s == 0:
            prev_e = wp.vec3i(-1)
        if q < n_items:
            p = sample_point(centres, dirs, offsets, ray, s)
            s += 1
            b0, l0, f = sample_cell(p, block_size, shift)
            fx = f[0]
            fy = f[1]
            fz = f[2]
            v = float(0.0)
            w = float(0.0)
            inner = l0[0] < block_size - 1 and l0[1] < block_size - 1 and l0[2] < block_size - 1
            row0 = table_row(table, lo, dims, b0[0], b0[1], b0[2])
            if n_rows > 0 and s <= n_int:  # s is already the next sample's index
                e = last_layers(l0, block_size)
                bin_segments((ray << t_bits) | (s - 1), b0, e, prev_b0, prev_e, table, lo, dims, 1, n_rows, run,
                             cursors, bins)
                prev_b0 = b0
                prev_e = e
            if row0 < 0:  # the lowest corner's block was refused (memory budget): unobserved
                v = truncation_m
            elif inner:  # all 8 corners in one block: one slot, the weights per axis
                base = int(row_slot[row0]) * nv + corner_local(l0, block_size, 0)
                for cx in range(2):
                    wx = axis_weight(fx, cx)
                    for cy in range(2):
                        wxy = wx * axis_weight(fy, cy)
                        for cz in range(2):
                            cw = wxy * axis_weight(fz, cz)  # corner_weight's (wx * wy) * wz, in its corner order
                            idx = base + (cx * block_size + cy) * block_size + cz
                            v = v + cw * float(values[idx])
                            w = w + cw * weights[idx]
            else:  # some corners lie in neighbour blocks: each one's storage offset looked up once
                bases = corner_bases(table, lo, dims, row_slot, nv, b0, int(row_slot[row0]) * nv,
                                     last_layer(l0[0], block_size), last_layer(l0[1], block_size),
                                     last_layer(l0[2], block_size))
                for cx in range(2):  # the corners in `corner_weight`'s order and arithmetic, as above
                    lx, dx = wrap_local(l0[0] + cx, block_size)
                    wx = axis_weight(fx, cx)
                    for cy in range(2):
                        ly, dy = wrap_local(l0[1] + cy, block_size)
                        wxy = wx * axis_weight(fy, cy)
                        for cz in range(2):
                            lz, dz = wrap_local(l0[2] + cz, block_size)
                            cw = wxy * axis_weight(fz, cz)
                            b = bases[(dx * 2 + dy) * 2 + dz]
                            val = truncation_m
                            wt = float(0.0)
                            if b >= 0:
                                idx = b + (lx * block_size + ly) * block_size + lz
                                val = float(values[idx])
                                wt = weights[idx]
                            v = v + cw * val
                            w = w + cw * wt
            o = out_pixel[ray] * n_samples + s - 1  # s is already the next sample's index
            out_values[o] = v
            out_weights[o] = w


@wp.kernel
def splat_samples(first_item: int, n_items: int, per_thread: int, part: int, n_parts: int,
                  centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                  offsets: wp.array(dtype=wp.float32), n_window: int, n_int: int,
                  block_size: int, shift: int, lo: wp.vec3i, dims: wp.vec3i, table: wp.array(dtype=wp.int32),
                  obs: wp.array(dtype=wp.float32), band: wp.array(dtype=wp.int32),
                  has_color: int, rgb: wp.array(dtype=wp.float32), has_labels: int,
                  label_key: wp.array(dtype=wp.int64), has_scale: int, ray_scale: wp.array(dtype=wp.float32),
                  acc_w: wp.array(dtype=wp.vec2), acc_c: wp.array(dtype=wp.vec4), acc_key: wp.array(dtype=wp.int64)):
    """Splat the first `n_int` samples of every ray (of `n_window`; sample `t` of ray `i` at
    `centres[i] + offsets[t] * dirs[i]`, as in `mark_blocks`) to their 8 corners: weight,
    weight x observation, and in the label band colour and the best label key. With `has_scale`
    1 a ray's corner weights are scaled by `ray_scale[ray]` (`splat_weight: "density"`), with 2
    every ray's by `ray_scale[0]` (`"frame"`); the label band test uses the unscaled weight.

    Only corners in blocks whose table row is `part` modulo `n_parts` are written: `n_parts`
    launches over all samples then share the work without colliding, and every voxel still sums
    its samples in ray order (the same bits as one launch with `n_parts` = 1)."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    first = first_item + tid * per_thread
    i = first / n_int  # one division per thread; (i, t) then advance
    t = first - i * n_int - 1
    for k in range(per_thread):
        q = first + k
        t = t + 1
        if t == n_int:
            t = 0
            i = i + 1
        if q < n_items:
            p = sample_point(centres, dirs, offsets, i, t)
            o = obs[q]
            in_band = band[t]
            ray_w = ray_weight(has_scale, ray_scale, i)
            b0, l0, f = sample_cell(p, block_size, shift)
            fx = f[0]
            fy = f[1]
            fz = f[2]
            inner = l0[0] < block_size - 1 and l0[1] < block_size - 1 and l0[2] < block_size - 1
            row0 = table_row(table, lo, dims, b0[0], b0[1], b0[2])
            n_corners = 8
            if row0 < 0:  # the lowest corner's block was refused (memory budget): the sample is dropped
                n_corners = 0
            own0 = row0 >= 0 and row0 % n_parts == part
            if inner and not own0:  # all 8 corners lie in another part's block
                n_corners = 0
            for c in range(n_corners):
                ri = wp.vec2i(row0, corner_local(l0, block_size, c))
                own = own0
                if not inner:  # some corners lie in a neighbour block
                    ri = corner_index(table, lo, dims, block_size, b0, l0, c)
                    own = ri[0] >= 0 and ri[0] % n_parts == part
                if own:
                    a = ri[0] * nv + ri[1]
                    cw = corner_weight(c, fx, fy, fz)
                    sw = cw * ray_w
                    wp.atomic_add(acc_w, a, wp.vec2(sw, sw * o))
                    if in_band == 1:
                        if has_color == 1:
                            wp.atomic_add(acc_c, a, wp.vec4(sw * rgb[i * 3], sw * rgb[i * 3 + 1], sw * rgb[i * 3 + 2], sw))
                        if has_labels == 1 and cw > LABEL_TOUCH_MIN_WEIGHT:
                            wp.atomic_max(acc_key, a, label_key[i])


@wp.kernel
def apply_accumulators(first_item: int, n_items: int, per_thread: int, block_size: int, row_slot: wp.array(dtype=wp.int32),
                       values: wp.array(dtype=Any), weights: wp.array(dtype=wp.float32),
                       colors: wp.array(dtype=wp.uint8), labels: wp.array(dtype=wp.int16),
                       scores: wp.array(dtype=Any), max_weight: float, vote: int, score_max: float,
                       has_color: int, has_labels: int,
                       acc_w: wp.array(dtype=wp.vec2), acc_c: wp.array(dtype=wp.vec4), acc_key: wp.array(dtype=wp.int64),
                       min_weight: float, near_m: float, row_changed: wp.array(dtype=wp.int32)):
    """Running averages and the label rule on every voxel a frame touched; zeroes the
    accumulators it read; `row_changed[row] = 1` where an update matters for the mesh."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    first = first_item + tid * per_thread  # per_thread divides nv: one row per thread
    row = first / nv
    base = int(row_slot[row]) * nv - row * nv
    for k in range(per_thread):
        a = first + k
        if a < n_items:
            acc = acc_w[a]
            if acc[0] > 0.0:
                ac = wp.vec4(0.0)
                if has_color == 1:
                    ac = acc_c[a]
                key = wp.int64(-1)
                if has_labels == 1:
                    key = acc_key[a]
                if apply_voxel(base + a, acc, ac, key, values, weights, colors, labels, scores, max_weight, vote,
                               score_max, has_color, has_labels, min_weight, near_m) == 1:
                    row_changed[row] = 1
                acc_w[a] = wp.vec2(0.0)
                if ac[3] > 0.0:
                    acc_c[a] = wp.vec4(0.0)
                if key >= wp.int64(0):
                    acc_key[a] = wp.int64(-1)


# Explicit overloads for both storage dtypes, so that ahead-of-time compilation (CUDA code
# generation is tested on CPU-only machines) covers the generic kernels too.
for _dtype in (wp.float16, wp.float32):
    _arr = wp.array(dtype=_dtype)
    wp.overload(extract_samples, {"values": _arr})
    wp.overload(apply_accumulators, {"values": _arr, "scores": _arr})
