"""Mesh markers built through rclpy message objects: the slow, obvious oracle that the node's
raw CDR serialisation (`jointfusion_ros.ros.cdr`) is tested against. Test-only."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from jointfusion_ros.core.meshing import ChunkKey, Mesh
from jointfusion_ros.ros.encode import MarkerIds, header


def mesh_marker(mesh: Mesh, marker_id: int, stamp_ns: int, frame_id: str, ns: str = "mesh",
                origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Marker:
    """One chunk mesh -> a TRIANGLE_LIST marker with per-vertex colours, posed at the map origin."""
    tri = mesh.vertices[mesh.faces.reshape(-1)].astype(np.float64)
    rgba = np.concatenate([mesh.colors[mesh.faces.reshape(-1)] / 255.0, np.ones((tri.shape[0], 1))], axis=1)
    m = Marker(header=header(stamp_ns, frame_id), ns=ns, id=marker_id, type=Marker.TRIANGLE_LIST, action=Marker.ADD)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in origin_m)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    m.points = [Point(x=x, y=y, z=z) for x, y, z in tri.tolist()]
    m.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in rgba.tolist()]
    return m


def delete_marker(marker_id: int, stamp_ns: int, frame_id: str, ns: str = "mesh",
                  origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Marker:
    m = Marker(header=header(stamp_ns, frame_id), ns=ns, id=marker_id, action=Marker.DELETE)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in origin_m)
    m.pose.orientation.w = 1.0
    return m


def mesh_marker_array(updated: dict[ChunkKey, Mesh], removed: list[ChunkKey], ids: MarkerIds, stamp_ns: int,
                      frame_id: str, origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> MarkerArray:
    """ADD markers for changed chunks, DELETE markers for emptied ones."""
    arr = MarkerArray()
    for key in sorted(updated):
        arr.markers.append(mesh_marker(updated[key], ids.get(key), stamp_ns, frame_id, origin_m=origin_m))
    for key in sorted(removed):
        arr.markers.append(delete_marker(ids.get(key), stamp_ns, frame_id, origin_m=origin_m))
    return arr
