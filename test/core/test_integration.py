"""Extraction and integration: adjointness, agreement with the slow reference, weights, labels."""

import dataclasses

import numpy as np
import pytest
import torch

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig
from jointfusion_ros.core.block_map import BlockMap
from jointfusion_ros.core.fusion import ClassicFusion, NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.core.geometry import rays_from_depth
from jointfusion_ros.core.eager import PaddedLayout, corner_blocks
from jointfusion_ros.core.reference import ReferenceMap
from jointfusion_ros.data import analytic
from jointfusion_ros.resources import load_label_map

LM = load_label_map()


def _layout_and_points(seed=0):
    gen = torch.Generator().manual_seed(seed)
    # samples around block seams (block size 4) so the apron is exercised
    points = torch.rand((50, 6, 3), generator=gen) * 11.0 - 3.0
    coords = corner_blocks(points, 4)
    return PaddedLayout(coords, 4), points, gen


def test_integration_is_the_adjoint_of_extraction():
    layout, points, gen = _layout_and_points()
    r1, b = layout.n_rows + 1, 4
    x = torch.randn(r1 * b**3, generator=gen, dtype=torch.float64)
    x[-(b**3):] = 0.0  # the void row is not part of the map
    y = torch.randn(points.shape[:2], generator=gen, dtype=torch.float64)
    flat, w = layout.sample_stencil(points, void_row=r1 - 1)
    Ex = (x[flat] * w.double()).sum(-1)
    ETy = torch.zeros(r1 * b**3, dtype=torch.float64)
    ETy.index_add_(0, flat.reshape(-1), (w.double() * y[..., None]).reshape(-1))
    ETy[-(b**3):] = 0.0
    lhs, rhs = float((Ex * y).sum()), float((x * ETy).sum())
    assert abs(lhs - rhs) < 1e-9 * max(1.0, abs(lhs))
    assert torch.isfinite(Ex).all() and Ex.abs().sum() > 0
    # every corner of every sample has a row (corner_blocks allocated them all)
    assert int((flat >= layout.n_rows * b**3).sum()) == 0


def test_extraction_reads_a_linear_field_across_block_seams():
    layout, points, _ = _layout_and_points(1)
    b = 4
    r1 = layout.n_rows + 1
    g = torch.arange(b)
    local = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1)
    vox = layout.coords[:, None, None, None, :] * b + local
    a = torch.tensor([0.5, -0.25, 0.125], dtype=torch.float64)
    x = torch.zeros((r1, b, b, b), dtype=torch.float64)
    x[:-1] = vox.double() @ a
    flat, w = layout.sample_stencil(points, void_row=r1 - 1)
    Ex = (x.reshape(-1)[flat] * w.double()).sum(-1)
    assert torch.allclose(Ex, points.double() @ a, atol=1e-5)


def _tiny_frame():
    scene = analytic.AnalyticScene((analytic.Sphere((0.0, 0.0, 1.0), 0.3, label=5),
                                    analytic.Plane((0.0, 0.0, 1.6), (0.0, 0.0, -1.0), label=1)))
    K = analytic.pinhole(9, 7, 60.0)
    T = np.eye(4)
    depth, labels = scene.render(K, T, 7, 9)
    conf = np.linspace(0.2, 1.0, 63).reshape(7, 9).astype(np.float32)
    return Frame(depth, K, T, labels=labels, confidence=conf)


def _relabelled(frame: Frame, old: int, new: int, conf_scale: float) -> Frame:
    labels = frame.labels.clone()
    labels[labels == old] = new
    return dataclasses.replace(frame, labels=labels, confidence=frame.confidence * conf_scale)


