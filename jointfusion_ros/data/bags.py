"""rosbag2 bags (MCAP or sqlite3) of RGB-D sequences, written and read with `rosbags`.

Bags written here carry `metadata.yaml`, so ROS 2 tools open them, and use the topics of
DESIGN.md §4.3. Messages are the Jazzy definitions from the rosbags type store.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from jointfusion_ros.core.frame import FrameArrays
from jointfusion_ros.core.transforms import quaternion_from_matrix
from jointfusion_ros.data import mcap_stream

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# REP 103: the optical frame (x right, y down, z forward) in the camera body frame (x forward,
# y left, z up): T_link_optical.
T_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


class BagError(RuntimeError):
    """A bag that cannot be opened or read."""


@dataclass(frozen=True)
class BagTopics:
    depth: str = "/camera/depth/image_raw"
    color: str = "/camera/color/image_raw"
    info: str = "/camera/depth/camera_info"
    pose: str = "/camera/pose"
    labels: str = "/camera/semantic/image_raw"
    confidence: str = "/camera/semantic/confidence"


def _header(stamp_ns: int, frame_id: str):  # noqa: ANN202 - rosbags dataclasses
    Header = TYPESTORE.types["std_msgs/msg/Header"]
    Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
    return Header(stamp=Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
                  frame_id=frame_id)


def image(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str):  # noqa: ANN201
    """A rosbags sensor_msgs/Image from an array already in `encoding`'s dtype and channels."""
    data = np.ascontiguousarray(pixels)
    if data.dtype.byteorder == ">":
        data = data.astype(data.dtype.newbyteorder("<"))
    h, w = data.shape[:2]
    channels = data.shape[2] if data.ndim == 3 else 1
    return TYPESTORE.types[IMAGE](
        header=_header(stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
        step=w * channels * data.itemsize, data=data.view(np.uint8).reshape(-1))


def compressed_image(fmt_data: tuple[str, bytes], stamp_ns: int, frame_id: str):  # noqa: ANN201
    """A rosbags sensor_msgs/CompressedImage from `(format, data)` (`data.compressed_images`' encoders)."""
    fmt, data = fmt_data
    return TYPESTORE.types[COMPRESSED_IMAGE](header=_header(stamp_ns, frame_id), format=fmt,
                                             data=np.frombuffer(data, dtype=np.uint8))


def camera_info(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str):  # noqa: ANN201
    Info = TYPESTORE.types[CAMERA_INFO]
    ROI = TYPESTORE.types["sensor_msgs/msg/RegionOfInterest"]
    P = np.zeros((3, 4))
    P[:3, :3] = K
    return Info(header=_header(stamp_ns, frame_id), height=height, width=width, distortion_model="plumb_bob",
                d=np.zeros(5), k=np.asarray(K, np.float64).reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
                binning_x=0, binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def pose_stamped(T_W_C: np.ndarray, stamp_ns: int, frame_id: str):  # noqa: ANN201
    t = TYPESTORE.types
    q = quaternion_from_matrix(T_W_C[:3, :3])
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(T_W_C[0, 3]), y=float(T_W_C[1, 3]), z=float(T_W_C[2, 3])),
        orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    return t[POSE](header=_header(stamp_ns, frame_id), pose=pose)


def tf_message(links: Iterable[tuple[str, str, np.ndarray]], stamp_ns: int):  # noqa: ANN201
    """A tf2_msgs/TFMessage of (parent, child, T_parent_child) links, all at one stamp."""
    t = TYPESTORE.types
    transforms = []
    for parent, child, T in links:
        q = quaternion_from_matrix(T[:3, :3])
        transforms.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(stamp_ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3])))))
    return t[TF_MESSAGE](transforms=transforms)


