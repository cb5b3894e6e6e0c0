"""The dispatcher's two stages (label, then integrate), which the node runs on two threads: what
each does with a frame, and how each counts a lost one (no ROS needed)."""

import numpy as np
import pytest

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig
from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.data.analytic import demo_room, orbit_poses, pinhole
from jointfusion_ros.pipeline import MappingPipeline
from jointfusion_ros.resources import load_label_map
from jointfusion_ros.ros.dispatch import FrameDispatcher
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter


class _Segmenter:
    """Labels every pixel 5 (class "table"), or fails on the stamps it is told to."""

    def __init__(self, fail_at: set[int]) -> None:
        self.fail_at = fail_at
        self.seen: list[int] = []

    def label_frame(self, frame):  # noqa: ANN001, ANN201
        import dataclasses

        import torch

        self.seen.append(frame.stamp_ns)
        if frame.stamp_ns in self.fail_at:
            raise RuntimeError("out of memory")
        labels = torch.full(frame.depth_m.shape, 5, dtype=torch.int64)
        return dataclasses.replace(frame, labels=labels, confidence=torch.ones(frame.depth_m.shape))

    def reset(self) -> None:
        pass


def _dispatcher(fail_at: set[int]) -> tuple[FrameDispatcher, _Segmenter]:
    config = MapperConfig(map=MapConfig(voxel_size_m=0.04, truncation_m=0.16),
                          integrator=IntegratorConfig(fusion="tsdf"))
    seg = _Segmenter(fail_at)
    pipeline = MappingPipeline(Mapper(config, load_label_map()), seg)
    sync = FrameSynchronizer(10_000_000, 1_000_000_000, 8)
    return FrameDispatcher(pipeline, sync, PoseJumpFilter(1.0)), seg


def _frames(n: int) -> list[FrameArrays]:
    room = demo_room()
    K = pinhole(64, 48, 90.0)
    out = []
    for i, T in enumerate(orbit_poses(n, np.array([0.0, 0.0]), 1.0, 1.5, 0.6)):
        depth, _ = room.render(K, T, 48, 64)
        out.append(FrameArrays(i * 100_000_000, depth.astype(np.float32), K, T))
    return out


def test_the_label_stage_labels_and_the_integrate_stage_fuses_in_the_order_given():
    dispatch, seg = _dispatcher(set())
    frames = _frames(3)
    labelled = [dispatch.label(s) for s in frames]
    assert seg.seen == [s.stamp_ns for s in frames] and dispatch.integrated == 0  # labelling integrates nothing
    assert all(int(f.labels.min()) == 5 for f in labelled)
    for f in labelled:
        result = dispatch.integrate_labelled(f)
        assert result is not None and result.n_valid_rays > 0
    assert dispatch.integrated == 3 and not dispatch.drops
    mesh = dispatch.pipeline.mapper.extract_mesh()
    assert len(mesh.faces) > 0 and set(np.unique(mesh.labels)) == {5}  # the segmenter's labels reached the map


def test_a_failing_segmenter_costs_one_counted_frame_and_not_the_map():
    frames = _frames(3)
    dispatch, _ = _dispatcher({frames[1].stamp_ns})
    results = [dispatch.integrate(s) for s in frames]
    assert results[0] is not None and results[1] is None and results[2] is not None
    assert dispatch.drops == {"integration_error": 1} and dispatch.integrated == 2
    strict, _ = _dispatcher({frames[0].stamp_ns})
    with pytest.raises(RuntimeError, match="out of memory"):  # replay: a failure is a bug to see
        strict.integrate(frames[0], catch_all=False)


def test_a_frame_without_valid_depth_is_dropped_before_the_segmenter_sees_it():
    dispatch, seg = _dispatcher(set())
    s = _frames(1)[0]
    empty = FrameArrays(s.stamp_ns, np.full_like(s.depth_m, np.nan), s.K, s.T_W_C)
    assert dispatch.label(empty) is None and seg.seen == []
    assert dispatch.drops == {"empty_depth": 1}
