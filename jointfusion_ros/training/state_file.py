"""Reading a training run's `state.pt` safely (weights_only) with a one-line error, and opening
its `log.csv` so that a resumed run continues the log from the saved step."""

from __future__ import annotations

import csv
import pickle
import zipfile
from pathlib import Path
from typing import TextIO

import torch


def load_training_state(path: str | Path, device: str) -> dict:
    """`torch.load(path, weights_only=True)`: tensors and plain containers only, never code.

    Raises:
        ValueError: missing, truncated, or not a state file (including one whose pickle holds
            anything but tensors and plain data, which weights_only refuses).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"training state not found: {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, zipfile.BadZipFile, AttributeError,
            ValueError) as exc:
        first = " ".join(str(exc).split())[:160]
        raise ValueError(f"{path}: not a readable training state, refused ({exc.__class__.__name__}: {first})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise ValueError(f"{path}: not a training state (no 'model' entry)")
    return state


def open_training_log(path: str | Path, header: list[str], resume_step: int | None) -> TextIO:
    """Open a run's `log.csv` for appending rows, the header written where it starts anew.

    A resumed run (`resume_step`, the saved state's step) keeps only the rows up to that step: a
    run stopped between two checkpoints (interrupted, crashed, or out of `--max-minutes` before
    its last save) logged steps that the resumed run does again, and a row cut off mid-write is
    not a row. The kept rows are written to a temporary file that replaces the log, so a crash
    here leaves the old log whole.

    Args:
        path: the log file.
        header: its column names (the first is the step).
        resume_step: the step the run continues from; None (or 0) starts a new log.

    Raises:
        ValueError: the existing log's header is not `header` (another kind of run's log).
    """
    path = Path(path)
    if not resume_step or not path.is_file():
        f = path.open("w", newline="")
        csv.writer(f).writerow(header)
        return f
    with path.open(newline="") as old:
        rows = list(csv.reader(old))
    if rows and rows[0] != header:
        raise ValueError(f"{path}: its columns {rows[0]} are not this run's {header}; move it away to resume")
    kept = [r for r in rows[1:] if len(r) == len(header) and r[0].isdigit() and int(r[0]) <= resume_step]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as new:
        writer = csv.writer(new)
        writer.writerow(header)
        writer.writerows(kept)
    tmp.replace(path)
    return path.open("a", newline="")
