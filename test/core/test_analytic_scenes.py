"""Noise-free analytic scenes: TSDF, mesh and watertightness against the exact geometry."""

import numpy as np
import pytest
import torch
from conftest import boundary_edges, make_mapper, render_frames

from jointfusion_ros.data import analytic

VOXEL = 0.02


def _orbit(n, radius, height, target_z=0.0):
    return analytic.orbit_poses(n, np.array([0.0, 0.0]), radius, height, target_z)


def _fused(label_map, scene, poses, size=96, distance="ray", classic_mode="ray_splat", **kw):
    mapper = make_mapper(label_map, voxel_size_m=VOXEL, truncation_m=4 * VOXEL, distance=distance,
                         classic_mode=classic_mode, **kw)
    for frame in render_frames(scene, poses, size, size, hfov_deg=60.0):
        mapper.integrate(frame)
    return mapper


SPHERE = analytic.AnalyticScene((analytic.Sphere((0.0, 0.0, 0.0), 0.35, label=5),))
BOX = analytic.AnalyticScene((analytic.Box((0.0, 0.0, 0.0), (0.3, 0.22, 0.17), label=3),))
PLANE = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),))


def _sphere_poses():
    return _orbit(8, 1.0, 0.5) + _orbit(8, 0.9, -0.5) + [analytic.look_at(np.array([0, 0, 1.1]), np.zeros(3), np.array([0, 1.0, 0]))] + [analytic.look_at(np.array([0, 0, -1.1]), np.zeros(3), np.array([0, 1.0, 0]))]


def _scene_and_poses(name):
    if name == "plane":
        poses = [analytic.look_at(np.array([x, y, 1.0]), np.array([x * 0.2, y * 0.2, 0.0]))
                 for x, y in [(0, 0), (0.3, 0), (0, 0.3), (-0.3, -0.2)]]
        return PLANE, poses
    return (SPHERE if name == "sphere" else BOX), _sphere_poses()


def _off_edges(points, k_vox):
    """Points farther than k voxels from the box's edges (two faces near), or all for other scenes."""
    box = BOX.primitives[0]
    q = np.abs(points - np.array(box.centre)) - np.array(box.half_extents)
    return (q > -k_vox * VOXEL).sum(axis=1) < 2


@pytest.mark.parametrize("mode,distance", [("ray_splat", "ray"), ("ray_splat", "normal"), ("projective", "ray")])
@pytest.mark.parametrize("name", ["plane", "sphere", "box"])
def test_tsdf_and_mesh_match_the_true_surface(label_map, name, mode, distance):
    scene, poses = _scene_and_poses(name)
    mapper = _fused(label_map, scene, poses, distance=distance, classic_mode=mode)
    vox = mapper.map.all_voxels()
    centres = vox.coords.double().numpy() * VOXEL
    true = scene.sdf(centres)
    near = (np.abs(true) <= 0.5 * VOXEL) & (vox.weights.numpy() >= 2.0)
    if name == "box":
        near &= _off_edges(centres, 2)
    err = np.abs(vox.values.numpy()[near] - true[near]) / VOXEL
    assert near.sum() > 200
    mesh = mapper.extract_mesh()
    assert mesh.n_faces > 500
    d = np.abs(scene.sdf(mesh.vertices.astype(np.float64))) / VOXEL
    if mode == "projective":  # (without the depth support filter: the algorithm itself)
        # voxel-projective distances are z-distances: exact for frontal planes, over-estimated at
        # oblique views (median under half a voxel); behind a silhouette edge voxels see the
        # background and are carved, so the box's edges erode (2 voxels off them: 95 % of the
        # faces within 0.4 voxel, all but 1 % within 0.75; measured 0.34 and 0.63)
        assert np.median(err) <= (0.05 if name == "plane" else 0.5)
        if name == "box":
            off = d[_off_edges(mesh.vertices.astype(np.float64), 2)]
            assert np.percentile(off, 95) <= 0.4 and np.percentile(off, 99) <= 0.75
        else:
            assert np.percentile(d, 99) <= 0.5, f"99% of mesh vertices within {np.percentile(d, 99):.3f} voxel"
            assert d.max() <= 0.6
    else:
        if distance == "normal" or name == "plane":
            # along-ray distances over-estimate at oblique views of curved or tilted faces; the
            # normal-corrected distance and frontal views stay within a quarter voxel
            assert np.percentile(err, 95) <= 0.25, f"95th percentile TSDF error {np.percentile(err, 95):.3f} voxel"
        assert np.median(err) <= 0.25
        if name == "box":
            # marching cubes rounds a sharp 90-degree edge by up to ~0.8 voxel (a percent of the
            # vertices, more where weights pass the outlier threshold sooner); the faces stay within 0.5
            assert d.max() <= 1.0
            assert d[_off_edges(mesh.vertices.astype(np.float64), 1)].max() <= 0.5
        else:
            assert np.percentile(d, 99) <= 0.5, f"99% of mesh vertices within {np.percentile(d, 99):.3f} voxel"
            assert d.max() <= 0.6
    if name != "plane":
        assert boundary_edges(mesh.faces) == 0
        # the mesh spans several chunks and blocks, so there are seams to cross
        assert len(mapper.chunk_meshes()) >= 8


def test_float16_storage_matches_float32_reference(label_map):
    poses = _sphere_poses()
    meshes = []
    for dtype in ("float16", "float32"):
        mapper = _fused(label_map, SPHERE, poses, storage_dtype=dtype)
        meshes.append(mapper.extract_mesh())
    from scipy.spatial import cKDTree

    d, _ = cKDTree(meshes[1].vertices).query(meshes[0].vertices)
    # float16 spacing at 0.08 m is 6e-5 m; the meshes agree to a hundredth of a voxel
    assert d.max() < 0.01 * VOXEL, f"float16 mesh differs by up to {d.max() / VOXEL:.4f} voxel"
    assert abs(meshes[0].n_vertices - meshes[1].n_vertices) <= 0.01 * meshes[1].n_vertices


def test_labels_on_the_mesh_come_from_the_label_volume(label_map):
    scene = analytic.AnalyticScene((
        analytic.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), label=2),
        analytic.Box((0.0, 0.0, 0.15), (0.15, 0.15, 0.15), label=7),
    ))
    poses = _orbit(8, 0.9, 0.8, 0.1)
    mapper = _fused(label_map, scene, poses)
    mesh = mapper.extract_mesh()
    gt = scene.label_at(mesh.vertices.astype(np.float64))
    assert np.mean(mesh.labels == gt) > 0.97
    assert set(np.unique(mesh.labels)) <= {0, 2, 7}
    palette = label_map.palette()
    assert (mesh.colors[mesh.labels == 7] == palette[7]).all()
    assert np.all((mesh.confidence >= 0) & (mesh.confidence <= 1))
    assert torch.is_tensor(mapper.map.values)
