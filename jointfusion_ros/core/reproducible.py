"""Bit-reproducible CPU inference.

oneDNN (PyTorch's CPU convolution backend) may pick kernels whose float rounding depends on where
the buffers happen to lie in memory, so the same frames give maps that differ by one float16 step
in a few thousand voxels from one process to the next (seen with `replay`: a longer output path
was enough). Its deterministic mode removes that; the fusion and segmentation networks run
inside `reproducible()`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def reproducible() -> Iterator[None]:
    """Run the block with oneDNN's deterministic algorithms, then restore the previous setting."""
    previous = torch.backends.mkldnn.deterministic
    torch.backends.mkldnn.deterministic = True
    try:
        yield
    finally:
        torch.backends.mkldnn.deterministic = previous
