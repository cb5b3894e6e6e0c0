"""Training dataset folders: per-frame images and poses, per-scene ground truth, a manifest.

Layout of one scene folder (written by `jointfusion make-scene OUT --dataset`)::

    frames/000000.depth.png       clean z-depth, 16-bit PNG, millimetres (0 = no return)
    frames/000000.noisy.png       the same after the noise model
    frames/000000.rgb.png         colour (8-bit RGB PNG)
    frames/000000.label.png       class ids (8-bit PNG; ScanNet-20 ids, 0 = unlabeled)
    frames/000000.pose.txt        T_W_C, 4x4, camera optical frame to world, metres
    intrinsics.txt                K, 3x3
    gt_sdf.npz                    origin_m (3,), voxel_size_m, truncation_m, sdf (X, Y, Z) float16
                                  metres clipped to +-truncation (positive in free space), labels
                                  (X, Y, Z) uint8 class of the nearest surface within the band
    gt_mesh.ply                   the labelled scene mesh (DESIGN.md §4.2 layout)
    manifest.json                 scene, camera, noise and file list

The SDF grid is evaluated from the analytic scene, chunk by chunk, with voxel centres at
`origin_m + voxel_size_m * (i, j, k)`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.data.scenes import IndoorScene

DEPTH_SCALE = 1000.0  # PNG units per metre


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> uint16 millimetres (0 where invalid or beyond 65.535 m)."""
    d = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.round(d * DEPTH_SCALE)
    return np.where((mm > 0) & (mm < 65536), mm, 0).astype(np.uint16)


def write_frame(folder: Path, index: int, clean_depth_m: np.ndarray, frame: FrameArrays) -> None:
    """Write one frame's PNGs and pose file (and `intrinsics.txt` with the first frame)."""
    out = folder / "frames"
    out.mkdir(parents=True, exist_ok=True)
    stem = str(out / f"{index:06d}")
    _write_png(Path(stem + ".depth.png"), depth_to_png16(clean_depth_m))
    _write_png(Path(stem + ".noisy.png"), depth_to_png16(frame.depth_m))
    if frame.rgb is not None:
        _write_png(Path(stem + ".rgb.png"), cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2BGR))
    if frame.labels is not None:
        _write_png(Path(stem + ".label.png"), np.clip(frame.labels, 0, 255).astype(np.uint8))
    np.savetxt(stem + ".pose.txt", frame.T_W_C, fmt="%.9f")
    if index == 0:
        np.savetxt(folder / "intrinsics.txt", frame.K, fmt="%.9f")


def read_frame(folder: str | Path, index: int) -> tuple[np.ndarray, FrameArrays]:
    """(clean depth, noisy frame) of frame `index` of a dataset folder (what `write_frame` wrote)."""
    folder = Path(folder)
    stem = str(folder / "frames" / f"{index:06d}")
    clean = cv2.imread(stem + ".depth.png", cv2.IMREAD_UNCHANGED)
    noisy = cv2.imread(stem + ".noisy.png", cv2.IMREAD_UNCHANGED)
    if clean is None or noisy is None:
        raise FileNotFoundError(f"{stem}.depth.png / .noisy.png: missing or unreadable")
    bgr = cv2.imread(stem + ".rgb.png", cv2.IMREAD_COLOR)
    lab = cv2.imread(stem + ".label.png", cv2.IMREAD_UNCHANGED)
    frame = FrameArrays(
        stamp_ns=index, depth_m=noisy.astype(np.float32) / DEPTH_SCALE, K=np.loadtxt(folder / "intrinsics.txt"),
        T_W_C=np.loadtxt(stem + ".pose.txt"), rgb=None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        labels=None if lab is None else lab.astype(np.int64))
    return clean.astype(np.float32) / DEPTH_SCALE, frame


def sdf_grid(scene: IndoorScene, voxel_size_m: float, truncation_m: float, chunk: int = 1_000_000,
             progress=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN001
    """The scene's TSDF and nearest-surface labels on a regular grid over the room.

    Returns:
        origin (3,) metres, sdf (X, Y, Z) float16 metres in [-truncation, truncation], labels
        (X, Y, Z) uint8 (0 outside the band).
    """
    lo, hi = scene.room.bounds
    origin = lo - truncation_m
    dims = np.ceil((hi + truncation_m - origin) / voxel_size_m).astype(int) + 1
    n = int(np.prod(dims))
    sdf = np.empty(n, np.float16)
    labels = np.zeros(n, np.uint8)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        ijk = np.stack(np.unravel_index(idx, tuple(dims)), axis=1)
        pts = origin + voxel_size_m * ijk
        d = scene.sdf_clipped(pts, truncation_m)
        sdf[idx] = d.astype(np.float16)
        band = np.abs(d) < truncation_m
        if band.any():
            labels[idx[band]] = np.clip(scene.geometry.label_at(pts[band]), 0, 255).astype(np.uint8)
        if progress is not None:
            progress.update(len(idx))
    return origin, sdf.reshape(tuple(dims)), labels.reshape(tuple(dims))


def write_sdf_grid(path: Path, origin: np.ndarray, voxel_size_m: float, truncation_m: float, sdf: np.ndarray,
                   labels: np.ndarray) -> None:
    np.savez_compressed(path, origin_m=origin.astype(np.float64), voxel_size_m=np.float64(voxel_size_m),
                        truncation_m=np.float64(truncation_m), sdf=sdf, labels=labels)


def read_sdf_grid(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a `gt_sdf.npz` (no pickle)."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def write_manifest(folder: Path, manifest: dict) -> None:
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1))