@pytest.mark.parametrize("label_update", ["max", "vote"])
def test_fast_integration_matches_the_reference_implementation(label_update):
    first = _tiny_frame()
    # the sphere (label 5) is then seen twice as label 3, less confidently: labels flip or not
    frames = [first, _relabelled(first, 5, 3, 0.7), _relabelled(first, 5, 3, 0.7)]
    vs, trunc = 0.02, 0.08
    cfg = MapperConfig(map=MapConfig(voxel_size_m=vs, truncation_m=trunc, block_size=4, storage_dtype="float32"),
                       integrator=IntegratorConfig(label_update=label_update, label_score_max=1.5,
                                                   classic_mode="ray_splat", splat_weight="unit"))
    mapper = Mapper(cfg, label_map=LM)  # the reference splats unit weights (frame ones: test_kernels)
    for frame in frames:
        mapper.integrate(frame)
    fusion = mapper.fusion
    rays = rays_from_depth(first.depth_m, first.K, first.T_W_C, 0.05, 5.0)
    ref = ReferenceMap(vs, trunc, cfg.map.max_weight)
    obs = fusion.observations(rays.n, None, None).numpy()
    for frame in frames:
        labels = frame.labels.reshape(-1)[rays.pixel_index].numpy()
        conf = frame.confidence.reshape(-1)[rays.pixel_index].numpy()
        ref.integrate(rays.points_W.numpy().astype(np.float64), rays.dirs_W.numpy().astype(np.float64),
                      fusion.offsets_vox.numpy(), obs, labels, conf, label_update=label_update, label_score_max=1.5)
    # voxels whose reference weight is a float64 rounding residue (< 1e-4) read 0 in float32
    voxels = torch.tensor([v for v, w in ref.weights.items() if w > 1e-4])
    got = mapper.map.read_voxels(voxels)
    assert torch.allclose(got.weights, torch.tensor([ref.weights[tuple(v)] for v in voxels.tolist()]), atol=1e-4)
    assert torch.allclose(got.values, torch.tensor([ref.values[tuple(v)] for v in voxels.tolist()]), atol=1e-5)
    lab_voxels = torch.tensor([v for v in ref.labels if ref.weights[v] > 1e-4])
    got = mapper.map.read_voxels(lab_voxels)
    assert got.labels.tolist() == [ref.labels[tuple(v)] for v in lab_voxels.tolist()]
    assert torch.allclose(got.scores, torch.tensor([ref.scores[tuple(v)] for v in lab_voxels.tolist()]), atol=1e-5)
    assert mapper.map.n_blocks > 1  # the frame spans several blocks, so seams were crossed
    assert float(got.scores.max()) <= (1.5 if label_update == "vote" else 1.0) + 1e-6
    # max keeps the first, more confident sphere label; the vote lets two later frames outvote it
    n3, n5 = int((got.labels == 3).sum()), int((got.labels == 5).sum())
    if label_update == "max":
        assert n3 == 0 and n5 > 0
    else:
        assert n3 > 0 and n5 < n3


def test_vote_outvotes_a_confident_wrong_label_that_max_keeps():
    frame = _tiny_frame()
    wrong = dataclasses.replace(frame, labels=torch.full_like(frame.labels, 7),
                                confidence=torch.full_like(frame.confidence, 0.95))
    right = dataclasses.replace(frame, confidence=torch.full_like(frame.confidence, 0.6))
    got = {}
    for rule in ("max", "vote"):
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, block_size=4),
                           integrator=IntegratorConfig(label_update=rule))
        mapper = Mapper(cfg, label_map=LM)
        for f in (wrong, right, right):  # 0.95 wrong, then 2 x 0.6 right: the vote is 1.2 against 0.95
            mapper.integrate(f)
        vox = mapper.map.all_voxels()
        got[rule] = vox.labels[vox.scores > 0]
    assert bool((got["max"] == 7).all())
    assert float((got["vote"] == 7).float().mean()) < 0.02
    with pytest.raises(ValueError, match="label_update"):
        IntegratorConfig(label_update="median")


