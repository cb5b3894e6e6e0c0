"""Blend rules of the learned-fusion issue's classic layer, measured on one mapping run per scene.

The v1 mapper with a separate classic layer (`classic_blend_layer: separate`) maps each test
scene once; the blend is made when the map is read, so every rule is scored on the same two
layers: per voxel

    v = (w_l v_l + b v_c) / (w_l + b),    w = w_l + b,    b = min(a w_c, cap),

for each share `a` of `--shares` (0: v1 alone) and each `cap` of `--caps` (inf: none), the mesh
at the outlier threshold of `--min-weight`, F@1cm on the seen surface (the `bench accuracy`
protocol). One JSON line per scene and rule; run scenes in parallel processes by hand.

    .venv/bin/python test/benchmarks/learned_classic_blend.py --noise tof --frames 150 --seeds 100
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.evaluation import accuracy_bench as ab
from jointfusion_ros.evaluation.metrics import geometry_scores, mesh_distances, sample_surface
from jointfusion_ros.evaluation.visibility import seen_mask
from jointfusion_ros.pipeline import build_pipeline
from jointfusion_ros.resources import load_label_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noise", default="tof")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    p.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.0625, 0.125, 0.25])
    p.add_argument("--caps", type=float, nargs="+", default=[math.inf, 1.0, 2.0])
    p.add_argument("--min-weight", type=float, default=2.0)
    p.add_argument("--samples", type=int, default=30000)
    p.add_argument("--voxel-size", type=float, default=0.01, help="voxel edge length [m]")
    args = p.parse_args()
    torch.set_num_threads(1)
    st = ab.BenchSettings(n_frames=args.frames, size=256, noise=args.noise, voxel_size_m=args.voxel_size,
                          samples=args.samples)
    label_map = load_label_map()
    method = ab.Method("v1", "gt", classic_blend=max(args.shares[0], 1e-3), classic_blend_layer="separate")
    for seed in args.seeds:
        test = ab.render_frames(seed, args.frames, 256, args.noise)
        gt = scene_gt_mesh(test.scene, 0.02, label_map.palette())
        gt_pts, _ = sample_surface(gt.vertices, gt.faces, args.samples, seed=0)
        seen = seen_mask(gt_pts, np.asarray(test.frames[0].K), [np.asarray(f.T_W_C) for f in test.frames],
                         test.clean_depths, st.max_depth_m)
        mapper = build_pipeline(ab.bench_config(method, st, args.min_weight), label_map, None, "topic").mapper
        for f in test.frames:
            mapper.integrate(f)
        layer = mapper.classic_layer
        for share in args.shares:
            for cap in args.caps if share > 0 else [math.inf]:
                layer.share, layer.cap = share, cap
                mapper.map.mark_all_changed()
                mesh = mapper.extract_mesh()
                d = mesh_distances(mesh.vertices, mesh.faces, gt.vertices, gt.faces, args.samples, gt_points=gt_pts)
                g = geometry_scores(d.d_pred, d.d_gt[seen], (0.01,))
                print(json.dumps({"noise": args.noise, "voxel_size_m": args.voxel_size, "frames": args.frames, "seed": seed, "share": share,
                                  "cap": None if math.isinf(cap) else cap, "fscore": round(g.fscore[0], 2),
                                  "precision": round(g.precision[0], 2), "recall": round(g.recall[0], 2)}),
                      flush=True)


if __name__ == "__main__":
    main()
