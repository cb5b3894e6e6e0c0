"""AdapNet++-style segmentation network: shapes at any size, both sizes, the bootstrapped loss."""

import math

import pytest
import torch

from jointfusion_ros.models.fusion_nets import count_parameters
from jointfusion_ros.models.segmentation import SegNet, SegNetConfig, bootstrapped_cross_entropy, segmentation_loss


@pytest.mark.parametrize("hw", [(64, 64), (45, 61)])
def test_light_net_runs_at_any_size_and_predicts_labels_with_confidence(hw):
    torch.manual_seed(0)
    net = SegNet(SegNetConfig(size="light")).eval()
    rgb, depth = torch.rand(2, 3, *hw), torch.rand(2, 1, *hw) * 3
    main, aux1, aux2 = net(rgb, depth)
    assert main.shape == (2, 21, *hw)
    assert aux1.shape[2] < aux2.shape[2] < hw[0]  # two coarser scales
    label, conf = net.predict(rgb, depth)
    assert label.shape == (2, *hw) and label.dtype == torch.int64
    assert ((conf > 1 / 21 - 1e-6) & (conf <= 1)).all()
    assert torch.equal(net.predict(rgb, depth)[0], label)  # no dropout: deterministic
    with pytest.raises(ValueError, match="rgb must be"):
        net(rgb[:, :2], depth)


def test_full_size_is_resnet50_scale():
    full, light = SegNet(SegNetConfig(size="full")), SegNet(SegNetConfig(size="light"))
    assert 40e6 < count_parameters(full) < 80e6  # two ResNet-50-sized encoders
    assert count_parameters(light) < 2e6


def test_bootstrapped_cross_entropy_follows_the_rule():
    # one image, 4 valid pixels with losses log(2)~0.69 (uniform over 2 classes) and ~0 (confident)
    logits = torch.zeros(1, 3, 1, 5)
    logits[0, 1, 0, 2:4] = 50.0  # pixels 2, 3: confident and right
    target = torch.tensor([[[1, 2, 1, 1, 0]]])  # pixel 4 ignored (class 0)
    logits[0, 0, 0, :2] = -50.0  # pixels 0, 1: uniform between classes 1 and 2
    per_pixel = [math.log(2), math.log(2), 0.0, 0.0]
    # k = 2: the 2nd largest (0.69) >= 0.5 -> mean of all losses above 0.5
    assert float(bootstrapped_cross_entropy(logits, target, k=2)) == pytest.approx(math.log(2), rel=1e-4)
    # k = 3: the 3rd largest (0) < 0.5 -> mean of the 3 largest
    assert float(bootstrapped_cross_entropy(logits, target, k=3)) == pytest.approx(sum(per_pixel[:3]) / 3, rel=1e-4)
    # the total loss weights the auxiliary terms 0.6 and 0.5
    total = segmentation_loss((logits, logits, logits), target, k=3)
    assert float(total) == pytest.approx(2.1 * sum(per_pixel[:3]) / 3, rel=1e-4)
