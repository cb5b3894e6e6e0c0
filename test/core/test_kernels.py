"""The Warp kernels against the eager PyTorch reference: bit-identical maps on the CPU.

Every fusion path (ray-splat classic, projective classic, learned), both label rules, colour,
both storage dtypes, eviction under a memory budget, and split CPU launches; then the runtime's
error for an unwritable kernel cache, CUDA code generation on a CPU-only machine (ahead of time),
and, where a GPU exists, the CUDA kernels themselves.
"""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig
from jointfusion_ros.core.fusion import ClassicFusion, NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.data import analytic
from jointfusion_ros.resources import load_label_map

LM = load_label_map()


def _frames(n=3, width=40, height=30, seed=0):
    """Demo-room frames with colour, labels and random confidences (ties and all)."""
    scene = analytic.demo_room()
    K = analytic.pinhole(width, height, 75.0)
    rng = np.random.default_rng(seed)
    frames = []
    for i, T in enumerate(analytic.orbit_poses(n, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)):
        depth, labels = scene.render(K, T, height, width)
        rgb = scene.render_rgb(K, T, depth, labels, LM.palette())
        conf = rng.choice([0.3, 0.5, 0.9], size=labels.shape).astype(np.float32)
        frames.append(Frame(depth, K, T, stamp_ns=i, rgb=rgb, labels=labels, confidence=conf))
    return frames


class _ConfidentSdfNet(ProjectiveSdfNet):
    """The stand-in network with a confidence head: per-ray confidences in [0.25, 1.75) that
    vary from pixel to pixel (`const`: one value for every ray)."""

    def __init__(self, n_samples, voxel_size_m, truncation_m, const=None):
        super().__init__(n_samples, voxel_size_m, truncation_m)
        self.const = const

    def forward_confidence(self, inputs):
        d = inputs.depth_m
        conf = torch.full_like(d, self.const) if self.const is not None else 0.25 + 1.5 * torch.frac(d * 37.0)
        return self(inputs), conf


def _mapper(kernels, mode="projective", learned=False, label_update="max", dtype="float16", max_blocks=400_000,
            threads=2, block_size=8, voxel=0.02, splat_weight="unit", confident=False, const=None, blend=0.0,
            layer="shared"):
    cfg = MapperConfig(map=MapConfig(voxel_size_m=voxel, truncation_m=4 * voxel, block_size=block_size,
                                     storage_dtype=dtype, max_blocks=max_blocks),
                       integrator=IntegratorConfig(kernels=kernels, classic_mode=mode, label_update=label_update,
                                                   kernel_threads=threads, label_score_max=1.5,
                                                   splat_weight=splat_weight, classic_blend=blend,
                                                   classic_blend_layer=layer, classic_blend_cap=0.0))
    fusion = None
    if learned:
        net = _ConfidentSdfNet(9, voxel, 4 * voxel, const) if confident else ProjectiveSdfNet(9, voxel, 4 * voxel)
        fusion = NetworkFusion(net, 9, 7)
    return Mapper(cfg, LM, fusion=fusion)


def _assert_same_maps(a: Mapper, b: Mapper):
    sa, sb = a.map.active_slots(), b.map.active_slots()
    assert sa.numel() > 10
    assert torch.equal(a.map.block_coords[sa], b.map.block_coords[sb])
    for name in ("values", "weights", "labels", "scores", "colors"):
        x, y = getattr(a.map, name)[sa], getattr(b.map, name)[sb]
        assert torch.equal(x, y), f"{name}: {int((x != y).sum())} voxels differ"


def _run_both(frames, **kw):
    maps = {}
    for kernels in ("eager", "warp"):
        m = _mapper(kernels, **kw)
        for f in frames:
            m.integrate(f)
        maps[kernels] = m
    return maps["eager"], maps["warp"]


