"""`bench integrate`'s interleaving of the modes and its frame-by-frame speed ratio."""

from __future__ import annotations

import pytest

from jointfusion_ros.evaluation import integrate_bench as ib
from jointfusion_ros.evaluation.integrate_bench import interleave, paired_speed


class _Recorder:
    def __init__(self, name: str, log: list) -> None:
        self.name, self.log = name, log

    def step(self, frame: int) -> None:
        self.log.append((frame, self.name))


def test_every_runner_takes_each_frame_before_the_next_and_the_first_runner_rotates():
    log: list = []
    interleave([_Recorder(n, log) for n in "abc"], [0, 1, 2, 3])
    assert log == [(0, "a"), (0, "b"), (0, "c"), (1, "b"), (1, "c"), (1, "a"),
                   (2, "c"), (2, "a"), (2, "b"), (3, "a"), (3, "b"), (3, "c")]


def test_the_paired_speed_is_unmoved_by_a_drift_that_moves_both_alike():
    # the machine slows down 3x over the run; the mode always takes twice the peer's time
    drift = [1.0 + 2.0 * i / 9 for i in range(10)]
    peer = [50.0 * d for d in drift]
    ours = [100.0 * d for d in drift]
    assert paired_speed(peer, ours, warmup=2) == pytest.approx(0.5)


def test_the_paired_speed_skips_the_warm_up_frames():
    assert paired_speed([10.0, 10.0, 10.0, 10.0], [100.0, 100.0, 10.0, 20.0], warmup=2) == pytest.approx(0.75)
    assert paired_speed([10.0], [20.0], warmup=2) == pytest.approx(0.5)  # too few frames: all of them


def test_the_rgbd_modes_integrate_depth_and_colour_without_labels():
    """The `_rgbd` modes feed what Open3D takes: their maps get colour but no label, where the
    same mode with labels labels its voxels."""
    s = ib.IntegrateBenchSettings(sizes=((32, 24),), n_frames=2, warmup=0, voxel_size_m=0.04, truncation_m=0.16,
                                  min_weight=0.5, accuracy=False)
    scene = ib.render_scene(s.seed, s.n_frames, 32, 24, s.noise)
    for labelled, bare in (("projective", "projective_rgbd"), ("extract+integrate", "extract+integrate_rgbd")):
        maps = {}
        for mode in (labelled, bare):
            ours = ib._Ours(mode, "warp", s)
            for frame in scene.frames:
                ours.step(frame)
            m = ours.mapper.map
            slots = m.active_slots()
            observed = m.weights[slots] > 0
            maps[mode] = (int((m.labels[slots][observed] > 0).sum()), int((m.colors[slots][observed] > 0).sum()),
                          int(observed.sum()))
        assert maps[labelled][0] > 0 and maps[bare][0] == 0, maps
        assert maps[bare][1] > 0 and maps[bare][2] == maps[labelled][2], maps  # colour, and the same voxels observed


def test_only_the_learned_modes_leave_a_stage_out_of_the_network_excluded_time():
    """ray_splat's `fuse` stage is its classic observation, not a network: its time stays whole."""
    s = ib.IntegrateBenchSettings(sizes=((32, 24),), n_frames=2, warmup=0, voxel_size_m=0.04, truncation_m=0.16,
                                  min_weight=0.5, accuracy=False)
    scene = ib.render_scene(s.seed, s.n_frames, 32, 24, s.noise)
    for mode, net in (("ray_splat", False), ("extract+integrate", True)):
        ours = ib._Ours(mode, "warp", s)
        for frame in scene.frames:
            ours.step(frame)
        assert all(t.fuse_ms > 0 for t in ours.timings), mode
        expected = [t.total_ms - t.fuse_ms for t in ours.timings] if net else ours.total_ms()
        assert ours.no_network_ms() == expected, mode
