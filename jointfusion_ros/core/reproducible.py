"""Bit-reproducible CPU inference for the offline commands.

oneDNN (PyTorch's default CPU convolution backend) may pick kernels whose float rounding depends on
where buffers happen to lie in memory: the same bag replayed with a longer `--out` path gave maps
that differed by one float16 step in a few thousand voxels. Its `deterministic` flag did not remove
that (a fresh clone still differed); PyTorch's native convolutions did, in every trial. `replay`
and `demo` therefore map inside `reproducible()`; the node keeps the faster oneDNN kernels (a live
stream is not replayable bit for bit anyway).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def reproducible() -> Iterator[None]:
    """Run the block with oneDNN switched off (native kernels), then restore the previous setting."""
    previous = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = previous
