"""Fusion training: the loss, a short run that learns, resuming, and two-process DDP (gloo)."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from jointfusion_ros.core.fusion import FusionInputs
from jointfusion_ros.models.checkpoint import load_fusion_net
from jointfusion_ros.training.commands import parse_seeds
from jointfusion_ros.training.fusion_trainer import confidence_loss, fused_value_loss
from jointfusion_ros.training.scene_stream import SceneStream

TINY = ["--variant", "v1", "--size", "32", "--frames-per-scene", "6", "--accumulate", "2", "--quiet",
        "--threads", "1"]


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *args], capture_output=True, text=True,
                          env=env, timeout=600)


def test_loss_is_zero_for_a_perfect_observation_and_counts_valid_rays_only():
    valid = torch.tensor([[True, False], [True, True]])
    values = torch.full((2, 2, 3), 0.1)
    weights = torch.zeros((2, 2, 3))
    target = torch.tensor([[0.05, 0.0, -0.05]] * 3)
    out = torch.zeros((2, 2, 3))
    out[valid] = target
    out[0, 1] = 99.0  # an invalid pixel's output is ignored
    inputs = FusionInputs(torch.ones(2, 2), valid, values, weights)
    loss, l1, l2 = fused_value_loss(inputs, out, target, 0.1, 10.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-7)
    # with weight 1 already in the map, the fused value is the mean of map and observation
    inputs = FusionInputs(torch.ones(2, 2), valid, values, torch.ones((2, 2, 3)))
    loss, l1, l2 = fused_value_loss(inputs, out, target, 0.1, 10.0)
    expected = ((0.1 + target) / 2 - target) / 0.1
    assert l1 == pytest.approx(float(expected.abs().mean()), rel=1e-5)
    assert l2 == pytest.approx(float((expected**2).mean()), rel=1e-5)


def test_stream_is_seeded_keeps_test_seeds_out_and_parses_ranges():
    a = SceneStream((1, 2), 3, 24, ("harsh",), rng_seed=5)
    b = SceneStream((1, 2), 3, 24, ("harsh",), rng_seed=5)
    for _ in range(4):
        fa, fb = a.next(), b.next()
        assert torch.equal(fa.frame.depth_m, fb.frame.depth_m)
    with pytest.raises(ValueError, match="below 100"):
        SceneStream((99, 100), 3, 24, ("harsh",), rng_seed=0)
    assert parse_seeds("0-3,7") == (0, 1, 2, 3, 7)


def test_stream_draws_scenes_from_the_chosen_families():
    """`families`: family B's scenes (its generator's poses and geometry), both families mixed,
    and one clear error for an unknown family; a run's config without the field reads as A."""
    import dataclasses

    from jointfusion_ros.data.scene_family_b import generate_scene_b
    from jointfusion_ros.data.scenes import generate_scene
    from jointfusion_ros.training.fusion_trainer import FusionTrainConfig

    b_only = SceneStream((4,), 3, 24, ("tof",), rng_seed=0, families=("b",))
    item = b_only.next()
    assert np.allclose(item.frame.T_W_C.numpy(), generate_scene_b(4, n_frames=3).poses[0])
    a_only = SceneStream((4,), 3, 24, ("tof",), rng_seed=0)
    assert np.allclose(a_only.next().frame.T_W_C.numpy(), generate_scene(4, n_frames=3).poses[0])
    mixed = SceneStream((4,), 1, 24, ("tof",), rng_seed=0, families=("a", "b"))
    first_poses = {tuple(np.round(mixed.next().frame.T_W_C.numpy()[:3, 3], 6)) for _ in range(12)}
    assert len(first_poses) == 2  # seed 4 of each family: two different scenes
    with pytest.raises(ValueError, match="scene families"):
        SceneStream((1,), 3, 24, ("tof",), rng_seed=0, families=("c",))
    config = dataclasses.replace(FusionTrainConfig(), families=("a", "b"))
    assert FusionTrainConfig.from_json(config.to_json()) == config
    old = json.loads(config.to_json())
    del old["families"]
    assert FusionTrainConfig.from_json(json.dumps(old)).families == ("a",)


def test_stream_applies_the_material_noise_with_the_rendered_labels_even_without_semantic_input():
    stream = SceneStream((1,), 20, 96, ("material",), rng_seed=3)
    biases = []
    for _ in range(20):
        item = stream.next()
        assert item.frame.labels is None  # the net gets no labels, the noise still used them
        T = item.frame.T_W_C.numpy()
        depth, _, labels = item.scene.render(stream.K, T, 96, 96)
        noisy = item.frame.depth_m.numpy()
        window = (labels == 9) & (depth > 0) & (noisy > 0)
        biases += list((noisy - depth)[window])
    assert len(biases) > 1000
    assert 0.025 < float(np.median(biases)) < 0.045  # windows read about 3 cm too far (tof alone: 0.8 cm)


def test_a_short_run_learns_and_resumes(tmp_path):
    out = tmp_path / "run"
    r = _cli("train-fusion", "--out", str(out), "--steps", "24", "--lr", "3e-3", "--checkpoint-every", "8", *TINY)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(x["step"]) for x in rows] == list(range(1, 25))
    loss = np.array([float(x["loss"]) for x in rows])
    assert loss[-8:].mean() < loss[:8].mean()  # it learns something within 24 frames
    assert (out / "loss.png").stat().st_size > 1000
    net = load_fusion_net(out / "fusion_v1.safetensors", variant="v1")
    assert not net.training
    # resume to 32 frames: the log continues where it stopped, without the rows a run stopped
    # between two checkpoints wrote after its saved state (here 25-27 and a row cut off mid-write)
    with (out / "log.csv").open("a") as f:
        f.write("25,1,1,1,1,0.001,100,9.0\n26,1,1,1,1,0.001,100,9.1\n27,1,1,1,1,0.001,100,9.2\n28,0.5")
    r = _cli("train-fusion", "--out", str(out), "--steps", "32", "--lr", "3e-3", "--resume", *TINY)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(x["step"]) for x in rows] == list(range(1, 33))
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["step"] == 32
    # a mismatched network cannot resume this run
    r = _cli("train-fusion", "--out", str(out), "--steps", "40", "--resume", *TINY[:-2], "--variant", "v2")
    assert r.returncode == 2 and "differs" in r.stderr and "Traceback" not in r.stderr


