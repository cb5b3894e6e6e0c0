"""The separate classic layer of a learned-plus-classic blend (`classic_blend_layer: separate`):
the learned map is the network's alone, the layer is classic fusion's alone, and every output
(mesh, occupancy grid, saved map) is their blend, equal to the post-hoc blend of two mappers."""

import dataclasses

import numpy as np
import pytest
import torch

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig, MeshConfig
from jointfusion_ros.core.classic_layer import blend_layers
from jointfusion_ros.core.fusion import NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.core.mapper import MapFileError
from jointfusion_ros.core.occupancy import occupancy_grid
from jointfusion_ros.data import analytic
from jointfusion_ros.resources import load_label_map

LM = load_label_map()
VOXEL = 0.02
SHARE = 0.25


@pytest.fixture(scope="module")
def frames():
    scene = analytic.demo_room()
    K = analytic.pinhole(40, 30, 75.0)
    out = []
    for i, T in enumerate(analytic.orbit_poses(4, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)):
        depth, labels = scene.render(K, T, 30, 40)
        rgb = scene.render_rgb(K, T, depth, labels, LM.palette())
        out.append(Frame(depth, K, T, stamp_ns=i, rgb=rgb, labels=labels))
    return out


def _mapper(learned=True, share=0.0, layer="separate", dtype="float32", cap=0.0, kernels="warp"):
    cfg = MapperConfig(map=MapConfig(voxel_size_m=VOXEL, truncation_m=4 * VOXEL, storage_dtype=dtype),
                       integrator=IntegratorConfig(classic_blend=share, classic_blend_layer=layer,
                                                   classic_blend_cap=cap, kernels=kernels),
                       mesh=MeshConfig(min_weight=0.5))
    fusion = NetworkFusion(ProjectiveSdfNet(9, VOXEL, 4 * VOXEL), 9, 7) if learned else None
    return Mapper(cfg, LM, fusion=fusion)


def _run(mapper, frames, mesh_each_frame=False):
    for f in frames:
        mapper.integrate(f)
        if mesh_each_frame:
            mapper.update_mesh()
    return mapper


def _same_layer(a, b, fields=("values", "weights")):
    sa, sb = a.active_slots(), b.active_slots()
    assert sa.numel() > 10
    assert torch.equal(a.block_coords[sa], b.block_coords[sb])
    for name in fields:
        assert torch.equal(getattr(a, name)[sa], getattr(b, name)[sb]), name


def _posthoc(frames, cap=float("inf")):
    """The learned mapper with the classic mapper's map blended in after all frames (the
    prototype's measurement), in float32 storage."""
    learned, classic = _run(_mapper(), frames), _run(_mapper(learned=False), [f.depth_only() for f in frames])
    base = learned.map.gather(learned.map.active_slots())
    c = classic.map.read_voxels(learned.map.all_voxels().coords)
    v, w = blend_layers(base.values, base.weights, c.values.reshape(base.values.shape),
                        c.weights.reshape(base.weights.shape), SHARE, cap)
    learned.map.scatter(dataclasses.replace(base, values=v, weights=w))
    learned.map.mark_all_changed()
    return learned, classic


def _sorted_vertices(mesh):
    return mesh.vertices[np.lexsort(mesh.vertices.T)]


def test_the_layers_hold_each_fusion_alone(frames):
    blended = _run(_mapper(share=SHARE), frames)
    alone = _run(_mapper(), frames)
    _same_layer(blended.map, alone.map, ("values", "weights", "labels", "scores", "colors"))
    classic = _run(_mapper(learned=False), [f.depth_only() for f in frames])
    _same_layer(blended.classic_layer.map, classic.map)
    assert blended.blend_fusion is None  # nothing is written into the learned map


@pytest.mark.parametrize("kernels,dtype", [("warp", "float16"), ("eager", "float32")])
def test_the_classic_layer_stores_geometry_only(frames, kernels, dtype):
    """The layer holds values and weights alone (6 bytes a voxel with float16 values, 8 with
    float32), the same as a full classic map of the depth; its missing fields read as zeros."""
    blended = _run(_mapper(share=SHARE, dtype=dtype, kernels=kernels), frames)
    layer = blended.classic_layer.map
    value_bytes = 2 if dtype == "float16" else 4
    assert layer.geometry_only and layer.bytes_per_voxel == value_bytes + 4
    assert blended.map.bytes_per_voxel == 2 * value_bytes + 9
    v = layer.config.voxels_per_block
    assert blended.storage_bytes == v * (blended.map.n_blocks * (2 * value_bytes + 9)
                                         + layer.n_blocks * (value_bytes + 4))
    assert layer.labels.numel() == layer.scores.numel() == layer.colors.numel() == 0
    classic = _run(_mapper(learned=False, dtype=dtype, kernels=kernels), [f.depth_only() for f in frames])
    _same_layer(layer, classic.map)
    slots = layer.active_slots()[:5]
    ws = layer.gather(slots)
    assert ws.labels.shape == (5, v) and ws.colors.shape == (5, v, 3) and not ws.labels.any()
    assert torch.equal(ws.values, layer.values[slots].float())
    everything = layer.all_voxels()
    assert everything.labels.shape == everything.values.shape and not everything.labels.any()
    some = layer.read_voxels(everything.coords[:100])
    assert torch.equal(some.values, everything.values[:100]) and not some.labels.any()
    # a frame with colour and labels fused straight into the layer: its depth alone (through a
    # device block cache, as a CUDA map with host storage has, too small for a frame or not)
    for cache_blocks in (8, 4096):
        layer_only = _mapper(share=SHARE, dtype=dtype, kernels=kernels).classic_layer
        layer_only.map.enable_device_cache(cache_blocks)
        for f in frames:
            layer_only.integrator.integrate(f, layer_only.fusion)
        _same_layer(layer_only.map, layer)


