"""Inference copies of a network: batch norms folded into their convolutions, channels-last weights.

A network in eval mode runs every `BatchNorm2d` as one more pass over its activations (a scale and
a shift per channel), which the convolution before it can absorb: `W' = W * g / s`, `b' = (b - m)
* g / s + beta` (torch's `fuse_conv_bn_eval`). The fusion nets and the segmenter keep their
convolutions and batch norms next to each other in `nn.Sequential`s, so folding them there is
enough. Channels-last weights make oneDNN pick its fast layout on the CPU. Measured at 320x240
on this project's 2-core CPU, the two forms alternating in one process: the light segmenter's
network (an image and its mirror) 82.6-88.4 ms plain (as it ran before), 50.5-61.1 ms folded and
channels-last (1.40-1.42x), and `Segmenter.segment` at its working size 1.07-1.17x; v1's forward
1.02-1.04x over channels-last alone, which it already had. Outputs differ from the unfolded net's
by float32 rounding (3e-8 m for v1, 3e-5 in the segmenter's logits).

The copy is made again whenever the original's tensors change in place (an optimizer step bumps
their version counters) or its training mode changes, so it never runs stale weights; in
training mode nothing is folded (batch norms then use the batch's statistics).
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batch_norms(net: nn.Module) -> int:
    """In place, in eval mode: every `BatchNorm2d` that directly follows a `Conv2d` in an
    `nn.Sequential` is folded into it and replaced by `nn.Identity` (indices stay as they were);
    the number folded. A net in training mode is left alone (0)."""
    if net.training:
        return 0
    folded = 0
    for module in net.modules():
        if not isinstance(module, nn.Sequential):
            continue
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats
                    and bn.running_mean is not None and conv.out_channels == bn.num_features):
                module[i] = fuse_conv_bn_eval(conv, bn)
                module[i + 1] = nn.Identity()
                folded += 1
    return folded


class InferenceCopy:
    """The inference copy of `net` (`fold_batch_norms`, then channels-last), kept in step with it.

    Args:
        net: the network; it is never modified.
    """

    def __init__(self, net: nn.Module) -> None:
        self.net = net
        self._copy: nn.Module | None = None
        self._key: tuple = ()

    def _state_key(self) -> tuple:
        return (self.net.training, *(t._version for t in (*self.net.parameters(), *self.net.buffers())))

    def for_device(self, cuda: bool) -> nn.Module:
        """The net to run: the copy (`get`) on CUDA or where oneDNN is on; the plain net with
        oneDNN off on the CPU (`reproducible()`), whose native kernels give the reference bits."""
        return self.get() if cuda or torch.backends.mkldnn.enabled else self.net

    def get(self) -> nn.Module:
        """The copy, made again where the net changed since the last call."""
        key = self._state_key()
        if self._copy is None or key != self._key:
            with torch.no_grad():
                fast = copy.deepcopy(self.net)
                fold_batch_norms(fast)
            self._copy = fast.to(memory_format=torch.channels_last)
            self._key = key
        return self._copy
