"""The `jointfusion` command line (DESIGN.md §4.1)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

from jointfusion_ros.core.config import (BLEND_LAYERS, LABEL_UPDATES, NETWORK_PRECISIONS, SPLAT_WEIGHTS,
                                         IntegratorConfig, MapConfig, MapperConfig, MeshConfig)
from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.kernel_runtime import KernelError
from jointfusion_ros.core.mapper import MapFileError
from jointfusion_ros.core.reproducible import reproducible
from jointfusion_ros.data import analytic
from jointfusion_ros.data.families import FAMILIES
from jointfusion_ros.models.segmenter import DEFAULT_SCALES as SEG_SCALES
from jointfusion_ros.outputs import check_output_dir, stage_table, write_outputs
from jointfusion_ros.resources import load_label_map


from jointfusion_ros.errors import CliError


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
    from jointfusion_ros.data.noise import noise_preset
    from jointfusion_ros.data.scenes import generate_scene
    from jointfusion_ros.pipeline import PipelineError, build_pipeline
    from jointfusion_ros.ros.replay import detect_topics, replay

    out = check_output_dir(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = generate_scene(args.seed, n_frames=args.frames)
    K = analytic.pinhole(args.size, args.size, 90.0)
    noise = noise_preset(args.noise)
    rng = np.random.default_rng(args.seed)
    arrays = []
    for i, T in enumerate(scene.poses):
        depth, rgb, labels = scene.render(K, T, args.size, args.size)
        noisy = noise.apply(depth, K, rng, labels)
        arrays.append(FrameArrays(1_700_000_000_000_000_000 + i * 100_000_000, noisy, K, T, rgb, labels, None))
    bag = out / "demo_bag"
    if bag.exists():
        shutil.rmtree(bag)
    write_bag(bag, arrays)
    config = MapperConfig(map=MapConfig(voxel_size_m=args.voxel_size), integrator=IntegratorConfig(fusion=args.fusion),
                          mesh=MeshConfig(min_weight=args.min_weight))
    try:
        pipeline = build_pipeline(config, semantics="topic")
    except PipelineError as exc:
        raise CliError(str(exc)) from None
    mapper = pipeline.mapper
    with reproducible():
        stats = replay(str(bag), pipeline, detect_topics(str(bag), semantics="topic"), progress=sys.stderr.isatty())
    paths = write_outputs(mapper, out, stats)
    mesh = mapper.extract_mesh()
    if mesh.n_vertices == 0:
        raise CliError(f"the map has no surface yet ({args.frames} frames at {args.size}x{args.size} leave every "
                       f"voxel below the outlier threshold); use more frames or a larger --size")
    verts = mesh.vertices.astype(np.float64)
    err = np.abs(scene.sdf_clipped(verts, 1.0))
    gt_labels = scene.geometry.label_at(verts)
    summary = json.loads(paths["metrics"].read_text())
    report = [
        "# jointfusion demo",
        "",
        f"Generated room (seed {args.seed}: {len(scene.room.boxes)}-box room, {len(scene.geometry.primitives)} parts), "
        f"{args.frames} frames at {args.size}x{args.size} with {args.noise} depth noise,",
        f"written to the bag {bag}, replayed with {args.fusion} fusion at {args.voxel_size * 100:.1f} cm voxels",
        f"and ground-truth labels from the bag's semantic topic, on {summary['device']}.",
        "",
        f"- frames integrated: {summary['frames_processed']}, dropped: {summary['frames_dropped']}",
        f"- mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces ({paths['mesh']})",
        f"- vertex distance to the true surface: median {np.median(err) * 1000:.2f} mm, "
        f"90th percentile {np.percentile(err, 90) * 1000:.2f} mm",
        f"- vertices within 1 cm / 2 cm of the surface: {100 * np.mean(err < 0.01):.1f} % / "
        f"{100 * np.mean(err < 0.02):.1f} %",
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
    from jointfusion_ros.data import dataset
    from jointfusion_ros.data.bags import write_bag
    from jointfusion_ros.data.noise import noise_preset
    from jointfusion_ros.data.families import generate_family_scene
    from jointfusion_ros.data.scene_truth import scene_gt_mesh

    out = Path(args.out)
    if (out / "bag").exists():
        raise CliError(f"{out / 'bag'} exists; choose another --out or remove it")
    model = noise_preset(args.noise)
    scene = generate_family_scene(args.family, args.seed, n_frames=args.frames)
    width, height = args.size, args.height or args.size
    K = pinhole(width, height, args.hfov)
    rng = np.random.default_rng(args.seed + 1_000_003)
    label_map = load_label_map()

    tty = sys.stderr.isatty()

    def frames():
        for i, T in enumerate(tqdm(scene.poses, desc="rendering", unit="frame", disable=not tty)):
            depth, rgb, labels = scene.render(K, T, height, width)
            noisy = model.apply(depth, K, rng, labels)
            f = FrameArrays(1_700_000_000_000_000_000 + i * int(1e9 / args.fps), noisy, K, T, rgb, labels,
                            np.ones(depth.shape, np.float32))
            if args.dataset:
                dataset.write_frame(out, i, depth, f)
            yield f

    out.mkdir(parents=True, exist_ok=True)
    write_bag(out / "bag", frames(), depth_encoding=args.depth_encoding, storage=args.storage,
              compression=args.compression)
    mesh = scene_gt_mesh(scene, args.gt_step, label_map.palette())
    write_ply(out / "gt_mesh.ply", mesh)
    extra = {}
    if args.dataset:
        lo, hi = scene.room.bounds
        n_vox = int(np.prod(np.ceil((hi - lo + 2 * args.truncation) / args.sdf_voxel_size) + 1))
        with tqdm(total=n_vox, desc="ground-truth SDF", unit="voxel", unit_scale=True, disable=not tty) as bar:
            origin, sdf, labels_grid = dataset.sdf_grid(scene, args.sdf_voxel_size, args.truncation, progress=bar)
        dataset.write_sdf_grid(out / "gt_sdf.npz", origin, args.sdf_voxel_size, args.truncation, sdf, labels_grid)
        extra = {"dataset": {"frames": "frames/NNNNNN.{depth,noisy,rgb,label}.png + .pose.txt (depth PNGs in mm)",
                             "intrinsics": "intrinsics.txt", "gt_sdf": "gt_sdf.npz",
                             "sdf_voxel_size_m": args.sdf_voxel_size, "truncation_m": args.truncation,
                             "sdf_shape": list(sdf.shape)}}
    manifest = {"family": args.family, "seed": args.seed, "frames": args.frames, "size": args.size, "width": width,
                "height": height, "hfov_deg": args.hfov,
                "noise": args.noise, "fps": args.fps, "depth_encoding": args.depth_encoding,
                "compression": args.compression,
                "room": [list(map(list, b)) for b in scene.room.boxes], "parts": len(scene.geometry.primitives),
                "gt_mesh": "gt_mesh.ply (vertex label = class, confidence = 1 on parts thinner than 5 cm)",
                "gt_step_m": args.gt_step, "K": K.tolist(), **extra}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"scene {args.seed} (family {args.family}): {args.frames} frames in {out / 'bag'}, ground truth {out / 'gt_mesh.ply'} "
          f"({mesh.n_faces} faces)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from jointfusion_ros.data.bags import BagError
    from jointfusion_ros.pipeline import PipelineError, build_pipeline
    from jointfusion_ros.ros.replay import detect_topics, replay

    if not Path(args.bag).exists():
        raise CliError(f"bag not found: {args.bag}")
    check_output_dir(args.out)  # before the replay, not after it
    try:
        topics = detect_topics(args.bag, args.depth_topic, args.rgb_topic, args.info_topic, args.pose_topic,
                               "none" if args.semantics == "auto" else args.semantics, pose_source=args.pose_source,
                               world_frame=args.world_frame, camera_frame=args.camera_frame)
        if args.semantics == "auto":  # the segmenter when the bag has colour images
            args.semantics = "net" if topics.color else "none"
            if not topics.color:
                logging.getLogger("jointfusion").info("no colour image topic: mapping without semantics")
        config = MapperConfig(
            map=MapConfig(voxel_size_m=args.voxel_size, truncation_m=args.truncation, device=args.device,
                          origin_m=tuple(args.map_origin)),
            integrator=IntegratorConfig(fusion=args.fusion, label_update=args.label_update,
                                        classic_mode=args.classic_mode, kernels=args.kernels,
                                        fusion_resolution=args.fusion_resolution,
                                        network_precision=args.network_precision, splat_weight=args.splat_weight,
                                        classic_blend=args.classic_blend, classic_blend_layer=args.classic_blend_layer,
                                        classic_blend_cap=args.classic_blend_cap),
            mesh=MeshConfig(min_weight=args.min_weight, color_mode=args.color_mode,
                            label_vote_radius=args.label_vote),
        )
        pipeline = build_pipeline(config, args.label_map, args.checkpoint, args.semantics, args.seg_checkpoint,
                                  args.seg_flip, seg_scales=tuple(args.seg_scales))
        # float32: bit-identical maps from run to run (native kernels); bfloat16 needs oneDNN
        exact = reproducible() if args.network_precision == "float32" else contextlib.nullcontext()
        with exact:
            stats = replay(args.bag, pipeline, topics, tolerance_s=args.sync_tolerance, progress=not args.quiet,
                           skip_corrupt=args.skip_corrupt)
    except (BagError, PipelineError) as exc:
        raise CliError(str(exc)) from None
    mapper = pipeline.mapper
    write_outputs(mapper, args.out, stats)
    summary = stats.summary(mapper)
    dropped = ", ".join(f"{k}: {v}" for k, v in summary["dropped"].items())
    skipped = ", ".join(f"{k}: {v}" for k, v in summary["errors"].items())
    print(f"{summary['frames_processed']} frames integrated, {summary['frames_dropped']} dropped"
          f"{f' ({dropped})' if dropped else ''}, {summary['fps_integration']:.2f} frames/s"
          f"{f'; messages left out: {skipped}' if skipped else ''}; outputs in {args.out}/")
    return 0


def _bag_views(bag: str) -> list:
    """(K, T_W_C, width, height) of every frame of a bag (convert-gt --cull-to)."""
    from jointfusion_ros.data.bags import BagError
    from jointfusion_ros.ros.replay import camera_views, detect_topics

    try:
        return list(camera_views(bag, detect_topics(bag)))
    except BagError as exc:
        raise CliError(str(exc)) from None


def cmd_play(args: argparse.Namespace) -> int:
    from jointfusion_ros.data.bags import BagError
    from jointfusion_ros.ros.play import main_play

    if not Path(args.bag).exists():
        raise CliError(f"bag not found: {args.bag}")
    try:
        return main_play(args.bag, args.rate, args.loop, args.wait, args.max_loops, args.skip_corrupt)
    except BagError as exc:
        raise CliError(str(exc)) from None


def cmd_bench_integrate(args: argparse.Namespace) -> int:
    from jointfusion_ros.evaluation.integrate_bench import IntegrateBenchSettings, markdown, run_integrate_bench

    sizes = []
    for size in args.sizes:
        try:
            width, height = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise CliError(f"bad size {size!r}: use WIDTHxHEIGHT, e.g. 640x480") from None
        sizes.append((width, height))
    settings = IntegrateBenchSettings(
        sizes=tuple(sizes), n_frames=args.frames, warmup=args.warmup, seed=args.seed, noise=args.noise,
        voxel_size_m=args.voxel_size, truncation_m=args.truncation, max_depth_m=args.max_depth,
        min_weight=args.min_weight, device=args.device, storage=args.storage, modes=tuple(args.modes), eager=args.eager, peer=args.peer,
        accuracy=not args.no_accuracy, samples=args.samples)
    try:
        rows = run_integrate_bench(settings, progress=None if args.quiet else
                                   (lambda r: print(f"  {r.size} {r.mode}: {r.stage_ms['total_ms']:.1f} ms/frame",
                                                    file=sys.stderr)))
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    table = markdown(rows, settings)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "integrate.md").write_text(table + "\n")
        (out / "integrate.json").write_text(json.dumps({"settings": vars(args) | {"func": None},
                                                        "rows": [r.to_dict() for r in rows]}, indent=1, default=str))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from jointfusion_ros.evaluation import commands as evaluation_commands
    from jointfusion_ros.evaluation.integrate_bench import MODES as INTEGRATE_MODES

    parser = argparse.ArgumentParser(prog="jointfusion", description="Joint 3D reconstruction and semantic mapping.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="map a small synthetic scene and write the outputs and a report")
    demo.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    demo.add_argument("--frames", type=int, default=40, help="number of frames (default: 40)")
    demo.add_argument("--size", type=int, default=128, help="image width and height in pixels (default: 128)")
    demo.add_argument("--voxel-size", type=float, default=0.02, help="voxel size in metres (default: 0.02)")
    demo.add_argument("--seed", type=int, default=200, help="scene seed (default: 200, neither a training nor a "
                      "test scene)")
    demo.add_argument("--noise", default="kinect", help="depth noise preset (default: kinect)")
    demo.add_argument("--fusion", default="tsdf", choices=["tsdf", "v1", "v2", "v3"], help="fusion (default: tsdf)")
    demo.add_argument("--min-weight", type=float, default=2.0, help="outlier threshold (default: 2, as the node)")
    demo.set_defaults(func=cmd_demo)

    rep = sub.add_parser("replay", help="map every frame of a rosbag2 bag (MCAP or sqlite3), deterministically")
    rep.add_argument("bag", help="bag directory (or .mcap / .db3 file)")
    rep.add_argument("--out", required=True, help="output directory")
    rep.add_argument("--fusion", default="v1", choices=["tsdf", "v1", "v2", "v3"],
                     help="fusion: tsdf (classic) or a learned network (default: v1)")
    rep.add_argument("--classic-mode", default="projective", choices=["projective", "ray_splat"],
                     help="classic fusion (--fusion tsdf): projective (voxel-projective, as Open3D; default) or "
                          "ray_splat (the paper's baseline)")
    rep.add_argument("--fusion-resolution", type=int, default=0,
                     help="learned fusion runs on the image downsampled to at most this width in pixels "
                          "(default: 0 = full image)")
    rep.add_argument("--splat-weight", default=IntegratorConfig.splat_weight, choices=list(SPLAT_WEIGHTS),
                     help="ray-splat integration (learned fusion, --classic-mode ray_splat): unit (each sample "
                          "splats weight 1) or density (a frame adds about 1 per observed voxel)")
    rep.add_argument("--classic-blend", type=float, default=IntegratorConfig.classic_blend,
                     help="learned fusion: each frame also fused by projective classic fusion at this weight per "
                          f"voxel observation (0 = off; default: {IntegratorConfig.classic_blend:g})")
    rep.add_argument("--classic-blend-layer", default=IntegratorConfig.classic_blend_layer, choices=list(BLEND_LAYERS),
                     help="--classic-blend: separate (a classic layer of its own, blended when read; twice the map "
                          "memory) or shared (into the learned map)")
    rep.add_argument("--classic-blend-cap", type=float, default=IntegratorConfig.classic_blend_cap,
                     help="--classic-blend-layer separate: a voxel's classic share is at most this (0 = none; "
                          f"default: {IntegratorConfig.classic_blend_cap:g})")
    rep.add_argument("--network-precision", default="float32", choices=list(NETWORK_PRECISIONS),
                     help="learned fusion's network: float32 (default; the same map bit for bit on every run), "
                          "bfloat16 (1.7x faster on CPUs with AMX or AVX512-BF16, not bit-reproducible) or auto "
                          "(bfloat16 where native)")
    rep.add_argument("--kernels", default="warp", choices=["warp", "eager"],
                     help="map kernels: warp (compiled; default) or eager (the slow PyTorch reference)")
    rep.add_argument("--checkpoint", default=None,
                     help="fusion network weights (.safetensors); default: the shipped weights of --fusion")
    rep.add_argument("--seg-checkpoint", default=None,
                     help="segmentation weights for --semantics net (.safetensors); default: the shipped light net")
    rep.add_argument("--semantics", default="auto", choices=["auto", "none", "topic", "net"],
                     help="labels: none, from the bag's label/confidence topics, or the segmentation net; "
                          "auto (default): net when the bag has colour images, else none")
    rep.add_argument("--voxel-size", type=float, default=0.01, help="voxel size in metres (default: 0.01)")
    rep.add_argument("--truncation", type=float, default=0.1, help="truncation in metres (default: 0.1)")
    rep.add_argument("--min-weight", type=float, default=2.0, help="outlier filter weight (default: 2.0)")
    rep.add_argument("--label-vote", type=int, default=0,
                     help="label cleaning at meshing: majority of the (2r+1)^3 neighbouring voxels (default: 0 = off)")
    rep.add_argument("--label-update", default="max", choices=list(LABEL_UPDATES),
                     help="voxel label rule: max (most confident label, published; default) or vote "
                          "(confidence-weighted running vote)")
    rep.add_argument("--no-seg-flip", dest="seg_flip", action="store_false",
                     help="segment each image once (default: also the mirrored image, averaged)")
    rep.add_argument("--seg-scales", type=float, nargs="+", default=list(SEG_SCALES),
                     help="the segmenter's focal lengths, as multiples of its training focal length; their class "
                          f"probabilities are averaged (default: {' '.join(f'{s:g}' for s in SEG_SCALES)})")
    rep.add_argument("--color-mode", default="label", choices=["label", "rgb"], help="mesh colours (default: label)")
    rep.add_argument("--label-map", default="scannet20", help="label map name or path (default: scannet20)")
    rep.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    rep.add_argument("--sync-tolerance", type=float, default=0.02, help="stamp tolerance in seconds (default: 0.02)")
    for role in ("depth", "rgb", "info", "pose"):
        rep.add_argument(f"--{role}-topic", default=None, help=f"{role} topic (default: found by type)")
    rep.add_argument("--pose-source", default="auto", choices=["auto", "topic", "tf"],
                     help="camera poses from a PoseStamped/Odometry topic or from /tf + /tf_static; auto (default): "
                          "the topic when the bag has one, else TF")
    rep.add_argument("--world-frame", default=None,
                     help="--pose-source tf: the fixed frame (default: the root of the camera's TF tree)")
    rep.add_argument("--camera-frame", default=None,
                     help="--pose-source tf: the camera's optical frame (default: the depth image's frame_id)")
    rep.add_argument("--map-origin", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                     help="world position of the map origin in metres (as the node's map_origin_m): poses far from "
                          "the world origin (UTM) keep full precision; outputs stay in world coordinates")
    rep.add_argument("--skip-corrupt", action="store_true",
                     help="skip and count undecodable messages and MCAP chunks that fail their checksum, and read "
                          "an unfinished MCAP recording (no summary) up to its cut (default: stop with an error "
                          "naming them)")
    rep.add_argument("--quiet", action="store_true", help="no progress bar")
    rep.set_defaults(func=cmd_replay)

    ms = sub.add_parser("make-scene", help="a procedural indoor scene: a noisy RGB-D bag and its ground truth")
    ms.add_argument("out", help="output directory (bag/, gt_mesh.ply, manifest.json; with --dataset also frames/, "
                                "intrinsics.txt, gt_sdf.npz)")
    ms.add_argument("--seed", type=int, default=0, help="scene seed (default: 0)")
    ms.add_argument("--family", default="a", choices=FAMILIES,
                    help="scene generator: a (the first), b (the second, written independently; default: a)")
    ms.add_argument("--frames", type=int, default=100, help="frames (default: 100)")
    ms.add_argument("--size", type=int, default=256, help="image width (and height, see --height; default: 256)")
    ms.add_argument("--height", type=int, default=None,
                    help="image height when it differs from the width (e.g. --size 320 --height 240)")
    ms.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view in degrees (default: 90)")
    ms.add_argument("--fps", type=float, default=10.0, help="frame rate of the bag (default: 10)")
    ms.add_argument("--noise", default="harsh", help="noise preset: clean, kinect, tof, routedfusion, harsh, material")
    ms.add_argument("--depth-encoding", default="16UC1", choices=["16UC1", "32FC1"], help="depth encoding")
    ms.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="bag storage (default: mcap)")
    ms.add_argument("--compression", default=None, choices=["png", "jpeg"],
                    help="images as image_transport publishes them (sensor_msgs/CompressedImage): depth on "
                         "<depth>/compressedDepth (PNG), colour on <color>/compressed in this codec, labels on "
                         "<labels>/compressed (PNG); default: raw sensor_msgs/Image")
    ms.add_argument("--gt-step", type=float, default=0.02, help="ground-truth mesh step in metres (default: 0.02)")
    ms.add_argument("--dataset", action="store_true",
                    help="also write the training dataset folder: frames/ PNGs and poses, intrinsics.txt, gt_sdf.npz")
    ms.add_argument("--sdf-voxel-size", type=float, default=0.02,
                    help="voxel size of the ground-truth SDF grid in metres (default: 0.02)")
    ms.add_argument("--truncation", type=float, default=0.1, help="truncation of the SDF grid (default: 0.1)")
    ms.set_defaults(func=cmd_make_scene)

    play = sub.add_parser("play", help="publish a bag over DDS with its original timing")
    play.add_argument("bag", help="bag directory")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor (default: 1.0)")
    play.add_argument("--loop", action="store_true", help="repeat (stamps keep increasing)")
    play.add_argument("--max-loops", type=int, default=None, help="stop after this many loops")
    play.add_argument("--wait", type=float, default=2.0, help="seconds to wait for subscribers (default: 2)")
    play.add_argument("--skip-corrupt", action="store_true",
                      help="skip and count MCAP chunks that fail their checksum, and play an unfinished MCAP "
                           "recording (no summary) up to its cut (default: stop with an error)")
    play.set_defaults(func=cmd_play)

    ev = sub.add_parser("eval", help="F-score and semantic IoU of a mesh against a ground-truth mesh")
    ev.add_argument("--gt", required=True, help="ground-truth mesh PLY (vertex property 'label' for semantics)")
    ev.add_argument("mesh", help="predicted mesh PLY (mesh.ply)")
    ev.add_argument("--labels", default=None, help="labels.json naming the classes (default: scannet20)")
    ev.add_argument("--samples", type=int, default=200000, help="surface samples per mesh (default: 200000)")
    ev.add_argument("--taus", type=float, nargs="+", default=[0.01, 0.02, 0.05], help="thresholds in metres")
    ev.add_argument("--out", default=None, help="write the scores as JSON here")
    ev.add_argument("--upper-bound", default=None,
                    help="mesh of the same geometry with ground-truth 2D labels fused (replay --semantics topic of "
                         "a make-scene bag): its IoU is drawn beside the prediction's")
    ev.add_argument("--figures", default=None, help="write PNG figures to this directory")
    ev.add_argument("--thin", action="store_true",
                    help="also report recall on thin parts (ground-truth vertices with confidence >= 0.5, as "
                         "make-scene writes them)")
    ev.set_defaults(func=evaluation_commands.cmd_eval)

    from jointfusion_ros.data.datasets.commands import add_parsers as add_dataset_parsers

    add_dataset_parsers(sub, _bag_views)

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    integ = bench_sub.add_parser("integrate", help="per-frame cost of the map core, with Open3D as a peer on the "
                                                   "same frames (--peer open3d)")
    integ.add_argument("--sizes", nargs="+", default=["320x240"], help="input sizes WIDTHxHEIGHT (default: 320x240)")
    integ.add_argument("--frames", type=int, default=50, help="frames of the test scene (default: 50)")
    integ.add_argument("--warmup", type=int, default=2, help="frames left out of the timing medians (default: 2)")
    integ.add_argument("--seed", type=int, default=100, help="test scene seed (default: 100, not a training scene)")
    integ.add_argument("--noise", default="tof", help="depth noise preset (default: tof)")
    integ.add_argument("--voxel-size", type=float, default=0.01, help="voxel size in metres (default: 0.01)")
    integ.add_argument("--truncation", type=float, default=0.1, help="truncation in metres (default: 0.1)")
    integ.add_argument("--max-depth", type=float, default=5.0, help="depth range in metres (default: 5)")
    integ.add_argument("--min-weight", type=float, default=2.0, help="outlier threshold of the meshes (default: 2)")
    integ.add_argument("--modes", nargs="+", default=list(INTEGRATE_MODES), choices=list(INTEGRATE_MODES),
                       help="our modes (default: all; projective_unfiltered: without the depth support filter; "
                            "projective_rgbd: depth and colour only, the inputs Open3D takes, no labels; "
                            "extract+integrate / extract+per_voxel: learned fusion's extraction with a stand-in "
                            "network, then the splat / splat_weight projective; extract+integrate_rgbd: the same splat "
                            "from depth and colour only, no labels; extract+integrate+blend: then also "
                            "the classic layer of the default classic_blend)")
    integ.add_argument("--eager", action="store_true", help="also time the eager PyTorch reference of each mode")
    integ.add_argument("--peer", default=None, choices=["open3d"],
                       help="also run Open3D's VoxelBlockGrid on the same frames (needs open3d-cpu==0.19.0)")
    integ.add_argument("--no-accuracy", action="store_true", help="timings only (no meshes scored)")
    integ.add_argument("--samples", type=int, default=100000, help="surface samples per mesh (default: 100000)")
    integ.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    integ.add_argument("--storage", default="host", choices=["host", "device"],
                       help="map storage: host (default) or device (with --device cuda: all on the GPU)")
    integ.add_argument("--out", default=None, help="write integrate.md and integrate.json here")
    integ.add_argument("--quiet", action="store_true", help="no progress lines")
    integ.set_defaults(func=cmd_bench_integrate)
    acc = bench_sub.add_parser("accuracy", help="fusion methods on generated test scenes: F-score, thin recall, fps")
    acc.add_argument("--out", default="out/bench_accuracy", help="output directory (default: out/bench_accuracy)")
    acc.add_argument("--methods", nargs="+", default=["tsdf", "tsdf+gt", "v1", "v1+gt", "v2", "v3+gt"],
                     help="NAME[+gt|+net][@WEIGHTS] with NAME tsdf (projective classic)|splat (ray-splat classic)|"
                          "open3d (Open3D's VoxelBlockGrid: needs open3d-cpu==0.19.0, geometry only)|v1|v2|v3; +gt: "
                          "ground-truth labels as input, +net: the segmentation network's labels")
    acc.add_argument("--seg-weights", default="light",
                     help="segmentation weights for +net methods: light (shipped) or a .safetensors path")
    acc.add_argument("--no-seg-flip", dest="seg_flip", action="store_false",
                     help="+net methods segment each image once (default: also mirrored, averaged)")
    acc.add_argument("--seg-scales", type=float, nargs="+", default=list(SEG_SCALES),
                     help="+net methods: the segmenter's focal lengths, as multiples of its training focal "
                          f"length, averaged (default: {' '.join(f'{s:g}' for s in SEG_SCALES)})")
    acc.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104], help="test scene seeds")
    acc.add_argument("--family", default="a", choices=FAMILIES,
                     help="scene generator: a (the first), b (the second, written independently; default: a)")
    acc.add_argument("--frames", type=int, default=60, help="frames per scene (default: 60)")
    acc.add_argument("--size", type=int, default=256, help="image size (default: 256)")
    acc.add_argument("--noise", default="harsh", help="noise preset (default: harsh)")
    acc.add_argument("--voxel-size", type=float, default=0.01, help="voxel size in metres (default: 0.01)")
    acc.add_argument("--min-weight", type=float, default=2.0, help="outlier threshold of the table (default: 2)")
    acc.add_argument("--sweep", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0],
                     help="outlier thresholds of the sweep")
    acc.add_argument("--samples", type=int, default=100000, help="surface samples per mesh (default: 100000)")
    acc.add_argument("--fps-sizes", type=int, nargs="*", default=[128, 256], help="sizes timed for fps (none: no timing)")
    acc.add_argument("--fps-frames", type=int, default=6, help="timed frames per size (default: 6; 0: no timing)")
    acc.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    acc.add_argument("--max-depth", type=float, default=5.0, help="depth range of the mapper in metres (default: 5)")
    acc.add_argument("--jobs", type=int, default=1,
                     help="scenes mapped in parallel processes, one thread each (fps is timed before, alone)")
    acc.set_defaults(func=evaluation_commands.cmd_bench_accuracy)
    seg = bench_sub.add_parser("seg", help="segmentation: 2D mIoU on held-out rendered images and fps per size")
    seg.add_argument("--nets", nargs="+", default=["light"],
                     help="shipped size names, .safetensors paths, or untrained:light|full (timing only)")
    seg.add_argument("--image-sizes", type=int, nargs="+", default=[128, 256],
                     help="sizes of the held-out images, 90 degree field of view (default: 128 256)")
    seg.add_argument("--per-scene", type=int, default=6, help="held-out images per test scene (default: 6)")
    seg.add_argument("--families", nargs="+", default=["a", "b"], choices=FAMILIES,
                     help="scene families whose test scenes are scored, each on its own (default: a b)")
    seg.add_argument("--frames", type=int, default=5, help="timed frames per size (default: 5; 0: accuracy only)")
    seg.add_argument("--flip", default="on", choices=["on", "off", "both"],
                     help="mirrored-image averaging: on (the default of the node and replay), off, or both rows")
    seg.add_argument("--scales", nargs="+", default=["1"],
                     help="focal-length scale sets, one row each: comma-separated multiples of the training focal "
                          "length whose probabilities are averaged, e.g. 1 1,1.5 (default: 1)")
    seg.add_argument("--device", default="cpu", help="compute device (default: cpu)")
    seg.add_argument("--out", default=None, help="write the rows as JSON here")
    seg.set_defaults(func=evaluation_commands.cmd_bench_seg)

    from jointfusion_ros.training.commands import add_train_fusion, add_train_seg

    add_train_fusion(sub)
    add_train_seg(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CliError, MapFileError, KernelError, FileNotFoundError, ValueError) as exc:
        print(f"jointfusion {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jointfusion {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
