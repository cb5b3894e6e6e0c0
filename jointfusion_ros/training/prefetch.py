"""Training batches rendered ahead in a second process (`train-seg --prefetch`).

The segmenter's training renders its images on the fly: on this project's 2-core machines a
batch of 8 renders at 128x128 took about as long as the network's step on one thread. Here one
spawned process owns the sampler and renders batches in the order the sampler draws them, a few
ahead, while the training process runs the network: the same batches in the same order as
without it (one sampler, one random stream), on the other core. The worker sends the sampler's
numpy images and the training process makes the tensors, as it does without the worker (so the
tensors' memory layout, and with it every sum of the network, is the same).

A process, not a thread: rendering is numpy work that holds the interpreter lock between its
array operations. `spawn`, not `fork`: the training process has torch's thread pools running.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import traceback
from typing import Any, Callable

import torch

_POLL_S = 1.0


def _produce(make_source: Callable[..., Any], kwargs: dict, batch: int, out: mp.Queue, stop: Any) -> None:
    """The worker: put `make_source(**kwargs).samples(batch)` into `out` until `stop` is set."""
    torch.set_num_threads(1)
    try:
        source = make_source(**kwargs)
        while not stop.is_set():
            item = source.samples(batch)
            while not stop.is_set():
                try:
                    out.put(("batch", item), timeout=_POLL_S)
                    break
                except queue.Full:
                    continue
    except BaseException as exc:  # noqa: BLE001 - handed to the training process, which raises it
        out.put(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


class PrefetchedBatches:
    """`convert(make_source(**kwargs).samples(batch))`, the samples drawn ahead in a spawned process.

    Args:
        make_source: a picklable callable (a class) that makes the sampler in the worker; the
            sampler's `samples(n)` returns picklable samples.
        kwargs: its arguments (picklable).
        batch: samples per batch (every `batch` call must ask for this many).
        convert: turns a batch of samples into what `batch` returns (in the training process).
        ahead: batches kept ready.
    """

    def __init__(self, make_source: Callable[..., Any], kwargs: dict, batch: int,
                 convert: Callable[[Any], Any], ahead: int = 2) -> None:
        ctx = mp.get_context("spawn")
        self.size, self._convert = batch, convert
        self._queue = ctx.Queue(maxsize=max(1, ahead))
        self._stop = ctx.Event()
        self._proc = ctx.Process(target=_produce, args=(make_source, kwargs, batch, self._queue, self._stop),
                                 name="jointfusion-prefetch", daemon=True)
        self._proc.start()

    def batch(self, n: int) -> Any:
        """The next batch; raises RuntimeError when the worker failed or died."""
        if n != self.size:
            raise ValueError(f"this prefetcher draws batches of {self.size}, not {n}")
        while True:
            try:
                kind, item = self._queue.get(timeout=_POLL_S)
                break
            except queue.Empty:
                if not self._proc.is_alive():
                    raise RuntimeError(f"the batch prefetch process exited (code {self._proc.exitcode})") from None
        if kind == "error":
            raise RuntimeError(f"the batch prefetch process failed: {item}")
        return self._convert(item)

    def close(self) -> None:
        """Stop the worker and wait for it (a few seconds at most, then it is terminated)."""
        self._stop.set()
        try:  # a worker blocked on a full queue sees the stop once there is room
            while True:
                self._queue.get_nowait()
        except (queue.Empty, OSError, ValueError):
            pass
        self._proc.join(timeout=5 * _POLL_S)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5 * _POLL_S)
        self._queue.close()

    def __enter__(self) -> "PrefetchedBatches":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
