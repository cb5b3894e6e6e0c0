"""Time of `jointfusion convert` / `convert-gt` / `replay` on dataset-sized fixtures (the README's
"Your own data" figures): ScanNet .sens at 640x480 depth + 1280x960 JPEG colour, Replica NICE-SLAM
at 1200x680, TUM at 640x480, and a Replica-like semantic mesh.

    python test/benchmarks/convert_bench.py [--frames 60] [--out DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))

import dataset_fixtures as fx  # noqa: E402

from jointfusion_ros.cli import main as jf  # noqa: E402
from jointfusion_ros.core.frame import FrameArrays  # noqa: E402
from jointfusion_ros.data import analytic  # noqa: E402
from jointfusion_ros.resources import load_label_map  # noqa: E402


def frames(n: int, width: int, height: int, hfov: float) -> list[FrameArrays]:
    scene = analytic.demo_room()
    K = analytic.pinhole(width, height, hfov)
    palette = load_label_map().palette()
    out = []
    for i, T in enumerate(analytic.orbit_poses(n, np.array([0.0, 0.0]), 1.1, 1.5, 0.6)):
        depth, labels = scene.render(K, T, height, width)
        out.append(FrameArrays(1_700_000_000_000_000_000 + i * 33_333_333, depth, K, T,
                               scene.render_rgb(K, T, depth, labels, palette), labels, None))
    return out


def timed(argv: list[str]) -> float:
    t0 = time.perf_counter()
    assert jf([str(a) for a in argv]) == 0, argv
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=None, help="keep the files here (default: a temporary folder)")
    args = ap.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="convert_bench_"))
    root.mkdir(parents=True, exist_ok=True)
    n = args.frames
    rows = []
    try:
        vga = frames(n, 640, 480, 58.0)
        fx.write_sens(root / "scene.sens", vga, factor=2)
        rows.append(("convert scannet .sens (640x480, colour 1280x960 JPEG)",
                     timed(["convert", "scannet", root / "scene.sens", "--out", root / "b_sens", "--quiet"]) / n))
        rows.append(("replay --fusion tsdf of that bag (1 cm)",
                     timed(["replay", root / "b_sens", "--out", root / "o_sens", "--fusion", "tsdf", "--quiet"]) / n))
        replica = frames(n, 1200, 680, 90.0)
        (root / "Replica").mkdir(exist_ok=True)
        fx.write_replica_nice_slam(root / "Replica" / "room0", replica)
        rows.append(("convert replica nice-slam (1200x680)",
                     timed(["convert", "replica", root / "Replica" / "room0", "--out", root / "b_rep", "--quiet"]) / n))
        fx.write_tum(root / "rgbd_dataset_freiburg1_room", vga)
        rows.append(("convert tum (640x480)",
                     timed(["convert", "tum", root / "rgbd_dataset_freiburg1_room", "--out", root / "b_tum",
                            "--quiet"]) / n))
        gt = analytic.ground_truth_mesh(analytic.demo_room(), np.array([-2.05, -1.55, -0.05]),
                                        np.array([2.05, 1.55, 2.55]), 0.01, load_label_map().palette())
        fx.write_replica_semantic_mesh(root / "mesh_semantic.ply", root / "info_semantic.json", gt)
        t = timed(["convert-gt", "replica", root / "mesh_semantic.ply", "--info", root / "info_semantic.json",
                   "--out", root / "gt.ply", "--cull-to", root / "b_sens"])
        print("| step | ms per frame | s per 1000 frames |")
        print("|---|---|---|")
        for name, s in rows:
            print(f"| {name} | {s * 1000:.0f} | {s * 1000:.0f} |")
        print(f"\nconvert-gt replica of a {gt.n_faces}-quad mesh, culled to {n} views: {t:.1f} s")
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
