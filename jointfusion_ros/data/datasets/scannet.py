"""ScanNet: the `.sens` v4 stream (read frame by frame, never whole) and the `reader.py` export tree.

Format facts (ScanNet's SensReader, summarised in docs/datasets.md): little-endian; matrices are 16
float32, row-major; colour is usually JPEG (1296x968), depth zlib-compressed uint16 (640x480) in units
of `1/depth_shift` metres; an invalid frame has a `-inf` camera-to-world matrix. Poses are OpenCV
camera-to-world in the mesh frame (+Z up).

Colour is registered to the depth image, as the dataset intends (its colour and depth cameras have
their own intrinsics and a depth->colour extrinsic): each depth pixel is back-projected with its
depth, moved into the colour camera and looked up in the colour image (bilinear); pixels without
depth use the same mapping at infinity.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.core.geometry import resized_intrinsics
from jointfusion_ros.data.datasets.sequence import (EPOCH_NS, DatasetError, FrameSelection, Sequence, check_pose,
                                                    numeric_files, read_matrix_file)

COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, timestamp colour/depth, sizes colour/depth


@dataclass(frozen=True)
class SensHeader:
    """The header of a `.sens` file (version 4)."""

    sensor_name: str
    K_color: np.ndarray  # (3, 3)
    T_rig_color: np.ndarray  # (4, 4) extrinsic_color
    K_depth: np.ndarray  # (3, 3)
    T_color_depth: np.ndarray  # (4, 4) extrinsic_depth (depth -> colour)
    color_compression: str
    depth_compression: str
    color_size: tuple[int, int]  # (width, height)
    depth_size: tuple[int, int]
    depth_shift: float
    n_frames: int
    first_frame_offset: int


def _read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise DatasetError(f"{path}: truncated .sens file ({what}: {len(data)} of {n} bytes)")
    return data


def read_sens_header(f: BinaryIO, path: Path) -> SensHeader:
    (version,) = struct.unpack("<I", _read_exact(f, 4, path, "version"))
    if version != 4:
        raise DatasetError(f"{path}: not a ScanNet .sens v4 file (version field {version}; a wrong file or "
                           "another version)")
    (n_name,) = struct.unpack("<Q", _read_exact(f, 8, path, "sensor name length"))
    if n_name > 4096:
        raise DatasetError(f"{path}: not a ScanNet .sens file (sensor name length {n_name})")
    name = _read_exact(f, n_name, path, "sensor name").decode("utf-8", "replace")
    mats = np.frombuffer(_read_exact(f, 4 * 64, path, "calibration"), "<f4").astype(np.float64).reshape(4, 4, 4)
    c_comp, d_comp = struct.unpack("<ii", _read_exact(f, 8, path, "compression"))
    cw, ch, dw, dh = struct.unpack("<4I", _read_exact(f, 16, path, "image sizes"))
    (shift,) = struct.unpack("<f", _read_exact(f, 4, path, "depth shift"))
    (n_frames,) = struct.unpack("<Q", _read_exact(f, 8, path, "frame count"))
    if c_comp not in (0, 1, 2):
        raise DatasetError(f"{path}: unknown colour compression {c_comp} "
                           f"({COLOR_COMPRESSION.get(c_comp, 'not a ScanNet value')})")
    if d_comp not in (0, 1):
        raise DatasetError(f"{path}: unsupported depth compression {d_comp} "
                           f"({DEPTH_COMPRESSION.get(d_comp, 'not a ScanNet value')}); raw and zlib are read")
    if not (0 < dw <= 8192 and 0 < dh <= 8192 and 0 < cw <= 16384 and 0 < ch <= 16384) or not shift > 0:
        raise DatasetError(f"{path}: implausible header (colour {cw}x{ch}, depth {dw}x{dh}, depth shift {shift})")
    return SensHeader(name, mats[0][:3, :3].copy(), mats[1], mats[2][:3, :3].copy(), mats[3],
                      COLOR_COMPRESSION[c_comp], DEPTH_COMPRESSION[d_comp], (cw, ch), (dw, dh), float(shift),
                      int(n_frames), f.tell())


def decode_color(payload: bytes, compression: str, size: tuple[int, int], where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    w, h = size
    if compression == "raw":
        if len(payload) != w * h * 3:
            raise DatasetError(f"{where}: raw colour of {len(payload)} bytes, expected {w * h * 3}")
        return np.frombuffer(payload, np.uint8).reshape(h, w, 3).copy()
    bgr = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{where}: colour payload is not a valid {compression} image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_depth(payload: bytes, compression: str, size: tuple[int, int], where: str) -> np.ndarray:
    """(H, W) uint16 depth in the file's units."""
    w, h = size
    if compression == "zlib_ushort":
        try:
            payload = zlib.decompress(payload)
        except zlib.error as exc:
            raise DatasetError(f"{where}: depth payload is not a zlib stream ({exc})") from None
    if len(payload) != w * h * 2:
        raise DatasetError(f"{where}: depth of {len(payload)} bytes, expected {w * h * 2} ({w}x{h} uint16)")
    return np.frombuffer(payload, "<u2").reshape(h, w).copy()


