"""Fusion strategy from a mapper config: classic, or a learned network with its weights."""

from __future__ import annotations

from jointfusion_ros.core.config import MapperConfig
from jointfusion_ros.core.fusion import Fusion, NetworkFusion
from jointfusion_ros.models.checkpoint import CheckpointError, load_fusion_net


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
                          truncation_m=config.map.truncation_m, voxel_size_m=config.map.voxel_size_m)
    # the sample window is the one the network was trained with (stored with its weights)
    return NetworkFusion(net, net.config.n_samples, net.config.n_tail)