def write_bag(path: str | Path, frames: Iterable[FrameArrays], topics: BagTopics = BagTopics(),
              depth_encoding: str = "16UC1", storage: str = "mcap", camera_frame: str = "camera_optical",
              world_frame: str = "map", tf_link: str | None = None, compression: str | None = None) -> Path:
    """Write a rosbag2 directory with depth, colour, camera info, pose and semantic topics.

    Args:
        path: the bag directory to create (must not exist).
        frames: the time steps.
        topics: topic names.
        depth_encoding: "16UC1" (millimetres) or "32FC1" (metres).
        storage: "mcap" or "sqlite3".
        camera_frame: the images' `frame_id` (the optical frame whose pose is `T_W_C`).
        world_frame: the poses' `frame_id`.
        tf_link: also write `/tf` (`world_frame -> tf_link`, per frame) and `/tf_static`
            (`tf_link -> camera_frame`, the REP 103 optical rotation), as a robot's driver
            publishes them; None writes no TF.
        compression: None (raw sensor_msgs/Image), or "png" / "jpeg": the images as
            image_transport's plugins publish them (sensor_msgs/CompressedImage on the topics
            with their transport's suffix: depth `<depth>/compressedDepth` (PNG), colour
            `<color>/compressed` in this codec, labels `<labels>/compressed` (PNG); confidence
            stays raw, no plugin carries 32FC1 but compressedDepth).
    """
    if depth_encoding not in ("16UC1", "32FC1"):
        raise ValueError(f"depth_encoding must be 16UC1 or 32FC1, got {depth_encoding!r}")
    if compression not in (None, "png", "jpeg"):
        raise ValueError(f"compression must be None, png or jpeg, got {compression!r}")
    if compression is not None:
        from jointfusion_ros.data.compressed_images import compressed_depth_data, compressed_image_data
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    path = Path(path)
    conns: dict[str, object] = {}
    with Writer(path, version=9, storage_plugin=plugin) as writer:

        def put(topic: str, msgtype: str, msg: object, stamp: int) -> None:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            writer.write(conns[topic], stamp, TYPESTORE.serialize_cdr(msg, msgtype))

        for i, f in enumerate(frames):
            h, w = f.depth_m.shape
            if tf_link is not None:
                if i == 0:
                    put("/tf_static", TF_MESSAGE, tf_message([(tf_link, camera_frame, T_LINK_OPTICAL)], f.stamp_ns),
                        f.stamp_ns)
                put("/tf", TF_MESSAGE, tf_message([(world_frame, tf_link, f.T_W_C @ np.linalg.inv(T_LINK_OPTICAL))],
                                                  f.stamp_ns), f.stamp_ns)
            if depth_encoding == "16UC1":
                depth = np.clip(np.round(np.nan_to_num(f.depth_m, nan=0.0) * 1000.0), 0, 65535).astype(np.uint16)
            else:
                depth = f.depth_m.astype(np.float32)
            put(topics.info, CAMERA_INFO, camera_info(f.K, w, h, f.stamp_ns, camera_frame), f.stamp_ns)
            put(topics.pose, POSE, pose_stamped(f.T_W_C, f.stamp_ns, world_frame), f.stamp_ns)
            if compression is None:
                put(topics.depth, IMAGE, image(depth, depth_encoding, f.stamp_ns, camera_frame), f.stamp_ns)
            else:
                packed = compressed_image(compressed_depth_data(depth, depth_encoding), f.stamp_ns, camera_frame)
                put(f"{topics.depth}/compressedDepth", COMPRESSED_IMAGE, packed, f.stamp_ns)
            if f.rgb is not None and compression is None:
                put(topics.color, IMAGE, image(f.rgb.astype(np.uint8), "rgb8", f.stamp_ns, camera_frame), f.stamp_ns)
            elif f.rgb is not None:
                put(f"{topics.color}/compressed", COMPRESSED_IMAGE, compressed_image(
                    compressed_image_data(f.rgb.astype(np.uint8), compression), f.stamp_ns, camera_frame), f.stamp_ns)
            if f.labels is not None and compression is None:
                put(topics.labels, IMAGE, image(f.labels.astype(np.uint16), "16UC1", f.stamp_ns, camera_frame),
                    f.stamp_ns)
            elif f.labels is not None:
                put(f"{topics.labels}/compressed", COMPRESSED_IMAGE, compressed_image(
                    compressed_image_data(f.labels.astype(np.uint16), "png", "16UC1"), f.stamp_ns, camera_frame),
                    f.stamp_ns)
            if f.confidence is not None:
                put(topics.confidence, IMAGE, image(f.confidence.astype(np.float32), "32FC1", f.stamp_ns,
                                                    camera_frame), f.stamp_ns)
    if plugin == StoragePlugin.MCAP:
        for mcap_file in path.glob("*.mcap"):
            add_chunk_crcs(mcap_file)
    return path


