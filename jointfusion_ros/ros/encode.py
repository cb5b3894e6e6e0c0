"""numpy / core -> ROS message conversions for the node's outputs and for `jointfusion play`."""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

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
POINT_DTYPE_F64 = np.dtype({  # with a map origin far from the world origin (map_origin_m)
    "names": ["x", "y", "z", "rgb", "confidence", "label"],
    "formats": ["<f8", "<f8", "<f8", "<f4", "<f4", "<u2"],
    "offsets": [0, 8, 16, 24, 28, 32],
    "itemsize": 40,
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


def pointcloud2_msg(points: Mesh, stamp_ns: int, frame_id: str, origin_m: np.ndarray | None = None) -> PointCloud2:
    """Surface points -> PointCloud2 with x, y, z, rgb (packed float), confidence, label (uint16).

    With a map origin away from zero (`origin_m`), the points (map coordinates) are moved to
    world coordinates and x, y, z are float64 (`POINT_DTYPE_F64`), exact far from the origin.
    """
    n = points.n_vertices
    far = origin_m is not None and bool(np.any(np.asarray(origin_m) != 0.0))
    layout = POINT_DTYPE_F64 if far else POINT_DTYPE
    cloud = np.zeros(n, dtype=layout)
    xyz = points.vertices.astype(np.float64) + np.asarray(origin_m, dtype=np.float64) if far else points.vertices
    cloud["x"], cloud["y"], cloud["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    c = points.colors.astype(np.uint32)
    cloud["rgb"] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).view(np.float32) if n else np.zeros(0, np.float32)
    cloud["confidence"] = points.confidence
    cloud["label"] = np.clip(points.labels, 0, 65535)
    kinds = {"<f4": PointField.FLOAT32, "<f8": PointField.FLOAT64, "<u2": PointField.UINT16}
    fields = [PointField(name=name, offset=layout.fields[name][1], datatype=kinds[layout.fields[name][0].str], count=1)
              for name in layout.names]
    msg = PointCloud2(header=header(stamp_ns, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
                      point_step=layout.itemsize, row_step=layout.itemsize * n, is_dense=True)
    msg.data = cloud.tobytes()
    return msg


def points_from_pointcloud2(msg: PointCloud2) -> np.ndarray:
    """The inverse of `pointcloud2_msg` for our layouts: a structured array (tests, tools)."""
    layout = POINT_DTYPE_F64 if msg.fields and msg.fields[0].datatype == PointField.FLOAT64 else POINT_DTYPE
    return np.frombuffer(bytes(msg.data), dtype=layout, count=msg.width * msg.height)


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


def mesh_from_markers(markers: dict[int, Marker]) -> np.ndarray:
    """(F, 3, 3) world triangles of the current ADD markers (points plus the marker's position;
    tests, tools)."""
    tris = [(np.array([[p.x, p.y, p.z] for p in m.points])
             + [m.pose.position.x, m.pose.position.y, m.pose.position.z]).reshape(-1, 3, 3)
            for m in markers.values() if m.points]
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def occupancy_msg(grid: OccupancyGrid2D, stamp_ns: int, frame_id: str,
                  origin_m: np.ndarray | None = None) -> OccupancyGrid:
    """The grid (in map coordinates) as a nav_msgs/OccupancyGrid in world coordinates."""
    ox, oy, oz = (float(v) for v in (np.zeros(3) if origin_m is None else origin_m))
    msg = OccupancyGrid(header=header(stamp_ns, frame_id))
    msg.info.map_load_time = time_msg(stamp_ns)
    msg.info.resolution = float(grid.resolution_m)
    msg.info.width = int(grid.cells.shape[1])
    msg.info.height = int(grid.cells.shape[0])
    msg.info.origin.position.x = float(grid.origin_xy_m[0]) + ox
    msg.info.origin.position.y = float(grid.origin_xy_m[1]) + oy
    msg.info.origin.position.z = float(grid.z_min_m) + oz
    msg.info.origin.orientation.w = 1.0
    msg.data = array.array("b", np.ascontiguousarray(grid.cells, dtype=np.int8).tobytes())
    return msg
