"""Fusion networks v1/v2/v3: shapes, parameter counts, any resolution, eval-mode determinism,
and the weights files (round trip, corrupt and mismatched files)."""

import numpy as np
import pytest
import torch

from jointfusion_ros.core.fusion import FusionInputs
from jointfusion_ros.models.blocks import VortexPooling
from jointfusion_ros.models.checkpoint import CheckpointError, load_fusion_net, read_metadata, save_fusion_net
from jointfusion_ros.models.fusion_nets import VARIANTS, FusionNet, FusionNetConfig, count_parameters

# (variant, semantics) -> published size, within 10 %
SIZES = {("v1", "scalar"): 80_000, ("v2", "none"): 400_000, ("v3", "scalar"): 572_000}


def _inputs(h, w, t=9, seed=0, labels=True):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand((h, w), generator=g) * 3 + 0.5
    depth[0, :3] = 0  # a few invalid pixels
    valid = depth > 0
    values = (torch.rand((h, w, t), generator=g) * 2 - 1) * 0.1
    weights = torch.rand((h, w, t), generator=g) * 20
    lab = torch.randint(0, 21, (h, w), generator=g) if labels else None
    return FusionInputs(depth, valid, values, weights, lab, None)


@pytest.mark.parametrize("key", sorted(SIZES))
def test_parameter_counts_match_the_published_sizes(key):
    n = count_parameters(FusionNet(FusionNetConfig(variant=key[0], semantics=key[1])))
    assert abs(n - SIZES[key]) / SIZES[key] < 0.1, n


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("semantics", ["none", "scalar", "embedding", "onehot"])
def test_any_resolution_and_bounded_output(variant, semantics):
    net = FusionNet(FusionNetConfig(variant=variant, semantics=semantics)).eval()
    for h, w in ((17, 23), (40, 32)):
        with torch.no_grad():
            out = net(_inputs(h, w))
        assert out.shape == (h, w, 9)
        assert torch.isfinite(out).all() and out.abs().max() <= 0.1


def test_eval_mode_is_deterministic_and_has_dropout_off():
    torch.manual_seed(0)
    net = FusionNet(FusionNetConfig(variant="v2", residual=False))  # a residual net starts at zero output
    x = _inputs(24, 24)
    net.eval()
    with torch.no_grad():
        a, b = net(x), net(x)
    assert torch.equal(a, b)
    net.train()
    with torch.no_grad():
        c, d = net(x), net(x)
    assert not torch.equal(c, d)  # dropout is active in training mode only


def test_vortex_global_branch_follows_the_input_size():
    block = VortexPooling(8, 8, 4).eval()
    for size in ((5, 7), (33, 12)):
        assert block(torch.randn(1, 8, *size)).shape == (1, 8, *size)


def test_bad_input_shapes_are_rejected():
    net = FusionNet(FusionNetConfig(variant="v1"))
    with pytest.raises(ValueError, match="do not match"):
        net.forward_batch(torch.ones(1, 8, 8), torch.zeros(1, 7, 8, 8), torch.zeros(1, 7, 8, 8))
    with pytest.raises(ValueError):
        FusionNetConfig(variant="v4")


def test_weights_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(1)
    net = FusionNet(FusionNetConfig(variant="v1", semantics="scalar")).eval()
    path = tmp_path / "w.safetensors"
    save_fusion_net(path, net, {"steps": 3})
    back = load_fusion_net(path)
    x = _inputs(16, 16)
    with torch.no_grad():
        assert torch.equal(net(x), back(x))
    config, info = read_metadata(path)
    assert config == net.config and info == {"steps": 3}
    with pytest.raises(CheckpointError, match="holds fusion v1, not v2"):
        load_fusion_net(path, variant="v2")
    with pytest.raises(CheckpointError, match="truncation"):
        load_fusion_net(path, truncation_m=0.05)
    with pytest.raises(CheckpointError, match="not found"):
        load_fusion_net(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_fusion_net(bad)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError):
        load_fusion_net(truncated)


