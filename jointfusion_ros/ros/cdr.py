"""Fast CDR serialisation of mesh MarkerArrays with numpy.

rclpy builds a `geometry_msgs/Point` object per vertex for `Marker.points` (about 4 s for a
370k-triangle map here) and has no numpy path for sequences of messages. The node therefore
writes the CDR bytes of its TRIANGLE_LIST markers directly (little-endian CDR, the encoding
rmw_fastrtps uses) and publishes them as a serialised message; a test checks the bytes against
`rclpy.serialization.serialize_message` and that they deserialise to the same message.
"""

from __future__ import annotations

import struct

import numpy as np

from jointfusion_ros.core.meshing import ChunkKey, Mesh

_ADD, _DELETE, _TRIANGLE_LIST = 0, 2, 11


class CdrWriter:
    """Little-endian CDR (XCDR1) writer; alignment counts from after the 4-byte header."""

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def align(self, n: int) -> None:
        self.buf += b"\x00" * ((-(len(self.buf) - 4)) % n)

    def u8(self, v: int) -> None:
        self.buf += struct.pack("<B", v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def f64s(self, *vals: float) -> None:
        self.align(8)
        self.buf += struct.pack(f"<{len(vals)}d", *vals)

    def f32s(self, *vals: float) -> None:
        self.align(4)
        self.buf += struct.pack(f"<{len(vals)}f", *vals)

    def string(self, s: str) -> None:
        data = s.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self.buf += data

    def array(self, arr: np.ndarray, item_align: int) -> None:
        """A sequence of fixed-size elements given as an (N, ...) array already in wire dtype."""
        self.u32(int(arr.shape[0]))
        if arr.shape[0]:
            self.align(item_align)
            self.buf += np.ascontiguousarray(arr).tobytes()

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.i32(int(stamp_ns // 1_000_000_000))
        self.u32(int(stamp_ns % 1_000_000_000))
        self.string(frame_id)


def _marker(w: CdrWriter, mesh: Mesh | None, marker_id: int, stamp_ns: int, frame_id: str, ns: str,
            origin: tuple[float, float, float]) -> None:
    w.header(stamp_ns, frame_id)
    w.string(ns)
    w.i32(marker_id)
    w.i32(_TRIANGLE_LIST if mesh is not None else 0)
    w.i32(_ADD if mesh is not None else _DELETE)
    w.f64s(*origin, 0.0, 0.0, 0.0, 1.0)  # pose: the map origin (points are in map coordinates)
    w.f64s(*((1.0, 1.0, 1.0) if mesh is not None else (0.0, 0.0, 0.0)))  # scale
    w.f32s(*((1.0, 1.0, 1.0, 1.0) if mesh is not None else (0.0, 0.0, 0.0, 0.0)))  # color
    w.i32(0)  # lifetime
    w.u32(0)
    w.u8(0)  # frame_locked
    if mesh is not None:
        idx = mesh.faces.reshape(-1)
        w.array(mesh.vertices[idx].astype("<f8"), 8)
        rgba = np.empty((idx.shape[0], 4), "<f4")
        rgba[:, :3] = mesh.colors[idx] / np.float32(255.0)
        rgba[:, 3] = 1.0
        w.array(rgba, 4)
    else:
        w.array(np.zeros((0, 3), "<f8"), 8)
        w.array(np.zeros((0, 4), "<f4"), 4)
    w.string("")  # texture_resource
    w.header(0, "")  # texture (CompressedImage)
    w.string("")
    w.array(np.zeros(0, np.uint8), 1)
    w.array(np.zeros((0, 2), "<f4"), 4)  # uv_coordinates
    w.string("")  # text
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.array(np.zeros(0, np.uint8), 1)  # mesh_file.data
    w.u8(0)  # mesh_use_embedded_materials


def mesh_marker_array_cdr(updated: dict[ChunkKey, Mesh], removed: list[ChunkKey], ids: dict[ChunkKey, int],
                          stamp_ns: int, frame_id: str, ns: str = "mesh",
                          origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    """Serialised visualization_msgs/MarkerArray: ADD per updated chunk, DELETE per removed one.

    Args:
        ids: the marker id of every chunk key used.
        origin_m: the map origin in `frame_id`, the markers' pose (their points are relative to
            it, so float64 world coordinates stay exact far from the world origin).
    """
    w = CdrWriter()
    w.u32(len(updated) + len(removed))
    origin = tuple(float(v) for v in origin_m)
    for key in sorted(updated):
        _marker(w, updated[key], ids[key], stamp_ns, frame_id, ns, origin)
    for key in sorted(removed):
        _marker(w, None, ids[key], stamp_ns, frame_id, ns, origin)
    return bytes(w.buf)