@pytest.mark.parametrize("label_update", ["max", "vote"])
@pytest.mark.parametrize("path", ["projective", "ray_splat", "learned"])
def test_kernels_are_bit_identical_to_the_eager_reference(path, label_update):
    frames = _frames()
    eager, warp = _run_both(frames, mode="ray_splat" if path == "ray_splat" else "projective",
                            learned=path == "learned", label_update=label_update)
    _assert_same_maps(eager, warp)
    vox = warp.map.all_voxels()
    observed = vox.weights > 0
    # the frames really updated geometry, colour and labels
    assert int(observed.sum()) > 1000
    assert int((vox.labels[observed] > 0).sum()) > 100
    assert int(warp.map.colors.reshape(-1, 3)[warp.map.active_slots()].sum()) > 0


@pytest.mark.parametrize("path", ["ray_splat", "learned"])
def test_density_splat_weights_are_bit_identical_and_count_observations(path):
    """`splat_weight: "density"`: the kernels equal the eager reference; and where a frame sees a
    surface, its voxels gain about 1 (they gain (f * voxel / z)**2 < 1 with unit weights here)."""
    frames = _frames()
    kw = {"mode": "ray_splat", "learned": False} if path == "ray_splat" else {"learned": True}
    eager, warp = _run_both(frames, splat_weight="density", **kw)
    _assert_same_maps(eager, warp)
    unit = _mapper("warp", **kw)
    dens = _mapper("warp", splat_weight="density", **kw)
    unit.integrate(frames[0])
    dens.integrate(frames[0])
    near = lambda m: m.map.all_voxels().weights[m.map.all_voxels().values.abs() < 0.5 * 0.02]  # noqa: E731
    w_unit, w_dens = near(unit), near(dens)
    assert 0.3 < float(w_dens.median()) < 3.0
    assert float(w_unit.median()) < 0.5 * float(w_dens.median())


@pytest.mark.parametrize("path", ["ray_splat", "learned"])
def test_frame_splat_weights_rescale_each_frame_by_one_factor(path):
    """`splat_weight: "frame"`: the kernels equal the eager reference; after one frame every
    voxel holds its unit-weight weight times the one factor (z_med / (f * voxel))**2 of the
    frame's median depth, so near voxels still outweigh far ones, as with unit weights."""
    frames = _frames()
    kw = {"mode": "ray_splat", "learned": False} if path == "ray_splat" else {"learned": True}
    eager, warp = _run_both(frames, splat_weight="frame", **kw)
    _assert_same_maps(eager, warp)
    unit, per_frame = _mapper("warp", **kw), _mapper("warp", splat_weight="frame", **kw)
    unit.integrate(frames[0])
    per_frame.integrate(frames[0])
    w_unit, w_frame = unit.map.all_voxels().weights, per_frame.map.all_voxels().weights
    seen = w_unit > 0
    assert int(seen.sum()) > 1000 and torch.equal(seen, w_frame > 0)
    ratio = w_frame[seen] / w_unit[seen]
    depth = torch.as_tensor(frames[0].depth_m)
    K = torch.as_tensor(frames[0].K, dtype=torch.float64)
    expected = (float(depth[depth > 0].median()) / (float(torch.sqrt(K[0, 0] * K[1, 1])) * 0.02)) ** 2
    assert abs(expected - 1.0) > 0.2  # the test frame's scale is not 1
    assert float(ratio.max() / ratio.min()) < 1 + 1e-5 and float(ratio.median()) == pytest.approx(expected, rel=0.02)
    assert float(w_unit[seen].max()) > 2 * float(w_unit[seen].median())  # near voxels weigh more, in both