def test_shipped_weights_load_and_fit_their_variant():
    from jointfusion_ros.models.checkpoint import shipped_weights

    for variant in VARIANTS:
        net = load_fusion_net(variant, variant=variant, truncation_m=0.1)
        _, info = read_metadata(shipped_weights(variant))
        assert info["steps"] > 0 and "train_config" in info  # produced by train-fusion
        assert not net.training
        assert shipped_weights(variant).stat().st_size < 4_000_000
        x = _inputs(12, 12, labels=net.config.semantics != "none")
        with torch.no_grad():
            assert np.isfinite(net(x).numpy()).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_an_untrained_residual_net_is_classic_fusion(variant):
    from jointfusion_ros.core.fusion import ProjectiveSdfNet

    net = FusionNet(FusionNetConfig(variant=variant, semantics="scalar")).eval()
    x = _inputs(20, 20)
    with torch.no_grad():
        assert torch.allclose(net(x), ProjectiveSdfNet(9, 0.01, 0.1)(x), atol=1e-5)
    published = FusionNet(FusionNetConfig(variant=variant, residual=False)).eval()
    with torch.no_grad():
        assert not torch.allclose(published(x), ProjectiveSdfNet(9, 0.01, 0.1)(x), atol=1e-3)


@pytest.mark.parametrize("variant", VARIANTS)
def test_an_untrained_confidence_head_gives_every_ray_one_and_travels_with_the_weights(variant, tmp_path):
    """`confidence=True`: the observations of the same net without the head, confidences exactly
    1 until trained; the head is stored with the weights, and files without it have none."""
    from jointfusion_ros.core.fusion import NetworkFusion

    x = _inputs(20, 20)
    torch.manual_seed(0)
    plain = FusionNet(FusionNetConfig(variant=variant, semantics="scalar")).eval()
    torch.manual_seed(0)
    net = FusionNet(FusionNetConfig(variant=variant, semantics="scalar", confidence=True)).eval()
    with torch.no_grad():
        obs, conf = net.forward_confidence(x)
        assert torch.equal(obs, plain(x)) and torch.equal(conf, torch.ones(20, 20))
        assert plain.forward_confidence(x)[1] is None
    observed = NetworkFusion(net, 9, 7).observe(int(x.valid.sum()), x, None)
    assert observed.ray_weights is not None and observed.ray_weights.shape == (int(x.valid.sum()),)
    assert NetworkFusion(plain, 9, 7).observe(int(x.valid.sum()), x, None).ray_weights is None
    with torch.no_grad():
        net.decoder.body[-1].bias[-1] = 0.7  # a trained head, in effect
    path = tmp_path / "conf.safetensors"
    save_fusion_net(path, net)
    loaded = load_fusion_net(path, variant=variant)
    assert loaded.config.confidence
    with torch.no_grad():
        conf = loaded.forward_confidence(x)[1]
    assert torch.allclose(conf, torch.full((20, 20), 2 * float(torch.sigmoid(torch.tensor(0.7)))))


