"""image_transport's CompressedImage (`compressed`, `compressedDepth`) decoded as the raw images are,
for rclpy and rosbags messages, and replayed from a bag into the same map."""

import json
import struct
import subprocess
import sys

import cv2
import numpy as np
import pytest
from ros_helpers import room_frames

from jointfusion_ros.data import bags
from jointfusion_ros.evaluation.io import read_labelled_ply
from jointfusion_ros.data import compressed_images as compressed
from jointfusion_ros.ros import decode
from jointfusion_ros.ros.replay import detect_topics

rng = np.random.default_rng(3)


def _msg(make, fmt_data):
    """A CompressedImage of `(format, data)` as rclpy or rosbags builds it."""
    if make == "rosbags":
        return bags.compressed_image(fmt_data, 5, "cam")
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage(format=fmt_data[0])
    msg.header.frame_id = "cam"
    msg.data = fmt_data[1]
    return msg


@pytest.mark.parametrize("make", ["rclpy", "rosbags"])
def test_compressed_depth_decodes_as_the_plugin_encodes(make):
    mm = rng.integers(300, 9000, (30, 40)).astype(np.uint16)
    mm[0, :5] = 0
    msg = _msg(make, compressed.compressed_depth_data(mm, "16UC1"))
    assert msg.format == "16UC1; compressedDepth png" and decode.is_compressed(msg)
    assert np.array_equal(decode.depth_from_image(msg), mm.astype(np.float32) / 1000.0)  # lossless
    # the layout by hand: the 12-byte header (format 0, no quantisation for 16 bits), then the PNG
    ok, png = cv2.imencode(".png", mm)
    by_hand = _msg(make, ("16UC1; compressedDepth", struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()))
    assert np.array_equal(decode.depth_from_image(by_hand), mm / np.float32(1000.0))
    # 32FC1: quantised inverse depth (A = 100 * 101, B = 1 - A / 10 at the plugin's defaults);
    # a step of v is d^2 / A: 0.9 mm at 3 m
    metres = rng.uniform(0.3, 4.0, (30, 40)).astype(np.float32)
    metres[1, 1], metres[2, 2], metres[3, 3] = np.nan, 0.0, 12.0  # none, none, beyond depth_max
    msg = _msg(make, compressed.compressed_depth_data(metres, "32FC1"))
    assert msg.format == "32FC1; compressedDepth png"
    a, b = struct.unpack("<iff", bytes(msg.data[:12]))[1:]
    assert a == pytest.approx(10100.0) and b == pytest.approx(1.0 - 10100.0 / 10.0)
    d = decode.depth_from_image(msg)
    assert d[1, 1] == 0 and d[2, 2] == 0 and d[3, 3] == 0
    valid = metres > 0
    valid[1, 1] = valid[3, 3] = False
    err = np.abs(d[valid] - metres[valid])
    assert err.max() <= 1.05 * float(np.max(metres[valid] ** 2 / a)) and np.median(err) < 0.001


def test_rvl_decodes_the_codec_by_hand_and_round_trips_its_reference_encoder():
    # [0, 0, 5, 7, 0]: zeros 2, non-zeros 2, deltas +5 (zigzag 10: nibbles 0xA, 0x1) and +2 (4),
    # zeros 1, non-zeros 0; nibbles 2 2 A 1 4 1 0 and a pad nibble, most significant first
    by_hand = struct.pack("<I", 0x22A14100)
    assert compressed.rvl_encode(np.array([0, 0, 5, 7, 0], np.uint16)) == by_hand
    assert compressed.rvl_decode(by_hand, 5).tolist() == [0, 0, 5, 7, 0]
    for trial in range(30):  # runs of random lengths and values, as the codec's own test; big jumps too
        n = int(rng.integers(1, 2000))
        x = np.zeros(n, np.uint16)
        i = 0
        while i < n:
            length = min(int(rng.integers(1, 10)), n - i)
            x[i:i + length] = rng.integers(0, 10) if rng.random() < 0.5 else rng.integers(0, 65536)
            i += length
        assert np.array_equal(compressed.rvl_decode(compressed.rvl_encode(x), n), x), trial
    assert not compressed.rvl_decode(compressed.rvl_encode(np.zeros(100, np.uint16)), 100).any()
    stream = compressed.rvl_encode(np.arange(1, 50, dtype=np.uint16))
    with pytest.raises(compressed.CodecError, match="ends within a run"):
        compressed.rvl_decode(stream[:4], 49)
    with pytest.raises(compressed.CodecError, match="ends after 49"):
        compressed.rvl_decode(stream, 60)
    with pytest.raises(compressed.CodecError, match="overruns"):
        compressed.rvl_decode(stream, 20)
    with pytest.raises(compressed.CodecError, match="nibbles"):
        compressed.rvl_decode(struct.pack("<II", 0xFFFFFFFF, 0xFFFF0000), 10)  # 12 continued nibbles


