"""Fusion strategy from a mapper config: classic, or a learned network with its weights."""

from __future__ import annotations

import logging

import torch

from jointfusion_ros.core.config import MapperConfig
from jointfusion_ros.core.fusion import Fusion, NetworkFusion
from jointfusion_ros.models.checkpoint import CheckpointError, load_fusion_net

_LOG = logging.getLogger("jointfusion")


def make_fusion(config: MapperConfig, checkpoint: str | None = None) -> Fusion | None:
    """None for classic fusion (the `Mapper` builds it); else a `NetworkFusion` around the
    shipped weights of `config.integrator.fusion`, or around `checkpoint` when given.

    Raises:
        CheckpointError: missing, corrupt or mismatched weights (one-line message).
    """
    icfg = config.integrator
    if icfg.fusion == "tsdf":
        if checkpoint:
            raise CheckpointError("a fusion checkpoint was given, but fusion is tsdf (classic); set fusion to v1|v2|v3")
        return None
    net = load_fusion_net(checkpoint or icfg.fusion, device=config.map.device, variant=icfg.fusion,
                          truncation_m=config.map.truncation_m, voxel_size_m=config.map.voxel_size_m,
                          splat_weight=icfg.splat_weight)
    # the sample window is the one the network was trained with (stored with its weights)
    precision = network_dtype(icfg.network_precision, torch.device(config.map.device))
    return NetworkFusion(net, net.config.n_samples, net.config.n_tail, precision)


def native_bfloat16(device: torch.device) -> bool:
    """Whether `device` computes bfloat16 convolutions natively (CUDA with bfloat16 support; a CPU
    with AMX or AVX512-BF16, as oneDNN reports it)."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # (a private query; older or other builds lack it)
        return False


def network_dtype(precision: str, device: torch.device) -> torch.dtype:
    """The dtype of a `network_precision` setting on `device` ("auto": bfloat16 where native)."""
    if precision == "auto":
        return torch.bfloat16 if native_bfloat16(device) else torch.float32
    if precision == "bfloat16" and not native_bfloat16(device):
        _LOG.warning("network_precision bfloat16 on %s, which does not compute it natively: the network "
                     "runs slower than in float32", device)
    return torch.bfloat16 if precision == "bfloat16" else torch.float32
