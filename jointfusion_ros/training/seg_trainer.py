"""Training of the RGB-D segmentation network on rendered scenes (`jointfusion train-seg`).

Batches of rendered frames from generated scenes (seeds below 100) with augmentation: horizontal
flips, random scale (zoom in or out, then crop or pad back), colour jitter, and a depth noise
preset drawn per image. The loss is `L_main + 0.6 L_aux1 + 0.5 L_aux2` of bootstrapped
cross-entropies; SGD with Nesterov momentum and polynomial decay. Two stages as published: first
a unimodal model per modality (`--modality rgb`, `--modality depth`), then the fused model
(`--modality rgbd --init-rgb RUN/state.pt --init-depth RUN/state.pt`). Held-out images of the
test scenes give the mIoU curve.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.data.noise import noise_preset
from jointfusion_ros.data.appearance import camera_effects, random_lighting
from jointfusion_ros.data.families import FAMILIES, generate_family_scene
from jointfusion_ros.data.scenes import IndoorScene, random_materials
from jointfusion_ros.models.hha import CAMERA_HEIGHT_PRIOR_M, hha_from_depth
from jointfusion_ros.models.segmentation import SIZES, SegNet, SegNetConfig, encoder_state, segmentation_loss, \
    transfer_weights
from jointfusion_ros.training import distributed as distributed_run
from jointfusion_ros.training.prefetch import PrefetchedBatches
from jointfusion_ros.training.scene_stream import TEST_SEEDS_START
from jointfusion_ros.training.state_file import load_training_state, open_training_log

SCENE_CACHE_MAX = 256  # generated scenes a sampler keeps (two families of 100 training seeds fit)


@dataclass(frozen=True)
class SegTrainConfig:
    """Everything a segmentation training run depends on."""

    net: SegNetConfig = field(default_factory=SegNetConfig)
    seeds: tuple[int, ...] = tuple(range(100))
    size: int = 128
    batch: int = 8
    steps: int = 2000
    optimizer: str = "sgd"
    lr: float = 5e-3
    momentum: float = 0.9
    weight_decay: float = 5e-4
    poly_power: float = 0.9
    noise_presets: tuple[str, ...] = ("clean", "kinect", "tof", "harsh")
    val_seeds: tuple[int, ...] = (100, 101, 102, 103, 104)
    val_every: int = 100
    seed: int = 0
    families: tuple[str, ...] = ("a",)
    appearance: bool = False
    class_balance: bool = False
    family_weights: tuple[float, ...] = ()  # one per family: how often each is drawn; () = equally
    balance_power: float = 0.5  # class balance: loss weight (median frequency / frequency) ** power

    def __post_init__(self) -> None:
        bad = [f for f in self.families if f not in FAMILIES]
        if bad or not self.families:
            raise ValueError(f"scene families must be among {', '.join(FAMILIES)}, got {self.families}")
        if len(set(self.families)) != len(self.families):
            raise ValueError(f"scene families must not repeat (weight them with family_weights), got {self.families}")
        family_probabilities(self.families, self.family_weights)  # raises on bad weights
        if not 0.0 <= self.balance_power <= 1.0:
            raise ValueError(f"balance_power must lie in [0, 1], got {self.balance_power}")

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @staticmethod
    def from_json(text: str) -> "SegTrainConfig":
        d = json.loads(text)
        d["net"] = SegNetConfig(**d["net"])
        d.setdefault("optimizer", "sgd")
        d.setdefault("families", ["a"])
        d.setdefault("family_weights", [])
        for k in ("seeds", "noise_presets", "val_seeds", "families", "family_weights"):
            d[k] = tuple(d[k])
        return SegTrainConfig(**d)


def family_probabilities(families: tuple[str, ...], weights: tuple[float, ...]) -> np.ndarray | None:
    """How often each of `families` is drawn: None (equally, the draw of runs before the weights
    existed) for no `weights`, else the weights normalised.

    Raises:
        ValueError: not one non-negative weight per family, or all zero.
    """
    if not weights:
        return None
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(families),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"family weights must be one non-negative number per family ({len(families)}), "
                         f"not all zero, got {list(weights)}")
    return w / w.sum()


class SegBatches:
    """Random augmented frames of generated scenes: (rgb (B,3,H,W), depth input, labels (B,H,W)).

    The depth input is (B, 1, H, W) metres, or for a gravity-aware net (`depth_input` "hha") the
    (B, 3, H, W) encoding, computed from the render's pose before the image is flipped or zoomed
    (those keep each pixel's height and normal). The floor is at z = 0 in every generated scene;
    training sees it with a few centimetres of error, and one image in ten with the camera-height
    prior of `FloorTracker`, as the mapper does before it has seen the floor.

    With `appearance`, seven renders in ten get a random light with shadows, half get a fresh
    draw of every material (textures and colours across the whole range), and every image goes
    through random camera effects (exposure, white balance, blur, noise, JPEG).

    `family_weights` (one per family) draw the families unequally (`family_probabilities`).
    """

    def __init__(self, seeds: tuple[int, ...], size: int, noise_presets: tuple[str, ...], rng_seed: int,
                 augment: bool = True, frames_per_scene: int = 50, families: tuple[str, ...] = ("a",),
                 depth_input: str = "depth", appearance: bool = False, depth_scale_m: float = 3.0,
                 family_weights: tuple[float, ...] = ()) -> None:
        self.seeds, self.size, self.augment = seeds, size, augment
        self.families, self.depth_input, self.appearance = families, depth_input, appearance
        self._family_p = family_probabilities(families, family_weights)
        self.depth_scale_m = depth_scale_m
        self.noises = [noise_preset(n) for n in noise_presets]
        self.rng = np.random.default_rng(rng_seed)
        self.K = pinhole(size, size, 90.0)
        self.frames_per_scene = frames_per_scene
        self._scenes: dict[tuple[str, int], IndoorScene] = {}

    @property
    def _earlier_stream(self) -> bool:
        """Whether this sampler draws as it did before scene families, HHA and appearance."""
        return self.families == ("a",) and self.depth_input == "depth" and not self.appearance

    def _scene(self, seed: int, family: str = "a") -> IndoorScene:
        # every scene the run draws from stays (up to SCENE_CACHE_MAX; a family-B scene holds
        # about 1 MB): generating one took longer than rendering a batch of its frames
        if (family, seed) not in self._scenes:
            if len(self._scenes) >= SCENE_CACHE_MAX:
                self._scenes.pop(next(iter(self._scenes)))
            self._scenes[(family, seed)] = generate_family_scene(family, seed, n_frames=self.frames_per_scene)
        return self._scenes[(family, seed)]

    def render(self, seed: int, index: int, family: str = "a", noise: int | None = 0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One frame: (rgb uint8 (H, W, 3), noisy depth float32 (H, W), labels int64 (H, W), T_W_C).

        `noise` indexes the presets; None draws one after rendering (the random stream of
        earlier runs without appearance randomisation is unchanged).
        """
        rng = self.rng
        scene = self._scene(seed, family)
        lighting = None
        if self.appearance and self.augment:
            if rng.random() < 0.5:
                scene = dataclasses.replace(scene, materials=random_materials(rng, len(scene.materials)))
            if rng.random() < 0.7:
                lighting = random_lighting(rng, *scene.room.bounds)
        T = scene.poses[index]
        depth, rgb, labels = scene.render(self.K, T, self.size, self.size, lighting)
        noise = int(rng.integers(len(self.noises))) if noise is None else noise
        depth = self.noises[noise].apply(depth, self.K, rng, labels)
        return rgb, depth, labels, T

    def encode_depth(self, depth: np.ndarray, T_W_C: np.ndarray, floor_z_m: float) -> np.ndarray:
        """The net's depth input for one image: (H, W) metres, or (H, W, 3) for "hha"."""
        if self.depth_input != "hha":
            return depth
        hha = hha_from_depth(torch.from_numpy(depth), torch.from_numpy(self.K), torch.from_numpy(T_W_C), floor_z_m,
                             self.depth_scale_m)
        return np.ascontiguousarray(hha.permute(1, 2, 0).numpy())

    def sample(self, seed: int | None = None, index: int | None = None, family: str | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One (rgb uint8, depth input float32, labels int64) image, augmented when `augment`."""
        rng = self.rng
        # The order of the random draws keeps every documented run reproducible: a family-A,
        # depth-only run without appearance randomisation draws as before the families existed
        # (seed, frame, render, noise); any other run draws the family, seed, frame and noise
        # first, and a floor error.
        first = not self._earlier_stream
        if family is None and not first:
            family = self.families[0]
        elif family is None:  # without weights, the unweighted draw of earlier runs
            family = str(rng.choice(self.families, p=self._family_p) if self._family_p is not None
                         else rng.choice(self.families))
        seed = int(rng.choice(self.seeds)) if seed is None else seed
        index = int(rng.integers(self.frames_per_scene)) if index is None else index
        noise = (int(rng.integers(len(self.noises))) if first else None) if self.augment else 0
        rgb, depth, labels, T = self.render(seed, index, family, noise)
        if not self.augment:
            return rgb, self.encode_depth(depth, T, 0.0), labels
        if not self._earlier_stream:
            floor_z = float(T[2, 3]) - CAMERA_HEIGHT_PRIOR_M if rng.random() < 0.1 else float(rng.normal(0.0, 0.03))
            depth = self.encode_depth(depth, T, floor_z)
        if rng.random() < 0.5:
            rgb, depth, labels = rgb[:, ::-1], depth[:, ::-1], labels[:, ::-1]
        scale = float(rng.uniform(0.75, 1.25))
        if abs(scale - 1) > 0.02:
            rgb, depth, labels = _rescale(rgb, depth, labels, scale, self.size, rng)
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 1] *= rng.uniform(0.7, 1.3)
        hsv[..., 2] = hsv[..., 2] * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)
        rgb = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
        if self.appearance:
            rgb = camera_effects(rgb, rng)
        return np.ascontiguousarray(rgb), np.ascontiguousarray(depth), np.ascontiguousarray(labels)

    def samples(self, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The next `n` images (`sample`)."""
        return [self.sample() for _ in range(n)]

    def batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The next `n` images as tensors (`to_tensors`)."""
        return to_tensors(self.samples(n))


def _rescale(rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray, scale: float, size: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zoom by `scale` about a random point and crop (or pad with invalid pixels) back to size."""
    s = max(8, int(round(size * scale)))
    rgb = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth, (s, s), interpolation=cv2.INTER_NEAREST)
    labels = cv2.resize(labels.astype(np.uint8), (s, s), interpolation=cv2.INTER_NEAREST).astype(np.int64)
    if s >= size:
        y, x = int(rng.integers(s - size + 1)), int(rng.integers(s - size + 1))
        return rgb[y:y + size, x:x + size], depth[y:y + size, x:x + size], labels[y:y + size, x:x + size]
    out_rgb = np.zeros((size, size, 3), np.uint8)
    out_d = np.zeros((size, size) + depth.shape[2:], np.float32)
    out_l = np.zeros((size, size), np.int64)
    y, x = int(rng.integers(size - s + 1)), int(rng.integers(size - s + 1))
    out_rgb[y:y + s, x:x + s], out_d[y:y + s, x:x + s], out_l[y:y + s, x:x + s] = rgb, depth, labels
    return out_rgb, out_d, out_l


def to_tensors(items: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor,
                                                                               torch.Tensor]:
    rgb = torch.from_numpy(np.stack([i[0] for i in items])).permute(0, 3, 1, 2).float() / 255.0
    depth = torch.from_numpy(np.stack([i[1] for i in items])).float()
    depth = depth[:, None] if depth.ndim == 3 else depth.permute(0, 3, 1, 2)  # (B, 1 or 3, H, W)
    labels = torch.from_numpy(np.stack([i[2] for i in items])).long()
    return rgb, depth, labels


def confusion(pred: torch.Tensor, target: torch.Tensor, n: int) -> torch.Tensor:
    """(n, n) counts of (target, prediction) pairs over pixels with target != 0."""
    keep = target != 0
    idx = target[keep] * n + pred[keep]
    return torch.bincount(idx, minlength=n * n).reshape(n, n)


def iou_from_confusion(conf: torch.Tensor) -> tuple[list[float | None], float]:
    """Per-class IoU (percent; None for class 0 and classes absent from the ground truth), mIoU."""
    tp = conf.diag().double()
    union = conf.sum(0).double() + conf.sum(1).double() - tp
    ious: list[float | None] = [None]
    for c in range(1, conf.shape[0]):
        ious.append(float(100 * tp[c] / union[c]) if conf[c].sum() > 0 else None)
    valid = [v for v in ious if v is not None]
    return ious, float(np.mean(valid)) if valid else 0.0


def evaluate(net: SegNet, images: list[tuple[np.ndarray, np.ndarray, np.ndarray]], device: str = "cpu",
             batch: int = 8) -> tuple[list[float | None], float]:
    """2D per-class IoU and mIoU of a network on (rgb, depth, labels) images."""
    was_training = net.training
    net.eval()
    n = net.config.n_classes
    conf = torch.zeros((n, n), dtype=torch.int64)
    for start in range(0, len(images), batch):
        rgb, depth, labels = to_tensors(images[start:start + batch])
        pred, _ = net.predict(rgb.to(device), depth.to(device))
        conf += confusion(pred.cpu(), labels, n)
    net.train(was_training)
    return iou_from_confusion(conf)


def validation_images(config: SegTrainConfig, per_scene: int = 6, families: tuple[str, ...] | None = None
                      ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """`validation_views` of the test scenes (`val_seeds`) of each family (default: the families
    the run trains on) as (rgb, depth input, labels), the depth in the net's encoding (floor at
    z = 0, where every generated scene has it)."""
    enc = SegBatches(config.val_seeds, config.size, ("clean",), rng_seed=0, augment=False,
                     depth_input=config.net.depth_input, depth_scale_m=config.net.depth_scale_m)
    return [(v.rgb, enc.encode_depth(v.depth_m, v.T_W_C, 0.0), v.labels) for family in families or config.families
            for v in validation_views(config.size, per_scene, family, config.val_seeds)]


@dataclass(frozen=True)
class ValidationView:
    """One clean held-out render with what a `Segmenter` needs: (H, W, 3) uint8 colour, (H, W)
    depth in metres, (H, W) labels, (3, 3) K and the (4, 4) pose."""

    seed: int
    rgb: np.ndarray
    depth_m: np.ndarray
    labels: np.ndarray
    K: np.ndarray
    T_W_C: np.ndarray


def validation_views(size: int, per_scene: int = 6, family: str = "a",
                     seeds: tuple[int, ...] = SegTrainConfig.val_seeds) -> list[ValidationView]:
    """Clean, unaugmented renders of the test scenes `seeds` of one family (`per_scene` frames
    spread over each trajectory), raw, with poses."""
    src = SegBatches(seeds, size, ("clean",), rng_seed=12345, augment=False)
    out = []
    for seed in seeds:
        for i in np.linspace(0, src.frames_per_scene - 1, per_scene).astype(int):
            rgb, depth, labels, T = src.render(seed, int(i), family)
            out.append(ValidationView(seed, rgb, depth, labels, src.K.copy(), np.asarray(T, np.float64)))
    return out


def class_weights(data: SegBatches, n_classes: int, images: int = 64, power: float = 0.5
                  ) -> tuple[list[float], torch.Tensor]:
    """Pixel frequencies of each class over `images` training samples, and loss weights from them
    (median-frequency balancing, `(median / frequency) ** power`, 0.5 the square root, clipped to
    [0.25, 4]; 0 for absent classes and class 0)."""
    counts = np.zeros(n_classes)
    for _ in range(images):
        counts += np.bincount(data.sample()[2].reshape(-1), minlength=n_classes)[:n_classes]
    freq = counts / max(counts[1:].sum(), 1)
    present = (freq > 0) & (np.arange(n_classes) > 0)
    w = np.zeros(n_classes)
    if present.any():
        w[present] = np.clip((np.median(freq[present]) / freq[present]) ** power, 0.25, 4.0)
    return [float(f) for f in freq], torch.tensor(w, dtype=torch.float32)


def train_seg(config: SegTrainConfig, out_dir: str | Path, device: str = "cpu", resume: bool = False,
              init_rgb: str | None = None, init_depth: str | None = None, max_minutes: float | None = None,
              progress: bool = True, init: str | None = None, prefetch: bool = False) -> dict:
    """Train a segmentation network; writes state.pt, log.csv, curves.png, seg_<size>.safetensors.

    `init_rgb` / `init_depth` start the fused model's encoders from the unimodal stage-1 runs;
    `init` starts the whole network from an earlier run of the same network (a fine-tuning stage
    with a fresh optimizer and schedule), or from a weights file or shipped name ("light"),
    widened where the run's net takes more depth channels (`transfer_weights`). `prefetch`
    renders the batches ahead in a second process (`prefetch.PrefetchedBatches`: the same
    batches, on another core).
    """
    from tqdm import tqdm

    from jointfusion_ros.models.seg_checkpoint import save_seg_net

    if any(s >= TEST_SEEDS_START for s in config.seeds):
        raise ValueError(f"training seeds must be below {TEST_SEEDS_START}")
    run = distributed_run.start(device)
    rank, world, device, distributed = run.rank, run.world, run.device, run.distributed
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    torch.manual_seed(config.seed)
    net = SegNet(config.net).to(device)
    for path, modality in ((init_rgb, "rgb"), (init_depth, "depth")):
        if path:
            st = load_training_state(path, device)
            missing = net.load_state_dict(encoder_state(_net_from_state(st), modality), strict=False)
            assert not missing.unexpected_keys
    if init and (init in SIZES or str(init).endswith(".safetensors")):
        from jointfusion_ros.models.seg_checkpoint import load_seg_net

        try:
            transfer_weights(load_seg_net(init, device).state_dict(), net)
        except ValueError as exc:
            raise ValueError(f"{init}: cannot start this network ({exc})") from None
    elif init:
        net.load_state_dict(_same_net_state(init, config, device)["model"])
    params = [p for p in net.parameters() if p.requires_grad]
    opt = make_optimizer(config, params)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda u: max(0.0, 1 - u / config.steps) ** config.poly_power)
    step, seconds = 0, 0.0
    if resume and state_path.is_file():
        st = _same_net_state(state_path, config, device)
        net.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        step, seconds = int(st["step"]), float(st["seconds"])
    model: nn.Module = net
    if distributed:
        model = nn.parallel.DistributedDataParallel(net, find_unused_parameters=config.net.modality != "rgbd")
    data_kwargs = dict(seeds=config.seeds, size=config.size, noise_presets=config.noise_presets,
                       rng_seed=int(np.random.SeedSequence([config.seed, rank, step]).generate_state(1)[0]),
                       families=config.families, depth_input=config.net.depth_input, appearance=config.appearance,
                       depth_scale_m=config.net.depth_scale_m, family_weights=config.family_weights)
    data = SegBatches(**data_kwargs)
    weights = None
    if config.class_balance:
        freq, weights = class_weights(SegBatches(config.seeds, config.size, config.noise_presets, config.seed,
                                                 families=config.families, depth_input=config.net.depth_input,
                                                 family_weights=config.family_weights),
                                      config.net.n_classes, power=config.balance_power)
        weights = weights.to(device)
        if rank == 0:
            (out / "class_frequencies.json").write_text(json.dumps(
                {"frequency": freq, "loss_weight": weights.tolist()}, indent=1))
    val = validation_images(config) if rank == 0 else []
    log_path = out / "log.csv"
    log_file = open_training_log(log_path, ["step", "loss", "lr", "val_miou", "seconds"],
                                 step if resume else None) if rank == 0 else open(os.devnull, "w")
    log = csv.writer(log_file)

    def save_state() -> None:
        if rank == 0:
            tmp = state_path.with_suffix(".tmp")
            torch.save({"config": config.to_json(), "model": net.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(), "step": step, "seconds": seconds}, tmp)
            tmp.replace(state_path)

    t0, s0 = time.perf_counter(), seconds
    bar = tqdm(total=config.steps, initial=step, desc=f"train-seg {config.net.size}/{config.net.modality}",
               disable=not progress or rank != 0)
    net.train()
    miou = float("nan")
    # started here, so that the worker is stopped by the `finally` below whatever happens after
    source = PrefetchedBatches(SegBatches, data_kwargs, config.batch, to_tensors) if prefetch else data
    try:
        while step < config.steps:
            rgb, depth, labels = (t.to(device) for t in source.batch(config.batch))
            loss = segmentation_loss(model(rgb, depth), labels, class_weights=weights)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            seconds = s0 + time.perf_counter() - t0
            miou_str = ""
            checkpoint = rank == 0 and (step % config.val_every == 0 or step == config.steps)
            if checkpoint:
                _, miou = evaluate(net, val, device)
                miou_str = f"{miou:.2f}"
            if rank == 0:
                log.writerow([step, f"{float(loss.detach()):.5g}", f"{sched.get_last_lr()[0]:.3g}", miou_str,
                              f"{seconds:.1f}"])
            if checkpoint:  # the log holds every step up to the saved state's, its validation row too
                save_state()
                log_file.flush()
            bar.update(1)
            if max_minutes is not None and time.perf_counter() - t0 > 60 * max_minutes:
                break
    finally:
        bar.close()
        log_file.close()
        if isinstance(source, PrefetchedBatches):
            source.close()
    save_state()
    summary = {"size": config.net.size, "modality": config.net.modality, "step": step, "steps": config.steps,
               "seconds": round(seconds, 1), "val_miou": miou, "device": str(device) + (f" x{world}" if distributed
                                                                                        else "")}
    if rank == 0:
        _plot(log_path, out / "curves.png")
        save_seg_net(out / f"seg_{config.net.size}_{config.net.modality}.safetensors", net,
                     {"steps": step, "seconds": round(seconds, 1), "device": summary["device"],
                      "focal_px": float(data.K[0, 0]),
                      "init": {"model": init, "rgb": init_rgb, "depth": init_depth},
                      "train_config": json.loads(config.to_json())})
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    distributed_run.finish(run)
    return summary


def make_optimizer(config: SegTrainConfig, params: list[nn.Parameter]) -> torch.optim.Optimizer:
    """SGD with Nesterov momentum (the published choice) or AdamW (faster from scratch)."""
    if config.optimizer == "sgd":
        return torch.optim.SGD(params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay,
                               nesterov=True)
    if config.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    raise ValueError(f"optimizer must be sgd or adamw, got {config.optimizer!r}")


def _same_net_state(path: str | Path, config: SegTrainConfig, device: str) -> dict:
    """A run's state.pt, checked to hold the network that `config` asks for."""
    st = load_training_state(path, device)
    if SegTrainConfig.from_json(st["config"]).net != config.net:
        raise ValueError(f"{path}: the checkpoint's network differs from the one asked for")
    return st


def _net_from_state(state: dict) -> SegNet:
    cfg = SegTrainConfig.from_json(state["config"])
    net = SegNet(cfg.net)
    net.load_state_dict(state["model"])
    return net


def _plot(log_path: Path, png: Path) -> None:
    from jointfusion_ros.evaluation.figures import pyplot

    plt = pyplot()

    with log_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = np.array([int(r["step"]) for r in rows])
    loss = np.array([float(r["loss"]) for r in rows])
    val = [(int(r["step"]), float(r["val_miou"])) for r in rows if r["val_miou"]]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, loss, lw=0.6, label="loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if val:
        ax2 = ax.twinx()
        ax2.plot(*zip(*val), color="C1", marker="o", label="val mIoU")
        ax2.set_ylabel("validation mIoU (%)")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
