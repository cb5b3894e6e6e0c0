"""What every dataset reader yields, frame selection, and the atomic bag writer of `convert`."""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jointfusion_ros.core.frame import FrameArrays

# stamps of datasets without their own (ScanNet, Replica renders): a fixed rate from this epoch
EPOCH_NS = 1_700_000_000_000_000_000


class DatasetError(ValueError):
    """A dataset file or folder that cannot be converted (one line: which file, what is wrong)."""


@dataclass(frozen=True)
class FrameSelection:
    """`--frames START:STOP:STEP` and `--max-frames N` over the dataset's frame indices."""

    start: int = 0
    stop: int | None = None
    step: int = 1
    max_frames: int | None = None

    @staticmethod
    def parse(text: str | None, max_frames: int | None = None) -> FrameSelection:
        if max_frames is not None and max_frames < 1:
            raise DatasetError(f"--max-frames must be at least 1, got {max_frames}")
        if not text:
            return FrameSelection(max_frames=max_frames)
        parts = text.split(":")
        if len(parts) > 3:
            raise DatasetError(f"--frames takes START:STOP:STEP, got {text!r}")
        try:
            values = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
        except ValueError:
            raise DatasetError(f"--frames takes integers START:STOP:STEP, got {text!r}") from None
        start, stop, step = values[0] or 0, values[1], values[2] or 1
        if start < 0 or (stop is not None and stop < start) or step < 1:
            raise DatasetError(f"--frames {text!r}: need 0 <= START <= STOP and STEP >= 1")
        return FrameSelection(start, stop, step, max_frames)

    def indices(self, n: int) -> list[int]:
        stop = n if self.stop is None else min(self.stop, n)
        chosen = list(range(self.start, stop, self.step))
        return chosen if self.max_frames is None else chosen[: self.max_frames]


@dataclass
class Sequence:
    """A dataset sequence ready to be written as a bag.

    Attributes:
        source: what was read (for the summary line), e.g. "ScanNet .sens v4".
        n_frames: the number of frames the selection asks for (an upper bound of what `frames` yields).
        notes: facts the user should see (which intrinsics, which depth scale, how colour was registered).
        skipped: frames left out, by reason (`invalid_pose`, `no_colour`, ...), filled while iterating.
        has_labels: whether frames carry per-pixel labels (in the target label map).
    """

    source: str
    n_frames: int
    frames: Iterable[FrameArrays]
    notes: list[str] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)
    has_labels: bool = False


def check_pose(T: np.ndarray) -> bool:
    """A usable camera-to-world matrix: finite, a rotation in the top-left block, [0 0 0 1] below."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-3) and abs(np.linalg.det(R) - 1.0) < 1e-3
                and np.allclose(T[3], [0, 0, 0, 1], atol=1e-6))


def read_matrix_lines(path: Path, what: str) -> np.ndarray:
    """A text file of 4x4 matrices: 16 numbers per line (traj.txt) -> (N, 4, 4)."""
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise DatasetError(f"{path}:{i + 1}: {what} line is not numbers") from None
        if len(values) != 16:
            raise DatasetError(f"{path}:{i + 1}: {what} line has {len(values)} numbers, expected 16 (row-major 4x4)")
        rows.append(values)
    return np.asarray(rows, np.float64).reshape(-1, 4, 4)


def read_matrix_file(path: Path) -> np.ndarray:
    """One 4x4 matrix as 4 lines of 4 numbers (ScanNet's exported pose and intrinsic files)."""
    try:
        values = [float(v) for v in path.read_text().split()]
    except FileNotFoundError:
        raise DatasetError(f"missing file {path}") from None
    except ValueError:
        raise DatasetError(f"{path}: not a 4x4 matrix of numbers") from None
    if len(values) != 16:
        raise DatasetError(f"{path}: {len(values)} numbers, expected a 4x4 matrix")
    return np.asarray(values, np.float64).reshape(4, 4)


def numeric_files(folder: Path, prefix: str, suffix: str) -> dict[int, Path]:
    """index -> file for `<prefix><index><suffix>` in a folder (numeric, not lexical, order)."""
    if not folder.is_dir():
        raise DatasetError(f"missing folder {folder}")
    found: dict[int, Path] = {}
    for p in folder.iterdir():
        name = p.name
        if name.startswith(prefix) and name.endswith(suffix):
            middle = name[len(prefix): len(name) - len(suffix)]
            if middle.isdigit():
                found[int(middle)] = p
    return dict(sorted(found.items()))


def write_sequence_bag(sequence: Sequence, out: str | Path, progress: bool = False) -> tuple[Path, int]:
    """Write the sequence as an MCAP bag at `out`, atomically: the bag is written beside it and
    renamed into place when complete, so a failure never leaves partial output at `out`.

    Returns:
        (the bag path, frames written).
    """
    from tqdm import tqdm

    from jointfusion_ros.data.bags import write_bag

    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out} exists; choose another --out or remove it")
    if not out.parent.is_dir():
        raise DatasetError(f"the parent folder of --out does not exist: {out.parent}")
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    written = 0

    def counted() -> Iterator[FrameArrays]:
        nonlocal written
        for f in tqdm(sequence.frames, total=sequence.n_frames, desc="convert", unit="frame", disable=not progress):
            written += 1
            yield f

    try:
        write_bag(partial, counted(), camera_frame="camera_optical_frame", world_frame="map", tf_link="camera_link")
        if written == 0:
            raise DatasetError("no frame to write (every selected frame was skipped: "
                               + (", ".join(f"{k} {v}" for k, v in sequence.skipped.items()) or "none selected") + ")")
        partial.rename(out)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return out, written
