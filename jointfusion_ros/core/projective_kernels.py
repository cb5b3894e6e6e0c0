"""Kernels that read the frame's images: the depth support filter, back-projection to rays,
and voxel-projective integration (classic projective fusion and ray profiles fused per voxel).

Conventions as in `jointfusion_ros.core.kernels` (work items `first_item + tid * per_thread + k`,
one row or block per thread on the CPU and one item per thread on CUDA, flat storage indexed
`slot * B**3 + local`); each kernel repeats the float operations of its eager twin in the same
order, so CPU results are bit-identical to it: `geometry.support_filtered`,
`geometry.rays_from_depth` and `eager.EagerIntegrator`'s projective paths.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from jointfusion_ros.core.kernels import local_ijk
from jointfusion_ros.core.voxel_update import mesh_relevant, store_color, store_label

wp.set_module_options({"enable_backward": False})


@wp.kernel
def support_filter(first_item: int, n_items: int, per_thread: int, depth: wp.array(dtype=wp.float32), width: int,
                   height: int, min_support: int, max_rel_diff: float, out: wp.array(dtype=wp.float32)):
    """`geometry.support_filtered`: a pixel keeps its depth where at least `min_support` of its 8
    neighbours are valid and within `max_rel_diff` of it (relative), else 0."""
    tid = wp.tid()
    first = first_item + tid * per_thread
    row = first / width  # one division per thread; the loop steps along the image
    col = first - row * width
    for k in range(per_thread):
        p = first + k
        if col == width:
            row += 1
            col = 0
        if p < n_items:
            d = depth[p]
            kept = float(0.0)
            if d > 0.0:
                tol = max_rel_diff * d
                support = int(0)
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        r = row + dy
                        c = col + dx
                        if (dy != 0 or dx != 0) and r >= 0 and c >= 0 and r < height and c < width:
                            q = depth[r * width + c]
                            if q > 0.0 and wp.abs(q - d) <= tol:
                                support += 1
                if support >= min_support:
                    kept = d
            out[p] = kept
            col += 1


@wp.kernel
def rays_from_pixels(first_item: int, n_items: int, per_thread: int, pixel_index: wp.array(dtype=wp.int64),
                     depth: wp.array(dtype=wp.float32), width: int, fx: wp.float64, fy: wp.float64, cx: wp.float64,
                     cy: wp.float64, skew: wp.float64, R_W_C: wp.mat33d, t_W_C: wp.vec3d,
                     points_W: wp.array(dtype=wp.vec3), dirs_W: wp.array(dtype=wp.vec3)):
    """`geometry.rays_from_depth` for the valid pixels `pixel_index`: each pixel's measured point
    and unit ray direction in the world frame, computed in float64 and stored in float32."""
    tid = wp.tid()
    first = first_item + tid * per_thread
    for k in range(per_thread):
        i = first + k
        if i < n_items:
            p = pixel_index[i]
            rows = p / wp.int64(width)
            row = wp.float64(rows)
            col = wp.float64(p - rows * wp.int64(width))
            z = wp.float64(depth[int(p)])
            y = (row - cy) / fy * z
            x = ((col - cx) - skew * (row - cy) / fy) / fx * z
            n = wp.max(wp.sqrt(x * x + y * y + z * z), wp.float64(1e-12))
            ux = x / n
            uy = y / n
            uz = z / n
            points_W[i] = wp.vec3(
                wp.float32(R_W_C[0, 0] * x + R_W_C[0, 1] * y + R_W_C[0, 2] * z + t_W_C[0]),
                wp.float32(R_W_C[1, 0] * x + R_W_C[1, 1] * y + R_W_C[1, 2] * z + t_W_C[1]),
                wp.float32(R_W_C[2, 0] * x + R_W_C[2, 1] * y + R_W_C[2, 2] * z + t_W_C[2]))
            dirs_W[i] = wp.vec3(
                wp.float32(R_W_C[0, 0] * ux + R_W_C[0, 1] * uy + R_W_C[0, 2] * uz),
                wp.float32(R_W_C[1, 0] * ux + R_W_C[1, 1] * uy + R_W_C[1, 2] * uz),
                wp.float32(R_W_C[2, 0] * ux + R_W_C[2, 1] * uy + R_W_C[2, 2] * uz))


@wp.func
def pixel_of(pc: wp.vec3, fx: float, fy: float, cx: float, cy: float, skew: float, width: int, height: int) -> int:
    """The flat index of the pixel nearest the projection of camera-frame point `pc`; -1 behind
    the camera or outside the image. One division (1 / z) and two products, not two divisions:
    the kernels that project every voxel of a frame's blocks ran 5-8 % faster."""
    z = pc[2]
    if z > 0.0:
        inv_z = 1.0 / z
        u = wp.rint((fx * pc[0] + skew * pc[1]) * inv_z + cx)
        v = wp.rint(fy * pc[1] * inv_z + cy)
        if u >= 0.0 and v >= 0.0 and u < float(width) and v < float(height):
            return int(v) * width + int(u)
    return -1


