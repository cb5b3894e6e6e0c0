"""`jointfusion convert` and `jointfusion convert-gt` (DESIGN.md §4.1)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from jointfusion_ros.data.datasets.sequence import DatasetError, FrameSelection, Sequence, write_sequence_bag

Views = Iterable[tuple[np.ndarray, np.ndarray, int, int]]


def _sequence(args: argparse.Namespace) -> Sequence:
    selection = FrameSelection.parse(args.frames, args.max_frames)
    if not args.hz > 0:
        raise DatasetError(f"--hz must be positive, got {args.hz}")
    src = Path(args.source)
    if args.dataset == "scannet":
        from jointfusion_ros.data.datasets.scannet import read_export, read_sens

        if src.is_dir():
            return read_export(src, selection, args.hz)
        return read_sens(src, selection, args.hz)
    if args.dataset == "replica":
        from jointfusion_ros.data.datasets.ground_truth import load_remap
        from jointfusion_ros.data.datasets.replica import read_replica
        from jointfusion_ros.resources import config_dir, load_label_map

        lookup = load_remap("replica", load_label_map(args.label_map), Path(args.label_map).stem, config_dir())
        return read_replica(src, args.layout, args.cam_params, selection, args.hz, class_to_label=lookup)
    from jointfusion_ros.data.datasets.tum import read_tum

    return read_tum(src, selection, tuple(args.intrinsics) if args.intrinsics else None)


def cmd_convert(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    seq = _sequence(args)
    for note in seq.notes:
        print(f"{args.dataset}: {note}", file=sys.stderr)
    out, written = write_sequence_bag(seq, args.out, progress=sys.stderr.isatty() and not args.quiet)
    skipped = ", ".join(f"{v} {k}" for k, v in sorted(seq.skipped.items()))
    dt = time.perf_counter() - t0
    print(f"{seq.source}: {written} frames written to {out}" + (f" ({skipped} skipped)" if skipped else "")
          + f" in {dt:.1f} s ({1000 * dt / max(written, 1):.0f} ms/frame)")
    return 0


def cmd_convert_gt(args: argparse.Namespace, bag_views: Callable[[str], Views]) -> int:
    from jointfusion_ros.core.export import write_ply
    from jointfusion_ros.data.datasets.ground_truth import cull_to_views, load_remap, replica_gt, scannet_gt
    from jointfusion_ros.resources import config_dir, load_label_map

    out = Path(args.out)
    if not out.parent.is_dir():
        raise DatasetError(f"the parent folder of --out does not exist: {out.parent}")
    label_map = load_label_map(args.label_map)
    name = Path(args.label_map).stem
    if args.dataset == "scannet":
        mesh, stats = scannet_gt(args.mesh, label_map, load_remap("nyu40", label_map, name, config_dir()))
    else:
        if not args.info:
            raise DatasetError("convert-gt replica needs --info info_semantic.json")
        mesh, stats = replica_gt(args.mesh, args.info, label_map, load_remap("replica", label_map, name, config_dir()))
    if args.cull_to:
        if not Path(args.cull_to).exists():
            raise DatasetError(f"--cull-to bag not found: {args.cull_to}")
        mesh, removed = cull_to_views(mesh, bag_views(args.cull_to))
        stats["culled_faces"] = removed
    if mesh.n_faces == 0:
        raise DatasetError("the ground-truth mesh has no faces left" + (" after culling" if args.cull_to else ""))
    write_ply(out, mesh)
    counts = np.bincount(mesh.labels[mesh.faces[:, 0]], minlength=label_map.num_classes)
    present = ", ".join(f"{label_map.names[i]} {c}" for i, c in enumerate(counts) if c and i < label_map.num_classes)
    print(f"{out}: {mesh.n_faces} faces, {len(mesh.vertices)} vertices; "
          + ", ".join(f"{k} {v}" for k, v in stats.items()) + f"; faces per class: {present}")
    return 0


def add_parsers(sub: argparse._SubParsersAction, bag_views: Callable[[str], Views]) -> None:
    conv = sub.add_parser("convert", help="a dataset sequence (ScanNet, Replica renders, TUM RGB-D) -> an MCAP bag "
                                          "with the mapper's topics and /tf")
    conv.add_argument("dataset", choices=["scannet", "replica", "tum"])
    conv.add_argument("source", help="scannet: SCENE.sens or the reader.py export folder; replica: the sequence "
                                     "folder; tum: the sequence folder")
    conv.add_argument("--out", required=True, help="the bag directory to write (must not exist)")
    conv.add_argument("--frames", default=None, help="START:STOP:STEP over the dataset's frames (default: all)")
    conv.add_argument("--max-frames", type=int, default=None, help="at most this many frames")
    conv.add_argument("--hz", type=float, default=30.0,
                      help="frame rate of the stamps for datasets without their own (ScanNet, Replica; default: 30)")
    conv.add_argument("--layout", default=None, choices=["nice-slam", "semantic-nerf"],
                      help="replica: the folder layout (default: detected)")
    conv.add_argument("--cam-params", default=None, help="replica: a cam_params.json (default: the sequence's, "
                                                         "its parent's, or the layout's published camera)")
    conv.add_argument("--label-map", default="scannet20",
                      help="replica (Semantic-NeRF labels): the label map the classes are mapped into "
                           "(default: scannet20; also replica30)")
    conv.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None,
                      help="tum: the depth camera (default: from the folder name freiburg1/2/3, else ROS's default)")
    conv.add_argument("--quiet", action="store_true", help="no progress bar")
    conv.set_defaults(func=cmd_convert)

    gt = sub.add_parser("convert-gt", help="a dataset's ground-truth mesh -> a PLY with vertex labels in our label "
                                           "map, for `eval --gt`")
    gt.add_argument("dataset", choices=["scannet", "replica"])
    gt.add_argument("mesh", help="scannet: <scan>_vh_clean_2.labels.ply; replica: habitat/mesh_semantic.ply")
    gt.add_argument("--info", default=None, help="replica: habitat/info_semantic.json")
    gt.add_argument("--out", required=True, help="the GT mesh to write (.ply)")
    gt.add_argument("--label-map", default="scannet20", help="target label map (default: scannet20; replica also "
                                                             "replica30)")
    gt.add_argument("--cull-to", default=None, metavar="BAG",
                    help="drop faces no frame of this bag sees (NICE-SLAM's culling: inside some image, no occlusion)")
    gt.set_defaults(func=lambda a: cmd_convert_gt(a, bag_views))