@pytest.mark.parametrize("make", ["rclpy", "rosbags"])
def test_compressed_depth_with_rvl(make):
    mm = rng.integers(300, 9000, (12, 17)).astype(np.uint16)
    mm[rng.random(mm.shape) < 0.1] = 0
    msg = _msg(make, compressed.compressed_depth_data(mm, "16UC1", codec="rvl"))
    assert msg.format == "16UC1; compressedDepth rvl"
    assert np.array_equal(decode.depth_from_image(msg), mm / np.float32(1000.0))
    metres = mm.astype(np.float32) / 1000.0
    png = decode.depth_from_image(_msg(make, compressed.compressed_depth_data(metres, "32FC1")))
    rvl = decode.depth_from_image(_msg(make, compressed.compressed_depth_data(metres, "32FC1", codec="rvl")))
    assert np.array_equal(png, rvl) and np.array_equal(rvl == 0, mm == 0)  # the same quantised values


@pytest.mark.parametrize("make", ["rclpy", "rosbags"])
def test_compressed_colour_and_labels(make):
    yy, xx = np.mgrid[0:24, 0:32]
    rgb = np.dstack([xx * 8, yy * 10, (xx + yy) * 4]).astype(np.uint8)  # smooth, as camera images are
    assert np.array_equal(decode.rgb_from_image(_msg(make, compressed.compressed_image_data(rgb, "png"))), rgb)
    jpeg = _msg(make, compressed.compressed_image_data(rgb, "jpeg"))
    assert jpeg.format == "rgb8; jpeg compressed bgr8"
    got = decode.rgb_from_image(jpeg)
    assert got.shape == rgb.shape and np.abs(got.astype(int) - rgb).mean() < 3.0  # RGB order, not BGR
    grey = decode.rgb_from_image(_msg(make, compressed.compressed_image_data(rgb[..., 1].copy(), "png", "mono8")))
    assert grey.shape == (24, 32, 3) and np.array_equal(grey[..., 0], rgb[..., 1])
    old_driver = _msg(make, ("jpeg", bytes(jpeg.data)))  # the format names only the codec
    assert np.array_equal(decode.rgb_from_image(old_driver), got)
    labels = rng.integers(0, 21, (24, 32))
    for dtype, enc in ((np.uint8, "mono8"), (np.uint16, "16UC1")):
        msg = _msg(make, compressed.compressed_image_data(labels.astype(dtype), "png", enc))
        assert np.array_equal(decode.labels_from_image(msg), labels)


@pytest.mark.parametrize("make", ["rclpy", "rosbags"])
def test_bad_compressed_images_are_one_line_errors(make):
    mm = np.full((8, 8), 1500, np.uint16)
    fmt, data = compressed.compressed_depth_data(mm, "16UC1")
    cases = [
        (decode.depth_from_image, (fmt, data[:12]), "no image after its header"),
        (decode.depth_from_image, (fmt, data[:12] + b"not a png at all"), "not a readable"),
        (decode.depth_from_image, ("16UC1; compressedDepth rvl", data[:12] + b"\x01\x00"), "no size"),
        (decode.depth_from_image, ("16UC1; compressedDepth rvl", data[:12] + struct.pack("<II", 9000, 9000)
                                   + b"\x00" * 8), "claims a size"),
        (decode.depth_from_image, ("16UC1; compressedDepth rvl", data[:12] + struct.pack("<II", 8, 8)
                                   + b"\xff" * 16), "RVL stream"),
        (decode.depth_from_image, ("8UC1; compressedDepth png", data), "expected 16UC1 or 32FC1"),
        (decode.depth_from_image, ("32FC1; compressedDepth png", struct.pack("<iff", 0, float("nan"), 0.0)
                                   + data[12:]), "invalid quantisation"),
        (decode.depth_from_image, compressed.compressed_image_data(np.zeros((8, 8, 3), np.uint8), "jpeg"),
         "expected compressedDepth"),
        (decode.depth_from_image, compressed.compressed_image_data(np.zeros((8, 8, 3), np.uint8), "png"),
         "expected 16-bit"),
        (decode.depth_from_image, (fmt, b""), "no data"),
        (decode.rgb_from_image, ("jpeg", b"\xff\xd8\xff garbage"), "not a readable"),
        (decode.labels_from_image, compressed.compressed_image_data(np.zeros((8, 8), np.uint8), "jpeg", "mono8"),
         "lossless PNG"),
        (decode.labels_from_image, compressed.compressed_image_data(np.zeros((8, 8, 3), np.uint8), "png"),
         "one 8- or 16-bit channel"),
        (decode.confidence_from_image, (fmt, data), "publish it raw"),
    ]
    for fn, fmt_data, match in cases:
        with pytest.raises(decode.ConversionError, match=match) as err:
            fn(_msg(make, fmt_data))
        assert "\n" not in str(err.value)


