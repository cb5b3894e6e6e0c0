"""Command-line entry points of the training loops (`jointfusion train-fusion`, `jointfusion train-seg`)."""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

import torch

from jointfusion_ros.core.config import SPLAT_WEIGHTS
from jointfusion_ros.data.families import FAMILIES
from jointfusion_ros.models.fusion_nets import SEMANTIC_ENCODINGS, VARIANTS, FusionNetConfig
from jointfusion_ros.training.fusion_trainer import FusionTrainConfig, train_fusion


def parse_seeds(text: str) -> tuple[int, ...]:
    """"0-79" or "0,3,5" or "0-9,20-29" -> a tuple of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            seeds += list(range(int(a), int(b) + 1))
        elif part:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {text!r}")
    return tuple(seeds)


def add_train_fusion(sub: argparse._SubParsersAction) -> None:
    d = FusionTrainConfig()
    p = sub.add_parser("train-fusion", help="train a fusion network online on generated scenes (torchrun for DDP)")
    p.add_argument("--out", required=True, help="run directory (state.pt, log.csv, loss.png, weights)")
    p.add_argument("--variant", default="v2", choices=VARIANTS, help="network variant (default: v2)")
    p.add_argument("--semantics", default="none", choices=SEMANTIC_ENCODINGS,
                   help="semantic input encoding; with anything but none, frames carry ground-truth labels")
    p.add_argument("--no-residual", action="store_true",
                   help="predict the observation outright (the paper) instead of a correction to the classic one")
    p.add_argument("--samples", type=int, default=d.net.n_samples,
                   help=f"T, samples per ray centred on the depth (default: {d.net.n_samples})")
    p.add_argument("--tail", type=int, default=9,
                   help="the first TAIL samples from the camera side are integrated (default: 9, all of them; "
                        "the paper integrates 7 of 9)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"frames to train on (default: {d.steps})")
    p.add_argument("--seeds", default="0-99", help="training scene seeds, below 100 (default: 0-99)")
    p.add_argument("--families", nargs="+", default=list(d.families), choices=FAMILIES,
                   help="scene families to train on, one drawn per scene (default: a)")
    p.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene, help="trajectory length")
    p.add_argument("--size", type=int, default=d.size, help=f"image width and height (default: {d.size})")
    p.add_argument("--noise", nargs="+", default=list(d.noise_presets), help="noise presets drawn per scene")
    p.add_argument("--accumulate", type=int, default=d.accumulate, help="frames per optimizer step")
    p.add_argument("--optimizer", default=d.optimizer, choices=["adam", "rmsprop"], help="optimizer")
    p.add_argument("--lr", type=float, default=d.lr, help=f"initial learning rate (default: {d.lr})")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="weight decay")
    p.add_argument("--reset-probability", type=float, default=d.reset_probability,
                   help="per-frame probability of resetting the scene's map")
    p.add_argument("--seed", type=int, default=d.seed, help="run seed")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="frames between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from OUT/state.pt")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this long")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--kernels", default="warp", choices=["warp", "eager"],
                   help="map kernels of the training map: warp (default) or eager (the PyTorch reference)")
    p.add_argument("--splat-weight", default=d.splat_weight, choices=list(SPLAT_WEIGHTS),
                   help="splat weights of the training map: unit (default, the shipped nets': each sample splats "
                        "weight 1; the mapper's default, frame, rescales them by one factor per frame), frame, "
                        "density (a frame adds about 1 per observed voxel) or projective (per voxel)")
    p.add_argument("--confidence", action="store_true",
                   help="the net also predicts a per-ray confidence in (0, 2) that scales the ray's splat weights "
                        "(trained through the fused value (W V + c o) / (W + c) and its own error likelihood)")
    p.add_argument("--confidence-weight", type=float, default=d.confidence_weight,
                   help="weight of the confidence head's own objective in the loss (0: the fused value alone)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_fusion)


def cmd_train_fusion(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.steps < 1 or args.accumulate < 1:
        raise ValueError("--steps and --accumulate must be positive")
    if args.confidence_weight < 0:
        raise ValueError("--confidence-weight must not be negative")
    config = replace(
        FusionTrainConfig(),
        net=FusionNetConfig(variant=args.variant, semantics=args.semantics, residual=not args.no_residual,
                            n_samples=args.samples, n_tail=args.tail, confidence=args.confidence),
        seeds=parse_seeds(args.seeds), families=tuple(args.families), frames_per_scene=args.frames_per_scene,
        size=args.size, noise_presets=tuple(args.noise), steps=args.steps, accumulate=args.accumulate,
        optimizer=args.optimizer, lr=args.lr, weight_decay=args.weight_decay,
        reset_probability=args.reset_probability, seed=args.seed, checkpoint_every=args.checkpoint_every,
        kernels=args.kernels, splat_weight=args.splat_weight, confidence_weight=args.confidence_weight,
    )
    summary = train_fusion(config, args.out, device=args.device, resume=args.resume, max_minutes=args.max_minutes,
                           progress=not args.quiet)
    if summary.get("world_size", 1) == 1 or int(os.environ.get("RANK", 0)) == 0:
        print(json.dumps(summary))
    return 0


def add_train_seg(sub: argparse._SubParsersAction) -> None:
    from jointfusion_ros.data.families import FAMILIES
    from jointfusion_ros.models.hha import DEPTH_INPUTS
    from jointfusion_ros.models.segmentation import MODALITIES, SIZES
    from jointfusion_ros.training.seg_trainer import SegTrainConfig

    d = SegTrainConfig()
    p = sub.add_parser("train-seg", help="train the RGB-D segmentation network on rendered scenes (torchrun for DDP)")
    p.add_argument("--out", required=True, help="run directory (state.pt, log.csv, curves.png, weights)")
    p.add_argument("--size", default="light", choices=SIZES, help="network size (default: light)")
    p.add_argument("--modality", default="rgbd", choices=MODALITIES,
                   help="rgb / depth: the unimodal first stage; rgbd: the fused model (default)")
    p.add_argument("--depth-input", default="depth", choices=DEPTH_INPUTS,
                   help="the depth encoder's input: depth, or hha (depth, height above the floor, normal vs gravity; "
                        "default: depth)")
    p.add_argument("--families", nargs="+", default=list(d.families), choices=FAMILIES,
                   help="scene families to train on (default: a)")
    p.add_argument("--family-weights", nargs="+", type=float, default=None,
                   help="how often each of --families is drawn, one weight each (default: equally)")
    p.add_argument("--appearance", action="store_true",
                   help="appearance randomisation: random lights with shadows, materials and camera effects")
    p.add_argument("--class-balance", action="store_true",
                   help="loss weights from the class frequencies (written to OUT/class_frequencies.json)")
    p.add_argument("--balance-power", type=float, default=d.balance_power,
                   help="--class-balance: loss weight (median frequency / frequency) ** this, in [0, 1] "
                        f"(default: {d.balance_power}, the square root)")
    p.add_argument("--init-rgb", default=None, help="stage-1 RGB run's state.pt to initialise the RGB encoder")
    p.add_argument("--init-depth", default=None, help="stage-1 depth run's state.pt to initialise the depth encoder")
    p.add_argument("--init", default=None,
                   help="an earlier run's state.pt (same network) to start the whole network from: a fine-tuning "
                        "stage with a fresh optimizer and schedule")
    p.add_argument("--steps", type=int, default=d.steps, help=f"optimizer steps (default: {d.steps})")
    p.add_argument("--batch", type=int, default=d.batch, help=f"images per step (default: {d.batch})")
    p.add_argument("--image-size", type=int, default=d.size, help=f"image width and height (default: {d.size})")
    p.add_argument("--seeds", default="0-99", help="training scene seeds, below 100 (default: 0-99)")
    p.add_argument("--optimizer", default=d.optimizer, choices=["sgd", "adamw"],
                   help="sgd: Nesterov SGD as published; adamw: converges faster from scratch (default: sgd)")
    p.add_argument("--lr", type=float, default=d.lr, help=f"initial learning rate (default: {d.lr})")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay,
                   help=f"weight decay (default: {d.weight_decay})")
    p.add_argument("--val-every", type=int, default=d.val_every, help="steps between validations / checkpoints")
    p.add_argument("--seed", type=int, default=d.seed, help="run seed")
    p.add_argument("--resume", action="store_true", help="continue from OUT/state.pt")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this long")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--prefetch", action="store_true",
                   help="render the batches ahead in a second process (the same batches; one more core busy)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_seg)


def cmd_train_seg(args: argparse.Namespace) -> int:
    from jointfusion_ros.models.segmentation import SegNetConfig
    from jointfusion_ros.training.seg_trainer import SegTrainConfig, train_seg

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.steps < 1 or args.batch < 1:
        raise ValueError("--steps and --batch must be positive")
    config = replace(SegTrainConfig(), net=SegNetConfig(size=args.size, modality=args.modality,
                                                        depth_input=args.depth_input),
                     families=tuple(args.families), appearance=args.appearance, class_balance=args.class_balance,
                     family_weights=tuple(args.family_weights or ()), balance_power=args.balance_power,
                     seeds=parse_seeds(args.seeds), size=args.image_size, batch=args.batch, steps=args.steps,
                     optimizer=args.optimizer, lr=args.lr, weight_decay=args.weight_decay,
                     val_every=args.val_every, seed=args.seed)
    summary = train_seg(config, args.out, device=args.device, resume=args.resume, init_rgb=args.init_rgb,
                        init_depth=args.init_depth, max_minutes=args.max_minutes, progress=not args.quiet,
                        init=args.init, prefetch=args.prefetch)
    if int(os.environ.get("RANK", 0)) == 0:
        print(json.dumps(summary))
    return 0
