"""Benchmark: the cost of meshing a whole map, split into gathering the chunk volumes (the part
that reads the map, under the node's lock) and marching cubes with the vertex attributes.

One test scene (family a) is mapped by v1 with ground-truth labels, without and with the classic
blend (the blend is made while the volumes are gathered), then every chunk is meshed
`--repeats` times; the best time of each part is reported, with the chunk and face counts, as
JSON lines.

    .venv/bin/python test/benchmarks/mesh_refresh.py [--frames 12] [--size 256] [--seed 100]

Not part of the test suite (timings are no unit tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from jointfusion_ros.evaluation import accuracy_bench as ab
from jointfusion_ros.pipeline import build_pipeline
from jointfusion_ros.resources import load_label_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--noise", default="tof")
    p.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.25], help="classic_blend values (0: none)")
    p.add_argument("--color-modes", nargs="+", default=["label"], choices=["label", "rgb"])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    label_map = load_label_map()
    st = ab.BenchSettings(n_frames=args.frames, size=args.size, noise=args.noise, voxel_size_m=0.01)
    test = ab.render_frames(args.seed, args.frames, args.size, args.noise)
    for share in args.shares:
        mapper = build_pipeline(ab.bench_config(ab.Method("v1", "gt", classic_blend=share), st, 2.0), label_map,
                                None, "topic").mapper
        for f in test.frames:
            mapper.integrate(f)
        mesher = mapper.mesher
        chunks = mesher.chunks_of_blocks(mapper.map.block_coords[mapper.map.active_slots()])
        for mode in args.color_modes:
            mesher.config = dataclasses.replace(mesher.config, color_mode=mode)
            gather = march = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                volumes = mesher.volumes(chunks)
                t1 = time.perf_counter()
                meshes = mesher.mesh_volumes(volumes)
                t2 = time.perf_counter()
                gather, march = min(gather, t1 - t0), min(march, t2 - t1)
            print(json.dumps({"seed": args.seed, "frames": args.frames, "classic_blend": share, "color_mode": mode,
                              "blocks": int(mapper.map.active_slots().numel()), "chunks": len(chunks),
                              "chunks_with_faces": sum(1 for m in meshes.values() if m.n_faces),
                              "faces": sum(m.n_faces for m in meshes.values()),
                              "gather_s": round(gather, 3), "march_s": round(march, 3),
                              "total_s": round(gather + march, 3)}), flush=True)


if __name__ == "__main__":
    main()
