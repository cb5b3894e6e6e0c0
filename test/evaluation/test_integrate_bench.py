"""`bench integrate`'s interleaving of the modes and its frame-by-frame speed ratio."""

from __future__ import annotations

import pytest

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
