"""Poses far from the world origin (UTM-referenced robots): a clear, counted refusal beyond the
block key range and a warning where float32 coordinates lose detail, never a silent empty map."""

import logging

import numpy as np
import pytest
from conftest import make_mapper, render_frames

from jointfusion_ros.core.mapper import MapRangeError
from jointfusion_ros.data import analytic


def _shifted(frames, dx):
    out = []
    for f in frames:
        T = f.T_W_C.clone()
        T[0, 3] += dx
        out.append(type(f)(f.depth_m, f.K, T, stamp_ns=f.stamp_ns))
    return out


def test_a_camera_beyond_the_key_range_is_refused_and_nearer_ones_warn(label_map, caplog):
    scene = analytic.demo_room()
    frames = render_frames(scene, analytic.orbit_poses(2, np.array([0.0, 0.0]), 1.0, 1.5, 0.6), labels=False)
    m = make_mapper(label_map, voxel_size_m=0.02)
    precision_m, range_m = m.coordinate_limits_m
    assert precision_m == pytest.approx(0.02 * 2**19) and range_m > 100_000  # 10.5 km; 167 km at 2 cm
    with pytest.raises(MapRangeError, match="km from the world origin"):
        m.integrate(_shifted(frames, 500_000.0)[0])
    assert m.map.n_blocks == 0  # nothing was allocated
    with caplog.at_level(logging.WARNING, logger="jointfusion"):
        m.integrate(_shifted(frames, 20_000.0)[0])
        m.integrate(_shifted(frames, 20_000.0)[1])
    assert sum("lose detail" in r.message for r in caplog.records) == 1  # once
    assert m.map.n_blocks > 0
