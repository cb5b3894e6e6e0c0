"""One construction of the mapping pipeline (label map, fusion network, segmenter, mapper) for
the node, `jointfusion replay` / `demo` and the benchmarks, so that they cannot drift apart."""

from __future__ import annotations

import logging
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

from jointfusion_ros.core.config import MapperConfig
from jointfusion_ros.core.frame import Frame, IntegrationResult
from jointfusion_ros.core.kernel_runtime import KernelError
from jointfusion_ros.core.labels import LabelMap
from jointfusion_ros.core.mapper import Mapper, MapFileError
from jointfusion_ros.models.checkpoint import CheckpointError
from jointfusion_ros.models.factory import make_fusion
from jointfusion_ros.resources import load_label_map

_LOG = logging.getLogger("jointfusion")
SEMANTICS = ("none", "topic", "net")


class PipelineError(RuntimeError):
    """The pipeline cannot be built (one-line reason: weights, kernels, map file, settings)."""


@dataclass
class MappingPipeline:
    """The mapper and, with semantics net, the segmenter that labels frames before integration."""

    mapper: Mapper
    segmenter: object | None = None  # jointfusion_ros.models.segmenter.Segmenter
    last_lock_wait_ms: float = 0.0  # the last `integrate` call's wait for the lock

    def label(self, frame: Frame) -> Frame:
        """The frame with the segmenter's labels (unchanged without a segmenter)."""
        return frame if self.segmenter is None else self.segmenter.label_frame(frame)

    def reset_segmenter(self) -> None:
        """Forget what the segmenter tracks across frames (the floor's height), for a new map."""
        if self.segmenter is not None:
            self.segmenter.reset()

    def integrate(self, frame: Frame, lock: AbstractContextManager | None = None) -> IntegrationResult:
        """Integrate a frame labelled already (`label`) inside `lock`; the node labels the next
        frame on another thread meanwhile.

        Raises:
            MapRangeError: the camera is outside the map's coordinate range.
        """
        t0 = time.perf_counter()
        with lock if lock is not None else nullcontext():
            self.last_lock_wait_ms = (time.perf_counter() - t0) * 1000.0
            return self.mapper.integrate(frame)


def build_segmenter(seg_checkpoint: str | None = None, device: str = "cpu", flip: bool = True,
                    scales: tuple[float, ...] = (1.0,)) -> object:
    """The segmenter of `semantics: net` (shipped light weights unless `seg_checkpoint`), at the
    focal-length `scales` (`Segmenter`).

    Raises:
        CheckpointError: missing or bad weights.
    """
    from jointfusion_ros.models.segmenter import Segmenter

    return Segmenter(source=seg_checkpoint or "light", device=device, flip=flip, scales=scales)


def build_pipeline(config: MapperConfig, label_map: str | LabelMap = "scannet20", checkpoint: str | None = None,
                   semantics: str = "none", seg_checkpoint: str | None = None, seg_flip: bool = True,
                   load_map_path: str | None = None, warm_up: bool = False,
                   seg_scales: tuple[float, ...] = (1.0,)) -> MappingPipeline:
    """Build the mapper (with the fusion network `config` names, or `checkpoint`) and, for
    `semantics="net"`, the segmenter (shipped light weights unless `seg_checkpoint`).

    Args:
        label_map: label map, or its name (`config/labels/NAME.yaml`) or path.
        seg_scales: the segmenter's focal-length multiples (`Segmenter`).
        load_map_path: a `map.npz` to continue from.
        warm_up: load or compile the map kernels now rather than on the first frame.

    Raises:
        PipelineError: missing or bad weights, kernels, label map or map file (one line).
    """
    if semantics not in SEMANTICS:
        raise PipelineError(f"semantics must be one of {', '.join(SEMANTICS)}, got {semantics!r}")
    try:
        labels = load_label_map(label_map) if isinstance(label_map, str) else label_map
        mapper = Mapper(config, labels, fusion=make_fusion(config, checkpoint or None))
        if warm_up:
            mapper.integrator.warm_up()
        segmenter = (build_segmenter(seg_checkpoint, config.map.device, seg_flip, seg_scales)
                     if semantics == "net" else None)
        if mapper.fusion_semantics and semantics == "none":
            _LOG.warning("fusion %s takes a semantic input, but semantics is none: it sees every pixel as unlabeled",
                         config.integrator.fusion)
        if load_map_path:
            mapper.load(load_map_path)
            _LOG.info("continuing from %s (%d blocks)", load_map_path, mapper.map.n_blocks)
    except (MapFileError, CheckpointError, KernelError, FileNotFoundError, ValueError) as exc:
        raise PipelineError(str(exc)) from None
    return MappingPipeline(mapper, segmenter)


__all__ = ["MappingPipeline", "PipelineError", "build_pipeline", "build_segmenter"]
