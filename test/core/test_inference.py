"""Inference copies: batch norms folded into their convolutions, channels-last weights."""

from __future__ import annotations

import torch
from torch import nn

from jointfusion_ros.core.inference import InferenceCopy, fold_batch_norms


def _net() -> nn.Module:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.LeakyReLU(0.1),
                        nn.Sequential(nn.Conv2d(8, 4, 1), nn.BatchNorm2d(4)), nn.BatchNorm2d(4))
    with torch.no_grad():  # running statistics and affine terms far from the identity
        for bn in (m for m in net.modules() if isinstance(m, nn.BatchNorm2d)):
            bn.running_mean.uniform_(-1, 1)
            bn.running_var.uniform_(0.5, 2)
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.uniform_(-0.5, 0.5)
    return net.eval()


def test_folding_keeps_the_outputs_and_replaces_each_batch_norm_after_a_convolution():
    net, x = _net(), torch.randn(2, 3, 16, 12)
    with torch.no_grad():
        ref = net(x)
        assert fold_batch_norms(net) == 2
        out = net(x)
    assert isinstance(net[1], nn.Identity) and isinstance(net[3][1], nn.Identity)
    assert isinstance(net[4], nn.BatchNorm2d)  # after an activation's block, not a convolution: kept
    assert net[0].bias is not None  # the folded shift
    assert torch.allclose(out, ref, atol=1e-5) and not torch.equal(out, torch.zeros_like(out))


def test_a_net_in_training_mode_is_not_folded():
    net = _net().train()
    assert fold_batch_norms(net) == 0
    assert isinstance(net[1], nn.BatchNorm2d)


def test_the_copy_follows_the_net_and_leaves_it_alone():
    net, x = _net(), torch.randn(1, 3, 10, 10)
    fast = InferenceCopy(net)
    with torch.no_grad():
        assert torch.allclose(fast.get()(x), net(x), atol=1e-5)
        assert fast.get() is fast.get()  # made once while the net is unchanged
        assert isinstance(net[1], nn.BatchNorm2d)  # the original keeps its batch norms
        assert fast.get()[0].weight.is_contiguous(memory_format=torch.channels_last)
        net[0].weight.mul_(2.0)  # an optimizer step: the copy is made again
        assert torch.allclose(fast.get()(x), net(x), atol=1e-5)
        net[1].running_mean.add_(0.3)  # a buffer changed in place
        assert torch.allclose(fast.get()(x), net(x), atol=1e-5)
    net.train()  # training mode: a copy that uses the batch's statistics, unfolded
    assert isinstance(fast.get()[1], nn.BatchNorm2d) and fast.get().training