@pytest.mark.parametrize("splat_weight", ["unit", "frame", "density"])
def test_a_learned_confidence_scales_each_rays_weights_bit_identically(splat_weight):
    """A fusion network with a confidence head: the kernels equal the eager reference with
    per-ray confidences (binned and accumulator splat alike); one confidence c for every ray
    gives c times the weights and the same values."""
    frames = _frames()
    eager, warp = _run_both(frames, learned=True, confident=True, splat_weight=splat_weight)
    _assert_same_maps(eager, warp)
    accumulated = _mapper("warp", learned=True, confident=True, splat_weight=splat_weight)
    accumulated.integrator.binned_splat = False
    for f in frames:
        accumulated.integrate(f)
    _assert_same_maps(warp, accumulated)
    plain = _mapper("warp", learned=True, splat_weight=splat_weight)
    half = _mapper("warp", learned=True, confident=True, const=0.5, splat_weight=splat_weight)
    plain.integrate(frames[0])
    half.integrate(frames[0])
    a, b = plain.map.all_voxels(), half.map.all_voxels()
    seen = a.weights > 0
    assert int(seen.sum()) > 1000 and torch.equal(seen, b.weights > 0)
    assert torch.allclose(b.weights[seen], 0.5 * a.weights[seen], rtol=2e-3)  # float16 storage
    assert torch.allclose(b.values[seen], a.values[seen], atol=2e-3 * 0.08)