def test_the_sample_window_travels_with_the_weights(tmp_path):
    """A net trained on the 21 / 15 window (classic fusion's band at 1 cm) is used with it; untrained,
    it maps exactly as classic fusion does."""
    from conftest import render_frames

    from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig, MeshConfig
    from jointfusion_ros.core.mapper import Mapper
    from jointfusion_ros.data import analytic
    from jointfusion_ros.models.factory import make_fusion
    from jointfusion_ros.resources import load_label_map

    with pytest.raises(ValueError, match="n_tail"):
        FusionNetConfig(n_samples=9, n_tail=10)
    torch.manual_seed(0)
    net = FusionNet(FusionNetConfig(variant="v1", n_samples=21, n_tail=15, voxel_size_m=0.02, truncation_m=0.2))
    path = tmp_path / "w21.safetensors"
    save_fusion_net(path, net.eval())
    assert read_metadata(path)[0].n_tail == 15
    config = MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.2),
                          integrator=IntegratorConfig(fusion="v1", classic_front_m=0.2, classic_back_m=0.08,
                                                      classic_blend=0.0),  # the network's map alone
                          mesh=MeshConfig(min_weight=0.5))
    fusion = make_fusion(config, str(path))
    assert fusion.offsets_vox.tolist() == list(range(-10, 11)) and fusion.n_integrate == 15
    classic_config = MapperConfig(map=config.map, integrator=IntegratorConfig(classic_front_m=0.2, classic_back_m=0.08,
                                                                              classic_mode="ray_splat"),
                                  mesh=config.mesh)
    scene = analytic.demo_room()
    poses = analytic.orbit_poses(3, np.array([0.0, 0.0]), 1.0, 1.4, 0.5)
    maps = []
    for cfg, fus in ((config, fusion), (classic_config, None)):
        mapper = Mapper(cfg, load_label_map(), fusion=fus)
        for f in render_frames(scene, poses, 48, 48, labels=False):
            mapper.integrate(f)
        maps.append(mapper.extract_mesh())
    assert len(maps[0].vertices) > 1000
    assert len(maps[0].vertices) == len(maps[1].vertices)
    assert np.allclose(maps[0].vertices, maps[1].vertices, atol=1e-4)


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_fast_layout_and_bfloat16_give_the_float32_observations(variant):
    """NetworkFusion runs the channels-last copy of the weights (oneDNN's fast layout) and, in
    bfloat16, autocast convolutions; with oneDNN off (`reproducible()`) it runs the plain net."""
    from jointfusion_ros.core.fusion import NetworkFusion
    from jointfusion_ros.core.reproducible import reproducible

    net = load_fusion_net(variant, variant=variant, truncation_m=0.1)
    cfg = net.config
    x = _inputs(24, 32, labels=cfg.semantics != "none")
    n = int(x.valid.sum())
    exact = NetworkFusion(net, cfg.n_samples, cfg.n_tail, torch.float32)
    with reproducible(), torch.no_grad():
        ref = net(x)[x.valid][:, : cfg.n_tail]
        assert torch.equal(exact.observations(n, x, None), ref)  # the same bits
    assert torch.allclose(exact.observations(n, x, None), ref, atol=1e-5)  # another summation order
    half = NetworkFusion(net, cfg.n_samples, cfg.n_tail, torch.bfloat16).observations(n, x, None)
    err = (half - ref).abs()
    assert half.dtype == torch.float32 and not torch.equal(half, ref)  # really ran in bfloat16
    assert float(err.max()) < 0.03 * 0.1 and float(err.mean()) < 0.003 * 0.1  # of the truncation
    with pytest.raises(ValueError, match="precision"):
        NetworkFusion(net, cfg.n_samples, cfg.n_tail, torch.float16)
    # weights changed in place (a training step) reach the fast copy too
    with torch.no_grad():
        for p in net.decoder.parameters():
            p.mul_(1.5).add_(0.01)
        with reproducible():
            changed = net(x)[x.valid][:, : cfg.n_tail]
    assert not torch.allclose(changed, ref, atol=1e-4)
    assert torch.allclose(exact.observations(n, x, None), changed, atol=1e-5)


def test_network_precision_setting():
    from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig
    from jointfusion_ros.models.factory import make_fusion, native_bfloat16, network_dtype

    cpu = torch.device("cpu")
    assert network_dtype("float32", cpu) == torch.float32
    assert network_dtype("bfloat16", cpu) == torch.bfloat16
    assert network_dtype("auto", cpu) == (torch.bfloat16 if native_bfloat16(cpu) else torch.float32)
    with pytest.raises(ValueError, match="network_precision"):
        IntegratorConfig(fusion="v1", network_precision="float16")
    for setting, dtype in (("float32", torch.float32), ("bfloat16", torch.bfloat16)):
        cfg = MapperConfig(map=MapConfig(voxel_size_m=0.01, truncation_m=0.1),
                           integrator=IntegratorConfig(fusion="v1", network_precision=setting))
        assert make_fusion(cfg).precision == dtype


def test_a_splat_weight_other_than_the_training_one_is_named_once(caplog):
    """The shipped nets were trained with unit splat weights; a map with density weights gets one
    warning per file (frame weights, unit ones rescaled per frame, none), and a run config from
    before the setting reads as unit."""
    import logging

    from jointfusion_ros.models.checkpoint import trained_splat_weight
    from jointfusion_ros.training.fusion_trainer import FusionTrainConfig

    assert trained_splat_weight({}) == "unit" and trained_splat_weight({"train_config": {"splat_weight": "density"}}) \
        == "density"
    old = FusionTrainConfig().to_json().replace(', "splat_weight": "unit"', "")
    assert "splat_weight" not in old and FusionTrainConfig.from_json(old).splat_weight == "unit"
    with caplog.at_level(logging.WARNING, logger="jointfusion"):
        load_fusion_net("v1", splat_weight="unit")
        load_fusion_net("v1", splat_weight="frame")
        assert "splat_weight" not in caplog.text
        load_fusion_net("v1", splat_weight="density")
        load_fusion_net("v1", splat_weight="density")
    assert caplog.text.count("was trained with splat_weight unit; the map uses density") == 1