@wp.func
def fuse_voxel(idx: int, pix: int, observation: float, obs_weight: float, near: bool, max_weight: float,
               values: wp.array(dtype=Any),
               weights: wp.array(dtype=wp.float32), has_color: int, rgb: wp.array(dtype=wp.uint8),
               colors: wp.array(dtype=wp.uint8), has_labels: int, pixel_key: wp.array(dtype=wp.int64),
               labels: wp.array(dtype=wp.int16), scores: wp.array(dtype=Any), vote: int, score_max: float,
               min_weight: float, near_m: float) -> int:
    """A projective update of voxel `idx` from pixel `pix`: the running average of `observation`
    with weight `obs_weight` (1 but for the classic share of a blend, `IntegratorConfig.classic_blend`;
    `1.0 * x` is `x`, so weight 1 keeps the bits), colour and the label rule where `near`; 1
    where it matters for the mesh (`mesh_relevant`). The averages multiply by 1 / w_new (one
    division a voxel, not four)."""
    w_old = weights[idx]
    v_old = float(values[idx])
    w_new = w_old + obs_weight
    inv_w = 1.0 / w_new
    other = int(0)
    if has_color == 1 and near:
        for c in range(3):
            other += store_color(colors, idx * 3 + c,
                                 (w_old * float(colors[idx * 3 + c]) + obs_weight * float(rgb[pix * 3 + c])) * inv_w)
    values[idx] = values.dtype((w_old * v_old + obs_weight * observation) * inv_w)
    weights[idx] = wp.min(w_new, max_weight)
    if has_labels == 1 and near:
        key = pixel_key[pix]
        if key >= wp.int64(0):
            other += store_label(labels, scores, idx, key, vote, score_max)
    return mesh_relevant(w_old, weights[idx], v_old, float(values[idx]), other, min_weight, near_m)


@wp.func
def line_start(q0: wp.vec3i, R_C_W: wp.mat33, voxel_size_m: float, origin_frac_m: wp.vec3) -> wp.vec3:
    """The camera-frame centre of voxel `q0` (voxels from the camera's voxel; from integer
    offsets, so precise far from the origin). The kernels take it for the first voxel of a line
    of a block (k = 0) and step along the line: voxel k of it is `start + float(k) * dline`, with
    `dline` the third column of R_C_W times the voxel size, as `eager._project_voxels` does."""
    return R_C_W * (wp.vec3(float(q0[0]), float(q0[1]), float(q0[2])) * voxel_size_m - origin_frac_m)


@wp.func
def projective_voxel(pc: wp.vec3, idx: int, fx: float, fy: float,
                     cx: float, cy: float, skew: float, width: int, height: int, depth: wp.array(dtype=wp.float32),
                     min_depth_m: float, max_depth_m: float, truncation_m: float, band_m: float, obs_weight: float,
                     max_weight: float, values: wp.array(dtype=Any), weights: wp.array(dtype=wp.float32),
                     has_color: int, rgb: wp.array(dtype=wp.uint8), colors: wp.array(dtype=wp.uint8),
                     has_labels: int, pixel_key: wp.array(dtype=wp.int64), labels: wp.array(dtype=wp.int16),
                     scores: wp.array(dtype=Any), vote: int, score_max: float, min_weight: float,
                     near_m: float) -> int:
    """The projective update of the voxel whose centre is at `pc` in the camera frame, stored
    at `idx`: 1 where it matters for the mesh."""
    pix = pixel_of(pc, fx, fy, cx, cy, skew, width, height)
    if pix >= 0:
        d = depth[pix]
        if d >= min_depth_m and d <= max_depth_m:
            sdf = d - pc[2]
            if sdf >= -truncation_m:
                return fuse_voxel(idx, pix, wp.min(sdf, truncation_m), obs_weight, wp.abs(sdf) <= band_m, max_weight,
                                  values, weights, has_color, rgb, colors, has_labels, pixel_key, labels, scores, vote,
                                  score_max, min_weight, near_m)
    return 0


