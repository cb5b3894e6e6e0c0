"""numpy / core -> ROS message conversions for the node's outputs and for `jointfusion play`."""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from jointfusion_ros.core.meshing import ChunkKey, Mesh
from jointfusion_ros.core.occupancy import OccupancyGrid2D

_ENCODING_DTYPES = {
    "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1), "mono8": (np.uint8, 1),
    "8UC1": (np.uint8, 1), "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
}

POINT_DTYPE = np.dtype({
    "names": ["x", "y", "z", "rgb", "confidence", "label"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "<u2"],
    "offsets": [0, 4, 8, 12, 16, 20],
    "itemsize": 24,
})


def time_msg(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=time_msg(stamp_ns), frame_id=frame_id)


def image_msg(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Image:
    """(H, W) or (H, W, C) array -> sensor_msgs/Image in `encoding`."""
    dtype, channels = _ENCODING_DTYPES[encoding]
    data = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder("<"))
    h, w = data.shape[:2]
    if (data.shape[2] if data.ndim == 3 else 1) != channels:
        raise ValueError(f"{encoding} needs {channels} channels, got shape {data.shape}")
    msg = Image(header=header(stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
                step=w * channels * data.itemsize)
    msg.data = data.tobytes()
    return msg


def pointcloud2_msg(points: Mesh, stamp_ns: int, frame_id: str) -> PointCloud2:
    """Surface points -> PointCloud2 with x, y, z, rgb (packed float), confidence, label (uint16)."""
    n = points.n_vertices
    cloud = np.zeros(n, dtype=POINT_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = points.vertices[:, 0], points.vertices[:, 1], points.vertices[:, 2]
    c = points.colors.astype(np.uint32)
    cloud["rgb"] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).view(np.float32) if n else np.zeros(0, np.float32)
    cloud["confidence"] = points.confidence
    cloud["label"] = np.clip(points.labels, 0, 65535)
    fields = [
        PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
        PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
        PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
        PointField(name="rgb", offset=12, datatype=PointField.FLOAT32, count=1),
        PointField(name="confidence", offset=16, datatype=PointField.FLOAT32, count=1),
        PointField(name="label", offset=20, datatype=PointField.UINT16, count=1),
    ]
    msg = PointCloud2(header=header(stamp_ns, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
                      point_step=POINT_DTYPE.itemsize, row_step=POINT_DTYPE.itemsize * n, is_dense=True)
    msg.data = cloud.tobytes()
    return msg


def points_from_pointcloud2(msg: PointCloud2) -> np.ndarray:
    """The inverse of `pointcloud2_msg` for our layout: a structured array (tests, tools)."""
    return np.frombuffer(bytes(msg.data), dtype=POINT_DTYPE, count=msg.width * msg.height)


class MarkerIds:
    """Stable int32 marker ids per mesh chunk."""

    def __init__(self) -> None:
        self._ids: dict[ChunkKey, int] = {}

    def get(self, key: ChunkKey) -> int:
        if key not in self._ids:
            self._ids[key] = len(self._ids)
        return self._ids[key]

    def known(self) -> dict[ChunkKey, int]:
        return dict(self._ids)


def mesh_marker(mesh: Mesh, marker_id: int, stamp_ns: int, frame_id: str, ns: str = "mesh") -> Marker:
    """One chunk mesh -> a TRIANGLE_LIST marker with per-vertex colours."""
    tri = mesh.vertices[mesh.faces.reshape(-1)].astype(np.float64)
    rgba = np.concatenate([mesh.colors[mesh.faces.reshape(-1)] / 255.0, np.ones((tri.shape[0], 1))], axis=1)
    m = Marker(header=header(stamp_ns, frame_id), ns=ns, id=marker_id, type=Marker.TRIANGLE_LIST, action=Marker.ADD)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    m.points = [Point(x=x, y=y, z=z) for x, y, z in tri.tolist()]
    m.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in rgba.tolist()]
    return m


def delete_marker(marker_id: int, stamp_ns: int, frame_id: str, ns: str = "mesh") -> Marker:
    return Marker(header=header(stamp_ns, frame_id), ns=ns, id=marker_id, action=Marker.DELETE)


def mesh_marker_array(updated: dict[ChunkKey, Mesh], removed: list[ChunkKey], ids: MarkerIds, stamp_ns: int,
                      frame_id: str) -> MarkerArray:
    """ADD markers for changed chunks, DELETE markers for emptied ones."""
    arr = MarkerArray()
    for key in sorted(updated):
        arr.markers.append(mesh_marker(updated[key], ids.get(key), stamp_ns, frame_id))
    for key in sorted(removed):
        arr.markers.append(delete_marker(ids.get(key), stamp_ns, frame_id))
    return arr


def mesh_from_markers(markers: dict[int, Marker]) -> np.ndarray:
    """(F, 3, 3) triangles of the current ADD markers (tests, tools)."""
    tris = [np.array([[p.x, p.y, p.z] for p in m.points]).reshape(-1, 3, 3) for m in markers.values() if m.points]
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def occupancy_msg(grid: OccupancyGrid2D, stamp_ns: int, frame_id: str) -> OccupancyGrid:
    msg = OccupancyGrid(header=header(stamp_ns, frame_id))
    msg.info.map_load_time = time_msg(stamp_ns)
    msg.info.resolution = float(grid.resolution_m)
    msg.info.width = int(grid.cells.shape[1])
    msg.info.height = int(grid.cells.shape[0])
    msg.info.origin.position.x = float(grid.origin_xy_m[0])
    msg.info.origin.position.y = float(grid.origin_xy_m[1])
    msg.info.origin.position.z = float(grid.z_min_m)
    msg.info.origin.orientation.w = 1.0
    msg.data = array.array("b", np.ascontiguousarray(grid.cells, dtype=np.int8).tobytes())
    return msg