def register_color(rgb: np.ndarray, depth_m: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray,
                   T_color_depth: np.ndarray) -> np.ndarray:
    """Colour resampled onto the depth image's pixels.

    Args:
        rgb: (Hc, Wc, 3) uint8 colour image.
        depth_m: (H, W) metres, 0 where invalid.
        K_depth, K_color: (3, 3) intrinsics of the two images.
        T_color_depth: (4, 4) depth camera -> colour camera.

    Returns:
        (H, W, 3) uint8, black where the depth pixel falls outside the colour image.
    """
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K_depth[0, 2]) / K_depth[0, 0], (v - K_depth[1, 2]) / K_depth[1, 1], np.ones_like(u)], -1)
    R, t = T_color_depth[:3, :3], T_color_depth[:3, 3]
    d = depth_m.astype(np.float64)[..., None]
    valid = d[..., 0] > 0
    p = np.where(valid[..., None], rays * d @ R.T + t, rays @ R.T)  # at infinity: the direction only
    z = np.where(p[..., 2] > 1e-6, p[..., 2], np.nan)
    map_x = (K_color[0, 0] * p[..., 0] / z + K_color[0, 2]).astype(np.float32)
    map_y = (K_color[1, 1] * p[..., 1] / z + K_color[1, 2]).astype(np.float32)
    map_x[~np.isfinite(map_x)] = -1e6
    map_y[~np.isfinite(map_y)] = -1e6
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def read_sens(path: str | Path, selection: FrameSelection = FrameSelection(), hz: float = 30.0) -> Sequence:
    """A `.sens` file as a sequence; frames are decoded one at a time as they are iterated.

    Frames with a non-finite or non-rigid pose are skipped and counted (`invalid_pose`). Stamps are
    `hz` apart (the file's timestamps have no documented unit and are often zero).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f".sens file not found: {path}")
    with path.open("rb") as f:
        header = read_sens_header(f, path)
    chosen = selection.indices(header.n_frames)
    seq = Sequence(source=f"ScanNet .sens v4 ({header.sensor_name or 'unnamed sensor'})", n_frames=len(chosen),
                   frames=())
    seq.notes.append(f"{header.n_frames} frames, colour {header.color_size[0]}x{header.color_size[1]} "
                     f"{header.color_compression}, depth {header.depth_size[0]}x{header.depth_size[1]} "
                     f"{header.depth_compression} (1/{header.depth_shift:g} m); colour registered to depth; "
                     f"stamps at {hz:g} Hz")
    wanted = set(chosen)
    T_color_depth = np.linalg.inv(header.T_rig_color) @ header.T_color_depth

    def frames() -> Iterator[FrameArrays]:
        with path.open("rb") as f:
            f.seek(header.first_frame_offset)
            last = max(wanted) if wanted else -1
            for i in range(last + 1):
                where = f"{path}: frame {i}"
                values = FRAME_HEADER.unpack(_read_exact(f, FRAME_HEADER.size, path, f"frame {i} header"))
                T = np.asarray(values[:16], np.float64).reshape(4, 4)
                c_size, d_size = values[18], values[19]
                if c_size > 1 << 30 or d_size > 1 << 30:
                    raise DatasetError(f"{where}: implausible payload sizes {c_size}, {d_size} (corrupt file)")
                if i not in wanted:
                    f.seek(c_size + d_size, 1)
                    continue
                c_bytes = _read_exact(f, c_size, path, f"frame {i} colour")
                d_bytes = _read_exact(f, d_size, path, f"frame {i} depth")
                if not check_pose(T):
                    seq.skipped["invalid_pose"] += 1
                    continue
                depth_m = decode_depth(d_bytes, header.depth_compression, header.depth_size, where) \
                    .astype(np.float32) / header.depth_shift
                rgb = decode_color(c_bytes, header.color_compression, header.color_size, where)
                rgb = register_color(rgb, depth_m, header.K_depth, header.K_color, T_color_depth)
                stamp = EPOCH_NS + int(round(i * 1e9 / hz))
                yield FrameArrays(stamp, depth_m, header.K_depth.copy(), T, rgb)

    seq.frames = frames()
    return seq


def read_export(folder: str | Path, selection: FrameSelection = FrameSelection(), hz: float = 30.0) -> Sequence:
    """The tree written by ScanNet's `reader.py`: color/<i>.jpg, depth/<i>.png (mm), pose/<i>.txt,
    intrinsic/{intrinsic,extrinsic}_{color,depth}.txt."""
    root = Path(folder)
    depth_files = numeric_files(root / "depth", "", ".png")
    color_files = numeric_files(root / "color", "", ".jpg") if (root / "color").is_dir() else {}
    pose_files = numeric_files(root / "pose", "", ".txt")
    if not depth_files:
        raise DatasetError(f"{root / 'depth'}: no <index>.png depth images")
    missing = sorted(set(depth_files) - set(pose_files))
    if missing:
        raise DatasetError(f"{root / 'pose'}: no pose for {len(missing)} depth images (first: {missing[0]}.txt)")
    intr = root / "intrinsic"
    K_depth = read_matrix_file(intr / "intrinsic_depth.txt")[:3, :3]
    K_color = read_matrix_file(intr / "intrinsic_color.txt")[:3, :3] if color_files else None
    T_color_depth = np.eye(4)
    if color_files and (intr / "extrinsic_depth.txt").is_file():
        T_color_depth = read_matrix_file(intr / "extrinsic_depth.txt")
        if (intr / "extrinsic_color.txt").is_file():
            T_color_depth = np.linalg.inv(read_matrix_file(intr / "extrinsic_color.txt")) @ T_color_depth
    indices = list(depth_files)
    chosen = [indices[k] for k in selection.indices(len(indices))]
    seq = Sequence(source="ScanNet export tree", n_frames=len(chosen), frames=())
    seq.notes.append(f"{len(indices)} frames; depth in mm; " + ("colour registered to depth" if color_files
                                                                else "no colour/ folder: no colour topic")
                     + f"; stamps at {hz:g} Hz")

    def frames() -> Iterator[FrameArrays]:
        for i in chosen:
            T = read_matrix_file(pose_files[i])
            if not check_pose(T):
                seq.skipped["invalid_pose"] += 1
                continue
            raw = cv2.imread(str(depth_files[i]), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
                raise DatasetError(f"{depth_files[i]}: not a 16-bit single-channel depth PNG")
            depth_m = raw.astype(np.float32) / 1000.0
            rgb = None
            if color_files:
                if i not in color_files:
                    seq.skipped["no_colour"] += 1
                    continue
                bgr = cv2.imread(str(color_files[i]), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise DatasetError(f"{color_files[i]}: not a readable image")
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                # reader.py may export resized colour: scale K_color from the size its principal point implies
                K_size = (int(round(2 * (K_color[0, 2] + 0.5))), int(round(2 * (K_color[1, 2] + 0.5))))
                size = (rgb.shape[1], rgb.shape[0])
                Kc = (K_color if abs(size[0] - K_size[0]) < 0.05 * size[0]
                      else resized_intrinsics(K_color, K_size[::-1], size[::-1]))
                rgb = register_color(rgb, depth_m, K_depth, Kc, T_color_depth)
            yield FrameArrays(EPOCH_NS + int(round(i * 1e9 / hz)), depth_m, K_depth.copy(), T, rgb)

    seq.frames = frames()
    return seq
