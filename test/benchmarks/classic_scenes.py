"""Benchmark: classic TSDF fusion on generated scenes with a noise preset.

    .venv/bin/python test/benchmarks/classic_scenes.py [--seeds 100 101 102 103 104] [--frames 60]
        [--size 256] [--voxel-size 0.01] [--noise harsh]

For each seed: `jointfusion make-scene`, `jointfusion replay` (classic fusion), `jointfusion eval
--thin`; prints precision, recall and F at 1 cm and the thin-structure recall. Seeds 100+ are the
test scenes (training recipes must use others).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def run(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args[:2])} failed: {r.stderr.strip()}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--voxel-size", type=float, default=0.01)
    ap.add_argument("--noise", default="harsh")
    ap.add_argument("--min-weight", type=float, default=2.0)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="jf_classic_"))
    print(f"| seed | P@1cm | R@1cm | F@1cm | F@2cm | thin R@1cm |  ({args.frames} frames {args.size}x{args.size}, "
          f"{args.noise} noise, {args.voxel_size * 100:g} cm voxels, outlier filter {args.min_weight})")
    print("|---|---|---|---|---|---|")
    rows = []
    for seed in args.seeds:
        d = root / str(seed)
        run("make-scene", str(d), "--seed", str(seed), "--frames", str(args.frames), "--size", str(args.size),
            "--noise", args.noise)
        run("replay", str(d / "bag"), "--out", str(d / "out"), "--voxel-size", str(args.voxel_size), "--min-weight",
            str(args.min_weight), "--quiet")
        run("eval", "--gt", str(d / "gt_mesh.ply"), str(d / "out" / "mesh.ply"), "--thin", "--samples", "100000",
            "--out", str(d / "scores.json"))
        s = json.loads((d / "scores.json").read_text())
        g = s["geometry"]
        row = (g["precision"][0], g["recall"][0], g["fscore"][0], g["fscore"][1], s["thin_recall_1cm"])
        rows.append(row)
        print(f"| {seed} | " + " | ".join(f"{v:.1f}" for v in row) + " |", flush=True)
    mean = [sum(r[i] for r in rows) / len(rows) for i in range(5)]
    print("| mean | " + " | ".join(f"{v:.1f}" for v in mean) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