def test_replay_maps_a_compressed_bag_as_its_raw_twin(tmp_path):
    """PNG everywhere is lossless: the same map, bit for bit; JPEG colour keeps the geometry and the
    labels and moves only the colours. Topics are found by type, raw before compressed."""
    frames = room_frames(n=8, size=96)
    paths = {kind: bags.write_bag(tmp_path / kind, frames, compression=None if kind == "raw" else kind)
             for kind in ("raw", "png", "jpeg")}
    topics = detect_topics(str(paths["png"]), semantics="topic")
    assert (topics.depth, topics.color, topics.labels, topics.confidence) == (
        "/camera/depth/image_raw/compressedDepth", "/camera/color/image_raw/compressed",
        "/camera/semantic/image_raw/compressed", "/camera/semantic/confidence")
    meshes = {}
    for kind, bag in paths.items():
        r = subprocess.run([sys.executable, "-m", "jointfusion_ros.cli", "replay", str(bag), "--out",
                            str(tmp_path / f"out_{kind}"), "--voxel-size", "0.02", "--semantics", "topic",
                            "--min-weight", "0.5", "--color-mode", "rgb", "--quiet"], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        metrics = json.loads((tmp_path / f"out_{kind}" / "metrics.json").read_text())
        assert metrics["frames_processed"] == 8 and metrics["frames_dropped"] == 0, metrics
        meshes[kind] = read_labelled_ply(tmp_path / f"out_{kind}" / "mesh.ply")
    raw = meshes["raw"]
    assert len(raw.vertices) > 1000
    for kind in ("png", "jpeg"):
        m = meshes[kind]
        assert np.array_equal(m.vertices, raw.vertices) and np.array_equal(m.faces, raw.faces), kind
        assert np.array_equal(m.labels, raw.labels), kind
    assert np.array_equal(meshes["png"].colors, raw.colors)
    assert 0 < np.abs(meshes["jpeg"].colors.astype(int) - raw.colors).mean() < 4.0


def test_a_bag_with_both_transports_replays_the_raw_images(tmp_path):
    """A driver recorded with every transport: the raw topics win, no 'several topics' error."""
    from rosbags.rosbag2 import Reader, Writer

    frames = room_frames(n=3, size=48, with_semantics=False)
    raw, packed = bags.write_bag(tmp_path / "raw", frames), bags.write_bag(tmp_path / "png", frames, compression="png")
    both = tmp_path / "both"
    with Writer(both, version=9) as writer:
        conns = {}
        for src in (raw, packed):
            with Reader(src) as reader:
                for conn, t, data in reader.messages():
                    if conn.topic not in conns:
                        conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=bags.TYPESTORE)
                    writer.write(conns[conn.topic], t, data)
    topics = detect_topics(str(both))
    assert (topics.depth, topics.color) == ("/camera/depth/image_raw", "/camera/color/image_raw")
    only_depth = detect_topics(str(packed), color="/camera/color/image_raw/compressed")
    assert only_depth.depth == "/camera/depth/image_raw/compressedDepth"


def test_random_bytes_are_conversion_errors_never_crashes():
    """Damaged payloads behind valid-looking headers: every decoder answers with a ConversionError
    (the dispatcher's counted bad message) or an image, never another exception."""
    fuzz = np.random.default_rng(11)
    header = struct.pack("<iff", 0, 10100.0, -1009.0)
    for trial in range(300):
        junk = fuzz.integers(0, 256, int(fuzz.integers(0, 64)), dtype=np.uint8).tobytes()
        size = struct.pack("<II", int(fuzz.integers(1, 40)), int(fuzz.integers(1, 40)))
        for fmt, data, fn in (("16UC1; compressedDepth rvl", header + size + junk, decode.depth_from_image),
                              ("32FC1; compressedDepth rvl", header + size + junk, decode.depth_from_image),
                              ("32FC1; compressedDepth png", header + junk, decode.depth_from_image),
                              ("rgb8; jpeg compressed bgr8", junk, decode.rgb_from_image),
                              ("16UC1; png compressed 16UC1", junk, decode.labels_from_image)):
            try:
                out = fn(bags.compressed_image((fmt, data), 0, "c"))
            except decode.ConversionError as exc:
                assert "\n" not in str(exc)
            else:
                assert out.ndim >= 2 and (fn is not decode.depth_from_image or np.isfinite(out).all()), (trial, fmt)
