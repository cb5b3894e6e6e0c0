"""Poses far from the world origin (UTM-referenced robots): a clear, counted refusal beyond the
block key range and a warning where float32 coordinates lose detail, never a silent empty map."""

import logging

import numpy as np
import torch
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


def _origin_mapper(label_map, origin):
    from jointfusion_ros.core import IntegratorConfig, MapConfig, Mapper, MapperConfig, MeshConfig

    cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, origin_m=origin),
                       integrator=IntegratorConfig(classic_min_support=0), mesh=MeshConfig(min_weight=0.5))
    return Mapper(cfg, label_map)


def test_a_map_origin_keeps_utm_sized_poses_exact(label_map, tmp_path):
    """±1000 km at 1-2 cm: poses 1000 km (and 4000 km) out, with map_origin_m near them, give the
    map a pose at the world origin gives, and the outputs are exact world coordinates."""
    from plyfile import PlyData

    from jointfusion_ros.core.mapper import MapFileError
    from jointfusion_ros.outputs import write_outputs

    scene = analytic.demo_room()
    poses = analytic.orbit_poses(3, np.array([0.0, 0.0]), 1.0, 1.5, 0.6)
    frames = render_frames(scene, poses, labels=True)
    shift = np.array([1_000_123.0, -4_000_000.0, 12.0])
    far = []
    for f in frames:
        T = f.T_W_C.clone()
        T[:3, 3] += torch.as_tensor(shift, dtype=T.dtype)
        far.append(type(f)(f.depth_m, f.K, T, stamp_ns=f.stamp_ns, labels=f.labels))
    near_map, far_map = _origin_mapper(label_map, (0.0, 0.0, 0.0)), _origin_mapper(label_map, tuple(shift))
    for a, b in zip(frames, far):
        near_map.integrate(a)
        far_map.integrate(b)
    near_mesh, far_mesh = near_map.extract_mesh(), far_map.extract_mesh()
    assert near_mesh.n_vertices > 1000 and far_mesh.n_vertices == near_mesh.n_vertices
    assert np.abs(far_mesh.vertices - near_mesh.vertices).max() < 1e-4  # map coordinates: the same map
    assert np.array_equal(far_mesh.labels, near_mesh.labels)
    paths = write_outputs(far_map, tmp_path / "far")
    ply = PlyData.read(str(paths["mesh"]))["vertex"]
    assert ply["x"].dtype == np.float64  # doubles: millimetres survive at 4000 km
    world = np.stack([ply["x"], ply["y"], ply["z"]], 1)
    assert np.abs(world - (near_mesh.vertices.astype(np.float64) + shift)).max() < 1e-4
    assert np.percentile(np.abs(scene.sdf(world - shift)), 90) < 0.02  # on the true surface, in world coordinates
    # the map file keeps its origin; loading it under another origin is refused
    again = _origin_mapper(label_map, tuple(shift))
    again.load(paths["map"])
    assert again.map.n_blocks == far_map.map.n_blocks
    with pytest.raises(MapFileError, match="origin"):
        _origin_mapper(label_map, (0.0, 0.0, 0.0)).load(paths["map"])
    # without the origin the same poses are a clear refusal that names the remedy
    with pytest.raises(MapRangeError, match="map_origin_m"):
        _origin_mapper(label_map, (0.0, 0.0, 0.0)).integrate(far[0])
