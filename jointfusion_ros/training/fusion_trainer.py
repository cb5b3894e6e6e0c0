"""Online, incremental training of the fusion networks (`jointfusion train-fusion`).

Per step one frame of a scene's trajectory is fused into a map that the network itself builds:
the integrator extracts T values and weights along every ray, the network predicts T
observations, and the map takes them (detached). The loss compares the locally fused values
`(W V + o) / (W + 1)` along each valid ray with the exact TSDF at the same points, in units of
the truncation: `L1 + l2_weight * L2`. The published cosine term acts on `sign()` and has no
gradient; it is dropped (see the README's training notes). A net with a confidence head fuses
`(W V + c o) / (W + c)` instead and adds `confidence_weight` times its own objective
(`confidence_loss`).

Gradients are accumulated over `accumulate` frames; under `torchrun` the network is wrapped in
DistributedDataParallel (gloo on CPU, NCCL on CUDA) and every rank streams its own scenes.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig
from jointfusion_ros.core.fusion import FusionInputs, NetworkFusion, Observations
from jointfusion_ros.core.geometry import rays_from_depth
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.models.checkpoint import save_fusion_net
from jointfusion_ros.models.fusion_nets import FusionNet, FusionNetConfig, count_parameters
from jointfusion_ros.resources import load_label_map
from jointfusion_ros.training import distributed as distributed_run
from jointfusion_ros.training.scene_stream import SceneStream
from jointfusion_ros.training.state_file import load_training_state, open_training_log


@dataclass(frozen=True)
class FusionTrainConfig:
    """Everything a training run depends on (stored in its checkpoint)."""

    net: FusionNetConfig = field(default_factory=FusionNetConfig)
    seeds: tuple[int, ...] = tuple(range(100))
    families: tuple[str, ...] = ("a",)  # scene generators of the training scenes (`data.families`)
    frames_per_scene: int = 100
    size: int = 128
    noise_presets: tuple[str, ...] = ("harsh", "harsh", "tof", "kinect", "routedfusion")
    voxel_size_m: float = 0.01
    steps: int = 2000
    accumulate: int = 8
    optimizer: str = "adam"
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 0.0
    clip_norm: float = 1.0
    poly_power: float = 0.9
    reset_probability: float = 0.01
    l2_weight: float = 10.0
    seed: int = 0
    checkpoint_every: int = 200
    kernels: str = "warp"  # IntegratorConfig.kernels of the training map ("eager": the PyTorch reference)
    # IntegratorConfig.splat_weight of the training map: the shipped nets' unit weights (the
    # mapper's default "frame" rescales them by one factor per frame, which they read as well)
    splat_weight: str = "unit"
    # the confidence head's own objective (`confidence_loss`): its weight in the loss and the
    # error (truncation units) that earns confidence 1
    confidence_weight: float = 0.1
    confidence_error: float = 0.1

    def to_json(self) -> str:
        d = asdict(self)
        return json.dumps(d)

    @staticmethod
    def from_json(text: str) -> "FusionTrainConfig":
        d = json.loads(text)
        if "n_tail" in d:  # older runs kept the window here
            d["net"].setdefault("n_tail", d.pop("n_tail"))
        d.setdefault("splat_weight", "unit")  # runs before the setting splatted unit weights
        d["families"] = tuple(d.get("families", ("a",)))  # runs before the setting trained on family A
        d["net"] = FusionNetConfig(**d["net"])
        d["seeds"], d["noise_presets"] = tuple(d["seeds"]), tuple(d["noise_presets"])
        return FusionTrainConfig(**d)


class _BatchForward(nn.Module):
    """Tensor-only forward, so that DistributedDataParallel sees plain tensors."""

    def __init__(self, net: FusionNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, depth: torch.Tensor, values: torch.Tensor, weights: torch.Tensor,
                labels: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.net.forward_batch_confidence(depth, values, weights, labels)


class _TrainingFusion(NetworkFusion):
    """Network fusion that keeps the inputs and the differentiable output of the last frame."""

    def __init__(self, forward: nn.Module, n_samples: int, n_tail: int) -> None:
        super().__init__(forward, n_samples, n_tail)
        self.last_inputs: FusionInputs | None = None
        self.last_output: torch.Tensor | None = None
        self.last_confidence: torch.Tensor | None = None

    def observe(self, n_rays: int, inputs: FusionInputs | None, cos_incidence: torch.Tensor | None) -> Observations:
        if inputs is None:
            raise ValueError("network fusion needs extracted inputs")
        labels = None if inputs.labels is None else inputs.labels[None].to(torch.int64)
        out, conf = self.net(inputs.depth_m[None], inputs.values.permute(2, 0, 1)[None],
                             inputs.weights.permute(2, 0, 1)[None], labels)
        out = out[0].permute(1, 2, 0)  # (H, W, T)
        conf = None if conf is None else conf[0]  # (H, W)
        self.last_inputs, self.last_output, self.last_confidence = inputs, out, conf
        weights = None if conf is None else conf.detach()[inputs.valid].to(torch.float32).contiguous()
        return Observations(out.detach()[inputs.valid][:, : self.n_integrate].to(torch.float32), weights)


def fused_value_loss(inputs: FusionInputs, output: torch.Tensor, target: torch.Tensor, truncation_m: float,
                     l2_weight: float, confidence: torch.Tensor | None = None) -> tuple[torch.Tensor, float, float]:
    """`L1 + l2_weight * L2` of the locally fused values against the target TSDF.

    Args:
        inputs: the frame's extracted values and weights, (H, W, T) each.
        output: (H, W, T) network observations (metres).
        target: (N, T) exact TSDF at the valid rays' samples, ray order of `inputs.valid`.
        confidence: (H, W) per-ray confidences c, or None (c = 1): the fused value is
            `(W V + c o) / (W + c)`.

    Returns:
        The loss, and its L1 and L2 parts as floats.
    """
    v, w = inputs.values[inputs.valid], inputs.weights[inputs.valid]
    c = 1.0 if confidence is None else confidence[inputs.valid][:, None]
    fused = (w * v + c * output[inputs.valid]) / (w + c)
    err = (fused - target) / truncation_m
    l1, l2 = err.abs().mean(), (err * err).mean()
    return l1 + l2_weight * l2, float(l1.detach()), float(l2.detach())


def confidence_loss(inputs: FusionInputs, output: torch.Tensor, target: torch.Tensor, truncation_m: float,
                    confidence: torch.Tensor, typical_error: float) -> torch.Tensor:
    """A direct objective for the per-ray confidence c: the Laplace negative log-likelihood
    `c e / e0 - log c` of the ray's mean observation error e (truncation units, the observation
    detached), smallest at `c = e0 / e`: a ray as accurate as `typical_error` (e0) gets 1, a ray
    ten times worse 0.1. The fused-value loss alone gives c a gradient only where the map already
    holds weight, and weakly (see the README's training notes).

    Args:
        inputs: the frame's inputs (for `valid`).
        output: (H, W, T) network observations (metres).
        target: (N, T) exact TSDF at the valid rays' samples.
        confidence: (H, W) per-ray confidences.
    """
    err = ((output.detach()[inputs.valid] - target) / truncation_m).abs().mean(dim=1)  # (N,)
    c = confidence[inputs.valid]
    return (c * err / typical_error - torch.log(c)).mean()


def classic_l1(inputs: FusionInputs, offsets_vox: torch.Tensor, voxel_size_m: float, target: torch.Tensor,
               truncation_m: float) -> float:
    """The L1 part of the loss had the frame been fused classically (the clamped along-ray
    distance): logged beside the network's, so a run shows whether it beats the baseline."""
    v, w = inputs.values[inputs.valid], inputs.weights[inputs.valid]
    obs = (-offsets_vox.to(v.device) * voxel_size_m).clamp(-truncation_m, truncation_m)[None, :]
    fused = (w * v + obs) / (w + 1.0)
    return float(((fused - target) / truncation_m).abs().mean())


def target_tsdf(item_scene, depth_m: torch.Tensor, K: torch.Tensor, T_W_C: torch.Tensor, offsets_vox: torch.Tensor,
                voxel_size_m: float, truncation_m: float, icfg: IntegratorConfig) -> torch.Tensor:  # noqa: ANN001
    """(N, T) exact TSDF at the ray samples of the valid pixels (same rays as the integrator)."""
    rays = rays_from_depth(depth_m, K, T_W_C, icfg.min_depth_m, icfg.max_depth_m)
    pts = rays.points_W[:, None, :].double() + (offsets_vox.double() * voxel_size_m)[None, :, None] * \
        rays.dirs_W[:, None, :].double()
    sdf = item_scene.sdf_clipped(pts.reshape(-1, 3).numpy(), truncation_m)
    return torch.from_numpy(sdf.reshape(pts.shape[:2]).astype(np.float32))


def _param_digest(net: nn.Module) -> str:
    """Digest of the trainable parameters (BatchNorm running statistics are per replica)."""
    flat = torch.cat([p.detach().reshape(-1).cpu() for p in net.parameters()])
    return hashlib.sha256(flat.numpy().tobytes()).hexdigest()[:16]


def _plot_log(log_path: Path, png_path: Path) -> None:
    from jointfusion_ros.evaluation.figures import pyplot

    plt = pyplot()

    with log_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = np.array([float(r["step"]) for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "l1", "l2", "l1_classic"):
        y = np.array([float(r[key]) for r in rows])
        k = max(1, len(y) // 50)
        smooth = np.convolve(y, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("loss (truncation units)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def train_fusion(config: FusionTrainConfig, out_dir: str | Path, device: str = "cpu", resume: bool = False,
                 max_minutes: float | None = None, progress: bool = True) -> dict:
    """Train (or continue training) a fusion network; returns a summary dict.

    Writes `state.pt` (resumable checkpoint, loadable with `weights_only=True`), `log.csv`,
    `loss.png`, `fusion_<variant>.safetensors` (the weights) and `summary.json` under `out_dir`.
    """
    from tqdm import tqdm

    run = distributed_run.start(device)
    rank, world, local_rank, device, distributed = run.rank, run.world, run.local_rank, run.device, run.distributed
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    torch.manual_seed(config.seed)
    net = FusionNet(config.net).to(device)
    initial_digest = _param_digest(net)  # the seeded initialisation (before any resume)
    forward: nn.Module = _BatchForward(net)
    n_updates = max(1, config.steps // config.accumulate)
    params = [p for p in net.parameters() if p.requires_grad]
    if config.optimizer == "adam":
        opt: torch.optim.Optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    elif config.optimizer == "rmsprop":
        opt = torch.optim.RMSprop(params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)
    else:
        raise ValueError(f"optimizer must be 'adam' or 'rmsprop', got {config.optimizer!r}")
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda u: max(0.0, 1.0 - u / n_updates) ** config.poly_power)
    step, seconds = 0, 0.0
    if resume and state_path.is_file():
        state = load_training_state(state_path, device)
        saved = FusionTrainConfig.from_json(state["config"])
        if saved.net != config.net:
            raise ValueError(f"{state_path}: the checkpoint's network {saved.net} differs from the one asked for")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, seconds = int(state["step"]), float(state["seconds"])
    if distributed:
        forward = nn.parallel.DistributedDataParallel(forward, device_ids=[local_rank] if device.startswith("cuda")
                                                      else None)
    net.train()

    # 4^3 blocks: the same voxels, but far less copying per frame for the sparse rays of small images
    mcfg = MapConfig(voxel_size_m=config.voxel_size_m, truncation_m=config.net.truncation_m, device=device,
                     block_size=4, max_blocks=1_000_000)
    # the network learns from its own map: no classic layer (it would only cost time)
    icfg = IntegratorConfig(fusion=config.net.variant, kernels=config.kernels, splat_weight=config.splat_weight,
                            classic_blend=0.0)
    fusion = _TrainingFusion(forward, config.net.n_samples, config.net.n_tail)
    mapper = Mapper(MapperConfig(map=mcfg, integrator=icfg), load_label_map(), fusion=fusion)
    # the data stream depends on (seed, rank, step): a resumed run continues with fresh scenes
    stream = SceneStream(config.seeds, config.frames_per_scene, config.size, config.noise_presets,
                         rng_seed=int(np.random.SeedSequence([config.seed, rank, step]).generate_state(1)[0]),
                         semantics=config.net.semantics != "none", families=config.families)
    reset_rng = np.random.default_rng([config.seed, rank, step, 7])
    log_path = out / "log.csv"
    log_file = open_training_log(log_path, ["step", "loss", "l1", "l2", "l1_classic", "lr", "rays", "seconds"],
                                 step if resume else None) if rank == 0 else open(os.devnull, "w")
    log = csv.writer(log_file)

    def save_state() -> None:
        if rank != 0:
            return
        tmp = state_path.with_suffix(".tmp")
        torch.save({"config": config.to_json(), "model": net.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "step": step, "seconds": seconds}, tmp)
        tmp.replace(state_path)

    t_start = time.perf_counter()
    seconds_at_start = seconds
    bar = tqdm(total=config.steps, initial=step, desc=f"train {config.net.variant}", unit="frame",
               disable=not progress or rank != 0)
    opt.zero_grad(set_to_none=True)
    stopped_early = False
    try:
        while step < config.steps:
            item = stream.next()
            if item.new_scene or reset_rng.random() < config.reset_probability:
                mapper.reset()
            micro = (step + 1) % config.accumulate != 0
            ctx = forward.no_sync() if distributed and micro else contextlib.nullcontext()
            with ctx:
                mapper.integrate(item.frame)
                if fusion.last_inputs is None or fusion.last_output is None:
                    continue  # no valid ray in this frame: it does not count as a step
                target = target_tsdf(item.scene, item.frame.depth_m, item.frame.K, item.frame.T_W_C,
                                     fusion.offsets_vox, config.voxel_size_m, config.net.truncation_m,
                                     icfg).to(device)
                loss, l1, l2 = fused_value_loss(fusion.last_inputs, fusion.last_output, target,
                                                config.net.truncation_m, config.l2_weight, fusion.last_confidence)
                if fusion.last_confidence is not None and config.confidence_weight > 0:
                    loss = loss + config.confidence_weight * confidence_loss(
                        fusion.last_inputs, fusion.last_output, target, config.net.truncation_m,
                        fusion.last_confidence, config.confidence_error)
                (loss / config.accumulate).backward()
                loss_val, n_rays = float(loss.detach()), int(target.shape[0])
                base = classic_l1(fusion.last_inputs, fusion.offsets_vox, config.voxel_size_m, target,
                                  config.net.truncation_m)
                fusion.last_inputs = fusion.last_output = fusion.last_confidence = None
            step += 1
            if not micro:
                torch.nn.utils.clip_grad_norm_(params, config.clip_norm)
                opt.step()
                sched.step()
                opt.zero_grad(set_to_none=True)
            seconds = seconds_at_start + time.perf_counter() - t_start
            if rank == 0:
                log.writerow([step, f"{loss_val:.6g}", f"{l1:.6g}", f"{l2:.6g}", f"{base:.6g}", f"{sched.get_last_lr()[0]:.3g}",
                              n_rays, f"{seconds:.1f}"])
            bar.update(1)
            bar.set_postfix(loss=f"{loss_val:.4f}")
            at_update = not micro
            if at_update and step % config.checkpoint_every < config.accumulate:
                save_state()
                log_file.flush()
            if max_minutes is not None and at_update and time.perf_counter() - t_start > 60 * max_minutes:
                stopped_early = step < config.steps
                break
    finally:
        bar.close()
        log_file.close()
    save_state()
    digests = [_param_digest(net)]
    if distributed:
        import torch.distributed as dist

        gathered: list = [None] * world
        dist.all_gather_object(gathered, digests[0])
        digests = [str(g) for g in gathered]
    summary = {"variant": config.net.variant, "semantics": config.net.semantics, "step": step,
               "steps": config.steps, "finished": not stopped_early, "seconds": round(seconds, 1),
               "device": str(device) + (f" x{world}" if distributed else ""), "parameters": count_parameters(net),
               "world_size": world, "replica_digests": digests,
               "moved_from_init": digests[0] != initial_digest, "scenes_seen_rank0": stream.n_scenes,
               "torch": torch.__version__}
    if rank == 0:
        _plot_log(log_path, out / "loss.png")
        info = {"steps": step, "seconds": round(seconds, 1), "device": summary["device"],
                "train_config": json.loads(config.to_json())}
        save_fusion_net(out / f"fusion_{config.net.variant}.safetensors", net, info)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    distributed_run.finish(run)
    return summary

