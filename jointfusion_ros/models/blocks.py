"""Building blocks of the fusion networks: dense encoder blocks and vortex pooling.

Both keep the spatial resolution (stride 1, "same" padding), so every network built from them
runs at any input size. The vortex block's global branch is broadcast back to the input size at
run time (the published block upsamples to a size fixed at construction).
"""

from __future__ import annotations

import torch
from torch import nn


def conv_bn_act(c_in: int, c_out: int, kernel: int = 3, dilation: int = 1, dropout: float = 0.0) -> nn.Sequential:
    """Conv (same padding) + BatchNorm + LeakyReLU (+ Dropout2d)."""
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, kernel, padding=dilation * (kernel // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(0.1, inplace=True),
    ]
    if dropout > 0:
        layers.append(nn.Dropout2d(dropout))
    return nn.Sequential(*layers)


class DenseBlock(nn.Module):
    """Two 3x3 conv + BN + LeakyReLU + Dropout2d layers whose output is concatenated to the input.

    Args:
        c_in: input channels.
        growth: channels added by the block (output has `c_in + growth`).
        dropout: Dropout2d probability (active in training mode only).
    """

    def __init__(self, c_in: int, growth: int, dropout: float = 0.2) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn_act(c_in, growth, dropout=dropout),
                                  conv_bn_act(growth, growth, dropout=dropout))
        self.c_out = c_in + growth

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c_in, H, W) -> (B, c_in + growth, H, W)."""
        return torch.cat([x, self.body(x)], dim=1)


class DenseEncoder(nn.Module):
    """A stack of `DenseBlock`s."""

    def __init__(self, c_in: int, n_blocks: int, growth: int, dropout: float = 0.2) -> None:
        super().__init__()
        blocks, c = [], c_in
        for _ in range(n_blocks):
            blocks.append(DenseBlock(c, growth, dropout))
            c = blocks[-1].c_out
        self.blocks = nn.Sequential(*blocks)
        self.c_out = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c_in, H, W) -> (B, c_out, H, W)."""
        return self.blocks(x)


class VortexPooling(nn.Module):
    """Vortex pooling (Xie et al. 2018): five context branches fused by a 1x1 convolution.

    Branch 0 is a 1x1 bottleneck on the input; branches 1-3 apply one, two and three cascaded 3x3
    average pools and then a 3x3 convolution dilated at rates 3, 9 and 27; branch 4 is global
    average pooling. Branches 0-3 are 1x1 -> 3x3 -> 1x1 bottlenecks.

    Args:
        c_in: input channels.
        c_out: output channels (and of each branch).
        bottleneck: channels inside each bottleneck.
        rates: the dilation rates of branches 1-3.
    """

    def __init__(self, c_in: int, c_out: int, bottleneck: int, rates: tuple[int, int, int] = (3, 9, 27)) -> None:
        super().__init__()
        self.pool = nn.AvgPool2d(3, stride=1, padding=1, count_include_pad=False)
        self.branches = nn.ModuleList()
        for rate in (1, *rates):
            self.branches.append(nn.Sequential(
                conv_bn_act(c_in, bottleneck, kernel=1),
                conv_bn_act(bottleneck, bottleneck, kernel=3, dilation=rate),
                conv_bn_act(bottleneck, c_out, kernel=1),
            ))
        self.global_branch = nn.Sequential(nn.Conv2d(c_in, c_out, 1), nn.LeakyReLU(0.1, inplace=True))
        self.fuse = conv_bn_act(5 * c_out, c_out, kernel=1)
        self.c_out = c_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c_in, H, W) -> (B, c_out, H, W), for any H, W."""
        outs = [self.branches[0](x)]
        pooled = x
        for branch in self.branches[1:]:
            pooled = self.pool(pooled)
            outs.append(branch(pooled))
        g = self.global_branch(x.mean(dim=(2, 3), keepdim=True))
        outs.append(g.expand(-1, -1, x.shape[2], x.shape[3]))
        return self.fuse(torch.cat(outs, dim=1))


class PointwiseDecoder(nn.Module):
    """1x1 prediction stages ending in `n_out` channels of logits.

    Args:
        zero_init: start the last stage at zero (a residual decoder then starts as the identity).
    """

    def __init__(self, c_in: int, hidden: tuple[int, ...], n_out: int, zero_init: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = c_in
        for h in hidden:
            layers += [nn.Conv2d(c, h, 1), nn.LeakyReLU(0.1, inplace=True)]
            c = h
        last = nn.Conv2d(c, n_out, 1)
        if zero_init:
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        layers.append(last)
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c_in, H, W) -> (B, n_out, H, W) logits."""
        return self.body(x)