def test_the_frame_scale_takes_torchs_lower_median():
    from jointfusion_ros.core.integration_parts import lower_median

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 76800, 76801):
        x = torch.from_numpy(rng.uniform(0.3, 5.0, n).astype(np.float32))
        x[: n // 3] = x[0]  # ties
        assert lower_median(x) == float(x.median())


@pytest.mark.parametrize("dtype,block_size", [("float32", 8), ("float16", 4)])
def test_kernels_match_for_float32_storage_and_small_blocks(dtype, block_size):
    for path in ("projective", "learned"):
        eager, warp = _run_both(_frames(), learned=path == "learned", dtype=dtype, block_size=block_size)
        _assert_same_maps(eager, warp)


def test_kernels_match_under_a_memory_budget_with_eviction():
    frames = _frames(n=4)
    full = _mapper("warp")
    full.integrate(frames[0])
    budget = full.map.n_blocks // 2  # every frame overflows: evictions and refused blocks
    for path in ("projective", "learned"):
        eager, warp = _run_both(frames, learned=path == "learned", max_blocks=budget)
        assert warp.map.n_blocks <= budget
        _assert_same_maps(eager, warp)


def test_split_cpu_launches_give_the_same_map():
    frames = _frames()
    maps = []
    for threads in (1, 3):
        m = _mapper("warp", learned=True, threads=threads)
        for f in frames:
            m.integrate(f)
        maps.append(m)
    _assert_same_maps(*maps)


@pytest.mark.parametrize("path", ["projective", "ray_splat", "learned", "learned_per_voxel"])
def test_one_item_per_thread_the_cuda_layout_gives_the_same_map_on_the_cpu(path, monkeypatch):
    """CUDA launches one work item per thread; the CPU gives a thread a whole ray or block (the
    projective kernels then walk a block in nested loops). Both layouts run the same kernels on
    the CPU here and must write the same bits."""
    from jointfusion_ros.core import kernel_runtime

    kw = {"mode": "ray_splat" if path == "ray_splat" else "projective", "learned": path.startswith("learned"),
          "splat_weight": "projective" if path == "learned_per_voxel" else "unit"}
    frames = _frames()
    whole = _mapper("warp", **kw)
    for f in frames:
        whole.integrate(f)
    monkeypatch.setattr(kernel_runtime, "items_per_thread", lambda device, per_ray: 1)
    single = _mapper("warp", **kw)
    single.integrator.binned_splat = False  # the splat of CUDA's layout: per-row accumulators, then apply
    for f in frames:
        single.integrate(f)
    _assert_same_maps(whole, single)
    dirty = [m.map.take_changed_blocks()[0] for m in (whole, single)]
    assert dirty[0].shape[0] > 10 and torch.equal(dirty[0], dirty[1])


@pytest.mark.parametrize("path,splat_weight", [("learned", "unit"), ("learned", "density"), ("learned", "frame"),
                                               ("ray_splat", "unit")])
def test_the_binned_cpu_splat_writes_what_the_accumulator_splat_writes(path, splat_weight):
    """The CPU splat binned by block (`splat_kernels`, the default there; filed by extraction on
    the learned path, by its own pass on the ray-splat classic one) and the per-row accumulator
    splat that CUDA runs write the same bits, colour, labels and changed blocks included, with
    1, 2 and 3 runs side by side."""
    frames = _frames()
    maps = []
    kw = {"learned": True} if path == "learned" else {"mode": "ray_splat"}
    for threads, binned in ((2, False), (1, True), (2, True), (3, True)):
        m = _mapper("warp", splat_weight=splat_weight, threads=threads, **kw)
        assert m.integrator.binned_splat  # the default on the CPU
        m.integrator.binned_splat = binned
        for f in frames:
            m.integrate(f)
        maps.append(m)
    dirty = [m.map.take_changed_blocks()[0] for m in maps]
    for m, d in zip(maps[1:], dirty[1:]):
        _assert_same_maps(maps[0], m)
        assert dirty[0].shape[0] > 10 and torch.equal(dirty[0], d)


@pytest.mark.parametrize("path", ["ray_splat", "learned"])
def test_each_bin_holds_every_ray_reaching_its_block_once_at_its_first_sample_there(path):
    """The binned splat's bins (`kernels.bin_segments`; filed by extraction on the learned path,
    by `bin_samples` on the ray-splat one): row r's bin lists, in ray order, each ray one of
    whose first n_int samples has a trilinear corner in r's block, once, with the first such
    sample; recomputed here in torch from the samples."""
    from jointfusion_ros.core import binned_splat

    seen = []
    real = binned_splat.BinnedSplat.splat

    def capture(self, samples, table_args, blocks, bins, *args):
        real(self, samples, table_args, blocks, bins, *args)
        seen.append((samples, blocks, bins))

    kw = {"learned": True} if path == "learned" else {"mode": "ray_splat"}
    m = _mapper("warp", **kw)
    binned_splat.BinnedSplat.splat = capture
    try:
        for f in _frames(n=2):
            m.integrate(f)
    finally:
        binned_splat.BinnedSplat.splat = real
    samples, blocks, bins = seen[-1]
    b = m.map.config.block_size
    p = samples.centres[:, None, :] + samples.offsets[None, : bins.n_int, None] * samples.dirs[:, None, :]
    v0 = torch.floor(p).to(torch.int64)  # (N, n_int, 3) each sample's cell's lowest corner
    corners = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    blk = torch.div(v0[:, :, None, :] + corners, b, rounding_mode="floor")  # (N, n_int, 8, 3)
    lo = torch.tensor(blocks.lo)
    rel = blk - lo
    row = blocks.table[(rel[..., 0] * blocks.dims[1] + rel[..., 1]) * blocks.dims[2] + rel[..., 2]].to(torch.int64)
    n_rays, n_int = row.shape[:2]
    ray = torch.arange(n_rays)[:, None, None].expand_as(row)
    t = torch.arange(n_int)[None, :, None].expand_as(row)
    pair = row * n_rays + ray  # (row, ray) of every corner
    first = torch.full((blocks.n_rows * n_rays,), n_int, dtype=torch.int64)
    first.scatter_reduce_(0, pair.reshape(-1), t.reshape(-1), reduce="amin")
    reached = torch.nonzero(first < n_int, as_tuple=True)[0]
    expected_rows, expected_rays = reached // n_rays, reached % n_rays  # sorted by row, then ray
    assert int(bins.start[-1]) == reached.numel() > 100
    counts = torch.bincount(expected_rows, minlength=blocks.n_rows)
    assert torch.equal(bins.start[1:] - bins.start[:-1], counts)
    entries = bins.entries[: int(bins.start[-1])].to(torch.int64)
    assert torch.equal(entries >> bins.t_bits, expected_rays)
    assert torch.equal(entries & ((1 << bins.t_bits) - 1), first[reached])
    assert reached.numel() < (n_rays * n_int) // 2  # far fewer entries than (sample, block) pairs


def test_support_filter_and_ray_kernels_equal_their_torch_twins():
    """On a noisy depth image with holes, NaN, inf and out-of-range values, a skewed camera and
    a general pose: the same kept pixels and the same ray bits as `geometry`."""
    from jointfusion_ros.core import geometry
    from jointfusion_ros.core.integrator import Integrator

    rng = np.random.default_rng(3)
    h, w = 37, 53
    depth = 1.0 + 0.01 * np.arange(w)[None, :] + 0.005 * rng.random((h, w))  # a slanted wall
    depth[rng.random((h, w)) < 0.15] = 0.0
    depth[rng.random((h, w)) < 0.2] *= 1.03  # at the 3 % tolerance
    depth[rng.random((h, w)) < 0.05] *= 1.5  # flying pixels
    depth[0, 0], depth[5, 7], depth[9, 9], depth[h - 1, w - 1] = np.nan, np.inf, 9.0, 0.05
    depth = torch.from_numpy(depth.astype(np.float32))
    K = torch.tensor([[41.3, 0.7, 26.1], [0.0, 39.9, 17.8], [0.0, 0.0, 1.0]], dtype=torch.float64)
    angle = 0.7
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    T[:3, 3] = torch.tensor([12.3, -4.56, 0.789])
    m = _mapper("warp", threads=2)
    frame = Frame(depth.numpy(), K.numpy(), T.numpy())
    for min_support in (1, 4, 8):
        m.integrator.config = dataclasses.replace(m.integrator.config, classic_min_support=min_support)
        got = m.integrator._fusion_input(frame, m.fusion).depth_m
        want = geometry.support_filtered(frame.depth_m, min_support)
        assert torch.equal(got, want), min_support
        assert 0 < int((got > 0).sum()) < int((torch.nan_to_num(frame.depth_m) > 0).sum())
    assert isinstance(m.integrator, Integrator)
    cfg = m.integrator.config
    got = m.integrator._rays(frame)
    want = geometry.rays_from_depth(frame.depth_m, frame.K, frame.T_W_C, cfg.min_depth_m, cfg.max_depth_m)
    assert got.n == want.n > 1000
    for name in ("pixel_index", "points_W", "dirs_W", "origin_W"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name
    # and the torch twin is the pinhole model: points at depth z along unit directions from the camera
    assert torch.allclose(torch.linalg.norm(want.dirs_W, dim=1), torch.ones(want.n), atol=1e-6)
    z = frame.depth_m.reshape(-1)[want.pixel_index].double()
    cam = (want.points_W.double() - T[:3, 3].float().double()) @ T[:3, :3]
    assert torch.allclose(cam[:, 2], z, atol=1e-5)


def test_extraction_reads_what_integration_wrote():
    """The learned path's extracted inputs equal the eager reference's (trilinear reads)."""
    from jointfusion_ros.core.fusion import FusionInputs

    seen = {}

    class Recorder(ProjectiveSdfNet):
        def forward(self, inputs: FusionInputs) -> torch.Tensor:
            seen.setdefault(self.tag, []).append((inputs.values.clone(), inputs.weights.clone()))
            return super().forward(inputs)

    for kernels in ("eager", "warp"):
        net = Recorder(9, 0.02, 0.08)
        net.tag = kernels
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08),
                           integrator=IntegratorConfig(kernels=kernels))
        m = Mapper(cfg, LM, fusion=NetworkFusion(net, 9, 7))
        for f in _frames():
            m.integrate(f)
    for (ve, we), (vw, ww) in zip(seen["eager"], seen["warp"]):
        # the kernel sums the 8 corners in order, torch's reduction in its own: float32 rounding
        assert torch.allclose(ve, vw, atol=1e-6) and torch.allclose(we, ww, atol=1e-5)
    assert float(seen["warp"][-1][1].max()) > 1.0  # later frames read earlier ones


