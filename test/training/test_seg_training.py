"""Segmentation training: two stages through the CLI, weights that load, IoU bookkeeping."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from jointfusion_ros.models.seg_checkpoint import load_seg_net
from jointfusion_ros.models.segmentation import SegNet, SegNetConfig, encoder_state
from jointfusion_ros.training.prefetch import PrefetchedBatches
from jointfusion_ros.training.seg_trainer import (SegBatches, SegTrainConfig, class_weights, confusion,
                                                  iou_from_confusion, to_tensors)

TINY = ["--steps", "3", "--batch", "2", "--image-size", "32", "--val-every", "2", "--quiet", "--threads", "1"]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=600)


def test_iou_from_a_hand_counted_confusion():
    target = torch.tensor([1, 1, 2, 2, 0, 3])
    pred = torch.tensor([1, 2, 2, 2, 1, 1])
    ious, miou = iou_from_confusion(confusion(pred, target, 4))
    # class 1: tp 1, union {0,1,5} = 3; class 2: tp 2, union {1,2,3} = 3; class 3: tp 0, union 1; pixel 4 ignored
    assert ious == [None, pytest.approx(100 / 3), pytest.approx(200 / 3), 0.0]
    assert miou == pytest.approx(100.0 / 3)


def test_batches_are_augmented_images_with_labels():
    rgb, depth, labels = SegBatches((1, 2), 40, ("harsh",), rng_seed=0).batch(3)
    assert rgb.shape == (3, 3, 40, 40) and depth.shape == (3, 1, 40, 40) and labels.shape == (3, 40, 40)
    assert 0 <= float(rgb.min()) and float(rgb.max()) <= 1 and int(labels.max()) <= 20 and (labels > 0).any()


def test_gravity_aware_batches_from_both_families_with_appearance_randomisation():
    data = SegBatches(tuple(range(3)), 40, ("tof",), rng_seed=1, families=("a", "b"), depth_input="hha",
                      appearance=True)
    rgb, hha, labels = data.batch(4)
    assert rgb.shape == (4, 3, 40, 40) and hha.shape == (4, 3, 40, 40) and labels.shape == (4, 40, 40)
    valid = hha[:, 0] > 0
    assert valid.float().mean() > 0.5 and (hha[:, :, ~valid.all(0)] == 0).any()
    assert float(hha[:, 2].max()) <= 1.0 + 1e-5 and float(hha[:, 2].min()) >= -1.0 - 1e-5
    # the floor (at z = 0, seen with a few cm of error) is up-facing at height ~0
    floor = (labels == 2) & (hha[:, 2] > 0.9)
    if floor.sum() > 10:
        assert float(hha[:, 1][floor].abs().median()) * 3.0 < 0.2
    freq, w = class_weights(data, 21, images=4)
    assert abs(sum(freq[1:]) - 1.0) < 1e-6 and w[0] == 0 and float(w.max()) <= 4.0
    present = [c for c in range(1, 21) if freq[c] > 0]
    rare, common = min(present, key=lambda c: freq[c]), max(present, key=lambda c: freq[c])
    assert w[rare] > w[common]


def _fake_render(drawn):
    """A stand-in for `SegBatches.render` that records the family drawn and returns labels
    covering 60 % (class 1), 30 % (class 2) and 10 % (class 3) of a 10 x 10 image."""
    labels = np.repeat(np.array([1] * 6 + [2] * 3 + [3])[None], 10, axis=0).astype(np.int64)

    def render(self, seed, index, family="a", noise=0):
        drawn.append(family)
        return np.zeros((10, 10, 3), np.uint8), np.ones((10, 10), np.float32), labels.copy(), np.eye(4)
    return render


def test_family_weights_set_how_often_each_family_is_drawn(monkeypatch):
    drawn = []
    monkeypatch.setattr(SegBatches, "render", _fake_render(drawn))
    weighted = SegBatches((0,), 10, ("clean",), rng_seed=0, augment=False, families=("a", "b"), family_weights=(1, 3))
    for _ in range(600):
        weighted.sample()
    assert drawn.count("b") / len(drawn) == pytest.approx(0.75, abs=0.05)
    drawn.clear()
    equal = SegBatches((0,), 10, ("clean",), rng_seed=0, augment=False, families=("a", "b"))
    for _ in range(600):
        equal.sample()
    assert drawn.count("b") / len(drawn) == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("bad", [dict(families=("a", "b"), family_weights=(1.0,)),
                                 dict(families=("a", "b"), family_weights=(0.0, 0.0)),
                                 dict(families=("a", "b"), family_weights=(1.0, -1.0)),
                                 dict(families=("a", "b", "b")),
                                 dict(balance_power=1.5)])
def test_bad_family_weights_and_balance_powers_are_refused(bad):
    with pytest.raises(ValueError):
        SegTrainConfig(**bad)


def test_class_balance_power_sets_how_strongly_rare_classes_weigh(monkeypatch):
    monkeypatch.setattr(SegBatches, "render", _fake_render([]))
    data = SegBatches((0,), 10, ("clean",), rng_seed=0, augment=False)
    freq, sqrt_w = class_weights(data, 5, images=3)
    assert freq[1:4] == pytest.approx([0.6, 0.3, 0.1])
    # median frequency 0.3: weights (0.3 / f) ** power, 0 for class 0 and absent classes
    assert sqrt_w.tolist() == pytest.approx([0.0, 0.5 ** 0.5, 1.0, 3.0 ** 0.5, 0.0])
    _, full_w = class_weights(data, 5, images=3, power=1.0)
    assert full_w.tolist() == pytest.approx([0.0, 0.5, 1.0, 3.0, 0.0])


def test_a_gravity_aware_two_family_run_starts_from_a_depth_only_net(tmp_path):
    from jointfusion_ros.models.seg_checkpoint import save_seg_net

    torch.manual_seed(0)
    depth_only = SegNet(SegNetConfig()).eval()
    save_seg_net(tmp_path / "depth_only.safetensors", depth_only)
    r = _cli("train-seg", "--out", tmp_path / "h", *TINY, "--depth-input", "hha", "--families", "a", "b",
             "--appearance", "--class-balance", "--init", tmp_path / "depth_only.safetensors", "--optimizer", "adamw",
             "--lr", "0")
    assert r.returncode == 0, r.stderr
    net = load_seg_net(tmp_path / "h" / "seg_light_rgbd.safetensors")
    assert net.config.depth_input == "hha" and net.depth_encoder.stem[0][0].weight.shape[1] == 3
    # lr 0: the widened first layer is the depth-only one with zeros for height and up-cosine
    w = net.depth_encoder.stem[0][0].weight
    assert torch.equal(w[:, :1], depth_only.depth_encoder.stem[0][0].weight) and not w[:, 1:].any()
    # the shipped net (gravity-aware) starts a run of its own kind as it is
    r = _cli("train-seg", "--out", tmp_path / "s", *TINY, "--depth-input", "hha", "--init", "light", "--optimizer",
             "adamw", "--lr", "0", "--families", "a", "b", "--family-weights", "1", "2", "--class-balance",
             "--balance-power", "0.75")
    assert r.returncode == 0, r.stderr
    shipped, tuned = load_seg_net("light"), load_seg_net(tmp_path / "s" / "seg_light_rgbd.safetensors")
    assert shipped.config.depth_input == "hha"
    assert all(torch.equal(p, q) for p, q in zip(shipped.parameters(), tuned.parameters()))
    run = SegTrainConfig.from_json(torch.load(tmp_path / "s" / "state.pt", weights_only=True)["config"])
    assert run.family_weights == (1.0, 2.0) and run.balance_power == 0.75
    r = _cli("train-seg", "--out", tmp_path / "w", *TINY, "--families", "a", "b", "--family-weights", "1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "family weights" in r.stderr
    freq = json.loads((tmp_path / "h" / "class_frequencies.json").read_text())
    assert len(freq["frequency"]) == 21 and len(freq["loss_weight"]) == 21
    r = _cli("train-seg", "--out", tmp_path / "x", *TINY, "--families", "c")
    assert r.returncode == 2


def test_two_stage_training_initialises_the_fused_encoders(tmp_path):
    for modality in ("rgb", "depth"):
        r = _cli("train-seg", "--out", tmp_path / modality, "--modality", modality, *TINY)
        assert r.returncode == 0, r.stderr
    r = _cli("train-seg", "--out", tmp_path / "fused", *TINY, "--init-rgb", tmp_path / "rgb" / "state.pt",
             "--init-depth", tmp_path / "depth" / "state.pt")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "fused" / "log.csv").open()))
    assert len(rows) == 3 and rows[1]["val_miou"] != ""
    assert (tmp_path / "fused" / "curves.png").stat().st_size > 1000
    net = load_seg_net(tmp_path / "fused" / "seg_light_rgbd.safetensors")
    assert net.config.modality == "rgbd" and not net.training
    # the stage-2 initialisation copies exactly the stage-1 encoder
    st = torch.load(tmp_path / "rgb" / "state.pt", weights_only=True)
    stage1 = SegNet(SegNetConfig(modality="rgb"))
    stage1.load_state_dict(st["model"])
    fused = SegNet(SegNetConfig())
    fused.load_state_dict(encoder_state(stage1, "rgb"), strict=False)
    assert all(torch.equal(v, fused.state_dict()[k]) for k, v in encoder_state(stage1, "rgb").items())
    # a bad initialisation file is a one-line error
    r = _cli("train-seg", "--out", tmp_path / "x", *TINY, "--init-rgb", tmp_path / "missing.pt")
    assert r.returncode == 2 and r.stderr.count("\n") == 1


def test_a_fine_tuning_stage_starts_from_the_whole_earlier_network(tmp_path):
    r = _cli("train-seg", "--out", tmp_path / "a", *TINY)
    assert r.returncode == 0, r.stderr
    # lr 0: the parameters stay those of the earlier run (batch-norm statistics still move)
    r = _cli("train-seg", "--out", tmp_path / "b", *TINY, "--init", tmp_path / "a" / "state.pt", "--optimizer",
             "adamw", "--lr", "0", "--seed", "1")
    assert r.returncode == 0, r.stderr
    a = load_seg_net(tmp_path / "a" / "seg_light_rgbd.safetensors")
    b = load_seg_net(tmp_path / "b" / "seg_light_rgbd.safetensors")
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    fresh = SegNet(SegNetConfig())
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), fresh.parameters()))
    # another network's checkpoint is a one-line error
    r = _cli("train-seg", "--out", tmp_path / "c", *TINY, "--init", tmp_path / "a" / "state.pt", "--modality", "rgb")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "differs" in r.stderr


def test_a_resumed_run_continues_its_log_from_the_saved_step(tmp_path):
    out = tmp_path / "run"
    r = _cli("train-seg", "--out", out, *TINY)
    assert r.returncode == 0, r.stderr
    # as if the run had gone on past its last checkpoint (step 3) and been killed mid-row
    with (out / "log.csv").open("a") as f:
        f.write("4,1.0,0.001,,9.0\n5,1.0,0.001,12.5,9.5\n6,1.")
    r = _cli("train-seg", "--out", out, *TINY, "--steps", "5", "--resume")  # (the last --steps counts)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(x["step"]) for x in rows] == [1, 2, 3, 4, 5]
    assert rows[3]["loss"] != "1.0" and rows[4]["val_miou"] not in ("", "12.5")  # the resumed run's own rows
    assert torch.load(out / "state.pt", weights_only=True)["step"] == 5


def test_prefetched_batches_are_the_samplers_batches_and_a_failure_is_raised():
    kwargs = dict(seeds=(0, 1, 2), size=32, noise_presets=("tof", "harsh"), rng_seed=4, families=("a", "b"),
                  depth_input="hha", appearance=True)
    direct = SegBatches(**kwargs)
    expected = [direct.batch(2) for _ in range(3)]
    with PrefetchedBatches(SegBatches, kwargs, 2, to_tensors) as ahead:
        got = [ahead.batch(2) for _ in range(3)]
        with pytest.raises(ValueError, match="batches of 2"):
            ahead.batch(3)
    for want, have in zip(expected, got):
        for a, b in zip(want, have):  # the same values, dtypes and memory layout (the network's sums)
            assert torch.equal(a, b) and a.dtype == b.dtype and a.stride() == b.stride()
    assert not ahead._proc.is_alive()
    broken = PrefetchedBatches(SegBatches, dict(kwargs, noise_presets=("no-such-preset",)), 2, to_tensors)
    with pytest.raises(RuntimeError, match="prefetch process failed: .*no-such-preset"):
        broken.batch(2)
    broken.close()


def test_a_prefetching_run_logs_the_same_losses(tmp_path):
    logs = []
    for flags in ([], ["--prefetch"]):
        out = tmp_path / f"run{len(flags)}"
        r = _cli("train-seg", "--out", out, *TINY, "--depth-input", "hha", "--appearance", *flags)
        assert r.returncode == 0, r.stderr
        logs.append([(x["step"], x["loss"], x["val_miou"]) for x in csv.DictReader((out / "log.csv").open())])
    assert logs[0] == logs[1] and len(logs[0]) == 3


class _Payload:
    """Unpickling this would run a command: weights_only loading must refuse it."""

    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_a_malicious_state_file_is_refused_with_one_line(tmp_path):
    torch.save({"model": _Payload()}, tmp_path / "state.pt")
    r = _cli("train-seg", "--out", tmp_path / "x", *TINY, "--init", tmp_path / "state.pt")
    assert r.returncode == 2 and "not a readable training state, refused" in r.stderr
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1
