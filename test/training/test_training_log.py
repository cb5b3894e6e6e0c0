"""A resumed run's log.csv continues from the saved step (`state_file.open_training_log`)."""

import csv

import pytest

from jointfusion_ros.training.state_file import open_training_log

HEADER = ["step", "loss", "seconds"]


def _steps(path):
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == HEADER
    return [int(r[0]) for r in rows[1:]]


def test_a_new_log_starts_with_its_header_and_replaces_an_old_one(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("step,loss,seconds\n1,0.5,1.0\n")
    with open_training_log(path, HEADER, None) as f:
        csv.writer(f).writerow([1, 0.25, 0.5])
    assert _steps(path) == [1]
    assert "0.25" in path.read_text() and "0.5,1.0" not in path.read_text()


def test_a_resumed_log_drops_the_steps_after_the_saved_state_and_a_cut_off_row(tmp_path):
    path = tmp_path / "log.csv"
    # the run saved its state at step 3, logged steps 4 and 5, and was killed while writing step 6
    path.write_text("step,loss,seconds\n1,0.9,1\n2,0.8,2\n3,0.7,3\n4,0.6,4\n5,0.5,5\n6,0.")
    with open_training_log(path, HEADER, 3) as f:
        w = csv.writer(f)
        for step in (4, 5, 6):
            w.writerow([step, 0.1, step])
    assert _steps(path) == [1, 2, 3, 4, 5, 6]
    assert "0.7,3" in path.read_text() and "0.6,4" not in path.read_text()
    assert not path.with_suffix(".tmp").exists()


def test_resuming_onto_another_kind_of_log_is_refused_and_leaves_it_alone(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("step,loss,lr,val_miou,seconds\n1,0.9,0.1,,1\n")
    with pytest.raises(ValueError, match="columns"):
        open_training_log(path, HEADER, 1)
    assert path.read_text() == "step,loss,lr,val_miou,seconds\n1,0.9,0.1,,1\n"


def test_resuming_without_a_log_starts_one(tmp_path):
    path = tmp_path / "log.csv"
    with open_training_log(path, HEADER, 5) as f:
        csv.writer(f).writerow([6, 0.1, 1])
    assert _steps(path) == [6]
