"""The `jointfusion` command line (DESIGN.md §4.1)."""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import statistics
import sys
from pathlib import Path

import numpy as np

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig, MeshConfig
from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.fusion import NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.core.mapper import Mapper, MapFileError
from jointfusion_ros.data import analytic
from jointfusion_ros.outputs import stage_table, write_outputs
from jointfusion_ros.resources import load_label_map


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def one_line(exc: BaseException, limit: int = 400) -> str:
    """An exception's message folded onto one line (and shortened)."""
    text = " ".join(str(exc).split()) or exc.__class__.__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _demo_frames(n_frames: int, width: int, height: int, palette: np.ndarray) -> tuple[analytic.AnalyticScene, list[Frame]]:
    scene = analytic.demo_room()
    K = analytic.pinhole(width, height, hfov_deg=90.0 if width == height else 75.0)
    poses = analytic.orbit_poses(n_frames, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)
    frames = []
    for i, T in enumerate(poses):
        depth, labels = scene.render(K, T, height, width)
        rgb = scene.render_rgb(K, T, depth, labels, palette)
        frames.append(Frame(depth, K, T, stamp_ns=1_700_000_000_000_000_000 + i * 200_000_000, rgb=rgb, labels=labels))
    return scene, frames


def cmd_demo(args: argparse.Namespace) -> int:
    from jointfusion_ros.core.frame import FrameArrays
    from jointfusion_ros.data.bags import write_bag
    from jointfusion_ros.ros.replay import detect_topics, replay

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    label_map = load_label_map()
    scene, frames = _demo_frames(args.frames, args.size, args.size, label_map.palette())
    bag = out / "demo_bag"
    if bag.exists():
        shutil.rmtree(bag)
    write_bag(bag, [FrameArrays(f.stamp_ns, f.depth_m.numpy(), f.K.numpy(), f.T_W_C.numpy(), f.rgb.numpy(),
                             f.labels.numpy(), None) for f in frames])
    config = MapperConfig(map=MapConfig(voxel_size_m=args.voxel_size), mesh=MeshConfig(min_weight=1.0))
    mapper = Mapper(config, label_map)
    stats = replay(str(bag), mapper, detect_topics(str(bag), semantics="topic"), progress=sys.stderr.isatty())
    paths = write_outputs(mapper, out, stats)
    mesh = mapper.extract_mesh()
    if mesh.n_vertices == 0:
        raise CliError(f"the map has no surface yet ({len(frames)} frames at {args.size}x{args.size} leave every "
                       f"voxel below the outlier threshold); use more frames or a larger --size")
    err = np.abs(scene.sdf(mesh.vertices.astype(np.float64)))
    gt_labels = scene.label_at(mesh.vertices.astype(np.float64))
    summary = json.loads(paths["metrics"].read_text())
    report = [
        "# jointfusion demo",
        "",
        f"Analytic room (walls, floor, table, sphere, cabinet): {len(frames)} frames at {args.size}x{args.size}",
        f"written to the bag {bag}, replayed with classic TSDF fusion at {args.voxel_size * 100:.1f} cm voxels",
        f"and ground-truth labels from the bag's semantic topic, on {summary['device']}.",
        "",
        f"- frames integrated: {summary['frames_processed']}, dropped: {summary['frames_dropped']}",
        f"- mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces ({paths['mesh']})",
        f"- vertex distance to the true surface: median {np.median(err) * 1000:.2f} mm, "
        f"90th percentile {np.percentile(err, 90) * 1000:.2f} mm",
        f"- vertices within 1 cm of the surface: {100 * np.mean(err < 0.01):.1f} %",
        f"- vertex labels equal to the ground truth: {100 * np.mean(gt_labels == mesh.labels):.1f} %",
        f"- integration: {summary['fps_integration']:.2f} frames/s; map: {summary['blocks_allocated']} blocks, "
        f"{summary['map_storage_bytes'] / 1e6:.1f} MB ({summary['bytes_per_voxel']} B/voxel)",
        "",
        stage_table(summary),
        "",
    ]
    (out / "report.md").write_text("\n".join(report))
    print("\n".join(report))
    print(f"outputs written to {out}/")
    return 0


