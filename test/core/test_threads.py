"""The calling thread's OpenMP workers are let go before the map kernels take the cores."""

from __future__ import annotations

import os
import threading
import time

import pytest
import torch

from jointfusion_ros.core import kernel_runtime as kr
from jointfusion_ros.core.threads import intra_op_threads, openmp_runtimes, release_openmp_workers

pytestmark = pytest.mark.skipif(not openmp_runtimes() or "OpenMP" not in torch.__config__.parallel_info(),
                                reason="PyTorch does not run on GNU OpenMP here")


def _tids() -> set[int]:
    return {int(t) for t in os.listdir("/proc/self/task")}


def _gone(tids: set[int], timeout_s: float = 2.0) -> bool:
    """Whether the threads `tids` exit (released workers do so within moments)."""
    end = time.monotonic() + timeout_s
    while tids & _tids() and time.monotonic() < end:
        time.sleep(0.01)
    return not tids & _tids()


def _in_a_thread(fn) -> dict:  # noqa: ANN001
    """Run `fn(out)` in a new thread (a thread of its own has its own OpenMP workers)."""
    out: dict = {}

    def run() -> None:
        try:
            fn(out)
        except BaseException as exc:  # noqa: BLE001
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out


def _parallel_region() -> torch.Tensor:
    """A PyTorch operation large enough to run on two threads."""
    return torch.arange(1 << 20, dtype=torch.float32).mul_(2.0)


def test_release_lets_the_calling_threads_workers_go_and_the_next_region_starts_new_ones():
    def body(out: dict) -> None:
        with intra_op_threads(2):
            before = _tids()
            first = _parallel_region()
            out["worker"] = worker = _tids() - before  # the region left its worker behind, spinning
            release_openmp_workers()
            out["released"] = _gone(worker)
            before = _tids()
            again = _parallel_region()  # a new region starts a new worker and computes the same
            out["same"] = torch.equal(first, again)
            out["worker_again"] = worker = _tids() - before
            release_openmp_workers()
            out["released_again"] = _gone(worker)

    out = _in_a_thread(body)
    assert len(out["worker"]) >= 1 and len(out["worker_again"]) >= 1
    assert out["released"] and out["same"] and out["released_again"]


def test_a_side_by_side_kernel_launch_releases_the_callers_workers_first():
    """`kernel_runtime.launch` on the CPU with two runs: the OpenMP worker left by the PyTorch
    operation before it is gone by the time the runs start (it would take one of their cores)."""
    module = kr.projective_kernels_module()
    depth = torch.rand(64, 64) + 1.0
    out_depth = torch.empty_like(depth)
    args = [depth.reshape(-1), 64, 64, 5, 0.03, out_depth.reshape(-1)]
    for _ in range(2):  # a kernel's first launch runs alone; the second starts the kernel pool's threads
        kr.launch(module.support_filter, 64 * 64, 64, args, torch.device("cpu"), 2)

    def body(out: dict) -> None:
        with intra_op_threads(2):
            before = _tids()
            _parallel_region()
            out["worker"] = worker = _tids() - before
            kr.launch(module.support_filter, 64 * 64, 64, args, torch.device("cpu"), 2)
            out["released"] = _gone(worker)

    out = _in_a_thread(body)
    assert len(out["worker"]) >= 1
    assert out["released"]


def test_release_is_harmless_without_workers_and_leaves_other_threads_workers():
    """No workers: nothing happens. Another thread's workers stay (each thread has its own)."""
    release_openmp_workers()  # this thread may have none: a no-op
    ready, done = threading.Event(), threading.Event()
    state: dict = {}

    def other() -> None:
        with intra_op_threads(2):
            before = _tids()
            _parallel_region()
            state["worker"] = _tids() - before
            ready.set()
            done.wait(5.0)
            state["after"] = _tids()

    t = threading.Thread(target=other)
    t.start()
    ready.wait(5.0)
    release_openmp_workers()  # the main thread's workers only
    time.sleep(0.1)
    done.set()
    t.join()
    assert state["worker"] and state["worker"] <= state["after"]  # the other thread's worker is still there


def test_a_mapped_frame_leaves_no_spinning_workers_behind():
    """`Mapper.integrate` ends by letting its thread's OpenMP workers go: the workers that its
    PyTorch operations started do not spin on after the frame (on the core the segmenter and the
    outputs run on). The eager path: all PyTorch, no kernel launch that would release them."""
    import numpy as np

    from jointfusion_ros.core import Frame, IntegratorConfig, MapConfig, Mapper, MapperConfig
    from jointfusion_ros.data import analytic
    from jointfusion_ros.resources import load_label_map

    scene = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 1.5), (0.0, 0.0, -1.0), label=1),))
    K = analytic.pinhole(320, 240, 60.0)
    depth, labels = scene.render(K, np.eye(4), 240, 320)
    frame = Frame(depth, K, np.eye(4), labels=labels)
    mapper = Mapper(MapperConfig(map=MapConfig(voxel_size_m=0.02, truncation_m=0.08),
                                 integrator=IntegratorConfig(kernels="eager")), load_label_map())
    mapper.integrate(frame)

    def body(out: dict) -> None:
        with intra_op_threads(2):
            before = _tids()
            _parallel_region()
            out["worker"] = _tids() - before
            before = _tids() - out["worker"]
            out["result"] = mapper.integrate(frame)
            out["left"] = _tids() - before  # what the frame started and left running
            out["gone"] = _gone(out["left"] | out["worker"], 0.5)

    out = _in_a_thread(body)
    assert out["worker"] and out["result"].n_valid_rays > 0.99 * 320 * 240
    assert out["gone"]
