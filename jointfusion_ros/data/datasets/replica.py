"""Rendered Replica sequences in the two published layouts.

- NICE-SLAM / iMAP (`Replica.zip`): `results/frame%06d.jpg`, `results/depth%06d.png` (depth_m =
  value / 6553.5), `traj.txt` (one row-major 4x4 camera-to-world per line, OpenCV camera), and
  `cam_params.json` (`{"camera": {w, h, fx, fy, cx, cy, scale}}`) in the sequence folder or, as the
  zip ships it, its parent; without one, the published defaults (1200x680, f 600, c 599.5/339.5).
- Semantic-NeRF / vMAP: `rgb/rgb_<i>.png`, `depth/depth_<i>.png` (mm), `semantic_class/
  semantic_class_<i>.png` (Replica class ids), `traj_w_c.txt`; hfov 90 degrees (f = W/2, c = (W-1)/2).
  The class ids are mapped into the label map by `config/labels/remap/replica_to_<map>.yaml`.

Both worlds are Replica's mesh frame (Z up).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.data.datasets.sequence import (EPOCH_NS, DatasetError, FrameSelection, Sequence, check_pose,
                                                    numeric_files, read_matrix_lines)

NICE_SLAM_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}
LAYOUTS = ("nice-slam", "semantic-nerf")


def detect_layout(folder: Path) -> str:
    if (folder / "traj.txt").is_file() or (folder / "results").is_dir():
        return "nice-slam"
    if (folder / "traj_w_c.txt").is_file() or (folder / "rgb").is_dir():
        return "semantic-nerf"
    raise DatasetError(f"{folder}: neither a NICE-SLAM Replica sequence (traj.txt, results/) nor a Semantic-NeRF "
                       "one (traj_w_c.txt, rgb/, depth/); pass --layout")


def read_cam_params(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        cam = data["camera"]
        out = {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy")}
        out["scale"] = float(cam.get("scale", NICE_SLAM_CAMERA["scale"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{path}: not a cam_params.json with camera w, h, fx, fy, cx, cy "
                           f"({exc.__class__.__name__}: {exc})") from None
    if not (out["fx"] > 0 and out["fy"] > 0 and out["scale"] > 0):
        raise DatasetError(f"{path}: focal lengths and depth scale must be positive")
    return out


def _K(cam: dict) -> np.ndarray:
    return np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])


def _imread(path: Path, flags: int, what: str) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{path}: not a readable {what} image")
    return img


def _check_count(poses: np.ndarray, n_images: int, traj: Path) -> None:
    if len(poses) != n_images:
        raise DatasetError(f"{traj}: {len(poses)} poses for {n_images} depth images (the counts must match)")


def read_replica(folder: str | Path, layout: str | None = None, cam_params: str | Path | None = None,
                 selection: FrameSelection = FrameSelection(), hz: float = 30.0,
                 class_to_label: np.ndarray | None = None) -> Sequence:
    """A rendered Replica sequence (frames decoded as they are iterated).

    Args:
        folder: the sequence folder.
        layout: "nice-slam" or "semantic-nerf"; None detects it from the files.
        cam_params: a cam_params.json overriding the layout's camera.
        class_to_label: (102,) int lookup from Replica class id to the label map (Semantic-NeRF
            labels); None leaves the labels out.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"Replica sequence folder not found: {root}")
    layout = layout or detect_layout(root)
    if layout not in LAYOUTS:
        raise DatasetError(f"unknown Replica layout {layout!r} (choose {', '.join(LAYOUTS)})")
    notes: list[str] = []
    if layout == "nice-slam":
        depth_files = numeric_files(root / "results", "depth", ".png")
        color_files = numeric_files(root / "results", "frame", ".jpg")
        traj = root / "traj.txt"
        label_files: dict[int, Path] = {}
        cam_file = Path(cam_params) if cam_params else next(
            (p for p in (root / "cam_params.json", root.parent / "cam_params.json") if p.is_file()), None)
        cam = read_cam_params(cam_file) if cam_file else dict(NICE_SLAM_CAMERA)
        notes.append(f"camera from {cam_file}" if cam_file else "camera: the published NICE-SLAM defaults "
                     "(1200x680, f 600, c 599.5/339.5, depth scale 6553.5)")
    else:
        depth_files = numeric_files(root / "depth", "depth_", ".png")
        color_files = numeric_files(root / "rgb", "rgb_", ".png")
        traj = root / "traj_w_c.txt"
        label_files = numeric_files(root / "semantic_class", "semantic_class_", ".png") \
            if (root / "semantic_class").is_dir() and class_to_label is not None else {}
        cam = read_cam_params(Path(cam_params)) if cam_params else None
        if cam is not None:
            cam["scale"] = 1000.0
        notes.append(f"camera from {cam_params}" if cam_params else "camera: hfov 90 degrees (f = W/2, c = (W-1)/2)")
    if not depth_files:
        raise DatasetError(f"{root}: no depth images in the {layout} layout")
    if not traj.is_file():
        raise DatasetError(f"missing trajectory file {traj}")
    poses = read_matrix_lines(traj, "trajectory")
    _check_count(poses, len(depth_files), traj)
    indices = list(depth_files)
    if indices != list(range(len(indices))):
        raise DatasetError(f"{root}: depth images are not numbered 0..{len(indices) - 1} (cannot pair them with "
                           f"{traj.name} lines)")
    chosen = selection.indices(len(indices))
    seq = Sequence(source=f"Replica ({layout} layout)", n_frames=len(chosen), frames=(), notes=notes,
                   has_labels=bool(label_files))
    seq.notes.append(f"{len(indices)} frames; stamps at {hz:g} Hz" + ("; labels from semantic_class/ mapped into "
                                                                       "the label map" if label_files else ""))

    def frames() -> Iterator[FrameArrays]:
        nonlocal cam
        for i in chosen:
            T = poses[i]
            if not check_pose(T):
                seq.skipped["invalid_pose"] += 1
                continue
            raw = _imread(depth_files[i], cv2.IMREAD_UNCHANGED, "depth")
            if raw.dtype != np.uint16 or raw.ndim != 2:
                raise DatasetError(f"{depth_files[i]}: not a 16-bit single-channel depth PNG")
            h, w = raw.shape
            if cam is None:  # Semantic-NeRF: hfov 90 degrees
                cam = {"w": w, "h": h, "fx": w / 2.0, "fy": w / 2.0, "cx": (w - 1) / 2.0, "cy": (h - 1) / 2.0,
                       "scale": 1000.0}
            if (int(cam["w"]), int(cam["h"])) != (w, h):
                raise DatasetError(f"{depth_files[i]}: {w}x{h} pixels, the camera says {int(cam['w'])}x{int(cam['h'])}")
            depth_m = raw.astype(np.float32) / np.float32(cam["scale"])
            rgb = None
            if i in color_files:
                bgr = _imread(color_files[i], cv2.IMREAD_COLOR, "colour")
                if bgr.shape[:2] != (h, w):
                    raise DatasetError(f"{color_files[i]}: {bgr.shape[1]}x{bgr.shape[0]}, depth is {w}x{h}")
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            elif color_files:
                seq.skipped["no_colour"] += 1
                continue
            labels = confidence = None
            if label_files:
                if i not in label_files:
                    seq.skipped["no_labels"] += 1
                    continue
                ids = _imread(label_files[i], cv2.IMREAD_UNCHANGED, "label")
                if ids.ndim == 3:
                    ids = ids[..., 0]
                ids = np.clip(ids.astype(np.int64), 0, len(class_to_label) - 1)
                labels = class_to_label[ids].astype(np.uint16)
                confidence = np.ones((h, w), np.float32)
            yield FrameArrays(EPOCH_NS + int(round(i * 1e9 / hz)), depth_m, _K(cam), T, rgb, labels, confidence)

    seq.frames = frames()
    return seq
