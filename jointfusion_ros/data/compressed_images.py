"""sensor_msgs/CompressedImage as image_transport's plugins write it: colour and labels
(`compressed`, JPEG or PNG) and depth (`compressedDepth`, PNG or RVL). No ROS import: the
decoders serve rclpy messages (the node) and rosbags messages (replay) alike, the encoders write
test and converted bags.

Formats (facts of `image_transport_plugins`, not its code):
- `compressed`: `format` is "<encoding>; <jpeg|png> compressed <target>" (older drivers write only
  "jpeg" or "png"); `data` is the image file. OpenCV decodes it to BGR.
- `compressedDepth`: `format` is "<encoding>; compressedDepth[ png| rvl]"; `data` is a 12-byte
  header (int32 format, float32 depthQuantA, float32 depthQuantB, little-endian) followed by a
  16-bit PNG. For 16UC1 the PNG holds the millimetres; for 32FC1 it holds quantised inverse
  depth `v = A / d + B` (0 = no depth), so `d = A / (v - B)`. With "compressedDepth rvl"
  (Humble and later, not the default) the header is followed by uint32 width, uint32 height and
  the RVL stream of those 16-bit values (Wilson 2017, "Fast lossless depth image compression").

RVL is decoded here (`rvl_decode`, vectorised with numpy but for one Python step per run of zero
or non-zero pixels) because no maintained Python library does it; `rvl_encode` is the plain
per-pixel reference the tests check it against.

Every decoder raises `CodecError` (a `ValueError`) with a one-line reason; `ros.decode` turns it
into its `ConversionError`, the dispatcher's counted bad message. Data, not ROS: `data.bags`
writes such messages, `ros.decode` reads them.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np


class CodecError(ValueError):
    """A compressed image that cannot be decoded (one line)."""

HEADER_BYTES = 12  # compressedDepth's ConfigHeader: int32 format, float32 depthParam[2]
INV_DEPTH = 0  # its only format value
# the publisher's defaults (compressed_depth_image_transport: depth_max 10 m, depth_quantization 100)
DEPTH_MAX_M = 10.0
DEPTH_QUANTIZATION = 100.0


def _split_format(fmt: str) -> tuple[str, str]:
    """(source encoding, the rest in lower case) of a `format` field; the encoding is "" where the
    format names only the codec ("jpeg", "png")."""
    head, _, tail = fmt.partition(";")
    head = head.strip()
    if not tail and head.lower() in ("jpeg", "jpg", "png"):
        return "", head.lower()
    return head, tail.strip().lower()


def _data(msg: object) -> np.ndarray:
    data = np.frombuffer(msg.data, dtype=np.uint8)  # type: ignore[attr-defined]
    if data.size == 0:
        raise CodecError("compressed image has no data")
    return data


def _imdecode(data: np.ndarray, flags: int, what: str) -> np.ndarray:
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error as exc:
        raise CodecError(f"{what}: undecodable ({' '.join(str(exc).split())[:120]})") from None
    if img is None or img.size == 0:
        raise CodecError(f"{what}: not a readable JPEG or PNG ({data.size} bytes)")
    return img


def rgb_from_compressed(msg: object) -> np.ndarray:
    """A `compressed` colour image (JPEG or PNG, colour or grey) -> (H, W, 3) uint8 RGB."""
    img = _imdecode(_data(msg), cv2.IMREAD_COLOR, "compressed colour image")
    return np.ascontiguousarray(img[..., ::-1])


def labels_from_compressed(msg: object) -> np.ndarray:
    """A `compressed` label image -> (H, W) int64 class ids. PNG only: JPEG blurs ids."""
    _, codec = _split_format(str(msg.format))  # type: ignore[attr-defined]
    if "png" not in codec:
        raise CodecError(f"compressed label image in format {msg.format!r}: labels need a lossless PNG")  # type: ignore[attr-defined]
    img = _imdecode(_data(msg), cv2.IMREAD_UNCHANGED, "compressed label image")
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise CodecError(f"compressed label image is {img.dtype} with shape {img.shape}, expected one "
                         "8- or 16-bit channel")
    return img.astype(np.int64)


def depth_from_compressed(msg: object) -> np.ndarray:
    """A `compressedDepth` image (or a `compressed` 16-bit PNG in millimetres) -> (H, W) float32
    metres, 0 where there is no depth."""
    fmt = str(msg.format)  # type: ignore[attr-defined]
    encoding, codec = _split_format(fmt)
    data = _data(msg)
    if "compresseddepth" not in codec:  # image_transport's `compressed` plugin: the PNG of a 16UC1 image
        if "png" not in codec:
            raise CodecError(f"compressed depth image in format {fmt!r}: expected compressedDepth or a 16-bit PNG")
        img = _imdecode(data, cv2.IMREAD_UNCHANGED, "compressed depth image")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise CodecError(f"compressed depth image is {img.dtype} with shape {img.shape}, expected 16-bit "
                             "millimetres")
        return img.astype(np.float32) / 1000.0
    if data.size <= HEADER_BYTES:
        raise CodecError(f"compressedDepth image of {data.size} bytes has no image after its header")
    _, quant_a, quant_b = struct.unpack("<iff", data[:HEADER_BYTES].tobytes())
    if "rvl" in codec:
        img = _rvl_image(data[HEADER_BYTES:])
    else:
        img = _imdecode(data[HEADER_BYTES:], cv2.IMREAD_UNCHANGED, "compressedDepth image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise CodecError(f"compressedDepth image is {img.dtype} with shape {img.shape}, expected 16-bit")
    if encoding in ("16UC1", "mono16"):
        return img.astype(np.float32) / 1000.0
    if encoding != "32FC1":
        raise CodecError(f"compressedDepth of a {encoding!r} image (expected 16UC1 or 32FC1)")
    if not (np.isfinite(quant_a) and np.isfinite(quant_b)) or quant_a <= 0:
        raise CodecError(f"compressedDepth header has invalid quantisation ({quant_a}, {quant_b})")
    inv = img.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(quant_a) / (inv - np.float32(quant_b))
    depth[(img == 0) | ~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


MAX_RVL_PIXELS = 1 << 24  # 4096 x 4096: a larger size in an RVL header is taken for damage
MAX_VLE_NIBBLES = 9  # 27 bits: a run of at most MAX_RVL_PIXELS (2**24) or a zigzag 16-bit delta (2**17)


def _rvl_image(payload: np.ndarray) -> np.ndarray:
    """(H, W) uint16 of a compressedDepth RVL payload: uint32 width, uint32 height, the stream."""
    if payload.size < 8:
        raise CodecError(f"compressedDepth rvl payload of {payload.size} bytes has no size")
    width, height = struct.unpack("<II", payload[:8].tobytes())
    if width == 0 or height == 0 or width * height > MAX_RVL_PIXELS:
        raise CodecError(f"compressedDepth rvl image claims a size of {width}x{height}")
    return rvl_decode(payload[8:].tobytes(), width * height).reshape(height, width)


def _vle_values(stream: bytes) -> np.ndarray:
    """Every variable-length value of an RVL stream, in order (int64). A value is a run of
    nibbles, most significant nibble of each little-endian uint32 word first, 3 payload bits
    each (the lowest first) and the high bit set on all but its last."""
    raw = np.frombuffer(stream[: len(stream) // 4 * 4], dtype=np.uint8).reshape(-1, 4)[:, ::-1]  # MSB first
    nibbles = np.stack([raw >> 4, raw & 0xF], axis=-1).reshape(-1)
    ends = np.flatnonzero(nibbles < 8)
    if ends.size == 0:
        raise CodecError("RVL stream holds no complete value")
    nibbles = nibbles[: ends[-1] + 1]  # the stream's last word is padded with zero nibbles: values 0
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts + 1
    if int(lengths.max()) > MAX_VLE_NIBBLES:
        raise CodecError(f"RVL stream has a value of {int(lengths.max())} nibbles (at most {MAX_VLE_NIBBLES})")
    k = np.arange(nibbles.size, dtype=np.int32) - np.repeat(starts.astype(np.int32), lengths)
    return np.add.reduceat((nibbles & 7).astype(np.int32) << (3 * k), starts).astype(np.int64)


def rvl_decode(stream: bytes, n_pixels: int) -> np.ndarray:
    """The (n_pixels,) uint16 values of an RVL stream.

    The stream alternates a count of zero pixels, a count of non-zero pixels and that many
    zigzag-coded differences to the previous non-zero value (0 at the start).

    Raises:
        CodecError: a stream that is truncated, overruns `n_pixels`, or is not RVL.
    """
    values = _vle_values(stream)
    vals = values.tolist()
    runs: list[tuple[int, int, int]] = []  # (first pixel, pixels, index of its first difference)
    i = pos = 0
    while pos < n_pixels:  # one Python step per run: the counts decide where the differences are
        if i + 1 >= len(vals):
            raise CodecError(f"RVL stream ends after {pos} of {n_pixels} pixels")
        zeros, nonzeros = vals[i], vals[i + 1]
        i, pos = i + 2, pos + zeros
        if nonzeros:
            runs.append((pos, nonzeros, i))
            i, pos = i + nonzeros, pos + nonzeros
        if pos > n_pixels:
            raise CodecError(f"RVL stream overruns its {n_pixels} pixels")
        if i > len(vals):
            raise CodecError(f"RVL stream ends within a run, before pixel {pos} of {n_pixels}")
    out = np.zeros(n_pixels, np.uint16)
    if not runs:
        return out
    first_px, counts, first_val = (np.array(c, dtype=np.int64) for c in zip(*runs))
    within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    positive = values[np.repeat(first_val, counts) + within]
    delta = (positive >> 1) ^ -(positive & 1)
    out[np.repeat(first_px, counts) + within] = (np.cumsum(delta) & 0xFFFF).astype(np.uint16)
    return out


def rvl_encode(pixels: np.ndarray) -> bytes:
    """The RVL stream of (N,) uint16 values: the plain per-pixel reference of the codec (slow;
    for tests and small images)."""
    nibbles: list[int] = []

    def vle(value: int) -> None:
        while True:
            nibble, value = value & 7, value >> 3
            nibbles.append(nibble | (8 if value else 0))
            if not value:
                return

    flat = [int(v) for v in np.asarray(pixels, np.uint16).ravel()]
    i, previous = 0, 0
    while i < len(flat):
        zeros = 0
        while i < len(flat) and flat[i] == 0:
            i, zeros = i + 1, zeros + 1
        vle(zeros)
        nonzeros = 0
        while i + nonzeros < len(flat) and flat[i + nonzeros] != 0:
            nonzeros += 1
        vle(nonzeros)
        for _ in range(nonzeros):
            delta = flat[i] - previous
            vle((delta << 1) ^ (-1 if delta < 0 else 0))
            previous = flat[i]
            i += 1
    nibbles += [0] * (-len(nibbles) % 8)
    words = [int("".join(f"{n:x}" for n in nibbles[j:j + 8]), 16) for j in range(0, len(nibbles), 8)]
    return np.array(words, dtype="<u4").tobytes()


def compressed_depth_data(depth: np.ndarray, encoding: str, depth_max_m: float = DEPTH_MAX_M,
                          depth_quantization: float = DEPTH_QUANTIZATION, codec: str = "png") -> tuple[str, bytes]:
    """(format, data) of a depth image as the `compressedDepth` plugin publishes it.

    Args:
        depth: (H, W) uint16 millimetres ("16UC1") or float32 metres ("32FC1", NaN or 0: none).
        encoding: "16UC1" or "32FC1".
        depth_max_m: depths at or beyond this are dropped (both encodings, as the plugin does).
        depth_quantization: the plugin's `depth_quantization` (32FC1 only).
        codec: "png" (the plugin's default) or "rvl" (`rvl_encode`: slow, small images).
    """
    if codec not in ("png", "rvl"):
        raise ValueError(f"codec must be png or rvl, got {codec!r}")
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    quant_a = quant_b = 0.0
    if encoding == "16UC1":
        inv = depth.astype(np.uint16).copy()
        inv[inv > np.uint16(min(65535, int(depth_max_m * 1000.0)))] = 0
    elif encoding == "32FC1":
        quant_a = float(np.float32(depth_quantization * (depth_quantization + 1.0)))
        quant_b = float(np.float32(1.0 - quant_a / depth_max_m))
        d = np.nan_to_num(depth.astype(np.float32), nan=np.inf)
        valid = (d > 0) & (d < depth_max_m)
        inv = np.zeros(d.shape, np.uint16)
        with np.errstate(divide="ignore"):
            inv[valid] = (np.float32(quant_a) / d[valid] + np.float32(quant_b)).astype(np.uint16)  # truncation, as in C
    else:
        raise ValueError(f"compressedDepth takes 16UC1 or 32FC1, got {encoding!r}")
    if codec == "rvl":
        body = struct.pack("<II", inv.shape[1], inv.shape[0]) + rvl_encode(inv)
    else:
        ok, png = cv2.imencode(".png", inv)
        if not ok:
            raise ValueError("PNG encoding failed")
        body = png.tobytes()
    return f"{encoding}; compressedDepth {codec}", struct.pack("<iff", INV_DEPTH, quant_a, quant_b) + body


def compressed_image_data(pixels: np.ndarray, codec: str = "jpeg", encoding: str = "rgb8",
                          quality: int = 95) -> tuple[str, bytes]:
    """(format, data) of an image as the `compressed` plugin publishes it.

    Args:
        pixels: (H, W, 3) uint8 RGB, or (H, W) uint8 / uint16 (grey, labels, millimetres).
        codec: "jpeg" or "png".
        encoding: the source encoding the format names ("rgb8", "mono8", "16UC1", ...).
        quality: JPEG quality.
    """
    if codec not in ("jpeg", "png"):
        raise ValueError(f"codec must be jpeg or png, got {codec!r}")
    img = pixels[..., ::-1] if pixels.ndim == 3 else pixels  # OpenCV writes BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if codec == "jpeg" else ".png", np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"{codec} encoding failed")
    target = "bgr8" if pixels.ndim == 3 else encoding
    return f"{encoding}; {codec} compressed {target}", buf.tobytes()
