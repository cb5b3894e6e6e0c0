"""Prototype measurement (learned-fusion issue): the learned v1 map blended with a small share of
the projective classic map, after the fact.

Both mappers fuse the same frames of a test scene (v1 with the frames' ground-truth labels, the
classic fusion without labels). Then every voxel of the v1 map takes

    v = (w_l v_l + a w_c v_c) / (w_l + a w_c),    w = w_l + a w_c

from its own value and weight (v_l, w_l) and the classic map's at the same voxel (v_c, w_c),
for each share `a` of `--shares`, and the mesh at each outlier threshold of `--min-weights` is
scored as `jointfusion bench accuracy` scores it (F@1cm on the surface the frames saw). This is
the running average of both observation streams, the classic one at weight `a` per frame, except
that the network here never saw the classic part in its input: an online version would integrate
the classic observation at weight `a` into the learned map on every frame.

Usage (about 8 minutes a scene at 24 frames on one core):
    .venv/bin/python test/benchmarks/learned_classic_blend.py --noise tof --frames 24 --seeds 100 101 102
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from jointfusion_ros.data.scene_truth import scene_gt_mesh
from jointfusion_ros.evaluation import accuracy_bench as ab
from jointfusion_ros.evaluation.metrics import geometry_scores, mesh_distances, sample_surface
from jointfusion_ros.evaluation.visibility import seen_mask
from jointfusion_ros.resources import load_label_map


def blend_into(learned, base, classic_values: torch.Tensor, classic_weights: torch.Tensor,  # noqa: ANN001
               share: float) -> None:
    """Overwrite the learned map's values and weights with the blend of its own (`base`, the
    `WorkingSet` of its blocks gathered before any blend, (M, V)) and `share` times the classic
    map's at the same voxels ((M, V) each)."""
    wc = share * classic_weights
    w = base.weights + wc
    v = torch.where(w > 0, (base.weights * base.values + wc * classic_values) / w.clamp_min(1e-12), base.values)
    learned.map.scatter(dataclasses.replace(base, values=v, weights=w))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noise", default="tof")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    p.add_argument("--shares", type=float, nargs="+", default=[0.0625, 0.125, 0.25, 0.5, 1.0])
    p.add_argument("--min-weights", type=float, nargs="+", default=[1.0, 2.0])
    p.add_argument("--samples", type=int, default=30000)
    args = p.parse_args()
    torch.set_num_threads(1)
    st = ab.BenchSettings(n_frames=args.frames, size=256, noise=args.noise, voxel_size_m=0.01, samples=args.samples)
    label_map = load_label_map()
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for seed in args.seeds:
        test = ab.render_frames(seed, args.frames, 256, args.noise)
        gt = scene_gt_mesh(test.scene, 0.02, label_map.palette())
        gt_pts, _ = sample_surface(gt.vertices, gt.faces, args.samples, seed=0)
        seen = seen_mask(gt_pts, np.asarray(test.frames[0].K), [np.asarray(f.T_W_C) for f in test.frames],
                         test.clean_depths, st.max_depth_m)

        def score(mapper) -> tuple[float, float, float]:  # noqa: ANN001
            mesh = mapper.extract_mesh()
            d = mesh_distances(mesh.vertices, mesh.faces, gt.vertices, gt.faces, args.samples, gt_points=gt_pts)
            g = geometry_scores(d.d_pred, d.d_gt[seen], (0.01,))
            return g.fscore[0], g.precision[0], g.recall[0]

        classic = ab._mapper(ab.Method.parse("tsdf"), st, st.min_weight, label_map)
        learned = ab._mapper(ab.Method.parse("v1+gt"), st, st.min_weight, label_map)
        for f in test.frames:
            classic.integrate(ab._strip_labels(f))
            learned.integrate(f)
        rows.setdefault("tsdf (projective classic)", []).append(score(classic))
        rows.setdefault("v1", []).append(score(learned))
        base = learned.map.gather(learned.map.active_slots())
        c = classic.map.read_voxels(learned.map.all_voxels().coords)  # the same blocks, in the same order
        for share in args.shares:
            blend_into(learned, base, c.values.reshape(base.values.shape), c.weights.reshape(base.weights.shape), share)
            for mw in args.min_weights:
                learned.set_mesh_config(dataclasses.replace(learned.config.mesh, min_weight=mw))
                rows.setdefault(f"v1 + {share:g} x classic, min_weight {mw:g}", []).append(score(learned))
            learned.set_mesh_config(dataclasses.replace(learned.config.mesh, min_weight=st.min_weight))
    print(f"{args.noise} noise, {args.frames} frames at 256x256, 1 cm, seeds {args.seeds}; F@1cm on the seen surface")
    print("| method | P@1cm | R@1cm | F@1cm | F@1cm per scene |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        a = np.array(r)
        print(f"| {name} | {a[:, 1].mean():.1f} | {a[:, 2].mean():.1f} | {a[:, 0].mean():.1f} | "
              + " / ".join(f"{x:.1f}" for x in a[:, 0]) + " |")


if __name__ == "__main__":
    main()
