"""The calling thread's torch intra-op thread count, set for a block of work.

With PyTorch's OpenMP backend the count is a per-thread setting (`omp_set_num_threads` sets the
calling thread's), so a worker thread can run a network of many small operations on one thread
while another thread keeps two for large convolutions, and the node's output callbacks can run
their torch operations without starting OpenMP thread teams of their own: every thread that
starts a parallel region gets a team, and once the teams outnumber the cores, OpenMP stops
spinning between regions and every region pays for waking its threads.

`release_openmp_workers` lets a thread's spinning workers go before the map kernels take the
cores (`kernel_runtime`).
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """Run the block with `n` torch intra-op threads in this thread (0: unchanged), then restore."""
    if n <= 0:
        yield
        return
    previous = torch.get_num_threads()
    if previous == n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


_OPENMP: list | None = None  # the process's loaded GNU OpenMP runtimes, found once
_OMP_PAUSE_SOFT = 1  # omp_pause_soft


def openmp_runtimes() -> list:
    """The GNU OpenMP runtimes (libgomp) loaded in this process, as ctypes libraries: PyTorch's
    CPU wheels bring one, and a library linked to the system's may add another. Empty where
    there is none (another OpenMP runtime, or no `/proc`)."""
    global _OPENMP
    if _OPENMP is None:
        found = []
        try:
            with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
                paths = {line.split(maxsplit=5)[-1].strip() for line in maps if "libgomp" in line}
        except OSError:
            paths = set()
        for path in sorted(p for p in paths if p.startswith("/")):
            try:
                lib = ctypes.CDLL(path)  # already loaded: the same library, not a second copy
                pause = lib.omp_pause_resource_all
            except (OSError, AttributeError):  # not loadable, or older than OpenMP 5.0
                continue
            pause.argtypes, pause.restype = [ctypes.c_int], ctypes.c_int
            found.append(pause)
        _OPENMP = found
    return _OPENMP


def release_openmp_workers() -> None:
    """Let the calling thread's OpenMP worker threads go (`omp_pause_resource_all`).

    After a parallel region GNU OpenMP keeps its workers spinning for the next one, for
    milliseconds (9.6-10.1 ms of CPU after one region on this project's CPU, measured from the
    worker's schedstat). The map kernels' side-by-side CPU launches follow PyTorch operations,
    so a spinning worker took one of their cores: on 2 cores the kernels ran three threads.
    Released, the workers exit; the next parallel region starts new ones (about 55 us). Only
    the calling thread's workers are affected; a no-op inside a parallel region or without
    libgomp (the runtimes are looked up at the first call)."""
    for pause in openmp_runtimes():
        pause(_OMP_PAUSE_SOFT)