@pytest.mark.parametrize("label_update", ["max", "vote"])
def test_a_classic_blend_is_bit_identical_to_the_eager_reference_and_leaves_labels_alone(label_update):
    """`classic_blend`: the projective pass of weight 0.25 after each learned frame, kernels
    against the eager reference; it changes geometry but not the labels, which stay the
    network pass's (the label rule does not read weights)."""
    frames = _frames()
    eager, warp = _run_both(frames, learned=True, label_update=label_update, blend=0.25)
    _assert_same_maps(eager, warp)
    alone = _mapper("warp", learned=True, label_update=label_update)
    for f in frames:
        alone.integrate(f)
    a_vox, b_vox = alone.map.all_voxels(), warp.map.all_voxels()
    key_a = {tuple(c): i for i, c in enumerate(a_vox.coords.tolist())}
    common = [(key_a[tuple(c)], j) for j, c in enumerate(b_vox.coords.tolist()) if tuple(c) in key_a]
    ia, ib = (torch.tensor(x) for x in zip(*common))
    assert torch.equal(a_vox.labels[ia], b_vox.labels[ib])
    assert torch.equal(a_vox.scores[ia], b_vox.scores[ib])
    observed = a_vox.weights[ia] > 0
    assert int(observed.sum()) > 1000
    assert float((b_vox.weights[ib] - a_vox.weights[ia])[observed].max()) > 0.2  # the classic share


