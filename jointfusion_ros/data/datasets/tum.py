"""TUM RGB-D sequences: `rgb.txt`, `depth.txt`, `groundtruth.txt` and the image folders.

Depth PNGs hold 5000 units per metre. Colour is associated with each depth image by the nearest
stamp at most 20 ms away (TUM's `associate.py` default); the ground-truth pose (100 Hz motion
capture, the colour camera's optical centre and orientation) is interpolated at the depth stamp
(linear translation, slerp rotation) and frames outside the ground truth's time span are skipped.
TUM's depth images are registered to the colour camera, so one K serves both. The published
calibrations are used when the folder name says the camera (`freiburg1/2/3`), else ROS's default;
lens distortion (fr1, fr2) is not undone.
"""

from __future__ import annotations

import re
from bisect import bisect_left
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.data.datasets.sequence import DatasetError, FrameSelection, Sequence
from jointfusion_ros.data.tf_buffer import TfBuffer, TfError

DEPTH_FACTOR = 5000.0
MAX_ASSOCIATION_S = 0.02
# fx, fy, cx, cy (TUM RGB-D's published colour calibrations; ROS's default for unknown cameras)
INTRINSICS = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg2": (520.9, 521.0, 325.1, 249.7),
              "freiburg3": (535.4, 539.2, 320.1, 247.6), "ros-default": (525.0, 525.0, 319.5, 239.5)}


def read_list(path: Path, n_fields: int) -> list[tuple[float, list[str]]]:
    """A TUM list file: `# comments`, then `timestamp field...` lines, sorted by stamp."""
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 1 + n_fields:
            raise DatasetError(f"{path}:{i + 1}: expected a timestamp and {n_fields} fields, got {line!r}")
        try:
            rows.append((float(parts[0]), parts[1: 1 + n_fields]))
        except ValueError:
            raise DatasetError(f"{path}:{i + 1}: the timestamp {parts[0]!r} is not a number") from None
    rows.sort(key=lambda r: r[0])
    return rows


def camera_from_name(folder: Path, intrinsics: tuple[float, float, float, float] | None) -> tuple[str, np.ndarray]:
    if intrinsics is not None:
        name, (fx, fy, cx, cy) = "given by --intrinsics", intrinsics
    else:
        match = re.search(r"freiburg([123])", folder.resolve().name)
        name = f"freiburg{match.group(1)}" if match else "ros-default"
        fx, fy, cx, cy = INTRINSICS[name]
        name = f"{name} (published)" if match else "ROS default (525, 525, 319.5, 239.5): the folder name names no camera"
    if not (fx > 0 and fy > 0):
        raise DatasetError(f"--intrinsics: focal lengths must be positive, got {fx}, {fy}")
    return name, np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _nearest(stamps: list[float], t: float) -> int | None:
    i = bisect_left(stamps, t)
    best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t), default=None)
    return best if best is not None and abs(stamps[best] - t) <= MAX_ASSOCIATION_S else None


def read_tum(folder: str | Path, selection: FrameSelection = FrameSelection(),
             intrinsics: tuple[float, float, float, float] | None = None) -> Sequence:
    """A TUM RGB-D sequence folder (frames decoded as they are iterated; the dataset's stamps)."""
    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"TUM sequence folder not found: {root}")
    depth_list = read_list(root / "depth.txt", 1)
    rgb_list = read_list(root / "rgb.txt", 1) if (root / "rgb.txt").is_file() else []
    gt = read_list(root / "groundtruth.txt", 7)
    if not depth_list:
        raise DatasetError(f"{root / 'depth.txt'}: no depth images listed")
    if not gt:
        raise DatasetError(f"{root / 'groundtruth.txt'}: no poses")
    camera, K = camera_from_name(root, intrinsics)
    poses = TfBuffer(tolerance_ns=0)
    for t, fields in gt:
        try:
            values = np.array([float(v) for v in fields])
        except ValueError:
            raise DatasetError(f"{root / 'groundtruth.txt'}: pose at {t} is not numbers") from None
        poses.add("world", "camera", int(round(t * 1e9)), values[:3], values[3:7])
    rgb_stamps = [t for t, _ in rgb_list]
    chosen = selection.indices(len(depth_list))
    seq = Sequence(source="TUM RGB-D", n_frames=len(chosen), frames=())
    seq.notes.append(f"camera: {camera}; depth factor {DEPTH_FACTOR:g}; colour matched within "
                     f"{MAX_ASSOCIATION_S * 1000:g} ms; poses interpolated at the depth stamps; the dataset's stamps")
    if poses.n_rejected:
        seq.notes.append(f"{poses.n_rejected} ground-truth lines with non-finite values ignored")

    def frames() -> Iterator[FrameArrays]:
        last_stamp = -1
        for k in chosen:
            t, (name,) = depth_list[k]
            stamp = int(round(t * 1e9))
            if stamp <= last_stamp:
                seq.skipped["repeated_stamp"] += 1
                continue
            try:
                T = poses.lookup("world", "camera", stamp)
            except TfError:
                seq.skipped["no_pose"] += 1
                continue
            rgb = None
            if rgb_list:
                j = _nearest(rgb_stamps, t)
                if j is None:
                    seq.skipped["no_colour"] += 1
                    continue
                bgr = cv2.imread(str(root / rgb_list[j][1][0]), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise DatasetError(f"{root / rgb_list[j][1][0]}: not a readable colour image")
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            raw = cv2.imread(str(root / name), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
                raise DatasetError(f"{root / name}: not a readable 16-bit depth PNG")
            if rgb is not None and rgb.shape[:2] != raw.shape:
                raise DatasetError(f"{root / name}: depth {raw.shape[1]}x{raw.shape[0]} but colour "
                                   f"{rgb.shape[1]}x{rgb.shape[0]}")
            last_stamp = stamp
            yield FrameArrays(stamp, raw.astype(np.float32) / DEPTH_FACTOR, K.copy(), T, rgb)

    seq.frames = frames()
    return seq