def test_training_with_per_voxel_integration_records_it_with_the_weights(tmp_path):
    """`--splat-weight projective`: the training map integrates per voxel, and the checkpoint says
    so (loading it into a splatting map warns)."""
    from jointfusion_ros.models.checkpoint import read_metadata, trained_splat_weight

    out = tmp_path / "run"
    r = _cli("train-fusion", "--out", str(out), "--steps", "6", "--splat-weight", "projective", "--families", "a", "b",
             *TINY)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert len(rows) == 6 and all(np.isfinite(float(x["loss"])) for x in rows)
    _, info = read_metadata(out / "fusion_v1.safetensors")
    assert trained_splat_weight(info) == "projective"
    assert json.dumps(info).count('"families": ["a", "b"]') == 1  # (--families: both generators' scenes)


def test_the_confidence_weighs_the_observation_in_the_loss_and_gets_a_gradient():
    """`(W V + c o) / (W + c)`: c = 1 is the plain loss; a small c keeps a good map's value
    against a bad observation (lower loss), and the loss reaches c."""
    valid = torch.ones((1, 2), dtype=torch.bool)
    target = torch.tensor([[0.05, 0.0, -0.05]] * 2)
    inputs = FusionInputs(torch.ones(1, 2), valid, target.reshape(1, 2, 3).clone(), torch.ones((1, 2, 3)))
    bad = (target + 0.08).reshape(1, 2, 3)  # the map is right, the observation 8 cm off
    plain = fused_value_loss(inputs, bad, target, 0.1, 10.0)[0]
    ones = fused_value_loss(inputs, bad, target, 0.1, 10.0, torch.ones(1, 2))[0]
    assert float(ones) == pytest.approx(float(plain), rel=1e-6)
    c = torch.full((1, 2), 0.2, requires_grad=True)
    low = fused_value_loss(inputs, bad, target, 0.1, 10.0, c)[0]
    assert float(low.detach()) < 0.3 * float(plain)
    low.backward()
    assert c.grad is not None and bool((c.grad > 0).all())  # less confidence, less loss
    # the head's own objective is smallest at c = typical error / the ray's error
    err = torch.tensor([0.05, 0.4])  # truncation units, one per ray
    out = (target + err[:, None] * 0.1).reshape(1, 2, 3)
    grid = torch.linspace(0.05, 2.0, 400)
    per_ray = []
    for ray in range(2):
        losses = torch.stack([confidence_loss(inputs, out, target, 0.1,
                                              torch.tensor([[g if r == ray else 1.0 for r in range(2)]]), 0.1)
                              for g in grid])
        per_ray.append(float(grid[losses.argmin()]))
    assert per_ray[0] == pytest.approx(2.0, abs=0.01)  # capped: twice as accurate as typical
    assert per_ray[1] == pytest.approx(0.25, abs=0.01)  # four times worse: a quarter


def test_a_short_run_with_a_confidence_head_learns_it_and_the_mapper_reads_it(tmp_path):
    """`--confidence`: the checkpoint keeps the head, and the confidences the mapper's fusion
    hands to the integration moved away from 1 and stay in (0, 2)."""
    from jointfusion_ros.core import IntegratorConfig, MapConfig, Mapper, MapperConfig
    from jointfusion_ros.core.fusion import NetworkFusion
    from jointfusion_ros.resources import load_label_map

    out = tmp_path / "run"
    r = _cli("train-fusion", "--out", str(out), "--steps", "16", "--lr", "3e-3", "--confidence", *TINY)
    assert r.returncode == 0, r.stderr
    net = load_fusion_net(out / "fusion_v1.safetensors", variant="v1")
    assert net.config.confidence
    stream = SceneStream((3,), 4, 48, ("harsh",), rng_seed=1)
    frame = stream.next().frame
    cfg = MapperConfig(map=MapConfig(voxel_size_m=0.01, truncation_m=0.1),
                       integrator=IntegratorConfig(fusion="v1", splat_weight="unit"))
    fusion = NetworkFusion(net, net.config.n_samples, net.config.n_tail)
    mapper = Mapper(cfg, load_label_map(), fusion=fusion)
    mapper.integrate(frame)
    mapper.integrate(stream.next().frame)
    seen = {}
    original = fusion.observe

    def spy(*a):
        seen["obs"] = original(*a)
        return seen["obs"]

    fusion.observe = spy
    mapper.integrate(stream.next().frame)
    conf = seen["obs"].ray_weights
    assert conf is not None and conf.numel() > 100
    assert 0 < float(conf.min()) and float(conf.max()) < 2
    assert float((conf - 1).abs().max()) > 1e-3  # trained away from the initial 1


def test_two_process_ddp_keeps_replicas_identical(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "jointfusion_ros.cli", "train-fusion", "--out", str(out), "--steps", "6", *TINY]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2
    assert summary["moved_from_init"]
    a, b = summary["replica_digests"]
    assert a == b  # gradients were all-reduced: both replicas took the same steps