def test_one_blended_frame_is_the_weighted_average_of_both_maps():
    """On an empty map one blended frame gives, per voxel, `(w_l v_l + a w_c v_c) / (w_l + a w_c)`
    with weight `w_l + a w_c`: the learned map `l` and the classic map `c` of the same frame, the
    post-hoc blend that `test/benchmarks/learned_classic_blend.py` measured (float32 storage)."""
    frame = _frames(1)[0]
    a = 0.125
    maps = {}
    for name, kw in {"l": {"learned": True}, "c": {}, "b": {"learned": True, "blend": a}}.items():
        m = _mapper("warp", dtype="float32", **kw)
        m.integrate(frame)
        vox = m.map.all_voxels()
        maps[name] = {tuple(c): (float(w), float(v)) for c, w, v in zip(vox.coords.tolist(), vox.weights, vox.values)
                      if w > 0}
    both = set(maps["l"]) & set(maps["c"])
    assert len(both) > 1000 and len(set(maps["c"]) - set(maps["l"])) > 0
    assert set(maps["b"]) == set(maps["l"]) | set(maps["c"])
    for key, (w, v) in maps["b"].items():
        wl, vl = maps["l"].get(key, (0.0, 0.0))
        wc, vc = maps["c"].get(key, (0.0, 0.0))
        assert w == pytest.approx(wl + a * wc, rel=1e-6)
        assert v == pytest.approx((wl * vl + a * wc * vc) / (wl + a * wc), abs=1e-6)


def test_a_classic_blend_is_timed_ignored_by_classic_fusion_and_checked():
    frame = _frames(1)[0]
    blended = _mapper("warp", learned=True, blend=0.5)
    result = blended.integrate(frame)
    assert result.timings.blend_ms > 0
    assert result.timings.total_ms >= result.timings.blend_ms + result.timings.integrate_ms
    assert _mapper("warp", learned=True).integrate(frame).timings.blend_ms == 0.0
    classic = _mapper("warp", blend=0.5)  # classic fusion ignores the share: the classic map, bit for bit
    assert classic.blend_fusion is None
    classic.integrate(frame)
    plain = _mapper("warp")
    plain.integrate(frame)
    _assert_same_maps(classic, plain)
    for bad in (-0.1, float("nan"), 101.0):
        with pytest.raises(ValueError, match="classic_blend"):
            IntegratorConfig(classic_blend=bad)
    with pytest.raises(ValueError, match="observation_weight"):
        ClassicFusion(0.02, 0.08, 0.1, 0.04, observation_weight=0.0)
    with pytest.raises(ValueError, match="projective mode only"):
        ClassicFusion(0.02, 0.08, 0.1, 0.04, mode="ray_splat", observation_weight=0.5)


