"""The `~/points` cloud kept per chunk (`SurfacePoints`): the same points, with the same
attributes, as the welded mesh's vertices, with only changed chunks split again."""

import dataclasses

import numpy as np
from test_kernels import _frames, _mapper

from jointfusion_ros.core.mapper import points_of, weld_chunks
from jointfusion_ros.core.meshing import Mesh
from jointfusion_ros.core.surface_points import SurfacePoints, split_chunk_vertices


def _rows(points: Mesh) -> np.ndarray:
    """Every point's position bits and attributes, rows sorted (the cloud's order is free)."""
    a = np.concatenate([points.vertices.astype(np.float32).view(np.int32), points.colors.astype(np.int32),
                        points.labels[:, None].astype(np.int32),
                        points.confidence[:, None].astype(np.float32).view(np.int32)], axis=1)
    return a[np.lexsort(a.T[::-1])]


def _welded_points(chunks: dict, voxel_size_m: float) -> np.ndarray:
    return _rows(points_of(weld_chunks(chunks, voxel_size_m)))


def test_the_cloud_holds_the_welded_vertices_and_splits_only_changed_chunks():
    m = _mapper("warp")
    vs, c = m.config.map.voxel_size_m, m.mesh.mesher.chunk_voxels
    frames = _frames(n=5)
    for f in frames[:3]:
        m.integrate(f)
    m.refresh_mesh()
    chunks = m.mesh.chunks()
    cloud = SurfacePoints(c, vs)
    points = cloud.of(chunks)
    n_vertices = sum(mesh.n_vertices for mesh in chunks.values())
    assert len(chunks) > 3 and points.n_vertices < n_vertices  # chunk borders duplicated vertices
    assert np.array_equal(_rows(points), _welded_points(chunks, vs))
    assert cloud.splits == len(chunks)
    assert np.array_equal(_rows(cloud.of(chunks)), _rows(points)) and cloud.splits == len(chunks)  # all cached

    for f in frames[3:]:
        m.integrate(f)
    m.refresh_mesh()
    later = m.mesh.chunks()
    changed = [k for k in later if chunks.get(k) is not later[k]]
    assert 0 < len(changed) < len(later)
    before = cloud.splits
    assert np.array_equal(_rows(cloud.of(later)), _welded_points(later, vs))
    assert cloud.splits - before == len(changed)

    fewer = dict(later)
    gone = sorted(fewer)[len(fewer) // 2]
    del fewer[gone]
    assert np.array_equal(_rows(cloud.of(fewer)), _welded_points(fewer, vs))
    assert gone not in cloud._chunks  # a chunk no longer meshed leaves the cache


def test_vertices_on_a_shared_chunk_plane_merge_into_the_first_chunks_copy():
    """Two chunks compute a vertex of their shared plane to the same bits: the cloud keeps one,
    with the attributes of the chunk first in key order (as welding does); interior vertices
    and vertices near a voxel corner are told apart from those that cannot have a partner."""
    vs, c = 0.01, 16
    plane = np.array([[16.0, 3.25, 4.0], [16.0, 7.0, 9.5]])  # on x = 16 voxels, the border of chunks 0 and 1
    own_a = np.array([[5.5, 6.0, 7.0], [9.0, 9.0, 2.0005]])  # interior; near the voxel corner (9, 9, 2)
    own_b = np.array([[20.25, 1.0, 1.0]])

    def chunk(v: np.ndarray, label: int) -> Mesh:
        n = len(v)
        return Mesh((v * vs).astype(np.float32), np.zeros((0, 3), np.int32), np.full((n, 3), label, np.uint8),
                    np.full(n, label, np.int64), np.full(n, 0.1 * label, np.float32))

    chunks = {(1, 0, 0): chunk(np.concatenate([plane, own_b]), 2), (0, 0, 0): chunk(np.concatenate([own_a, plane]), 1)}
    alone, border = split_chunk_vertices((0, 0, 0), chunks[(0, 0, 0)], c, vs)
    assert alone.n_vertices == 1 and border.n_vertices == 3  # the corner-near vertex and the two on the plane
    points = SurfacePoints(c, vs).of(chunks)
    assert points.n_vertices == 5
    on_plane = np.isclose(points.vertices[:, 0], 16 * vs)
    assert on_plane.sum() == 2 and np.all(points.labels[on_plane] == 1)  # chunk (0, 0, 0)'s copies
    assert np.array_equal(_rows(points), _welded_points(chunks, vs))


def test_a_new_mesh_object_for_a_chunk_is_split_again():
    m = _mapper("warp")
    for f in _frames(n=3):
        m.integrate(f)
    m.refresh_mesh()
    chunks = m.mesh.chunks()
    assert chunks
    cloud = SurfacePoints(m.mesh.mesher.chunk_voxels, m.config.map.voxel_size_m)
    cloud.of(chunks)
    key = sorted(chunks)[0]
    relabelled = dict(chunks)
    relabelled[key] = dataclasses.replace(chunks[key], labels=np.full_like(chunks[key].labels, 7))
    points = cloud.of(relabelled)
    assert cloud.splits == len(chunks) + 1
    assert np.array_equal(_rows(points), _welded_points(relabelled, m.config.map.voxel_size_m))