MCAP_MAGIC = b"\x89MCAP0\r\n"


def add_chunk_crcs(mcap_path: Path) -> int:
    """Fill in the CRC-32 of every uncompressed chunk of an MCAP file, in place; returns how many.

    rosbags' MCAP writer stores 0 ("no checksum") there, so a damaged bag would replay silently with a
    different map; `ros2 bag record` and the `mcap` library store the checksum, and readers
    (rosbags, mcap) verify it. Chunk layout (MCAP spec): opcode 0x06, u64 length, then u64 start,
    u64 end, u64 uncompressed size, u32 crc, string compression, u64 size, records.
    """
    import struct
    from binascii import crc32

    n = 0
    with mcap_path.open("r+b") as f:
        if f.read(8) != MCAP_MAGIC:
            raise BagError(f"{mcap_path}: not an MCAP file")
        while True:
            head = f.read(9)
            if len(head) < 9:
                break
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            body_at = f.tell()
            if op == 0x06:
                f.seek(body_at + 24)
                crc_at = f.tell()
                f.seek(4, 1)
                (clen,) = struct.unpack("<I", f.read(4))
                compression = f.read(clen)
                (size,) = struct.unpack("<Q", f.read(8))
                if compression == b"":
                    crc = crc32(f.read(size))
                    f.seek(crc_at)
                    f.write(struct.pack("<I", crc))
                    n += 1
            elif op == 0x02:  # footer
                break
            f.seek(body_at + length)
    return n


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    raw: bytes

    def decode(self) -> object:
        return TYPESTORE.deserialize_cdr(self.raw, self.msgtype)


UNFINISHED_HINT = "an unfinished recording, without its summary: --skip-corrupt reads the messages it holds"


def _unfinished(path: str | Path) -> list[str]:
    """Names of the bag's MCAP files that end without their summary."""
    return [f.name for f in _mcap_files(Path(path)) if mcap_stream.is_unfinished(f)]


def _bag_error(text: str, path: str | Path) -> BagError:
    """A one-line error about the bag, naming an unfinished MCAP recording as such."""
    return BagError(text + (f" ({UNFINISHED_HINT})" if _unfinished(path) else ""))


def _open_error(path: str | Path, exc: Exception) -> BagError:
    """The one-line error of a bag that does not open."""
    return _bag_error(f"cannot open bag {path}: {exc}", path)


def require_finished(path: str | Path) -> None:
    """Raise the one-line `BagError` of an unfinished MCAP recording (before any message is read).

    Raises:
        BagError: one of the bag's MCAP files has no summary and footer.
    """
    unfinished = _unfinished(path)
    if unfinished:
        raise BagError(f"cannot read bag {path}: {', '.join(unfinished)} ends without its summary ({UNFINISHED_HINT})")


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> message type of a bag (of an unfinished MCAP recording: of its readable part)."""
    try:
        with Reader(Path(path)) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as exc:  # rosbags raises several types for unreadable bags
        scanned = mcap_stream.messages_by_topic(_mcap_files(Path(path)))
        if scanned is not None:
            return {topic: msgtype for topic, (msgtype, _) in scanned.items()}
        raise _open_error(path, exc) from None


@dataclass
class BagDamage:
    """What `read_bag(..., damage=...)` skipped: MCAP chunks whose checksum or compression is broken."""

    chunks: int = 0
    first: str = ""

    def add(self, text: str) -> None:
        self.chunks += 1
        self.first = self.first or text


def split_order(file: Path) -> tuple[str, int, str]:
    """Sort key of a split bag's files: `bag_2.mcap` before `bag_10.mcap` (rosbag2 numbers its
    splits `<name>_<index>`; a name sort put the eleventh split after the second)."""
    stem = file.stem
    digits = len(stem) - len(stem.rstrip("0123456789"))
    return (stem[: len(stem) - digits], int(stem[len(stem) - digits:]) if digits else -1, file.name)


def _mcap_files(path: Path) -> list[Path]:
    """The MCAP file, or a bag directory's MCAP files in split order."""
    return [path] if path.suffix == ".mcap" else sorted(path.glob("*.mcap"), key=split_order) if path.is_dir() else []


