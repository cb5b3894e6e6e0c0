"""The `jointfusion` command line (DESIGN.md §4.1)."""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig, MeshConfig
from jointfusion_ros.core.frame import Frame
from jointfusion_ros.core.fusion import NetworkFusion, ProjectiveSdfNet
from jointfusion_ros.core.mapper import Mapper, MapFileError
from jointfusion_ros.data import analytic
from jointfusion_ros.outputs import RunStats, stage_table, write_outputs
from jointfusion_ros.resources import load_label_map


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _demo_frames(n_frames: int, width: int, height: int, palette: np.ndarray) -> tuple[analytic.AnalyticScene, list[Frame]]:
    scene = analytic.demo_room()
    K = analytic.pinhole(width, height, hfov_deg=90.0 if width == height else 75.0)
    poses = analytic.orbit_poses(n_frames, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)
    frames = []
    for i, T in enumerate(poses):
        depth, labels = scene.render(K, T, height, width)
        rgb = scene.render_rgb(K, T, depth, labels, palette)
        frames.append(Frame(depth, K, T, stamp_ns=i * 33_333_333, rgb=rgb, labels=labels))
    return scene, frames


def cmd_demo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    out = Path(args.out)
    label_map = load_label_map()
    scene, frames = _demo_frames(args.frames, args.size, args.size, label_map.palette())
    config = MapperConfig(map=MapConfig(voxel_size_m=args.voxel_size), mesh=MeshConfig(min_weight=1.0))
    mapper = Mapper(config, label_map)
    stats = RunStats()
    t0 = time.perf_counter()
    for frame in tqdm(frames, desc="mapping", unit="frame", disable=not sys.stderr.isatty()):
        stats.results.append(mapper.integrate(frame))
    stats.wall_s = time.perf_counter() - t0
    paths = write_outputs(mapper, out, stats)
    mesh = mapper.extract_mesh()
    err = np.abs(scene.sdf(mesh.vertices.astype(np.float64)))
    gt_labels = scene.label_at(mesh.vertices.astype(np.float64))
    summary = json.loads(paths["metrics"].read_text())
    report = [
        "# jointfusion demo",
        "",
        f"Analytic room (walls, floor, table, sphere, cabinet), {len(frames)} frames at {args.size}x{args.size},",
        f"classic TSDF fusion, {args.voxel_size * 100:.1f} cm voxels, ground-truth labels, on {summary['device']}.",
        "",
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jointfusion", description="Joint 3D reconstruction and semantic mapping.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="map a small synthetic scene and write the outputs and a report")
    demo.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    demo.add_argument("--frames", type=int, default=24, help="number of frames (default: 24)")
    demo.add_argument("--size", type=int, default=128, help="image width and height in pixels (default: 128)")
    demo.add_argument("--voxel-size", type=float, default=0.02, help="voxel size in metres (default: 0.02)")
    demo.set_defaults(func=cmd_demo)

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
        print(f"jointfusion {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jointfusion {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
