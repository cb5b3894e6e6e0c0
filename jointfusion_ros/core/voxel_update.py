"""The per-voxel update shared by every apply pass (`kernels.apply_accumulators`, the CPU's
`splat_kernels.splat_blocks`, the projective kernels): the running averages of value, weight and
colour, the label rule, and whether an update can change the mesh. Warp functions only (inlined
into the kernels that call them); conventions as in `jointfusion_ros.core.kernels`."""

from __future__ import annotations

from typing import Any

import warp as wp

from jointfusion_ros.core.integration_parts import SCORE_SCALE

wp.set_module_options({"enable_backward": False})

# Label keys (`integration_parts.label_keys`): round(confidence * SCORE_SCALE) * 65536 + (65535 - label).


@wp.func
def update_label(stored_score: float, stored_label: int, key: wp.int64, vote: int, score_max: float) -> wp.vec2:
    """The label rule: (new label, new score) from the stored pair and the frame's best key."""
    frame_score = float(key >> wp.int64(16)) / SCORE_SCALE
    frame_label = 65535 - int(key & wp.int64(65535))
    if vote == 1:
        signed = stored_score - frame_score
        if frame_label == stored_label:
            signed = stored_score + frame_score
        label = stored_label
        if signed < 0.0:
            label = frame_label
        return wp.vec2(float(label), wp.min(wp.abs(signed), score_max))
    label = stored_label
    if frame_score >= stored_score:
        label = frame_label
    return wp.vec2(float(label), wp.max(stored_score, frame_score))


@wp.func
def store_color(colors: wp.array(dtype=wp.uint8), idx: int, value: float) -> int:
    """Store one colour channel; 1 where the stored byte changed."""
    new = wp.uint8(int(wp.clamp(wp.rint(value), 0.0, 255.0)))
    changed = int(0)
    if new != colors[idx]:
        changed = 1
    colors[idx] = new
    return changed


@wp.func
def store_label(labels: wp.array(dtype=wp.int16), scores: wp.array(dtype=Any), idx: int, key: wp.int64, vote: int,
                score_max: float) -> int:
    """The label rule on one voxel; 1 where its stored label or score changed."""
    ls = update_label(float(scores[idx]), int(labels[idx]), key, vote, score_max)
    label = wp.int16(wp.clamp(int(ls[0]), 0, 32767))
    score = scores.dtype(ls[1])
    changed = int(0)
    if label != labels[idx] or score != scores[idx]:
        changed = 1
    labels[idx] = label
    scores[idx] = score
    return changed


@wp.func
def mesh_relevant(w_old: float, w_new: float, v_old: float, v_new: float, other_changed: int, min_weight: float,
                  near_m: float) -> int:
    """1 where a voxel's update can change the mesh: its weight crossed the outlier threshold, or a
    voxel at or above it, inside the truncation band (not capped free space), changed its value,
    colour or label (`BlockMap.dirty_rule`, the eager twin)."""
    if (w_old >= min_weight) != (w_new >= min_weight):
        return 1
    if w_new >= min_weight and (wp.abs(v_old) < near_m or wp.abs(v_new) < near_m):
        if v_old != v_new or other_changed != 0:
            return 1
    return 0


@wp.func
def apply_voxel(idx: int, acc: wp.vec2, ac: wp.vec4, key: wp.int64, values: wp.array(dtype=Any),
                weights: wp.array(dtype=wp.float32), colors: wp.array(dtype=wp.uint8), labels: wp.array(dtype=wp.int16),
                scores: wp.array(dtype=Any), max_weight: float, vote: int, score_max: float, has_color: int,
                has_labels: int, min_weight: float, near_m: float) -> int:
    """One voxel's running averages (weight, weight x observation `acc`; weight x RGB and weight
    `ac`) and label rule (best key `key`, -1 for none) at storage index `idx`; 1 where the update
    matters for the mesh (`mesh_relevant`)."""
    w_old = weights[idx]
    v_old = float(values[idx])
    other = int(0)
    if has_color == 1 and ac[3] > 0.0:
        inv_den = 1.0 / (w_old + ac[3])  # one division for the three channels
        other += store_color(colors, idx * 3, (w_old * float(colors[idx * 3]) + ac[0]) * inv_den)
        other += store_color(colors, idx * 3 + 1, (w_old * float(colors[idx * 3 + 1]) + ac[1]) * inv_den)
        other += store_color(colors, idx * 3 + 2, (w_old * float(colors[idx * 3 + 2]) + ac[2]) * inv_den)
    w_new = w_old + acc[0]
    values[idx] = values.dtype((w_old * v_old + acc[1]) / w_new)
    weights[idx] = wp.min(w_new, max_weight)
    if has_labels == 1 and key >= wp.int64(0):
        other += store_label(labels, scores, idx, key, vote, score_max)
    return mesh_relevant(w_old, weights[idx], v_old, float(values[idx]), other, min_weight, near_m)
