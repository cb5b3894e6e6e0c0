"""Message -> numpy conversions, duck-typed so they serve rclpy messages (the node) and rosbags
messages (offline replay) alike. No ROS import here. The image conversions also take
sensor_msgs/CompressedImage (image_transport's `compressed` and `compressedDepth`; see
`jointfusion_ros.data.compressed_images`).

Every function raises `ConversionError` (a `ValueError`) with a one-line reason on bad input.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from jointfusion_ros.core.transforms import matrix_from_quaternion
from jointfusion_ros.data import compressed_images

DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
LABEL_ENCODINGS = ("mono8", "8UC1", "16UC1", "mono16")


class ConversionError(ValueError):
    """A message that cannot be converted."""


def is_compressed(msg: object) -> bool:
    """Whether `msg` is a CompressedImage (it has `format` where an Image has `encoding`)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def _compressed(decoder: Callable[[object], np.ndarray], msg: object) -> np.ndarray:
    """A CompressedImage decoded, its `CodecError` as a `ConversionError`."""
    try:
        return decoder(msg)
    except compressed_images.CodecError as exc:
        raise ConversionError(str(exc)) from None


def stamp_ns(header: object) -> int:
    """Header stamp as integer nanoseconds."""
    stamp = header.stamp  # type: ignore[attr-defined]
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pixels(msg: object, dtype: np.dtype, channels: int) -> np.ndarray:
    h, w = int(msg.height), int(msg.width)  # type: ignore[attr-defined]
    step = int(msg.step)  # type: ignore[attr-defined]
    if h <= 0 or w <= 0:
        raise ConversionError(f"empty image ({w}x{h})")
    itemsize = np.dtype(dtype).itemsize
    row_bytes = w * channels * itemsize
    if step < row_bytes:
        raise ConversionError(f"image step {step} is smaller than a row ({row_bytes} bytes)")
    buf = np.frombuffer(msg.data, dtype=np.uint8)  # type: ignore[attr-defined]
    if buf.size < step * (h - 1) + row_bytes:
        raise ConversionError(f"image data has {buf.size} bytes, expected {step * h} for {w}x{h}")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row_bytes), strides=(step, 1))
    big = bool(getattr(msg, "is_bigendian", False))
    out = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big else "<"))
    return out.reshape(h, w, channels).astype(np.dtype(dtype).newbyteorder("="), copy=False)


def depth_from_image(msg: object) -> np.ndarray:
    """16UC1 (millimetres) or 32FC1 (metres) -> (H, W) float32 metres; NaN/inf/0 become 0."""
    if is_compressed(msg):
        return _compressed(compressed_images.depth_from_compressed, msg)
    enc = str(msg.encoding)  # type: ignore[attr-defined]
    if enc in ("16UC1", "mono16"):
        depth = _pixels(msg, np.uint16, 1)[..., 0].astype(np.float32) / 1000.0
    elif enc == "32FC1":
        depth = _pixels(msg, np.float32, 1)[..., 0].copy()
    else:
        raise ConversionError(f"unsupported depth encoding {enc!r} (expected one of {', '.join(DEPTH_ENCODINGS)})")
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def rgb_from_image(msg: object) -> np.ndarray:
    """rgb8 / bgr8 / rgba8 / bgra8 / mono8 -> (H, W, 3) uint8 RGB."""
    if is_compressed(msg):
        return _compressed(compressed_images.rgb_from_compressed, msg)
    enc = str(msg.encoding)  # type: ignore[attr-defined]
    if enc == "rgb8":
        return _pixels(msg, np.uint8, 3).copy()
    if enc == "bgr8":
        return _pixels(msg, np.uint8, 3)[..., ::-1].copy()
    if enc == "rgba8":
        return _pixels(msg, np.uint8, 4)[..., :3].copy()
    if enc == "bgra8":
        return _pixels(msg, np.uint8, 4)[..., 2::-1].copy()
    if enc == "mono8":
        return np.repeat(_pixels(msg, np.uint8, 1), 3, axis=2)
    raise ConversionError(f"unsupported colour encoding {enc!r} (expected one of {', '.join(COLOR_ENCODINGS)})")


def labels_from_image(msg: object) -> np.ndarray:
    """mono8 / 8UC1 / 16UC1 / mono16 class ids -> (H, W) int64."""
    if is_compressed(msg):
        return _compressed(compressed_images.labels_from_compressed, msg)
    enc = str(msg.encoding)  # type: ignore[attr-defined]
    if enc in ("mono8", "8UC1"):
        return _pixels(msg, np.uint8, 1)[..., 0].astype(np.int64)
    if enc in ("16UC1", "mono16"):
        return _pixels(msg, np.uint16, 1)[..., 0].astype(np.int64)
    raise ConversionError(f"unsupported label encoding {enc!r} (expected one of {', '.join(LABEL_ENCODINGS)})")


def confidence_from_image(msg: object) -> np.ndarray:
    """32FC1 confidence -> (H, W) float32 in [0, 1] (NaN -> 0)."""
    if is_compressed(msg):
        raise ConversionError("a compressed confidence image cannot hold 32FC1; publish it raw")
    enc = str(msg.encoding)  # type: ignore[attr-defined]
    if enc != "32FC1":
        raise ConversionError(f"unsupported confidence encoding {enc!r} (expected 32FC1)")
    conf = _pixels(msg, np.float32, 1)[..., 0]
    return np.clip(np.nan_to_num(conf, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0).astype(np.float32)


def intrinsics_from_camera_info(msg: object) -> tuple[np.ndarray, int, int]:
    """CameraInfo -> (K (3, 3) float64, width, height)."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)  # type: ignore[attr-defined]
    if k.size != 9:
        raise ConversionError(f"CameraInfo.k has {k.size} entries, expected 9")
    K = k.reshape(3, 3)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0:
        raise ConversionError("CameraInfo.k is not a valid pinhole matrix (fx, fy > 0, k[8] = 1)")
    return K, int(msg.width), int(msg.height)  # type: ignore[attr-defined]


def rectified_intrinsics(msg: object) -> np.ndarray | None:
    """(3, 3) intrinsics of the rectified image from CameraInfo.p (its left 3x3), or None where p
    is not a valid pinhole projection (all zeros, as some drivers leave it)."""
    p = np.asarray(getattr(msg, "p", ()), dtype=np.float64).reshape(-1)
    if p.size != 12:
        return None
    P = p.reshape(3, 4)[:, :3]
    if not np.isfinite(P).all() or P[0, 0] <= 0 or P[1, 1] <= 0 or P[2, 2] != 1.0 or P[2, :2].any():
        return None
    return P.copy()


def distortion_of(msg: object) -> tuple[str, float]:
    """(distortion model, largest |coefficient|) of a CameraInfo; 0 for a rectified image's."""
    d = np.asarray(getattr(msg, "d", ()), dtype=np.float64).reshape(-1)
    largest = float(np.max(np.abs(d))) if d.size and np.isfinite(d).all() else (0.0 if not d.size else float("inf"))
    return str(getattr(msg, "distortion_model", "")), largest


def matrix_from_pose(pose: object) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64 T_W_C."""
    p, q = pose.position, pose.orientation  # type: ignore[attr-defined]
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = float(np.linalg.norm(quat))
    if not (np.isfinite(t).all() and np.isfinite(quat).all()) or not math.isclose(norm, 1.0, abs_tol=1e-2):
        raise ConversionError(f"pose is not finite or its quaternion is not unit length (|q| = {norm:.3g})")
    return matrix_from_quaternion(quat / norm, t)
