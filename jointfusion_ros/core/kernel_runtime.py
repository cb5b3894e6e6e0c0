"""Start-up of the Warp kernel runtime: the kernel cache, devices, warm-up and launch shapes.

Warp compiles `jointfusion_ros.core.kernels` and `jointfusion_ros.core.projective_kernels` once per
machine (3-5 s each on the CPU) and loads them from its cache afterwards (milliseconds). The cache is `$WARP_CACHE_PATH/<version>` when the variable is
set, else `~/.cache/warp/<version>`; an unwritable one is a `KernelError` with the path and the fix, not an
`OSError` from deep inside Warp.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from jointfusion_ros.core.threads import release_openmp_workers

_LOCK = threading.Lock()
_STATE: dict[str, object] = {}


class KernelError(RuntimeError):
    """The kernel runtime cannot start (no writable cache, a device Warp does not know)."""


def _check_writable(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise KernelError(f"the kernel cache directory {path} is not writable ({exc.strerror or exc}); "
                          "set WARP_CACHE_PATH to a writable directory") from None


def _silent_init(wp) -> None:  # noqa: ANN001
    """`wp.init()`, without the line Warp's native library prints on machines with no CUDA
    driver (anything else it prints is passed on)."""
    if torch.cuda.is_available():
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    rest = [line for line in text.splitlines() if line.strip() and "NVIDIA CUDA driver" not in line]
    if rest:
        print("\n".join(rest), file=sys.stderr)


def warp_module():  # noqa: ANN201
    """The initialised `warp` module (initialised once per process, thread-safe)."""
    with _LOCK:
        if "wp" in _STATE:
            return _STATE["wp"]
        import warp as wp

        cache = os.environ.get("WARP_CACHE_PATH")
        base = Path(cache) if cache else Path.home() / ".cache" / "warp"
        _check_writable(base / wp.config.version)  # Warp keeps its entries under <base>/<version>
        wp.config.log_level = wp.LOG_WARNING
        wp.config.kernel_cache_dir = str(base)
        try:
            _silent_init(wp)
        except OSError as exc:
            raise KernelError(f"Warp failed to start: {exc}") from None
        _STATE["wp"] = wp
        return wp


def warp_device(device: torch.device) -> str:
    """The Warp device name of a torch device ("cpu", "cuda:0", ...)."""
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    raise KernelError(f"the kernels run on cpu or cuda devices, not {device}")


def kernels_module():  # noqa: ANN201
    """`jointfusion_ros.core.kernels` (marking, extraction, the splat), imported after the
    runtime is initialised."""
    warp_module()
    from jointfusion_ros.core import kernels

    return kernels


def projective_kernels_module():  # noqa: ANN201
    """`jointfusion_ros.core.projective_kernels` (the support filter, rays, projective
    integration), imported after the runtime is initialised."""
    warp_module()
    from jointfusion_ros.core import projective_kernels

    return projective_kernels


def splat_kernels_module():  # noqa: ANN201
    """`jointfusion_ros.core.splat_kernels` (the CPU splat binned by block), imported after the
    runtime is initialised."""
    warp_module()
    from jointfusion_ros.core import splat_kernels

    return splat_kernels


def kernel_modules() -> tuple:
    """Every Warp module of the map core (each compiles on its own)."""
    return kernels_module(), projective_kernels_module(), splat_kernels_module()


def warm_up(device: torch.device) -> None:
    """Compile (first run on a machine) or load the kernels for `device`, so that the first frame
    does not pay for it."""
    wp = warp_module()
    for module in kernel_modules():
        wp.load_module(module, device=warp_device(device))


def items_per_thread(device: torch.device, per_ray: int) -> int:
    """Work items per thread: a whole ray (or block) per thread on the CPU, where Warp runs the
    threads one after another and each costs a call; one item per thread on CUDA."""
    return per_ray if device.type == "cpu" else 1


def _pool() -> ThreadPoolExecutor:
    with _LOCK:
        if "pool" not in _STATE:
            _STATE["pool"] = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1),
                                                thread_name_prefix="jointfusion-kernels")
        return _STATE["pool"]


def launch(kernel, n_items: int, per_thread: int, inputs: list, device: torch.device, threads: int = 1) -> None:  # noqa: ANN001
    """Launch `kernel(first_item, n_items, per_thread, *inputs)` over `n_items` work items.

    On CUDA: one launch on the torch device's current stream. On the CPU, `threads > 1` splits the
    items into that many contiguous runs (whole `per_thread` groups) launched side by side: Warp's
    CPU backend is single-threaded but releases the GIL, so the runs share the cores. Only kernels
    whose work items write disjoint memory may be split (the splat, whose corners collide, uses
    `launch_partitioned`).
    """
    if n_items == 0:
        return
    wp = warp_module()
    args = [wp.from_torch(a) if isinstance(a, torch.Tensor) else a for a in inputs]
    if device.type == "cuda":
        wp.launch(kernel, dim=(n_items + per_thread - 1) // per_thread, inputs=[0, n_items, per_thread, *args],
                  device=warp_device(device), stream=wp.stream_from_torch(device))
        return
    n_groups = (n_items + per_thread - 1) // per_thread
    threads = max(1, min(threads, n_groups))
    bounds = [n_groups * i // threads for i in range(threads + 1)]

    def run(i: int) -> None:
        wp.launch(kernel, dim=bounds[i + 1] - bounds[i], inputs=[bounds[i] * per_thread, n_items, per_thread, *args],
                  device="cpu")

    _side_by_side(kernel, run, threads)


def _side_by_side(kernel, run: Callable[[int], None], n: int) -> None:  # noqa: ANN001
    """`run(0)` ... `run(n - 1)` on the kernel pool's threads, waiting for all; a kernel's first
    launch runs alone (Warp finishes building a kernel lazily, not thread-safely). The calling
    thread's OpenMP workers, still spinning after its last PyTorch operation, are let go first
    (`threads.release_openmp_workers`): they would take a core from the runs."""
    release_openmp_workers()
    launched = _STATE.setdefault("launched", set())
    if n == 1 or kernel.key not in launched:
        with _LOCK:
            for i in range(n):
                run(i)
            launched.add(kernel.key)
        return
    for future in [_pool().submit(run, i) for i in range(n)]:
        future.result()


def launch_partitioned(kernel, n_items: int, per_thread: int, inputs: list, device: torch.device,  # noqa: ANN001
                       threads: int = 1) -> None:
    """Launch `kernel(first_item, n_items, per_thread, part, n_parts, *inputs)` whose writes are
    partitioned by ownership (`part` of `n_parts`): on the CPU, `threads` launches over all items
    run side by side, each writing only its part (for kernels whose items collide, as the splat);
    on CUDA one launch writes everything (`n_parts` = 1, atomics resolve the collisions)."""
    if n_items == 0:
        return
    parts = 1 if device.type == "cuda" else max(1, threads)
    if parts == 1:
        launch(kernel, n_items, per_thread, [0, 1, *inputs], device)
        return
    wp = warp_module()
    args = [wp.from_torch(a) if isinstance(a, torch.Tensor) else a for a in inputs]
    n_groups = (n_items + per_thread - 1) // per_thread

    def run(part: int) -> None:
        wp.launch(kernel, dim=n_groups, inputs=[0, n_items, per_thread, part, parts, *args], device="cpu")

    _side_by_side(kernel, run, parts)


def launch_runs(kernel, bounds: list[int], per_thread: int, inputs: list) -> None:  # noqa: ANN001
    """CPU only: launch `kernel(first_item, end_item, per_thread, run, *inputs)` once per run
    `r`, over items `bounds[r]` to `bounds[r + 1]` (multiples of `per_thread`), the runs side by
    side; for kernels that keep per-run state (counts, cursors, scratch) indexed by `run`."""
    wp = warp_module()
    args = [wp.from_torch(a) if isinstance(a, torch.Tensor) else a for a in inputs]

    def run(r: int) -> None:
        lo, hi = bounds[r], bounds[r + 1]
        if hi > lo:
            wp.launch(kernel, dim=(hi - lo + per_thread - 1) // per_thread, inputs=[lo, hi, per_thread, r, *args],
                      device="cpu")

    _side_by_side(kernel, run, len(bounds) - 1)