@wp.kernel
def integrate_projective(first_item: int, n_items: int, per_thread: int, block_size: int, shift: int, row_slot: wp.array(dtype=wp.int32),
                         row_coords: wp.array(dtype=wp.vec3i), origin_vox: wp.vec3i, origin_frac_m: wp.vec3,
                         R_C_W: wp.mat33, fx: float, fy: float, cx: float, cy: float, skew: float,
                         width: int, height: int, depth: wp.array(dtype=wp.float32),
                         min_depth_m: float, max_depth_m: float,
                         voxel_size_m: float, truncation_m: float, band_m: float, obs_weight: float, max_weight: float,
                         values: wp.array(dtype=Any), weights: wp.array(dtype=wp.float32),
                         has_color: int, rgb: wp.array(dtype=wp.uint8), colors: wp.array(dtype=wp.uint8),
                         has_labels: int, pixel_key: wp.array(dtype=wp.int64), labels: wp.array(dtype=wp.int16),
                         scores: wp.array(dtype=Any), vote: int, score_max: float,
                         min_weight: float, near_m: float, row_changed: wp.array(dtype=wp.int32)):
    """Voxel-projective TSDF fusion (Curless-Levoy / KinectFusion): every voxel of the frame's
    blocks is projected to its nearest pixel and updated with `clamp(d(u, v) - z, max=trunc)`,
    weight `obs_weight`; voxels more than `truncation_m` behind the surface are left alone. Colour and the
    label rule apply where |sdf| <= `band_m`; `row_changed` as in `apply_accumulators`.

    A thread that takes a whole block (the CPU) walks it in three nested loops, without the
    per-voxel index arithmetic of the general case (11 % faster on one core); the voxels, their
    order and their arithmetic are the same, so are the bits. Both step along each voxel line of
    a block from its start (`line_start`), 4 % faster than a full projection per voxel."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    first = first_item + tid * per_thread  # per_thread divides nv: one row per thread
    row = first / nv
    slot_base = int(row_slot[row]) * nv
    corner = row_coords[row] * block_size - origin_vox
    dline = wp.vec3(R_C_W[0, 2], R_C_W[1, 2], R_C_W[2, 2]) * voxel_size_m
    changed = int(0)
    if per_thread == nv:
        for i in range(block_size):
            for j in range(block_size):
                line = (i * block_size + j) * block_size
                start = line_start(corner + wp.vec3i(i, j, 0), R_C_W, voxel_size_m, origin_frac_m)
                for k in range(block_size):
                    changed = changed | projective_voxel(
                        start + float(k) * dline, slot_base + line + k, fx, fy, cx, cy, skew, width, height, depth,
                        min_depth_m, max_depth_m, truncation_m, band_m, obs_weight, max_weight, values, weights,
                        has_color, rgb, colors, has_labels, pixel_key, labels, scores, vote, score_max, min_weight,
                        near_m)
    else:
        for k in range(per_thread):
            a = first + k
            if a < n_items:
                local = a - row * nv
                ijk = local_ijk(local, block_size, shift)
                start = line_start(corner + wp.vec3i(ijk[0], ijk[1], 0), R_C_W, voxel_size_m, origin_frac_m)
                changed = changed | projective_voxel(
                    start + float(ijk[2]) * dline, slot_base + local, fx, fy, cx, cy, skew, width, height, depth,
                    min_depth_m, max_depth_m, truncation_m, band_m, obs_weight, max_weight, values, weights,
                    has_color, rgb, colors, has_labels, pixel_key, labels, scores, vote, score_max, min_weight, near_m)
    if changed == 1:
        row_changed[row] = 1


@wp.func
def profile_voxel(ijk: wp.vec3i, pc: wp.vec3, idx: int, fx: float, fy: float, cx: float,
                  cy: float, skew: float, width: int, height: int, ray_of_pixel: wp.array(dtype=wp.int32),
                  centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.float32),
                  n_obs: int, first_offset: float, step: float, band_vox: float,
                  max_weight: float, values: wp.array(dtype=Any), weights: wp.array(dtype=wp.float32),
                  has_color: int, rgb: wp.array(dtype=wp.uint8), colors: wp.array(dtype=wp.uint8),
                  has_labels: int, pixel_key: wp.array(dtype=wp.int64), labels: wp.array(dtype=wp.int16),
                  scores: wp.array(dtype=Any), vote: int, score_max: float, min_weight: float,
                  near_m: float) -> int:
    """The update of the voxel at `ijk` (voxels from the camera's voxel; its centre at `pc` in
    the camera frame), stored at `idx`, from its pixel's ray profile: 1 where it matters for the
    mesh."""
    q = wp.vec3(float(ijk[0]), float(ijk[1]), float(ijk[2]))
    pix = pixel_of(pc, fx, fy, cx, cy, skew, width, height)
    if pix >= 0:
        ray = ray_of_pixel[pix]
        if ray >= 0:
            d = q - centres[ray]
            e = dirs[ray]
            along = d[0] * e[0] + d[1] * e[1] + d[2] * e[2]
            t = (along - first_offset) / step
            if t >= 0.0 and t <= float(n_obs - 1):
                j = wp.min(int(wp.floor(t)), n_obs - 2)
                fr = t - float(j)
                o = obs[ray * n_obs + j] * (1.0 - fr) + obs[ray * n_obs + j + 1] * fr
                return fuse_voxel(idx, pix, o, 1.0, wp.abs(along) <= band_vox, max_weight, values, weights, has_color,
                                  rgb, colors, has_labels, pixel_key, labels, scores, vote, score_max, min_weight,
                                  near_m)
    return 0


@wp.kernel
def integrate_profiles(first_item: int, n_items: int, per_thread: int, block_size: int, shift: int,
                       row_slot: wp.array(dtype=wp.int32), row_coords: wp.array(dtype=wp.vec3i), origin_vox: wp.vec3i,
                       origin_frac_m: wp.vec3, R_C_W: wp.mat33, fx: float, fy: float, cx: float, cy: float,
                       skew: float, width: int, height: int, ray_of_pixel: wp.array(dtype=wp.int32),
                       centres: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.float32),
                       n_obs: int, first_offset: float, step: float, voxel_size_m: float, band_vox: float,
                       max_weight: float, values: wp.array(dtype=Any), weights: wp.array(dtype=wp.float32),
                       has_color: int, rgb: wp.array(dtype=wp.uint8), colors: wp.array(dtype=wp.uint8),
                       has_labels: int, pixel_key: wp.array(dtype=wp.int64), labels: wp.array(dtype=wp.int16),
                       scores: wp.array(dtype=Any), vote: int, score_max: float,
                       min_weight: float, near_m: float, row_changed: wp.array(dtype=wp.int32)):
    """Ray observations fused per voxel (`splat_weight: "projective"`): every voxel of the frame's
    blocks is projected to its nearest pixel; where that pixel has a ray and the voxel lies inside
    the ray's observation window (`first_offset + step * [0, n_obs - 1]` voxels along the ray from
    the measured point, `centres` and voxel coordinates relative to `origin_vox`), it takes the
    observation interpolated linearly at its position, weight 1. Colour and the label rule apply
    within `band_vox` of the measured point; `row_changed` as in `apply_accumulators`. The
    nested loops of a whole-block thread as in `integrate_projective`."""
    tid = wp.tid()
    nv = block_size * block_size * block_size
    first = first_item + tid * per_thread  # per_thread divides nv: one row per thread
    row = first / nv
    slot_base = int(row_slot[row]) * nv
    corner = row_coords[row] * block_size - origin_vox
    dline = wp.vec3(R_C_W[0, 2], R_C_W[1, 2], R_C_W[2, 2]) * voxel_size_m
    changed = int(0)
    if per_thread == nv:
        for i in range(block_size):
            for j in range(block_size):
                line = (i * block_size + j) * block_size
                start = line_start(corner + wp.vec3i(i, j, 0), R_C_W, voxel_size_m, origin_frac_m)
                for k in range(block_size):
                    changed = changed | profile_voxel(
                        corner + wp.vec3i(i, j, k), start + float(k) * dline, slot_base + line + k, fx, fy, cx, cy,
                        skew, width, height, ray_of_pixel, centres, dirs, obs, n_obs, first_offset, step, band_vox,
                        max_weight, values, weights, has_color, rgb, colors, has_labels, pixel_key, labels, scores,
                        vote, score_max, min_weight, near_m)
    else:
        for k in range(per_thread):
            a = first + k
            if a < n_items:
                local = a - row * nv
                ijk = local_ijk(local, block_size, shift)
                start = line_start(corner + wp.vec3i(ijk[0], ijk[1], 0), R_C_W, voxel_size_m, origin_frac_m)
                changed = changed | profile_voxel(
                    ijk + corner, start + float(ijk[2]) * dline, slot_base + local, fx, fy, cx, cy, skew, width,
                    height, ray_of_pixel, centres, dirs, obs, n_obs, first_offset, step, band_vox, max_weight,
                    values, weights, has_color, rgb, colors, has_labels, pixel_key, labels, scores, vote, score_max,
                    min_weight, near_m)
    if changed == 1:
        row_changed[row] = 1


# Explicit overloads for both storage dtypes (ahead-of-time compilation covers them too).
for _dtype in (wp.float16, wp.float32):
    _arr = wp.array(dtype=_dtype)
    wp.overload(integrate_projective, {"values": _arr, "scores": _arr})
    wp.overload(integrate_profiles, {"values": _arr, "scores": _arr})
