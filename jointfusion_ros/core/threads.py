"""The calling thread's torch intra-op thread count, set for a block of work.

With PyTorch's OpenMP backend the count is a per-thread setting (`omp_set_num_threads` sets the
calling thread's), so a worker thread can run a network of many small operations on one thread
while another thread keeps two for large convolutions, and the node's output callbacks can run
their torch operations without starting OpenMP thread teams of their own: every thread that
starts a parallel region gets a team, and once the teams outnumber the cores, OpenMP stops
spinning between regions and every region pays for waking its threads.
"""

from __future__ import annotations

import contextlib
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