def cmd_make_scene(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from jointfusion_ros.core.export import write_ply
    from jointfusion_ros.core.frame import FrameArrays
    from jointfusion_ros.data.analytic import pinhole
    from jointfusion_ros.data.bags import write_bag
    from jointfusion_ros.data.noise import noise_preset
    from jointfusion_ros.data.scenes import generate_scene, scene_gt_mesh

    out = Path(args.out)
    if (out / "bag").exists():
        raise CliError(f"{out / 'bag'} exists; choose another --out or remove it")
    model = noise_preset(args.noise)
    scene = generate_scene(args.seed, n_frames=args.frames)
    K = pinhole(args.size, args.size, args.hfov)
    rng = np.random.default_rng(args.seed + 1_000_003)
    label_map = load_label_map()

    def frames():
        for i, T in enumerate(tqdm(scene.poses, desc="rendering", unit="frame", disable=not sys.stderr.isatty())):
            depth, rgb, labels = scene.render(K, T, args.size, args.size)
            yield FrameArrays(1_700_000_000_000_000_000 + i * int(1e9 / args.fps), model.apply(depth, K, rng), K, T,
                              rgb, labels, np.ones(depth.shape, np.float32))

    out.mkdir(parents=True, exist_ok=True)
    write_bag(out / "bag", frames(), depth_encoding=args.depth_encoding, storage=args.storage)
    mesh = scene_gt_mesh(scene, args.gt_step, label_map.palette())
    write_ply(out / "gt_mesh.ply", mesh)
    manifest = {"seed": args.seed, "frames": args.frames, "size": args.size, "hfov_deg": args.hfov,
                "noise": args.noise, "fps": args.fps, "depth_encoding": args.depth_encoding,
                "room": [list(map(list, b)) for b in scene.room.boxes], "parts": len(scene.geometry.primitives),
                "gt_mesh": "gt_mesh.ply (vertex label = class, confidence = 1 on parts thinner than 5 cm)",
                "gt_step_m": args.gt_step, "K": K.tolist()}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"scene {args.seed}: {args.frames} frames in {out / 'bag'}, ground truth {out / 'gt_mesh.ply'} "
          f"({mesh.n_faces} faces)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from jointfusion_ros.data.bags import BagError
    from jointfusion_ros.ros.replay import detect_topics, replay

    if not Path(args.bag).exists():
        raise CliError(f"bag not found: {args.bag}")
    if args.fusion != "tsdf":
        raise CliError(f"fusion {args.fusion!r} needs a trained network, which this version does not ship yet")
    if args.semantics == "net":
        raise CliError("semantics 'net' needs the segmentation network, which this version does not ship yet")
    try:
        topics = detect_topics(args.bag, args.depth_topic, args.rgb_topic, args.info_topic, args.pose_topic,
                               args.semantics)
        config = MapperConfig(
            map=MapConfig(voxel_size_m=args.voxel_size, truncation_m=args.truncation, device=args.device),
            integrator=IntegratorConfig(fusion=args.fusion),
            mesh=MeshConfig(min_weight=args.min_weight, color_mode=args.color_mode),
        )
        mapper = Mapper(config, load_label_map(args.label_map))
        stats = replay(args.bag, mapper, topics, tolerance_s=args.sync_tolerance, progress=not args.quiet)
    except BagError as exc:
        raise CliError(str(exc)) from None
    write_outputs(mapper, args.out, stats)
    summary = stats.summary(mapper)
    print(f"{summary['frames_processed']} frames integrated, {summary['frames_dropped']} dropped, "
          f"{summary['fps_integration']:.2f} frames/s; outputs in {args.out}/")
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from jointfusion_ros.data.bags import BagError
    from jointfusion_ros.ros.play import main_play

    if not Path(args.bag).exists():
        raise CliError(f"bag not found: {args.bag}")
    try:
        return main_play(args.bag, args.rate, args.loop, args.wait, args.max_loops)
    except BagError as exc:
        raise CliError(str(exc)) from None


def cmd_bench_integrate(args: argparse.Namespace) -> int:
    label_map = load_label_map()
    rows = []
    for size in args.sizes:
        try:
            width, height = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise CliError(f"bad size {size!r}: use WIDTHxHEIGHT, e.g. 640x480") from None
        _, frames = _demo_frames(args.frames + args.warmup, width, height, label_map.palette())
        for mode in ("tsdf", "extract+integrate"):
            config = MapperConfig(map=MapConfig(voxel_size_m=args.voxel_size, device=args.device),
                                  integrator=IntegratorConfig())
            fusion = None
            if mode != "tsdf":
                net = ProjectiveSdfNet(config.integrator.n_samples, args.voxel_size, config.map.truncation_m)
                fusion = NetworkFusion(net.to(args.device), config.integrator.n_samples, config.integrator.n_tail)
            mapper = Mapper(config, label_map, fusion=fusion)
            results = [mapper.integrate(f) for f in frames]
            timed = results[args.warmup:]
            med = {k: statistics.median(getattr(r.timings, k) for r in timed)
                   for k in ("prepare_ms", "allocate_ms", "extract_ms", "integrate_ms", "total_ms")}
            rows.append((f"{width}x{height}", mode, med))
    print(f"| input | mode | prepare | allocate | extract | integrate | total ms | fps |  (device {args.device}, "
          f"{args.voxel_size * 100:.0f} cm voxels, median of {args.frames} frames)")
    print("|---|---|---|---|---|---|---|---|")
    for size, mode, m in rows:
        print(f"| {size} | {mode} | {m['prepare_ms']:.1f} | {m['allocate_ms']:.1f} | {m['extract_ms']:.1f} | "
              f"{m['integrate_ms']:.1f} | {m['total_ms']:.1f} | {1000.0 / m['total_ms']:.2f} |")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from jointfusion_ros.core.labels import LabelMap
    from jointfusion_ros.evaluation.io import MeshFileError, read_labelled_ply
    from jointfusion_ros.evaluation.metrics import mesh_scores, sample_surface, semantic_scores, thin_recall

    try:
        gt = read_labelled_ply(args.gt)
        pred = read_labelled_ply(args.mesh)
    except MeshFileError as exc:
        raise CliError(str(exc)) from None
    if gt.n_faces == 0:
        raise CliError(f"{args.gt}: the ground truth must be a mesh with faces")
    label_map = load_label_map()
    if args.labels:
        try:
            label_map = LabelMap.from_dict(json.loads(Path(args.labels).read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise CliError(f"{args.labels}: not a readable labels.json ({exc})") from None
    geo = mesh_scores(pred.vertices, pred.faces, gt.vertices, gt.faces, args.samples, tuple(args.taus))
    gt_pts, gt_face = sample_surface(gt.vertices, gt.faces, args.samples, seed=0)
    gt_lab = gt.labels[gt.faces[gt_face, 0]]
    sem = semantic_scores(gt_pts, gt_lab, pred.vertices.astype(np.float64), pred.labels, label_map.ids)
    result = {"geometry": geo.to_dict(), "semantics": sem.to_dict(label_map.names),
              "gt": str(args.gt), "mesh": str(args.mesh), "samples": args.samples}
    if args.thin:
        result["thin_recall_1cm"] = thin_recall(pred.vertices, pred.faces, gt.vertices, gt.faces, gt.confidence >= 0.5,
                                                0.01, args.samples)
    print("| tau (cm) | precision | recall | F-score |")
    print("|---|---|---|---|")
    for t, p, r, f in zip(geo.taus_m, geo.precision, geo.recall, geo.fscore):
        print(f"| {t * 100:g} | {p:.1f} | {r:.1f} | {f:.1f} |")
    print(f"accuracy {geo.accuracy_m * 100:.2f} cm, completion {geo.completion_m * 100:.2f} cm, "
          f"mIoU {sem.miou:.1f}" + (f", thin-structure recall at 1 cm {result['thin_recall_1cm']:.1f}"
                                    if args.thin else ""))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jointfusion", description="Joint 3D reconstruction and semantic mapping.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="map a small synthetic scene and write the outputs and a report")
    demo.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    demo.add_argument("--frames", type=int, default=24, help="number of frames (default: 24)")
    demo.add_argument("--size", type=int, default=128, help="image width and height in pixels (default: 128)")
    demo.add_argument("--voxel-size", type=float, default=0.02, help="voxel size in metres (default: 0.02)")
    demo.set_defaults(func=cmd_demo)

    rep = sub.add_parser("replay", help="map every frame of a rosbag2 bag (MCAP or sqlite3), deterministically")
    rep.add_argument("bag", help="bag directory (or .mcap / .db3 file)")
    rep.add_argument("--out", required=True, help="output directory")
    rep.add_argument("--fusion", default="tsdf", choices=["tsdf", "v1", "v2", "v3"], help="fusion (default: tsdf)")
    rep.add_argument("--semantics", default="none", choices=["none", "topic", "net"],
                     help="labels: none, from the bag's label/confidence topics, or the segmentation net")
    rep.add_argument("--voxel-size", type=float, default=0.01, help="voxel size in metres (default: 0.01)")
    rep.add_argument("--truncation", type=float, default=0.1, help="truncation in metres (default: 0.1)")
    rep.add_argument("--min-weight", type=float, default=2.0, help="outlier filter weight (default: 2.0)")
    rep.add_argument("--color-mode", default="label", choices=["label", "rgb"], help="mesh colours (default: label)")
    rep.add_argument("--label-map", default="scannet20", help="label map name or path (default: scannet20)")
    rep.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    rep.add_argument("--sync-tolerance", type=float, default=0.02, help="stamp tolerance in seconds (default: 0.02)")
    for role in ("depth", "rgb", "info", "pose"):
        rep.add_argument(f"--{role}-topic", default=None, help=f"{role} topic (default: found by type)")
    rep.add_argument("--quiet", action="store_true", help="no progress bar")
    rep.set_defaults(func=cmd_replay)

    ms = sub.add_parser("make-scene", help="a procedural indoor scene: a noisy RGB-D bag and its ground truth")
    ms.add_argument("out", help="output directory (bag/, gt_mesh.ply, manifest.json)")
    ms.add_argument("--seed", type=int, default=0, help="scene seed (default: 0)")
    ms.add_argument("--frames", type=int, default=100, help="frames (default: 100)")
    ms.add_argument("--size", type=int, default=256, help="image width and height (default: 256)")
    ms.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view in degrees (default: 90)")
    ms.add_argument("--fps", type=float, default=10.0, help="frame rate of the bag (default: 10)")
    ms.add_argument("--noise", default="harsh", help="noise preset: clean, kinect, tof, routedfusion, harsh")
    ms.add_argument("--depth-encoding", default="16UC1", choices=["16UC1", "32FC1"], help="depth encoding")
    ms.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="bag storage (default: mcap)")
    ms.add_argument("--gt-step", type=float, default=0.02, help="ground-truth mesh step in metres (default: 0.02)")
    ms.set_defaults(func=cmd_make_scene)

    play = sub.add_parser("play", help="publish a bag over DDS with its original timing")
    play.add_argument("bag", help="bag directory")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor (default: 1.0)")
    play.add_argument("--loop", action="store_true", help="repeat (stamps keep increasing)")
    play.add_argument("--max-loops", type=int, default=None, help="stop after this many loops")
    play.add_argument("--wait", type=float, default=2.0, help="seconds to wait for subscribers (default: 2)")
    play.set_defaults(func=cmd_play)

    ev = sub.add_parser("eval", help="F-score and semantic IoU of a mesh against a ground-truth mesh")
    ev.add_argument("--gt", required=True, help="ground-truth mesh PLY (vertex property 'label' for semantics)")
    ev.add_argument("mesh", help="predicted mesh PLY (mesh.ply)")
    ev.add_argument("--labels", default=None, help="labels.json naming the classes (default: scannet20)")
    ev.add_argument("--samples", type=int, default=200000, help="surface samples per mesh (default: 200000)")
    ev.add_argument("--taus", type=float, nargs="+", default=[0.01, 0.02, 0.05], help="thresholds in metres")
    ev.add_argument("--out", default=None, help="write the scores as JSON here")
    ev.add_argument("--thin", action="store_true",
                    help="also report recall on thin parts (ground-truth vertices with confidence >= 0.5, as "
                         "make-scene writes them)")
    ev.set_defaults(func=cmd_eval)

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    integ = bench_sub.add_parser("integrate", help="per-frame time of extraction and integration")
    integ.add_argument("--sizes", nargs="+", default=["256x256", "640x480"], help="input sizes WIDTHxHEIGHT")
    integ.add_argument("--frames", type=int, default=8, help="timed frames per size (default: 8)")
    integ.add_argument("--warmup", type=int, default=2, help="untimed frames first (default: 2)")
    integ.add_argument("--voxel-size", type=float, default=0.01, help="voxel size in metres (default: 0.01)")
    integ.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    integ.set_defaults(func=cmd_bench_integrate)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CliError, MapFileError, FileNotFoundError, ValueError) as exc:
        print(f"jointfusion {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jointfusion {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
