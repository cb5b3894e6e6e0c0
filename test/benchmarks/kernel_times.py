"""Benchmark: where a frame's integration time goes, kernel by kernel.

    .venv/bin/python test/benchmarks/kernel_times.py [--modes extract+integrate projective]
        [--frames 50] [--size 320 240] [--warmup 2]

Integrates `bench integrate`'s frames (test scene 100, ToF-like noise, 1 cm; the learned modes
with its parameter-free stand-in network) and times every Warp kernel launch inside the
pipeline, as the frames run (caches as warm or cold as integration leaves them). Prints, per
mode, the median of each `StageTimings` stage and each kernel's milliseconds a frame (summed over
its launches in the frame, median over frames after the warm-up), and what is left of the total
outside the kernels (PyTorch and Python between them). Timings on a shared VM move by 10-20 %
between runs; compare kernels within one run.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time

from jointfusion_ros.core import kernel_runtime as kr
from jointfusion_ros.evaluation import integrate_bench as ib


class KernelClock:
    """Wraps the launch helpers of `kernel_runtime`, summing each kernel's wall time per frame."""

    def __init__(self) -> None:
        self.frame: dict[str, float] = collections.defaultdict(float)
        self.frames: list[dict[str, float]] = []
        self._launch, self._launch_runs = kr.launch, kr.launch_runs

    def __enter__(self) -> "KernelClock":
        def timed(helper):  # noqa: ANN001, ANN202
            def run(kernel, *args, **kwargs):  # noqa: ANN001, ANN202
                t = time.perf_counter()
                try:
                    return helper(kernel, *args, **kwargs)
                finally:
                    self.frame[kernel.key] += (time.perf_counter() - t) * 1000.0
            return run

        kr.launch, kr.launch_runs = timed(self._launch), timed(self._launch_runs)
        return self

    def __exit__(self, *exc: object) -> None:
        kr.launch, kr.launch_runs = self._launch, self._launch_runs

    def next_frame(self) -> None:
        self.frames.append(dict(self.frame))
        self.frame.clear()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", nargs="+", default=["extract+integrate", "projective"], choices=ib.MODES)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--size", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    ap.add_argument("--warmup", type=int, default=2)
    a = ap.parse_args()
    s = ib.IntegrateBenchSettings(sizes=(tuple(a.size),), n_frames=a.frames, warmup=a.warmup, accuracy=False)
    scene = ib.render_scene(s.seed, s.n_frames, a.size[0], a.size[1], s.noise)
    for mode in a.modes:
        ours = ib._Ours(mode, "warp", s)
        with KernelClock() as clock:
            for frame in scene.frames:
                ours.step(frame)
                clock.next_frame()
        timed = ours.timings[s.warmup:] or ours.timings
        kernels = clock.frames[s.warmup:] or clock.frames
        print(f"{mode} ({a.size[0]}x{a.size[1]}, {len(timed)} frames timed)")
        for stage in ib.STAGES:
            print(f"  {stage:29s} {statistics.median(getattr(t, stage) for t in timed):7.2f}")
        names = sorted({k for f in kernels for k in f})
        in_kernels = statistics.median(sum(f.values()) for f in kernels)
        for name in names:
            print(f"  kernel {name:22s} {statistics.median(f.get(name, 0.0) for f in kernels):7.2f}")
        total = statistics.median(t.total_ms for t in timed)
        print(f"  {'outside the kernels':29s} {total - in_kernels:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