def test_projective_fusion_of_a_frontal_plane_is_exact():
    """A wall 1 m in front of the camera: every updated voxel holds min(1 - z, trunc) (float16)."""
    K = analytic.pinhole(64, 48, 60.0)
    depth = np.full((48, 64), 1.0, np.float32)
    m = _mapper("warp", voxel=0.01)
    m.integrate(Frame(depth, K, np.eye(4)))
    vox = m.map.all_voxels()
    hit = vox.weights > 0
    z = vox.coords[hit, 2].double() * 0.01
    expected = np.minimum(1.0 - z.numpy(), 0.04)
    assert int(hit.sum()) > 5000
    assert np.allclose(vox.values[hit].numpy(), expected, atol=2e-4)
    # nothing more than the truncation behind the wall is touched, all weights are 1
    assert float(z.max()) <= 1.0 + 0.04 + 1e-9
    assert torch.all(vox.weights[hit] == 1.0)


def test_per_voxel_integration_of_a_frontal_plane_follows_the_rays():
    """A wall 1 m in front of the camera, ray-splat classic observations integrated per voxel:
    every updated voxel holds minus its distance along its pixel's ray from the measured point
    (clamped; float16), and its nearest pixel's ray is the one it took."""
    K = analytic.pinhole(64, 48, 60.0)
    depth = np.full((48, 64), 1.0, np.float32)
    m = _mapper("warp", mode="ray_splat", voxel=0.01, splat_weight="projective")
    m.integrate(Frame(depth, K, np.eye(4)))
    vox = m.map.all_voxels()
    hit = vox.weights > 0
    c = vox.coords[hit].double().numpy() * 0.01  # voxel centres (identity pose: camera frame)
    u = np.rint(K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2])
    v = np.rint(K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2])
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
    point = d * 1.0  # the pixel's measured point on the wall (z = 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    along = np.sum((c - point) * d, axis=1)
    assert int(hit.sum()) > 5000 and torch.all(vox.weights[hit] == 1.0)
    assert along.min() >= -0.1 - 1e-6 and along.max() <= 0.04 + 1e-6  # inside the window (10 cm front, 4 back)
    assert np.allclose(vox.values[hit].double().numpy(), np.clip(-along, -0.04, 0.04), atol=1e-4)


