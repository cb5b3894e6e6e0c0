"""`jointfusion eval`, `jointfusion bench accuracy` and `jointfusion bench seg`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from jointfusion_ros.errors import CliError
from jointfusion_ros.evaluation.metrics import geometry_scores, mesh_distances, sample_surface, semantic_scores, \
    thin_recall
from jointfusion_ros.resources import load_label_map


def _read(path: str):  # noqa: ANN202
    from jointfusion_ros.evaluation.io import MeshFileError, read_labelled_ply

    try:
        return read_labelled_ply(path)
    except MeshFileError as exc:
        raise CliError(str(exc)) from None


def cmd_eval(args: argparse.Namespace) -> int:
    from jointfusion_ros.core.labels import LabelMap

    gt, pred = _read(args.gt), _read(args.mesh)
    if gt.n_faces == 0:
        raise CliError(f"{args.gt}: the ground truth must be a mesh with faces")
    if len(pred.vertices) == 0:
        raise CliError(f"{args.mesh}: the prediction is empty (no vertices): nothing to score")
    label_map = load_label_map()
    if args.labels:
        try:
            label_map = LabelMap.from_dict(json.loads(Path(args.labels).read_text()))
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise CliError(f"{args.labels}: not a readable labels.json ({exc})") from None
    dist = mesh_distances(pred.vertices, pred.faces, gt.vertices, gt.faces, args.samples)
    geo = geometry_scores(dist.d_pred, dist.d_gt, tuple(args.taus))
    gt_pts, gt_face = sample_surface(gt.vertices, gt.faces, args.samples, seed=0)
    gt_lab = gt.labels[gt.faces[gt_face, 0]]
    sem = semantic_scores(gt_pts, gt_lab, pred.vertices.astype(np.float64), pred.labels, label_map.ids)
    result = {"geometry": geo.to_dict(), "semantics": sem.to_dict(label_map.names),
              "gt": str(args.gt), "mesh": str(args.mesh), "samples": args.samples}
    upper = None
    if args.upper_bound:
        ub = _read(args.upper_bound)
        upper = semantic_scores(gt_pts, gt_lab, ub.vertices.astype(np.float64), ub.labels, label_map.ids)
        result["upper_bound"] = {"mesh": str(args.upper_bound), "semantics": upper.to_dict(label_map.names)}
    if args.thin:
        result["thin_recall_1cm"] = thin_recall(pred.vertices, pred.faces, gt.vertices, gt.faces, gt.confidence >= 0.5,
                                                0.01, args.samples)
    print("| tau (cm) | precision | recall | F-score |")
    print("|---|---|---|---|")
    for t, p, r, f in zip(geo.taus_m, geo.precision, geo.recall, geo.fscore):
        print(f"| {t * 100:g} | {p:.1f} | {r:.1f} | {f:.1f} |")
    print(f"accuracy {geo.accuracy_m * 100:.2f} cm, completion {geo.completion_m * 100:.2f} cm, "
          f"mIoU {sem.miou:.1f}" + ("" if upper is None else f" (upper bound {upper.miou:.1f})")
          + (f", thin-structure recall at 1 cm {result['thin_recall_1cm']:.1f}" if args.thin else ""))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    if args.figures:
        from jointfusion_ros.evaluation import figures

        fig_dir = Path(args.figures)
        fig_dir.mkdir(parents=True, exist_ok=True)
        figures.plot_iou_bars(label_map.names, sem.iou, fig_dir / "iou_per_class.png",
                              None if upper is None else upper.iou, label_map.palette())
        figures.plot_precision_recall(dist, fig_dir / "precision_recall.png")
        face_labels = pred.labels[pred.faces[np.maximum(dist.pred_faces, 0), 0]] if pred.n_faces else pred.labels
        figures.plot_topdown(dist.pred_points, dist.d_pred, face_labels, label_map.palette(),
                             fig_dir / "topdown.png")
        print(f"figures in {fig_dir}/ (iou_per_class.png, precision_recall.png, topdown.png)")
    return 0


def cmd_bench_accuracy(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from jointfusion_ros.data.noise import noise_preset
    from jointfusion_ros.evaluation import accuracy_bench as ab
    from jointfusion_ros.models.checkpoint import CheckpointError

    try:
        noise_preset(args.noise)
        methods = [ab.Method.parse(m) for m in args.methods]
    except ValueError as exc:
        raise CliError(str(exc)) from None
    labels = [m.label for m in methods]
    for label in labels:
        if labels.count(label) > 1:
            same = [t for t, m in zip(args.methods, methods) if m.label == label]
            raise CliError(f"methods {' and '.join(same)} would share the row {label!r}; give their weights files "
                           "different names")
    if any(m.fusion == "open3d" for m in methods):
        from jointfusion_ros.evaluation.open3d_peer import require_open3d

        try:
            require_open3d()
        except RuntimeError as exc:
            raise CliError(str(exc)) from None
    try:
        params = {m.label: ab.method_parameters(m, args.device) for m in methods}
    except CheckpointError as exc:
        raise CliError(str(exc)) from None
    if any(s < 100 for s in args.seeds):
        logging.getLogger("jointfusion").warning("seeds below 100 are training scenes: not a fair test")
    settings = ab.BenchSettings(n_frames=args.frames, size=args.size, noise=args.noise, voxel_size_m=args.voxel_size,
                                min_weight=args.min_weight, sweep=tuple(args.sweep), samples=args.samples,
                                device=args.device, max_depth_m=args.max_depth, seg_weights=args.seg_weights,
                                seg_flip=args.seg_flip, seg_scales=tuple(args.seg_scales), family=args.family)
    out = Path(args.out)
    try:
        ab.check_cached_settings(out / "scenes", settings)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    fps_path = out / "fps.json"
    fps: dict[str, dict[int, float]] = {m.label: {} for m in methods}
    if fps_path.is_file():  # an interrupted run: keep its timings
        fps.update({k: {int(s): v for s, v in d.items()} for k, d in json.loads(fps_path.read_text()).items()})
    if args.fps_frames < 0:
        raise CliError(f"--fps-frames must be >= 0 (0: no timing), got {args.fps_frames}")
    warmup = 2
    for size in args.fps_sizes if args.fps_frames > 0 else []:
        if all(size in fps[m.label] for m in methods):
            continue
        frames = ab.render_frames(100, args.fps_frames + warmup, size, "harsh").frames  # rendered once per size
        for m in methods:
            if size not in fps[m.label]:
                fps[m.label][size] = 1000.0 / ab.time_method(m, frames, settings, warmup)
    out.mkdir(parents=True, exist_ok=True)
    fps_path.write_text(json.dumps(fps))
    bar = tqdm(total=len(args.seeds) * len(methods) * args.frames, desc="bench accuracy", unit="frame",
               disable=not sys.stderr.isatty() or args.jobs > 1)
    results = ab.run_scenes(args.seeds, methods, settings, args.jobs, bar, out / "scenes")
    bar.close()
    rows = ab.summarise(results, methods, params, fps)
    table = ab.write_report(out, rows, results, {k: v for k, v in vars(args).items() if k != "func"})
    print(f"family {args.family} seeds {args.seeds}, {args.frames} frames {args.size}x{args.size}, {args.noise} noise, "
          f"{args.voxel_size * 100:g} cm voxels, outlier threshold {args.min_weight}, device {args.device}")
    print(table)
    print(f"written to {args.out}/ (accuracy.json, accuracy.md, outlier_sweep.png)")
    return 0




def _segmenter_miou(segmenter, views: list, n_classes: int) -> tuple[list[float | None], float]:  # noqa: ANN001
    """2D per-class IoU and mIoU of a `Segmenter` on `validation_views` (its floor tracker starts
    afresh with each scene, as with a new map)."""
    import torch

    from jointfusion_ros.training.seg_trainer import confusion, iou_from_confusion

    conf = torch.zeros((n_classes, n_classes), dtype=torch.int64)
    last_seed = None
    for view in views:
        if view.seed != last_seed:
            segmenter.reset()
            last_seed = view.seed
        pred, _ = segmenter.segment(torch.from_numpy(view.rgb), torch.from_numpy(view.depth_m), float(view.K[0, 0]),
                                    torch.from_numpy(view.K), torch.from_numpy(view.T_W_C))
        conf += confusion(pred, torch.from_numpy(view.labels), n_classes)
    return iou_from_confusion(conf)


def _segment_fps(segmenter, width: int, height: int, fx_px: float | None, frames: int, device: str) -> float:  # noqa: ANN001
    """Frames per second of `Segmenter.segment` on random images (fx_px None: at full resolution);
    gravity-aware nets also get intrinsics and a level pose 1.4 m above the world origin."""
    import time

    import torch

    rgb = torch.randint(0, 255, (height, width, 3), dtype=torch.uint8)
    depth = torch.rand(height, width) * 3
    f = fx_px if fx_px is not None else width / 2.0
    K = torch.tensor([[f, 0.0, width / 2 - 0.5], [0.0, f, height / 2 - 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = 1.4

    segmenter.segment(rgb, depth, fx_px, K, T)
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        segmenter.segment(rgb, depth, fx_px, K, T)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1.0 / float(np.median(times))


# (width, height, focal length in pixels) of the timed cameras: the benchmark renders (90 degrees),
# a 320x240 camera of the same field of view and a Kinect-like 640x480 camera
TIMED_CAMERAS = ((256, 256, 128.0), (320, 240, 160.0), (640, 480, 525.0))


def parse_scale_sets(texts: list[str]) -> list[tuple[float, ...]]:
    """`bench seg --scales` values ("1", "1,1.5") as the segmenter's scale tuples.

    Raises:
        CliError: not numbers, or not scales the segmenter takes (one line).
    """
    from jointfusion_ros.models.segmenter import check_scales

    out = []
    for text in texts:
        try:
            out.append(check_scales([float(x) for x in text.split(",")]))
        except ValueError as exc:
            raise CliError(f"bad --scales {text!r}: {exc}") from None
    return out


def cmd_bench_seg(args: argparse.Namespace) -> int:
    """2D mIoU on held-out rendered images of each family's test scenes, and frames per second."""
    import torch

    from jointfusion_ros.models.checkpoint import CheckpointError
    from jointfusion_ros.models.segmentation import SegNet, SegNetConfig
    from jointfusion_ros.models.segmenter import Segmenter
    from jointfusion_ros.training.seg_trainer import validation_views

    rows = []
    flips = {"on": (True,), "off": (False,), "both": (True, False)}[args.flip]
    scale_sets = parse_scale_sets(args.scales)
    if args.frames < 0:
        raise CliError(f"--frames must not be negative, got {args.frames}")
    timed = args.frames > 0  # 0: accuracy only (None in the JSON, "-" in the table)
    views: dict[tuple[str, int], list] = {}  # held-out renders per family and size, shared by every net
    for source in args.nets:
        untrained = source.startswith("untrained:")
        try:
            seg = Segmenter(SegNet(SegNetConfig(size=source.split(":", 1)[1])).eval() if untrained else None,
                            source=source, device=args.device)
        except CheckpointError as exc:
            raise CliError(str(exc)) from None
        net = seg.net
        for flip, scales in ((f, s) for s in scale_sets for f in flips):
            seg.flip, seg.scales = flip, scales
            name = source + ("" if flip else " (no flip)")
            name += "" if scales == (1.0,) else f" (scales {','.join(f'{s:g}' for s in scales)})"
            row = {"net": name, "flip": flip, "scales": list(scales), "size": net.config.size,
                   "depth_input": net.config.depth_input, "parameters": sum(p.numel() for p in net.parameters()),
                   "focal_px": seg.focal_px, "miou": {}, "per_class_iou": {}}
            if not untrained:
                for family in args.families:
                    for size in args.image_sizes:
                        if (family, size) not in views:
                            views[(family, size)] = validation_views(size, args.per_scene, family)
                        ious, miou = _segmenter_miou(seg, views[(family, size)], net.config.n_classes)
                        row["miou"][f"{family}/{size}"] = miou
                        row["per_class_iou"][f"{family}/{size}"] = ious
            for w, h, fx in TIMED_CAMERAS:
                for key, focal in ((f"fps_{w}x{h}", fx), (f"fps_{w}x{h}_full_res", None)):
                    row[key] = _segment_fps(seg, w, h, focal, args.frames, args.device) if timed else None
            rows.append(row)
    keys = [f"{f}/{s}" for f in args.families for s in args.image_sizes]
    print(f"device {args.device}, torch threads {torch.get_num_threads()}; fps at the working focal length "
          "(full resolution in brackets); 2D mIoU per scene family / image size")
    cams = [f"{w}x{h}" for w, h, _ in TIMED_CAMERAS]
    print("| net | size | depth input | parameters | " + " | ".join(f"2D mIoU {k}" for k in keys) + " | " +
          " | ".join(f"fps {c}" for c in cams) + " |")
    print("|---|---|---|---|" + "---|" * (len(keys) + len(cams)))
    for r in rows:
        mious = " | ".join(f"{r['miou'][k]:.1f}" if k in r["miou"] else "-" for k in keys)
        fps = " | ".join(f"{r[f'fps_{c}']:.1f} ({r[f'fps_{c}_full_res']:.1f})" if r[f"fps_{c}"] is not None else "-"
                         for c in cams)
        print(f"| {r['net']} | {r['size']} | {r['depth_input']} | {r['parameters'] / 1e6:.2f} M | {mious} | {fps} |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0
