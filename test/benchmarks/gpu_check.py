"""One prepared GPU check (`make gpu-check`, under 8 minutes on one H100): the CUDA tests, then
per-frame times on CUDA, printed as one table.

Rows: the map core (`bench integrate` modes, network excluded) for both storages at 128x128,
256x256, 320x240 and 640x480; the learned variants v1/v2/v3 end to end (extraction, network,
integration) and the segmenter at 256x256; an end-to-end replay of a generated bag. Run on a
machine with a GPU only: `python test/benchmarks/gpu_check.py [--out DIR]`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch


def _median_ms(fn, frames, warmup: int = 3) -> float:  # noqa: ANN001
    times = []
    for i, f in enumerate(frames):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn(f)
        torch.cuda.synchronize()
        if i >= warmup:
            times.append(1000.0 * (time.perf_counter() - t0))
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/gpu_check", help="output directory")
    parser.add_argument("--frames", type=int, default=20, help="frames per row")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t_start = time.perf_counter()
    tests = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test/core/test_kernels.py",
                            "-k", "cuda"], capture_output=True, text=True)
    print(tests.stdout[-2000:])
    rows.append({"check": "CUDA tests", "result": tests.stdout.strip().splitlines()[-1] if tests.stdout else "none"})

    from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig
    from jointfusion_ros.core.mapper import Mapper
    from jointfusion_ros.evaluation.integrate_bench import _mapper, IntegrateBenchSettings, render_scene
    from jointfusion_ros.models.factory import make_fusion
    from jointfusion_ros.models.segmenter import Segmenter
    from jointfusion_ros.resources import load_label_map

    for width, height in ((128, 128), (256, 256), (320, 240), (640, 480)):
        scene = render_scene(100, args.frames, width, height, "tof")
        for storage in ("device", "host"):
            for mode in ("projective", "ray_splat", "extract+integrate", "extract+per_voxel"):
                m = _mapper(mode, "warp", IntegrateBenchSettings(device="cuda", storage=storage))
                m.integrator.warm_up()
                ms = _median_ms(m.integrate, scene.frames)
                row = {"check": f"integrate {mode}", "size": f"{width}x{height}", "storage": storage,
                       "ms": ms, "fps": 1000.0 / ms}
                if m.map.cache is not None:  # host storage: the device block cache's hit rate
                    row["cache_hit_rate"] = round(m.map.cache.stats.hit_rate, 3)
                rows.append(row)
                print(rows[-1], flush=True)

    scene = render_scene(100, args.frames, 256, 256, "tof")
    seg = Segmenter(source="light", device="cuda", flip=True)
    rows.append({"check": "segmenter light (flip)", "size": "256x256",
                 "ms": _median_ms(lambda f: seg.label_frame(f), scene.frames)})
    for variant in ("v1", "v2", "v3"):
        cfg = MapperConfig(map=MapConfig(device="cuda", storage="device"), integrator=IntegratorConfig(fusion=variant))
        m = Mapper(cfg, load_label_map(), fusion=make_fusion(cfg))
        m.integrator.warm_up()
        ms = _median_ms(lambda f: m.integrate(seg.label_frame(f)), scene.frames)
        rows.append({"check": f"{variant} + segmenter end to end", "size": "256x256", "ms": ms, "fps": 1000.0 / ms})
        print(rows[-1], flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "make-scene", f"{tmp}/scene", "--frames", "60",
                        "--size", "256", "--noise", "tof"], check=True, capture_output=True)
        t0 = time.perf_counter()
        rep = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "replay", f"{tmp}/scene/bag", "--out",
                              f"{tmp}/replay", "--device", "cuda", "--quiet"], capture_output=True, text=True)
        rows.append({"check": "replay 60 frames 256x256 (v1 + segmenter, cuda)", "result": rep.stdout.strip()
                     or rep.stderr.strip()[-300:], "s": time.perf_counter() - t0})

    print(f"\n{torch.cuda.get_device_name()}, total {time.perf_counter() - t_start:.0f} s\n")
    print("| check | size | storage | ms/frame | fps | result |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        ms = f"{r['ms']:.2f}" if "ms" in r else "-"
        fps = f"{r['fps']:.1f}" if "fps" in r else "-"
        print(f"| {r['check']} | {r.get('size', '-')} | {r.get('storage', '-')} | {ms} | {fps} | {r.get('result', '')} |")
    (out / "gpu_check.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