def test_network_path_with_the_classic_observation_matches_classic_fusion():
    frame = _tiny_frame()
    cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, block_size=4))
    classic = Mapper(cfg, LM)
    classic.fusion = ClassicFusion(0.02, 0.08, 0.08, 0.02, mode="ray_splat")  # the network's window (-4..+1)
    net = ProjectiveSdfNet(9, 0.02, 0.08)
    learned = Mapper(cfg, LM, fusion=NetworkFusion(net, 9, 6))
    for _ in range(2):
        classic.integrate(frame)
        learned.integrate(frame)
    # the network path also allocates the blocks of the 3 extracted-only samples (weight 0)
    seen = learned.map.all_voxels()
    seen = seen.coords[seen.weights > 0]
    a, b = classic.map.read_voxels(seen), learned.map.read_voxels(seen)
    assert seen.shape[0] > 1000
    assert torch.allclose(a.values, b.values, atol=1e-6) and torch.allclose(a.weights, b.weights, atol=1e-6)
    c = classic.map.all_voxels()
    assert int((c.weights > 0).sum()) == seen.shape[0]


def test_weights_are_capped_and_keep_growing_past_float16_range():
    cfg = MapConfig(voxel_size_m=0.02, truncation_m=0.08, block_size=4, max_weight=1e6)
    bm = BlockMap(cfg)
    alloc = bm.allocate(torch.tensor([[0, 0, 0]]), torch.zeros(3))
    ws = bm.gather(alloc.slots)
    ws.weights[:] = 3000.0
    bm.scatter(ws)
    ws = bm.gather(alloc.slots)
    ws.weights += 0.3
    bm.scatter(ws)
    assert torch.allclose(bm.gather(alloc.slots).weights, torch.full((1, 64), 3000.3), atol=1e-3)
    frame = _tiny_frame()
    capped = Mapper(MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, max_weight=1.5)), LM)
    for _ in range(5):
        capped.integrate(frame)
    assert float(capped.map.all_voxels().weights.max()) <= 1.5 + 1e-6


def test_empty_and_all_invalid_frames_change_nothing():
    mapper = Mapper(MapperConfig(), LM)
    depth = np.full((8, 8), np.nan, np.float32)
    depth[0, 0] = np.inf
    depth[1, 1] = -1.0
    result = mapper.integrate(Frame(depth, analytic.pinhole(8, 8), np.eye(4)))
    assert result.n_valid_rays == 0 and mapper.map.n_blocks == 0


def test_fusion_resolution_runs_the_learned_path_on_a_downsampled_frame():
    scene = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 1.5), (0.0, 0.0, -1.0), label=1),))
    K = analytic.pinhole(64, 48, 60.0)
    depth, labels = scene.render(K, np.eye(4), 48, 64)
    frame = Frame(depth, K, np.eye(4), labels=labels)
    maps = {}
    for res in (0, 32):
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08),
                           integrator=IntegratorConfig(fusion="v1", fusion_resolution=res))
        m = Mapper(cfg, LM, fusion=NetworkFusion(ProjectiveSdfNet(9, 0.02, 0.08), 9, 7))
        result = m.integrate(frame)
        maps[res] = (m, result)
    assert maps[0][1].n_valid_rays == 64 * 48 and maps[32][1].n_valid_rays == 32 * 24
    # the same plane: voxels observed at the lower resolution hold about the same values (the
    # ray-splat's average depends a little on the ray density)
    vox = maps[32][0].map.all_voxels()
    # the voxels with unit weights above 0.5: the frame splat weights scale the low-resolution
    # frame by (z_med / (f voxel))**2 (a frontal plane at 1.5 m, f half the full image's)
    scale = (1.5 / (K[0, 0] / 2 * 0.02)) ** 2
    seen = vox.coords[vox.weights > 0.5 * scale]
    full = maps[0][0].map.read_voxels(seen)
    low = maps[32][0].map.read_voxels(seen)
    near = full.values.abs() < 0.03
    assert int(near.sum()) > 200
    diff = (full.values[near] - low.values[near]).abs()
    assert float(diff.median()) < 1e-3 and float(diff.max()) < 0.25 * 0.02, (float(diff.median()), float(diff.max()))
    with pytest.raises(ValueError, match="fusion_resolution"):
        IntegratorConfig(fusion_resolution=-1)
