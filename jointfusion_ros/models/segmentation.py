"""AdapNet++-style RGB-D segmentation network (Valada et al. 2019), in two sizes from one definition.

- Encoders (one for RGB, one for depth): residual networks whose later stages use multiscale
  residual units (the 3x3 convolution of a bottleneck split into two parallel 3x3 convolutions at
  two dilations, concatenated).
- eASPP on each encoder output: a 1x1 branch, three branches at rates 3, 6, 12, each a 1x1 -> two
  3x3 dilated -> 1x1 bottleneck, and image pooling (broadcast back at run time: any input size).
- SSMA fusion of the two modalities at the eASPP output and at the two skip connections: the
  concatenated features pass a bottleneck ending in a sigmoid gate that re-weights them, then a
  1x1 convolution.
- Decoder: two x2 upsampling stages, each refined with the fused skip features, a final
  upsampling to the input size, and auxiliary heads after both stages (for the auxiliary losses).

Sizes: `SegNetConfig.size="full"` is the ResNet-50 layout (bottleneck stages of 3, 4, 6, 3 units,
256-2048 channels, eASPP at 256 channels) for a GPU; "light" keeps the structure with 1, 1, 2, 1
units and 32-160 channels for a laptop CPU. No dropout anywhere, so inference is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from jointfusion_ros.models.hha import DEPTH_INPUTS

SIZES = ("light", "full")
MODALITIES = ("rgbd", "rgb", "depth")


@dataclass(frozen=True)
class SegNetConfig:
    """Architecture of the segmentation network.

    Attributes:
        size: "light" or "full".
        modality: "rgbd" (both encoders, SSMA fusion) or a unimodal "rgb" / "depth" model (the
            first training stage; its encoder and eASPP initialise the fused model).
        n_classes: output classes including 0 = unlabeled (21 for ScanNet-20).
        depth_scale_m: depth input normalisation.
        depth_input: what the depth encoder sees: "depth" (metres, one channel) or "hha" (depth,
            height above the floor and the normal's up-cosine, three channels from
            `jointfusion_ros.models.hha.hha_from_depth`, already normalised).
    """

    size: str = "light"
    modality: str = "rgbd"
    n_classes: int = 21
    depth_scale_m: float = 3.0
    depth_input: str = "depth"

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ValueError(f"size must be one of {SIZES}, got {self.size!r}")
        if self.modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.n_classes < 2:
            raise ValueError("n_classes must be at least 2")
        if self.depth_input not in DEPTH_INPUTS:
            raise ValueError(f"depth_input must be one of {DEPTH_INPUTS}, got {self.depth_input!r}")

    @property
    def depth_channels(self) -> int:
        return 3 if self.depth_input == "hha" else 1

    @property
    def layout(self) -> tuple[tuple[int, ...], tuple[int, ...], int, int]:
        """(units per stage, stage widths, stem width, eASPP width)."""
        if self.size == "full":
            return (3, 4, 6, 3), (256, 512, 1024, 2048), 64, 256
        return (1, 1, 2, 1), (32, 64, 96, 160), 16, 64


def _cbr(c_in: int, c_out: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, dilation * (k // 2), dilation, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class ResidualUnit(nn.Module):
    """Bottleneck residual unit; `multiscale` splits the 3x3 into two dilations (1 and `dilation`)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, multiscale: bool = False, dilation: int = 2) -> None:
        super().__init__()
        mid = max(8, c_out // 4)
        self.reduce = _cbr(c_in, mid, 1)
        if multiscale:
            self.spatial = nn.ModuleList([_cbr(mid, mid // 2, 3, stride, 1), _cbr(mid, mid - mid // 2, 3, stride,
                                                                                   dilation)])
        else:
            self.spatial = nn.ModuleList([_cbr(mid, mid, 3, stride)])
        self.expand = nn.Sequential(nn.Conv2d(mid, c_out, 1, bias=False), nn.BatchNorm2d(c_out))
        self.skip = None if stride == 1 and c_in == c_out else nn.Sequential(
            nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.reduce(x)
        y = torch.cat([s(y) for s in self.spatial], dim=1)
        y = self.expand(y)
        return F.relu(y + (x if self.skip is None else self.skip(x)), inplace=True)


class Encoder(nn.Module):
    """Stem (stride 4) and four residual stages (strides 1, 2, 2, 1 -> output stride 16); the
    last two stages use multiscale units. Returns the stride-4 and stride-8 skips and the output."""

    def __init__(self, c_in: int, units: tuple[int, ...], widths: tuple[int, ...], stem: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(_cbr(c_in, stem, 3, 2), _cbr(stem, stem, 3, 1), nn.MaxPool2d(3, 2, 1))
        stages, c = [], stem
        for i, (n, w) in enumerate(zip(units, widths)):
            stride = (1, 2, 2, 1)[i]
            multiscale = i >= 2
            blocks = [ResidualUnit(c, w, stride, multiscale, dilation=2 if i == 2 else 4)]
            blocks += [ResidualUnit(w, w, 1, multiscale, dilation=2 if i == 2 else 4) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            c = w
        self.stages = nn.ModuleList(stages)
        self.widths = widths

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        s4 = self.stages[0](x)
        s8 = self.stages[1](s4)
        return s4, s8, self.stages[3](self.stages[2](s8))


class EASPP(nn.Module):
    """Efficient atrous spatial pyramid pooling."""

    def __init__(self, c_in: int, c_out: int, rates: tuple[int, int, int] = (3, 6, 12)) -> None:
        super().__init__()
        mid = max(8, c_out // 4)
        self.one = _cbr(c_in, c_out, 1)
        self.branches = nn.ModuleList([
            nn.Sequential(_cbr(c_in, mid, 1), _cbr(mid, mid, 3, 1, r), _cbr(mid, mid, 3, 1, r), _cbr(mid, c_out, 1))
            for r in rates
        ])
        self.pool = nn.Sequential(nn.Conv2d(c_in, c_out, 1), nn.ReLU(inplace=True))
        self.fuse = _cbr(5 * c_out, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = [self.one(x)] + [b(x) for b in self.branches]
        outs.append(self.pool(x.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, x.shape[2], x.shape[3]))
        return self.fuse(torch.cat(outs, dim=1))


class SSMA(nn.Module):
    """Self-supervised model adaptation: a learned sigmoid gate over the concatenated modalities."""

    def __init__(self, c: int, c_out: int, reduction: int = 4) -> None:
        super().__init__()
        mid = max(8, 2 * c // reduction)
        self.gate = nn.Sequential(_cbr(2 * c, mid, 3), nn.Conv2d(mid, 2 * c, 3, padding=1), nn.Sigmoid())
        self.out = nn.Sequential(nn.Conv2d(2 * c, c_out, 1, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        x = torch.cat([a, b], dim=1)
        return self.out(x * self.gate(x))


class SegNet(nn.Module):
    """The RGB-D segmentation network (see the module docstring)."""

    def __init__(self, config: SegNetConfig) -> None:
        super().__init__()
        self.config = config
        units, widths, stem, e = config.layout
        skip = max(8, e // 4)
        # every module exists in every modality (unused ones stay at their initialisation), so
        # unimodal checkpoints load into the fused model by name
        self.rgb_encoder = Encoder(3, units, widths, stem)
        self.depth_encoder = Encoder(config.depth_channels, units, widths, stem)
        self.rgb_aspp, self.depth_aspp = EASPP(widths[-1], e), EASPP(widths[-1], e)
        self.skip_reduce = nn.ModuleList([_cbr(widths[1], skip, 1), _cbr(widths[1], skip, 1),
                                          _cbr(widths[0], skip, 1), _cbr(widths[0], skip, 1)])
        self.fuse_top = SSMA(e, e)
        self.fuse_s8 = SSMA(skip, skip)
        self.fuse_s4 = SSMA(skip, skip)
        self.up1 = nn.ConvTranspose2d(e, e, 4, 2, 1, bias=False)
        self.refine1 = nn.Sequential(_cbr(e + skip, e, 3), _cbr(e, e, 3))
        self.up2 = nn.ConvTranspose2d(e, e, 4, 2, 1, bias=False)
        self.refine2 = nn.Sequential(_cbr(e + skip, e, 3), _cbr(e, e, 3))
        n = config.n_classes
        self.head = nn.Conv2d(e, n, 1)
        self.aux1 = nn.Conv2d(e, n, 1)  # after the first upsampling stage (stride 8)
        self.aux2 = nn.Conv2d(e, n, 1)  # after the second (stride 4)

    def forward(self, rgb: torch.Tensor, depth_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Logits at full, 1/8 and 1/4 resolution.

        Args:
            rgb: (B, 3, H, W) float in [0, 1].
            depth_m: (B, 1, H, W) metres, 0 = invalid; with `depth_input` "hha" the (B, 3, H, W)
                encoding of `hha_from_depth`.

        Returns:
            main (B, C, H, W), aux1 (B, C, ~H/8, ~W/8), aux2 (B, C, ~H/4, ~W/4) logits.
        """
        c = self.config.depth_channels
        if rgb.ndim != 4 or rgb.shape[1] != 3 or depth_m.shape != (rgb.shape[0], c, *rgb.shape[2:]):
            raise ValueError(f"rgb must be (B, 3, H, W) and depth (B, {c}, H, W); got {tuple(rgb.shape)}, "
                             f"{tuple(depth_m.shape)}")
        h, w = rgb.shape[2:]
        mod = self.config.modality
        if mod != "depth":
            r4, r8, r = self.rgb_encoder(rgb * 2 - 1)
        if mod != "rgb":
            d4, d8, d = self.depth_encoder(depth_m if c == 3 else depth_m / self.config.depth_scale_m)
        if mod == "rgbd":
            x = self.fuse_top(self.rgb_aspp(r), self.depth_aspp(d))
            s8 = self.fuse_s8(self.skip_reduce[0](r8), self.skip_reduce[1](d8))
            s4 = self.fuse_s4(self.skip_reduce[2](r4), self.skip_reduce[3](d4))
        elif mod == "rgb":
            x, s8, s4 = self.rgb_aspp(r), self.skip_reduce[0](r8), self.skip_reduce[2](r4)
        else:
            x, s8, s4 = self.depth_aspp(d), self.skip_reduce[1](d8), self.skip_reduce[3](d4)
        x = self.up1(x)
        x = self.refine1(torch.cat([_fit(x, s8), s8], dim=1))
        aux1 = self.aux1(x)
        x = self.up2(x)
        x = self.refine2(torch.cat([_fit(x, s4), s4], dim=1))
        aux2 = self.aux2(x)
        main = F.interpolate(self.head(x), size=(h, w), mode="bilinear", align_corners=False)
        return main, aux1, aux2

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, depth_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pixel label (B, H, W) int64 and confidence (B, H, W) float (softmax maximum)."""
        prob = torch.softmax(self.forward(rgb, depth_m)[0], dim=1)
        conf, label = prob.max(dim=1)
        return label, conf


def encoder_state(net: SegNet, modality: str) -> dict[str, torch.Tensor]:
    """The encoder, eASPP and skip-reduction weights of one modality (stage-1 -> stage-2 transfer)."""
    prefix = {"rgb": ("rgb_encoder.", "rgb_aspp.", "skip_reduce.0.", "skip_reduce.2."),
              "depth": ("depth_encoder.", "depth_aspp.", "skip_reduce.1.", "skip_reduce.3.")}[modality]
    return {k: v for k, v in net.state_dict().items() if k.startswith(prefix)}


def transfer_weights(source: dict[str, torch.Tensor], net: SegNet) -> None:
    """Load a state dict into `net`, widening first-layer inputs: a depth-only encoder's first
    convolution (1 input channel) starts a gravity-aware one (3) with the extra channels at zero,
    so the widened net computes exactly what the source did until training moves those weights.

    Raises:
        ValueError: a key is missing or a shape differs in any other way.
    """
    dst = net.state_dict()
    out = {}
    for key, value in dst.items():
        if key not in source:
            raise ValueError(f"the source weights have no {key}")
        src = source[key]
        if src.shape == value.shape:
            out[key] = src
        elif src.ndim == 4 and src.shape[1] < value.shape[1] and src.shape[0] == value.shape[0] \
                and src.shape[2:] == value.shape[2:]:
            widened = torch.zeros_like(value)
            widened[:, :src.shape[1]] = src
            out[key] = widened
        else:
            raise ValueError(f"{key}: shape {tuple(src.shape)} cannot start {tuple(value.shape)}")
    net.load_state_dict(out)


def _fit(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Resize x to ref's spatial size (odd input sizes make strided sizes round differently)."""
    return x if x.shape[2:] == ref.shape[2:] else F.interpolate(x, size=ref.shape[2:], mode="bilinear",
                                                                align_corners=False)


def bootstrapped_cross_entropy(logits: torch.Tensor, target: torch.Tensor, k: int = 4096, threshold: float = 0.5,
                               ignore_index: int = 0, class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Bootstrapped cross-entropy, per image: sort the pixel losses; if the k-th largest is at
    least `threshold`, average all losses above `threshold`, else average the k largest.

    Args:
        logits: (B, C, H, W); target: (B, H', W') int64 (resized to the logits by nearest).
        class_weights: (C,) per-class factors of the pixel losses (rare classes up), or None.
    """
    if target.shape[1:] != logits.shape[2:]:
        target = F.interpolate(target[:, None].float(), size=logits.shape[2:], mode="nearest")[:, 0].long()
    losses = F.cross_entropy(logits, target, ignore_index=ignore_index, reduction="none")  # (B, H, W)
    if class_weights is not None:
        losses = losses * class_weights.to(losses)[target]
    out = []
    for b in range(losses.shape[0]):
        pix = losses[b][target[b] != ignore_index]
        if pix.numel() == 0:
            out.append(losses[b].sum() * 0.0)
            continue
        top, _ = torch.sort(pix, descending=True)
        kk = min(k, top.numel())
        if top[kk - 1] >= threshold:
            out.append(top[top >= threshold].mean())
        else:
            out.append(top[:kk].mean())
    return torch.stack(out).mean()


def segmentation_loss(outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], target: torch.Tensor,
                      k: int = 4096, threshold: float = 0.5, class_weights: torch.Tensor | None = None
                      ) -> torch.Tensor:
    """`L_main + 0.6 L_aux1 + 0.5 L_aux2`, each bootstrapped cross-entropy (class 0 ignored)."""
    main, aux1, aux2 = outputs
    w = class_weights
    return (bootstrapped_cross_entropy(main, target, k, threshold, class_weights=w)
            + 0.6 * bootstrapped_cross_entropy(aux1, target, k, threshold, class_weights=w)
            + 0.5 * bootstrapped_cross_entropy(aux2, target, k, threshold, class_weights=w))