def _read_mcap_skipping(files: list[Path], topics: set[str] | None, damage: BagDamage) -> Iterator[BagMessage]:
    """Messages of MCAP files in log-time order, chunk by chunk from the summary's chunk index;
    a chunk that fails its CRC or does not decompress is skipped and counted (the mcap library
    stops at the first bad chunk, which would lose the rest of the bag)."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    from mcap.data_stream import ReadDataStream

    for file in files:
        with file.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                raise BagError(f"{file}: no chunk index, cannot skip damaged chunks (replay without --skip-corrupt)")
            channels = {cid: c for cid, c in summary.channels.items() if topics is None or c.topic in topics}
            msgtype = {cid: summary.schemas[c.schema_id].name for cid, c in channels.items()}

            def chunks() -> Iterator[tuple[int, list[BagMessage]]]:
                for index in sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)):
                    try:
                        f.seek(index.chunk_start_offset + 1 + 8)
                        records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
                    except Exception as exc:  # CRC mismatch, truncation; zstd and lz4 raise their own types
                        damage.add(f"chunk at byte {index.chunk_start_offset}, log time "
                                   f"{index.message_start_time * 1e-9:.3f}-{index.message_end_time * 1e-9:.3f} s: "
                                   f"{exc}")
                        continue
                    yield index.message_start_time, [
                        BagMessage(channels[r.channel_id].topic, msgtype[r.channel_id], int(r.log_time), bytes(r.data))
                        for r in records if isinstance(r, Message) and r.channel_id in channels]

            yield from mcap_stream.in_log_time_order(chunks())


def bag_message_count(path: str | Path, topic: str) -> int:
    """Messages on `topic` by the bag's own index (no message is read; an unfinished MCAP
    recording has none, and its readable part is counted)."""
    try:
        with Reader(Path(path)) as reader:
            return sum(c.msgcount for c in reader.connections if c.topic == topic)
    except Exception as exc:  # rosbags raises several types for unreadable bags
        scanned = mcap_stream.messages_by_topic(_mcap_files(Path(path)))
        if scanned is not None:
            return scanned.get(topic, ("", 0))[1]
        raise _open_error(path, exc) from None


def read_bag(path: str | Path, topics: Iterable[str] | None = None,
             damage: BagDamage | None = None) -> Iterator[BagMessage]:
    """Messages in log-time order (raw CDR; `BagMessage.decode` deserialises).

    With `damage`, MCAP chunks that fail their checksum are skipped and counted there instead of
    ending the read with a `BagError`, and an unfinished MCAP recording (no summary: the recorder
    stopped) is read up to its cut (`mcap_stream`), the cut counted there too.
    """
    files = _mcap_files(Path(path)) if damage is not None else []
    if files:
        wanted = set(topics) if topics is not None else None
        if any(mcap_stream.is_unfinished(f) for f in files):
            for file in files:  # one after the other, as rosbags reads a split bag
                yield from (mcap_stream.read_unfinished(file, wanted, damage) if mcap_stream.is_unfinished(file)
                            else _read_mcap_skipping([file], wanted, damage))
            return
        yield from _read_mcap_skipping(files, wanted, damage)
        return
    try:
        reader = Reader(Path(path))
        reader.open()
    except Exception as exc:
        raise _open_error(path, exc) from None
    try:
        wanted = set(topics) if topics is not None else None
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        try:
            for conn, stamp, raw in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(raw))
        except Exception as exc:
            raise _bag_error(f"bag {path} is corrupt or truncated: {exc}", path) from None
    finally:
        reader.close()
