"""Blocks count as changed for meshing only where an update can move the mesh (issue 16): the
kernels and the eager reference mark the same blocks, the incremental mesh stays equal to a full
re-mesh, and repeated observations or voxels below the outlier threshold re-mesh nothing."""

import dataclasses

import numpy as np
import pytest
from test_kernels import _frames, _mapper

from jointfusion_ros.core import Mapper


def _changed(m: Mapper) -> set[tuple[int, int, int]]:
    dirty, _ = m.map.take_changed_blocks()
    return {tuple(c) for c in dirty.tolist()}


def _with_min_weight(m: Mapper, min_weight: float) -> Mapper:
    m.set_mesh_config(dataclasses.replace(m.config.mesh, min_weight=min_weight))
    m.map.take_changed_blocks()
    return m


@pytest.mark.parametrize("path", ["projective", "ray_splat", "learned"])
def test_kernels_and_eager_mark_the_same_blocks(path):
    frames = _frames(n=4)
    maps = {k: _with_min_weight(_mapper(k, mode="ray_splat" if path == "ray_splat" else "projective",
                                        learned=path == "learned"), 1.5) for k in ("eager", "warp")}
    seen = 0
    for f in frames:
        marked = {k: (m.integrate(f), _changed(m))[1] for k, m in maps.items()}
        assert marked["eager"] == marked["warp"]
        seen += len(marked["warp"])
        assert len(marked["warp"]) <= maps["warp"].map.n_blocks
    assert seen > 0


@pytest.mark.parametrize("kernels", ["warp", "eager"])
def test_the_incremental_mesh_equals_a_full_remesh(kernels):
    m = _with_min_weight(_mapper(kernels), 2.0)
    for f in _frames(n=5):
        m.integrate(f)
        m.refresh_mesh()  # chunk by chunk, from the blocks marked changed
    incremental = m.mesh.chunks()
    m.mesh.clear()
    m.map.mark_all_changed()
    m.refresh_mesh()
    full = m.mesh.chunks()
    assert set(incremental) == set(full) and len(full) > 3
    for key, mesh in full.items():
        assert np.array_equal(incremental[key].vertices, mesh.vertices), key
        assert np.array_equal(incremental[key].colors, mesh.colors) and np.array_equal(incremental[key].labels,
                                                                                         mesh.labels)


@pytest.mark.parametrize("kernels", ["warp", "eager"])
def test_voxels_below_the_outlier_threshold_and_repeated_views_re_mesh_nothing(kernels):
    frames = _frames(n=1)
    m = _with_min_weight(_mapper(kernels, dtype="float32"), 3.0)
    m.integrate(frames[0])
    assert m.map.n_blocks > 10 and _changed(m) == set()  # new blocks, weight 1 < 3: no mesh can change
    m.integrate(frames[0])
    assert _changed(m) == set()
    m.integrate(frames[0])  # weight 3 reaches the threshold: the surface appears
    third = _changed(m)
    assert len(third) > 0.3 * m.map.n_blocks
    m.integrate(frames[0])  # the same view again: values, colours and labels unchanged
    assert len(_changed(m)) < 0.05 * len(third)
    m.map.mark_all_changed()  # (every touched block, as before this rule)
    m.refresh_mesh()
    assert m.mesh.chunks()  # the view does hold a surface


def test_a_loaded_map_is_meshed_whole(tmp_path):
    m = _mapper("warp")
    for f in _frames(n=2):
        m.integrate(f)
    m.save(tmp_path / "map.npz")
    again = _mapper("warp")
    again.load(tmp_path / "map.npz")
    assert np.array_equal(again.extract_mesh().vertices, m.extract_mesh().vertices)
    assert sum(c.n_vertices for c in again.chunk_meshes().values()) == sum(c.n_vertices
                                                                            for c in m.chunk_meshes().values())


def test_chunk_volumes_hold_exactly_the_map_voxels_they_cover():
    """The mesher gathers a chunk's (C+1)^3 volume straight from the blocks it covers (its own and
    one voxel layer of its neighbours); it must equal reading those voxels one by one."""
    import torch

    m = _mapper("warp")
    for f in _frames(n=2):
        m.integrate(f)
    mesher = m.mesher
    chunks = mesher.chunks_of_blocks(m.map.block_coords[m.map.active_slots()])[:40]
    c = mesher.chunk_voxels + 1
    x = torch.arange(c)
    grid = torch.stack(torch.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
    for key, vol in mesher.volumes(chunks):
        coords = grid + torch.tensor(key) * mesher.chunk_voxels
        ref = m.map.read_voxels(coords)
        values = ref.values.numpy().reshape(c, c, c).copy()
        values[values == 0.0] = 1e-6 * m.config.map.truncation_m  # (the mesher's exact-zero rule)
        assert np.array_equal(vol.values, values), key
        assert np.array_equal(vol.labels, ref.labels.numpy().reshape(c, c, c)), key
        weights = ref.weights.numpy().reshape(c, c, c)
        assert np.array_equal(vol.valid, (weights > 0) & (weights >= m.config.mesh.min_weight)), key


@pytest.mark.parametrize("band", [(0.05, 0.1, 1.8, 0.5), (0.03, 0.4, 0.9, 1.5), (0.1, -1.0, 5.0, 0.0)])
def test_the_occupancy_grid_equals_the_voxel_by_voxel_reference(band):
    from jointfusion_ros.core.occupancy import occupancy_grid
    from jointfusion_ros.core.reference import occupancy_grid_reference

    m = _mapper("warp")
    for f in _frames(n=3):
        m.integrate(f)
    fast, slow = occupancy_grid(m.map, *band), occupancy_grid_reference(m.map, *band)
    assert np.array_equal(fast.cells, slow.cells) and fast.origin_xy_m == slow.origin_xy_m
    assert (fast.cells == 100).sum() > 10 and (fast.cells == 0).sum() > 10