def test_an_unwritable_kernel_cache_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code = ("from jointfusion_ros.core import kernel_runtime as kr\n"
            "try:\n    kr.warp_module()\nexcept kr.KernelError as e:\n    print('KernelError:', e)\n")
    env = dict(os.environ, WARP_CACHE_PATH=str(blocker / "cache"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "KernelError:" in out.stdout and "WARP_CACHE_PATH" in out.stdout and str(blocker) in out.stdout


def test_cuda_code_generation_compiles_ahead_of_time(tmp_path):
    """The kernels compile to an sm_90 cubin on a machine without a GPU (Warp's bundled NVRTC)."""
    from jointfusion_ros.core import kernel_runtime as kr

    wp = kr.warp_module()
    for module in kr.kernel_modules():
        files = wp.compile_aot_module(module, device=None, arch=90, module_dir=str(tmp_path / module.__name__))
        assert files and all(p.suffix == ".cubin" and p.stat().st_size > 10_000 for p in files)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("storage,cache_blocks", [("device", 0), ("host", 16384), ("host", 64), ("host", 0)])
def test_cuda_kernels_match_the_cpu_map(storage, cache_blocks):
    """CUDA maps (all on the GPU; host storage with the device block cache, a cache too small for
    the map, and no cache) against the CPU map."""
    frames = _frames()
    maps = []
    for device in ("cpu", "cuda"):
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, device=device,
                                         storage=storage if device == "cuda" else "device",
                                         device_cache_blocks=cache_blocks),
                           integrator=IntegratorConfig(kernels="warp"))
        m = Mapper(cfg, LM, fusion=NetworkFusion(ProjectiveSdfNet(9, 0.02, 0.08).to(device), 9, 7))
        for f in frames:
            m.integrate(f)
        maps.append(m)
    cpu, gpu = maps
    sa, sb = cpu.map.active_slots(), gpu.map.active_slots()
    assert torch.equal(cpu.map.block_coords[sa].cpu(), gpu.map.block_coords[sb].cpu())
    # float atomics sum in another order on CUDA: one float16 step in values, labels exact
    assert torch.allclose(cpu.map.values[sa].float(), gpu.map.values[sb.to(gpu.map.storage_device)].cpu().float(),
                          atol=2e-4)
    assert torch.equal(cpu.map.labels[sa], gpu.map.labels[sb.to(gpu.map.storage_device)].cpu())


def test_a_frame_too_wide_for_the_block_table_falls_back_to_the_same_eager_map(monkeypatch):
    """The eager fallback gets the frame as given: the support filter applies once, not twice."""
    from jointfusion_ros.core import integrator

    frames = _frames()
    eager = _mapper("eager")
    for f in frames:
        eager.integrate(f)
    monkeypatch.setattr(integrator, "DENSE_TABLE_MAX", 1)  # every frame's table is "too large"
    warp = _mapper("warp")
    for f in frames:
        warp.integrate(f)
    _assert_same_maps(eager, warp)


def test_whole_numbers_for_float_settings_run_the_kernels():
    """`max_weight=64`, `min_depth_m=0`, `min_weight=1` (ints, as a YAML file or a caller may give
    them) are stored as floats, so that the kernels, which take float arguments only, run."""
    from jointfusion_ros.core import MeshConfig

    cfg = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08, max_weight=64),
                       integrator=IntegratorConfig(min_depth_m=0, max_depth_m=5, label_score_max=2),
                       mesh=MeshConfig(min_weight=1))
    assert isinstance(cfg.map.max_weight, float) and isinstance(cfg.integrator.min_depth_m, float)
    assert isinstance(cfg.mesh.min_weight, float) and isinstance(cfg.map.block_size, int)
    m = Mapper(cfg, LM)
    for f in _frames(2):
        m.integrate(f)
    assert m.map.n_blocks > 10 and len(m.extract_mesh().faces) > 100


@pytest.mark.parametrize("label_update", ["max", "vote"])
@pytest.mark.parametrize("path", ["ray_splat", "learned"])
def test_per_voxel_integration_is_bit_identical_and_fills_the_window(path, label_update):
    """`splat_weight: "projective"`: the kernel equals the eager reference; every voxel updated
    gains exactly 1 per frame, and a frame updates more voxels of its window than the splat."""
    frames = _frames()
    kw = {"mode": "ray_splat", "learned": False} if path == "ray_splat" else {"learned": True}
    eager, warp = _run_both(frames, splat_weight="projective", label_update=label_update, **kw)
    _assert_same_maps(eager, warp)
    assert int((warp.map.all_voxels().labels > 0).sum()) > 100
    one = _mapper("warp", splat_weight="projective", **kw)
    one.integrate(frames[0])
    w = one.map.all_voxels().weights
    assert set(torch.unique(w[w > 0]).tolist()) == {1.0}
    splat = _mapper("warp", **kw)
    splat.integrate(frames[0])
    assert int((w > 0).sum()) > 0.5 * int((splat.map.all_voxels().weights > 0).sum())