def test_the_mesh_and_occupancy_are_the_post_hoc_blend_and_follow_each_frame(frames):
    blended = _run(_mapper(share=SHARE), frames, mesh_each_frame=True)  # meshed incrementally
    posthoc, classic = _posthoc(frames)
    mesh, expected = blended.extract_mesh(), posthoc.extract_mesh()
    assert len(expected.vertices) > 500
    assert mesh.vertices.shape == expected.vertices.shape
    assert np.allclose(_sorted_vertices(mesh), _sorted_vertices(expected), atol=1e-5)
    # and the blend moved the surface: the learned map's own mesh differs
    own = _run(_mapper(), frames).extract_mesh()
    assert own.vertices.shape != mesh.vertices.shape or not np.allclose(_sorted_vertices(own),
                                                                         _sorted_vertices(mesh), atol=1e-4)
    band = (0.02, 0.5, 1.2, 0.5)
    grid = occupancy_grid(blended.map, *band, blended.classic_layer)
    ref = occupancy_grid(posthoc.map, *band)
    assert (grid.cells == 100).sum() > 10 and np.array_equal(grid.cells, ref.cells)


def test_a_saved_blend_loads_whole_and_bad_layers_are_refused(frames, tmp_path):
    a = _run(_mapper(share=SHARE), frames)
    path = tmp_path / "map.npz"
    a.save(path)
    b = _mapper(share=SHARE)
    b.load(path)
    _same_layer(a.map, b.map)
    _same_layer(a.classic_layer.map, b.classic_layer.map)
    assert np.allclose(_sorted_vertices(a.extract_mesh()), _sorted_vertices(b.extract_mesh()))
    plain = _mapper()  # a mapper without the layer loads the learned map alone
    plain.load(path)
    _same_layer(a.map, plain.map)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for change, message in ((lambda d: d.pop("classic_weights"), "incomplete classic layer"),
                            (lambda d: d.__setitem__("classic_values", d["classic_values"][:, :5]), "classic_values"),
                            (lambda d: d["classic_weights"].__setitem__((0, 0), -1.0), "negative weights"),
                            (lambda d: d["classic_values"].__setitem__((0, 0), np.nan), "not finite")):
        bad = {k: v.copy() for k, v in arrays.items()}
        change(bad)
        np.savez(tmp_path / "bad.npz", **bad)
        with pytest.raises(MapFileError, match=message):
            b.load(tmp_path / "bad.npz")
        _same_layer(a.map, b.map)  # a refused file leaves the map as it was
        _same_layer(a.classic_layer.map, b.classic_layer.map)
    b.reset()
    assert b.map.n_blocks == 0 and b.classic_layer.map.n_blocks == 0


def test_a_capped_blend_is_the_capped_post_hoc_blend(frames):
    capped = _run(_mapper(share=SHARE, cap=0.5), frames)
    assert capped.classic_layer.cap == 0.5
    mesh, expected = capped.extract_mesh(), _posthoc(frames, cap=0.5)[0].extract_mesh()
    assert mesh.vertices.shape == expected.vertices.shape
    assert np.allclose(_sorted_vertices(mesh), _sorted_vertices(expected), atol=1e-5)
    uncapped = _run(_mapper(share=SHARE), frames).extract_mesh()
    assert uncapped.vertices.shape != mesh.vertices.shape or not np.allclose(
        _sorted_vertices(uncapped), _sorted_vertices(mesh), atol=1e-4)
    for bad, message in (({"classic_blend_cap": -1.0}, ">= 0"), ({"classic_blend_cap": float("inf")}, ">= 0")):
        with pytest.raises(ValueError, match=message):
            IntegratorConfig(**bad)


def test_blend_layers_is_the_weighted_average():
    v, w = blend_layers(torch.tensor([0.1, 0.0, 0.3]), torch.tensor([2.0, 0.0, 0.0]), torch.tensor([-0.1, 0.05, 0.2]),
                        torch.tensor([4.0, 0.0, 8.0]), 0.25)
    assert torch.allclose(v, torch.tensor([(0.2 - 0.1) / 3.0, 0.0, 0.2]))
    assert torch.equal(w, torch.tensor([3.0, 0.0, 2.0]))
    v, w = blend_layers(torch.tensor([0.1]), torch.tensor([2.0]), torch.tensor([-0.1]), torch.tensor([40.0]), 0.25,
                        cap=1.0)
    assert torch.allclose(v, torch.tensor([(0.2 - 0.1) / 3.0])) and torch.equal(w, torch.tensor([3.0]))
    with pytest.raises(ValueError, match="layer shapes"):
        blend_layers(torch.zeros(2), torch.zeros(2), torch.zeros(3), torch.zeros(3), 0.5)
