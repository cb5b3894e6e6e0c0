"""Learned depth-fusion networks v1, v2 and v3 (RoutedFusion-style fusion without routing).

Every variant maps per-pixel image channels - the depth, the T extracted TSDF values and weights
along the ray and, optionally, the semantic frame - to T new TSDF observations per ray,
`truncation * tanh(.)`. Input normalisation (`FusionNetConfig`):

- values are divided by the truncation, so they lie in [-1, 1] (unobserved = +1);
- weights are squashed to `w / (w + weight_half)` in [0, 1): they grow without bound (up to the
  map's `max_weight`), and what the network needs is "unseen / seen a few times / well
  observed", which this saturating map keeps distinct while bounding the input;
- depth is divided by `depth_scale_m` (0 = no measurement at that pixel);
- semantics: "scalar" is the published `(1 + id) / n_ids`, "embedding" a learned 4-vector per
  class, "onehot" one channel per class, "none" no semantic input.

Optional per-ray confidence (`FusionNetConfig.confidence`): one more decoder channel, `c =
2 * sigmoid(z_c)` in (0, 2), which scales the ray's splat weights (a predicted confidence instead of
the paper's weight 1, the role RoutedFusion's routing network's uncertainty plays). Its stage
starts at zero, so an untrained head gives every ray c = 1 exactly; training sees it through the
fused value `(W V + c o) / (W + c)`, so a ray whose observation would pull a good map away from the
truth learns a small c.

Output: `truncation * tanh(z)`. With `residual` (the default) the logits are added to those of the
classic projective observation, `z = atanh(clamp(-offset * voxel_size, +-truncation) / truncation)
+ decoder(x)`, and the decoder's last stage starts at zero: an untrained network is classic
fusion over the same 9-sample window, and training learns corrections to it. This departs from
the paper (which predicts the observation outright) because our training budget is hours on CPUs,
not days on GPUs; `residual=False` gives the published form.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from jointfusion_ros.core.fusion import FusionInputs
from jointfusion_ros.models.blocks import DenseEncoder, PointwiseDecoder, VortexPooling

VARIANTS = ("v1", "v2", "v3")
SEMANTIC_ENCODINGS = ("none", "scalar", "embedding", "onehot")
EMBEDDING_DIM = 4


@dataclass(frozen=True)
class FusionNetConfig:
    """Architecture and input normalisation of a fusion network.

    Attributes:
        variant: "v1", "v2" or "v3".
        n_samples: T, samples per ray (odd), one voxel apart and centred on the depth.
        n_tail: the first `n_tail` samples (camera side first) are integrated: the window the
            network was trained with (9 / 7 = 4 voxels in front of the depth, 2 behind;
            9 / 9 = 4 and 4, what `train-fusion` uses by default). The default here is the
            published 7, which files written before the window was stored were trained with.
        truncation_m: output scale and value normalisation.
        semantics: semantic input encoding (see the module docstring).
        n_ids: number of label ids including 0 = unlabeled (21 for ScanNet-20).
        weight_half: weight normalisation `w / (w + weight_half)`.
        depth_scale_m: depth normalisation.
        dropout: Dropout2d probability in the encoder blocks (off in eval mode).
        residual: add the logits to those of the classic observation (see the module docstring).
        voxel_size_m: the voxel size the residual base is computed for.
        confidence: also predict a per-ray confidence that scales the ray's splat weights (see
            the module docstring); files written before the setting have none.
    """

    variant: str = "v2"
    n_samples: int = 9
    n_tail: int = 7
    truncation_m: float = 0.1
    semantics: str = "none"
    n_ids: int = 21
    weight_half: float = 4.0
    depth_scale_m: float = 3.0
    dropout: float = 0.2
    residual: bool = True
    voxel_size_m: float = 0.01
    confidence: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.semantics not in SEMANTIC_ENCODINGS:
            raise ValueError(f"semantics must be one of {SEMANTIC_ENCODINGS}, got {self.semantics!r}")
        if self.n_samples < 1 or self.n_samples % 2 == 0:
            raise ValueError(f"n_samples must be a positive odd number, got {self.n_samples}")
        if not 1 <= self.n_tail <= self.n_samples:
            raise ValueError(f"n_tail must be in [1, n_samples], got {self.n_tail}")
        if self.truncation_m <= 0 or self.weight_half <= 0 or self.depth_scale_m <= 0 or self.voxel_size_m <= 0:
            raise ValueError("truncation_m, weight_half, depth_scale_m and voxel_size_m must be positive")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def semantic_channels(self) -> int:
        return {"none": 0, "scalar": 1, "embedding": EMBEDDING_DIM, "onehot": self.n_ids}[self.semantics]


class FusionNet(nn.Module):
    """One of the three fusion variants (see `FusionNetConfig.variant`).

    v1: a 4-block dense encoder (growth 24) and a 1x1 decoder (~80 k parameters with scalar
    semantics). v2: a 5-block dense encoder and two vortex pooling blocks (~400 k). v3: two
    encoder heads, `[depth, values, weights]` and `[semantics, values, weights]`, each a dense
    encoder and a vortex block, concatenated and fused by a third vortex block (~570 k).
    """

    def __init__(self, config: FusionNetConfig) -> None:
        super().__init__()
        self.config = config
        t, cs = config.n_samples, config.semantic_channels
        self.embedding = nn.Embedding(config.n_ids, EMBEDDING_DIM) if config.semantics == "embedding" else None
        growth, drop = 24, config.dropout
        half = t // 2
        base = (-torch.arange(-half, half + 1, dtype=torch.float32) * config.voxel_size_m / config.truncation_m)
        base_logits = torch.atanh(base.clamp(-0.999, 0.999)) if config.residual else torch.zeros(t)
        self.register_buffer("base_logits", base_logits.reshape(1, t, 1, 1), persistent=False)
        zero = config.residual
        n_conf = int(config.confidence)
        if config.variant == "v1":
            self.encoder = DenseEncoder(1 + 2 * t + cs, 4, growth, drop)
            body_out = self.encoder.c_out
            self.decoder = PointwiseDecoder(body_out, (64, 32), t + n_conf, zero)
        elif config.variant == "v2":
            self.encoder = DenseEncoder(1 + 2 * t + cs, 5, growth, drop)
            self.vortex = nn.Sequential(VortexPooling(self.encoder.c_out, 64, 48), VortexPooling(64, 64, 48))
            self.decoder = PointwiseDecoder(64, (64, 32), t + n_conf, zero)
        else:
            self.encoder = DenseEncoder(1 + 2 * t, 4, growth, drop)  # depth head
            self.sem_encoder = DenseEncoder(cs + 2 * t, 4, growth, drop)
            self.vortex_depth = VortexPooling(self.encoder.c_out, 64, 48)
            self.vortex_sem = VortexPooling(self.sem_encoder.c_out, 64, 48)
            self.vortex_joint = VortexPooling(128, 64, 48)
            self.decoder = PointwiseDecoder(64, (64, 32), t + n_conf, zero)
        if config.confidence:  # the confidence stage starts at zero: c = 1 for every ray
            last = self.decoder.body[-1]
            with torch.no_grad():
                last.weight[t:].zero_()
                last.bias[t:].zero_()

    # ------------------------------------------------------------------ inputs
    def encode(self, depth_m: torch.Tensor, values: torch.Tensor, weights: torch.Tensor,
               labels: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Normalised input channels.

        Args:
            depth_m: (B, H, W) depth, 0 = invalid.
            values: (B, T, H, W) extracted TSDF values, metres.
            weights: (B, T, H, W) extracted weights.
            labels: (B, H, W) int64 ids, or None (treated as 0 = unlabeled).

        Returns:
            depth (B, 1, H, W), map channels (B, 2T, H, W), semantics (B, Cs, H, W) or None.
        """
        cfg = self.config
        b, t, h, w = values.shape
        if t != cfg.n_samples or depth_m.shape != (b, h, w) or weights.shape != values.shape:
            raise ValueError(f"fusion inputs: depth {tuple(depth_m.shape)}, values {tuple(values.shape)}, weights "
                             f"{tuple(weights.shape)} do not match (B, H, W) / (B, {cfg.n_samples}, H, W)")
        valid = (depth_m > 0).unsqueeze(1)
        d = (depth_m / cfg.depth_scale_m).unsqueeze(1)
        m = torch.cat([values / cfg.truncation_m, weights / (weights + cfg.weight_half)], dim=1)
        if cfg.semantics == "none":
            return d, m, None
        ids = torch.zeros((b, h, w), dtype=torch.int64, device=depth_m.device) if labels is None else labels
        ids = ids.clamp(0, cfg.n_ids - 1)
        if cfg.semantics == "scalar":
            s = ((1 + ids).to(d.dtype) / cfg.n_ids).unsqueeze(1)
        elif cfg.semantics == "onehot":
            s = nn.functional.one_hot(ids, cfg.n_ids).permute(0, 3, 1, 2).to(d.dtype)
        else:
            assert self.embedding is not None
            s = self.embedding(ids).permute(0, 3, 1, 2)
        return d, m, s * valid

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        """The input in the memory layout of the weights (channels last after
        `.to(memory_format=torch.channels_last)`, oneDNN's fast layout on the CPU)."""
        w = self.encoder.blocks[0].body[0][0].weight
        if not w.is_contiguous() and w.is_contiguous(memory_format=torch.channels_last):
            return x.contiguous(memory_format=torch.channels_last)
        return x

    def forward_channels_confidence(self, depth: torch.Tensor, maps: torch.Tensor, sem: torch.Tensor | None
                                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Normalised channels (from `encode`) -> (B, T, H, W) observations in metres and (B, H, W) per-ray
        confidences in (0, 2) (None without `FusionNetConfig.confidence`)."""
        v = self.config.variant
        if v == "v3":
            s_in = maps if sem is None else torch.cat([sem, maps], dim=1)
            fd = self.vortex_depth(self.encoder(self._layout(torch.cat([depth, maps], dim=1))))
            fs = self.vortex_sem(self.sem_encoder(self._layout(s_in)))
            logits = self.decoder(self.vortex_joint(torch.cat([fd, fs], dim=1)))
        else:
            x = self._layout(torch.cat([depth, maps] + ([] if sem is None else [sem]), dim=1))
            feats = self.encoder(x)
            if v == "v2":
                feats = self.vortex(feats)
            logits = self.decoder(feats)
        t = self.config.n_samples
        obs = self.config.truncation_m * torch.tanh(self.base_logits + logits[:, :t])
        return obs, (2.0 * torch.sigmoid(logits[:, t]) if self.config.confidence else None)

    def forward_batch(self, depth_m: torch.Tensor, values: torch.Tensor, weights: torch.Tensor,
                      labels: torch.Tensor | None = None) -> torch.Tensor:
        """Batched forward: (B, H, W), (B, T, H, W) x2, (B, H, W) -> (B, T, H, W) metres."""
        return self.forward_batch_confidence(depth_m, values, weights, labels)[0]

    def forward_batch_confidence(self, depth_m: torch.Tensor, values: torch.Tensor, weights: torch.Tensor,
                                 labels: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`forward_batch` and the (B, H, W) per-ray confidences (None without a confidence head)."""
        return self.forward_channels_confidence(*self.encode(depth_m, values, weights, labels))

    def forward(self, inputs: FusionInputs) -> torch.Tensor:
        """One frame's `FusionInputs` -> (H, W, T) observations in metres."""
        return self.forward_confidence(inputs)[0]

    def forward_confidence(self, inputs: FusionInputs) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One frame's `FusionInputs` -> (H, W, T) observations in metres and (H, W) per-ray
        confidences (None without `FusionNetConfig.confidence`)."""
        labels = None if inputs.labels is None else inputs.labels[None].to(torch.int64)
        out, conf = self.forward_batch_confidence(inputs.depth_m[None], inputs.values.permute(2, 0, 1)[None],
                                                  inputs.weights.permute(2, 0, 1)[None], labels)
        return out[0].permute(1, 2, 0), (None if conf is None else conf[0])


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
