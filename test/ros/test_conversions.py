"""Message conversions and the synchroniser, without DDS."""

import numpy as np
import pytest
from marker_oracle import mesh_marker_array

from jointfusion_ros.core.meshing import Mesh
from jointfusion_ros.core.occupancy import OccupancyGrid2D
from jointfusion_ros.core.transforms import matrix_from_quaternion, quaternion_from_matrix
from jointfusion_ros.data import bags
from jointfusion_ros.ros import decode, encode
from jointfusion_ros.ros.sync import FrameSynchronizer, PoseJumpFilter

rng = np.random.default_rng(0)


@pytest.mark.parametrize("make", ["rclpy", "rosbags"])
def test_depth_and_colour_images_round_trip(make):
    depth_m = rng.uniform(0.3, 4.0, (6, 7)).astype(np.float32)
    depth_m[0, 0] = np.nan
    rgb = rng.integers(0, 255, (6, 7, 3), dtype=np.uint8)
    build = encode.image_msg if make == "rclpy" else (lambda a, e, s, f: bags.image(a, e, s, f))
    mm = np.nan_to_num(np.round(depth_m * 1000), nan=0).astype(np.uint16)
    d16 = decode.depth_from_image(build(mm, "16UC1", 5, "cam"))
    assert np.allclose(d16, mm / 1000.0) and d16[0, 0] == 0
    d32 = decode.depth_from_image(build(depth_m, "32FC1", 5, "cam"))
    assert d32[0, 0] == 0 and np.allclose(d32[1:], depth_m[1:])
    for enc, arr in (("rgb8", rgb), ("bgr8", rgb[..., ::-1]), ("rgba8", np.dstack([rgb, np.full((6, 7), 9, np.uint8)])),
                     ("bgra8", np.dstack([rgb[..., ::-1], np.zeros((6, 7), np.uint8)]))):
        assert np.array_equal(decode.rgb_from_image(build(np.ascontiguousarray(arr), enc, 5, "cam")), rgb), enc
    labels = rng.integers(0, 21, (6, 7))
    assert np.array_equal(decode.labels_from_image(build(labels.astype(np.uint8), "mono8", 5, "c")), labels)
    assert np.array_equal(decode.labels_from_image(build(labels.astype(np.uint16), "16UC1", 5, "c")), labels)


def test_row_padding_big_endian_and_bad_images():
    msg = encode.image_msg(np.arange(12, dtype=np.uint16).reshape(3, 4), "16UC1", 0, "c")
    padded = np.zeros((3, 12), np.uint8)
    padded[:, :8] = np.frombuffer(bytes(msg.data), np.uint8).reshape(3, 8)
    msg.step, msg.data = 12, padded.tobytes()
    assert np.allclose(decode.depth_from_image(msg) * 1000, np.arange(12).reshape(3, 4))
    big = encode.image_msg(np.arange(12, dtype=np.uint16).reshape(3, 4), "16UC1", 0, "c")
    big.is_bigendian = 1
    big.data = np.arange(12, dtype=">u2").tobytes()
    assert np.allclose(decode.depth_from_image(big) * 1000, np.arange(12).reshape(3, 4))
    with pytest.raises(decode.ConversionError, match="unsupported depth encoding"):
        decode.depth_from_image(encode.image_msg(np.zeros((2, 2, 3), np.uint8), "rgb8", 0, "c"))
    short = encode.image_msg(np.zeros((4, 4), np.float32), "32FC1", 0, "c")
    short.data = bytes(short.data)[:10]
    with pytest.raises(decode.ConversionError, match="bytes"):
        decode.depth_from_image(short)
    with pytest.raises(decode.ConversionError, match="confidence"):
        decode.confidence_from_image(encode.image_msg(np.zeros((2, 2), np.uint8), "mono8", 0, "c"))


def test_camera_info_and_pose_conversions():
    K = np.array([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]])
    info = bags.camera_info(K, 64, 48, 0, "cam")
    K2, w, h = decode.intrinsics_from_camera_info(info)
    assert np.allclose(K2, K) and (w, h) == (64, 48)
    info.k = np.zeros(9)
    with pytest.raises(decode.ConversionError):
        decode.intrinsics_from_camera_info(info)
    from scipy.spatial.transform import Rotation

    for i in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=i).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        msg = bags.pose_stamped(T, 0, "map")
        assert np.allclose(decode.matrix_from_pose(msg.pose), T, atol=1e-9)
        assert np.allclose(matrix_from_quaternion(quaternion_from_matrix(T[:3, :3]))[:3, :3], T[:3, :3])
    msg.pose.orientation.w, msg.pose.orientation.x = 0.0, 0.0
    msg.pose.orientation.y = msg.pose.orientation.z = 0.0
    with pytest.raises(decode.ConversionError, match="quaternion"):
        decode.matrix_from_pose(msg.pose)


def _mesh():
    v = rng.normal(size=(30, 3)).astype(np.float32)
    f = rng.integers(0, 30, (20, 3)).astype(np.int32)
    return Mesh(v, f, rng.integers(0, 255, (30, 3), dtype=np.uint8), rng.integers(0, 21, 30), rng.random(30).astype(np.float32))


def test_pointcloud_markers_and_occupancy_messages():
    mesh = _mesh()
    cloud = encode.pointcloud2_msg(mesh, 123, "map")
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb", "confidence", "label"]
    back = encode.points_from_pointcloud2(cloud)
    assert np.allclose(back["x"], mesh.vertices[:, 0]) and np.array_equal(back["label"], mesh.labels)
    rgb = back["rgb"].view(np.uint32)
    assert np.array_equal(np.stack([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255], 1), mesh.colors)
    ids = encode.MarkerIds()
    arr = mesh_marker_array({(0, 0, 0): mesh, (1, 0, 0): mesh}, [(5, 5, 5)], ids, 1, "map")
    assert [m.action for m in arr.markers] == [0, 0, 2]
    assert len({m.id for m in arr.markers}) == 3
    tris = encode.mesh_from_markers({arr.markers[0].id: arr.markers[0]})
    assert np.allclose(tris, mesh.vertices[mesh.faces], atol=1e-6)
    assert len(arr.markers[0].colors) == len(arr.markers[0].points) == 3 * mesh.n_faces
    again = mesh_marker_array({(1, 0, 0): mesh}, [], ids, 2, "map")
    assert again.markers[0].id == arr.markers[1].id
    grid = OccupancyGrid2D(np.array([[-1, 0], [100, 0]], np.int8), (1.0, -2.0), 0.05, 0.1, 1.8)
    occ = encode.occupancy_msg(grid, 5, "map")
    assert (occ.info.width, occ.info.height) == (2, 2) and list(occ.data) == [-1, 0, 100, 0]
    assert occ.info.origin.position.x == 1.0 and occ.info.resolution == pytest.approx(0.05)


def test_outputs_far_from_the_world_origin_are_exact_in_world_coordinates():
    # map_origin_m: points are map-relative float32 inside, float64 world coordinates outside
    origin = np.array([512_345.678, -4_000_000.25, 30.5])
    mesh = _mesh()
    cloud = encode.pointcloud2_msg(mesh, 1, "map", origin_m=origin)
    assert [f.datatype for f in cloud.fields[:3]] == [8, 8, 8]  # PointField.FLOAT64
    back = encode.points_from_pointcloud2(cloud)
    xyz = np.stack([back["x"], back["y"], back["z"]], 1)
    assert np.abs(xyz - (mesh.vertices.astype(np.float64) + origin)).max() < 1e-9
    assert np.array_equal(back["label"], mesh.labels)
    near = encode.points_from_pointcloud2(encode.pointcloud2_msg(mesh, 1, "map", origin_m=np.zeros(3)))
    assert near.dtype == encode.POINT_DTYPE  # the usual float32 layout at the world origin
    arr = mesh_marker_array({(0, 0, 0): mesh}, [], encode.MarkerIds(), 1, "map", origin_m=tuple(origin))
    tris = encode.mesh_from_markers({0: arr.markers[0]})
    assert np.abs(tris - (mesh.vertices[mesh.faces].astype(np.float64) + origin)).max() < 1e-9
    grid = OccupancyGrid2D(np.zeros((2, 2), np.int8), (1.0, -2.0), 0.05, 0.1, 1.8)
    occ = encode.occupancy_msg(grid, 5, "map", origin_m=origin)
    assert (occ.info.origin.position.x, occ.info.origin.position.y) == (1.0 + origin[0], -2.0 + origin[1])
    assert occ.info.origin.position.z == pytest.approx(0.1 + origin[2])


def _sync(**kw):
    s = FrameSynchronizer(tolerance_ns=10, timeout_ns=1000, queue_size=8, **kw)
    s.add_info(np.eye(3), 4, 3)
    return s


def test_synchroniser_matches_by_stamp_and_counts_drops():
    depth = np.ones((3, 4), np.float32)
    s = _sync()
    s.add("pose", 95, np.eye(4) * 2)
    s.add_depth(100, depth)
    assert s.poll() == []  # the pose at 95 may still be beaten by a later one
    s.add("pose", 103, np.eye(4) * 3)
    out = s.poll()
    assert len(out) == 1 and out[0].T_W_C[0, 0] == 3  # the nearest pose
    s.add_depth(100, depth)  # same stamp again: out of order
    s.add_depth(200, np.ones((5, 5), np.float32))  # size mismatch
    s.add("pose", 300, np.eye(4))
    s.add_depth(250, depth)  # the next pose is 50 ns away: never matches
    assert s.poll() == []
    assert s.drops == {"out_of_order": 1, "size_mismatch": 1, "no_pose": 1}
    # missing camera info: waits, then drops after the timeout
    s2 = FrameSynchronizer(10, 1000, 8)
    s2.add_depth(10, depth)
    s2.add("pose", 10, np.eye(4))
    assert s2.poll() == []
    s2.add("pose", 5000, np.eye(4))
    assert s2.poll() == [] and s2.drops["no_camera_info"] == 1


def test_synchroniser_optional_streams():
    depth = np.ones((3, 4), np.float32)
    s = _sync(want=("color",))
    s.add("pose", 100, np.eye(4))
    s.add("pose", 110, np.eye(4))
    s.add_depth(100, depth)
    s.add("color", 101, np.full((3, 4, 3), 7, np.uint8))
    s.add("color", 120, np.full((3, 4, 3), 9, np.uint8))
    out = s.poll()
    assert len(out) == 1 and np.array_equal(out[0].rgb, np.full((3, 4, 3), 7, np.uint8))  # the nearest image
    # a colour image of another aspect ratio (not registered to the depth image): left out, the
    # frame goes on without it
    s.add("pose", 200, np.eye(4))
    s.add("pose", 205, np.eye(4))
    s.add("color", 201, np.zeros((9, 9, 3), np.uint8))
    s.add("color", 230, np.zeros((3, 4, 3), np.uint8))
    s.add_depth(200, depth)
    out = s.poll()
    assert len(out) == 1 and out[0].rgb is None and s.unregistered["color"] == 1 and not s.drops
    # the same aspect ratio at twice the size: scaled to the depth image
    s.add("pose", 300, np.eye(4))
    s.add("pose", 305, np.eye(4))
    s.add("color", 301, np.full((6, 8, 3), 5, np.uint8))
    s.add("color", 330, np.zeros((3, 4, 3), np.uint8))
    s.add_depth(300, depth)
    out = s.poll()
    assert len(out) == 1 and np.array_equal(out[0].rgb, np.full((3, 4, 3), 5, np.uint8)) and s.resized["color"] == 1
    # a dead colour stream does not hold frames back forever
    s.add("pose", 5000, np.eye(4))
    s.add("pose", 5001, np.eye(4))
    s.add_depth(5000, depth)
    s.add_depth(7000, depth)
    s.add("pose", 7000, np.eye(4))
    s.add("pose", 7001, np.eye(4))
    out = s.poll()
    assert len(out) == 2 and all(o.rgb is None for o in out)
    assert s.poll(flush=True) == []


def test_synchroniser_waits_for_a_known_stream_before_its_first_message():
    depth = np.ones((3, 4), np.float32)
    for known in (False, True):
        s = FrameSynchronizer(2, timeout_ns=10**18, queue_size=100, want=("color",), streams_known=known)
        s.add_info(np.eye(3), 4, 3)
        s.add("pose", 100, np.eye(4))
        s.add("pose", 110, np.eye(4))
        s.add_depth(100, depth)  # its colour image comes next, as in a bag written depth first
        first = s.poll()
        s.add("color", 100, np.zeros((3, 4, 3), np.uint8))
        s.add("color", 110, np.zeros((3, 4, 3), np.uint8))
        out = first + s.poll()
        assert len(out) == 1
        assert (out[0].rgb is not None) == known  # live: an unheard stream is absent; a bag's: waited for


def test_pose_jump_filter():
    f = PoseJumpFilter(1.0)
    T = np.eye(4)
    assert f.accept(0, T)
    T2 = np.eye(4)
    T2[0, 3] = 5.0
    assert not f.accept(100_000_000, T2)
    T3 = np.eye(4)
    T3[0, 3] = 0.3
    assert f.accept(200_000_000, T3)
    assert f.accept(5_000_000_000, T2)  # long after the last pose: accepted


def test_fast_marker_serialisation_matches_rclpy():
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    from jointfusion_ros.ros.cdr import mesh_marker_array_cdr

    mesh = _mesh()
    small = Mesh(mesh.vertices[:5], mesh.faces[:1] % 5, mesh.colors[:5], mesh.labels[:5], mesh.confidence[:5])
    updated = {(0, 0, 0): mesh, (2, -1, 3): small}
    removed = [(9, 9, 9)]
    ids = encode.MarkerIds()
    slow = mesh_marker_array(updated, removed, ids, 1_700_000_000_123_456_789, "map")
    fast = mesh_marker_array_cdr(updated, removed, ids.known(), 1_700_000_000_123_456_789, "map")
    # byte for byte except the padding, which rclpy leaves uninitialised
    assert len(fast) == len(serialize_message(slow))
    back = deserialize_message(fast, MarkerArray)
    assert back == deserialize_message(serialize_message(slow), MarkerArray)  # (float32 colours)
    origin = (500_000.5, -20.25, 3.0)
    far = mesh_marker_array(updated, removed, encode.MarkerIds(), 7, "utm", origin_m=origin)
    assert deserialize_message(mesh_marker_array_cdr(updated, removed, ids.known(), 7, "utm", origin_m=origin),
                               MarkerArray) == deserialize_message(serialize_message(far), MarkerArray)
    assert len(back.markers) == 3 and back.markers[2].action == 2
    assert np.allclose([[p.x, p.y, p.z] for p in back.markers[0].points], mesh.vertices[mesh.faces.reshape(-1)])
    assert deserialize_message(mesh_marker_array_cdr({}, [], {}, 0, "map"), MarkerArray) == MarkerArray()


class _Clock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def test_a_stamp_far_from_its_stream_is_rejected_and_does_not_block_it():
    """A pose or a depth image stamped a day ahead used to end the node's mapping for good
    (every later frame no_pose / out_of_order)."""
    depth = np.ones((3, 4), np.float32)
    day = 86_400 * 10**9
    clock = _Clock()
    s = FrameSynchronizer(tolerance_ns=10**7, timeout_ns=10**9, queue_size=8, clock=clock,
                          max_stamp_jump_ns=10 * 10**9)
    s.add_info(np.eye(3), 4, 3)
    out = []
    for i in range(10):
        clock.t = i * 10**8
        stamp = 10**12 + i * 10**8
        if i == 3:
            s.add("pose", stamp + day, np.eye(4))  # a future pose
            s.add_depth(stamp + day, depth)  # and a future frame
        s.add("pose", stamp, np.eye(4))
        s.add_depth(stamp, depth)
        out += s.poll()
    assert len(out) == 10 and s.drops == {"stamp_jump": 1} and s.rejected == {"pose": 1}


def test_three_consistent_messages_on_a_new_timeline_are_followed():
    depth = np.ones((3, 4), np.float32)
    clock = _Clock()
    s = FrameSynchronizer(10**7, 10**9, 8, clock=clock, max_stamp_jump_ns=10 * 10**9)
    s.add_info(np.eye(3), 4, 3)
    out = []
    for i in range(8):  # the driver restarts at i = 4 with a clock an hour behind
        clock.t = i * 10**8
        stamp = 10**13 + i * 10**8 - (3600 * 10**9 if i >= 4 else 0)
        s.add("pose", stamp, np.eye(4))
        s.add_depth(stamp, depth)
        out += s.poll()
    assert s.timeline_changes == {"depth": 1, "pose": 1}
    assert len(out) == 6 and s.drops["stamp_jump"] == 2  # 0-3, then the new timeline from its third frame on


def test_live_timeouts_count_from_arrival_and_reset_clears_the_synchroniser():
    depth = np.ones((3, 4), np.float32)
    clock = _Clock()
    s = FrameSynchronizer(10**7, 10**9, 1000, clock=clock)
    s.add_info(np.eye(3), 4, 3)
    # a burst: 50 depth images (50 s of stamps) arrive before any pose, all within a moment
    for i in range(50):
        s.add_depth(i * 10**9, depth)
    assert s.poll() == [] and not s.drops  # stamp time would have expired all but the last
    for i in range(50):
        s.add("pose", i * 10**9, np.eye(4))
    assert len(s.poll()) == 50
    assert len(s.buffers["pose"].stamps) == 1  # matched poses are forgotten
    s.add_depth(5 * 10**9, depth)
    assert s.drops["out_of_order"] == 1  # before ~/reset an earlier stamp is refused
    s.add_depth(60 * 10**9, depth)  # a frame in flight at ~/reset (its pose comes after)
    s.reset()
    assert s.last_emitted_ns is None and len(s.pending) == 1  # frames in flight are kept
    s.add("pose", 5 * 10**9, np.eye(4))  # an earlier timeline after ~/reset is fine
    s.add_depth(5 * 10**9, depth)
    s.add("pose", 60 * 10**9, np.eye(4))
    assert [f.stamp_ns for f in s.poll()] == [5 * 10**9, 60 * 10**9]
    # no camera info at all: depth images pushed out of a full queue say why
    s2 = FrameSynchronizer(10, 1000, 2)
    for i in range(4):
        s2.add("pose", i, np.eye(4))
        s2.add_depth(i, depth)
    assert s2.drops == {"no_camera_info": 2}


def test_frames_still_waiting_when_the_depth_stream_changes_timeline_are_counted():
    depth = np.ones((3, 4), np.float32)
    clock = _Clock()
    s = FrameSynchronizer(10**7, 10**9, 8, clock=clock, max_stamp_jump_ns=10 * 10**9)
    s.add_info(np.eye(3), 4, 3)
    s.add_depth(10**13, depth)  # waits for its pose, which never comes
    for i in range(1, 4):  # the driver restarts an hour behind: the third message starts the new timeline
        clock.t = i * 10**8
        s.add_depth(10**13 - 3600 * 10**9 + i * 10**8, depth)
    assert s.timeline_changes["depth"] == 1
    assert s.drops["stamp_jump"] == 2 + 1 and len(s.pending) == 1  # two rejected, one left waiting, counted


def test_live_a_depth_image_waits_for_a_lagging_pose_stream():
    """Live, a pose callback that waits for an executor thread arrives after its depth image: the
    image waits past sync_timeout while the pose stream is alive and behind it (up to 5 timeouts),
    so the lossless recipe loses no frame to a busy executor; a stream that stopped still times out."""
    now = [0]
    s = FrameSynchronizer(tolerance_ns=10, timeout_ns=1000, queue_size=100, clock=lambda: now[0])
    s.add_info(np.eye(3), 4, 3)
    depth = np.ones((3, 4), np.float32)
    s.add("pose", 50, np.eye(4))
    s.add_depth(100, depth)  # its pose (stamp 100) is late
    now[0] = 1500  # past the timeout; the pose stream is alive (last arrival within 2 timeouts)
    assert s.poll() == [] and not s.drops
    s.add("pose", 100, np.eye(4) * 2)
    out = s.poll()
    assert len(out) == 1 and out[0].T_W_C[0, 0] == 2 and not s.drops
    # the whole process stalls for 3 timeouts right after a depth image came in: the stream was
    # alive then, so the image still waits for the pose queued behind the stall
    s.add_depth(150, depth)
    now[0] = 1500 + 3000
    assert s.poll() == [] and not s.drops
    s.add("pose", 150, np.eye(4) * 3)
    out = s.poll()
    assert len(out) == 1 and out[0].T_W_C[0, 0] == 3 and not s.drops
    s.add_depth(200, depth)  # its pose never comes, and the stream goes quiet
    now[0] = 4500 + 5100  # overdue (more than 5 timeouts)
    assert s.poll() == [] and s.drops == {"no_pose": 1}
    s.add_depth(300, depth)  # a depth image that comes in after the pose stream went quiet
    now[0] = 9600 + 1100  # expired; the pose stream was already silent for 2 timeouts at its arrival
    assert s.poll() == [] and s.drops == {"no_pose": 2}


def test_a_distorted_camera_info_is_used_as_rectified_with_one_warning():
    from jointfusion_ros.ros.dispatch import FrameDispatcher

    lines = []
    dispatch = FrameDispatcher(None, FrameSynchronizer(10_000_000, 1_000_000_000, 8), PoseJumpFilter(1.0),
                               warn=lines.append)
    K = np.array([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]])
    rectified = bags.camera_info(K, 64, 48, 0, "cam")
    assert decode.distortion_of(rectified) == ("plumb_bob", 0.0)
    assert dispatch.decode_camera_info(rectified) is not None and lines == []
    distorted = bags.camera_info(K, 64, 48, 1, "cam")
    distorted.d = np.array([0.12, -0.3, 0.0, 0.001, 0.05])
    for _ in range(3):
        K2, w, h = dispatch.decode_camera_info(distorted)
        assert np.allclose(K2, K) and (w, h) == (64, 48)  # still used
    assert len(lines) == 1 and "lens distortion (plumb_bob, largest |d| = 0.3)" in lines[0], lines
    assert "with the intrinsics of P" in lines[0]
    # the rectified image's intrinsics are P's (image_rect shares image_raw's CameraInfo)
    P = np.array([[95.0, 0, 30.0, 0], [0, 104.0, 22.0, 0], [0, 0, 1, 0]])
    distorted.p = P.reshape(-1)
    K2, _, _ = dispatch.decode_camera_info(distorted)
    assert np.allclose(K2, P[:, :3])
    rectified.p = P.reshape(-1)  # without distortion K is the image's (P may carry a rectification)
    assert np.allclose(dispatch.decode_camera_info(rectified)[0], K)
    distorted.p = np.zeros(12)  # a driver that leaves P empty: K
    assert np.allclose(dispatch.decode_camera_info(distorted)[0], K)
    assert decode.rectified_intrinsics(distorted) is None
    distorted.d = np.array([np.nan, 0.0, 0.0, 0.0, 0.0])
    assert decode.distortion_of(distorted)[1] == float("inf")


def test_optional_images_at_another_resolution_are_scaled_to_the_depth_image():
    from jointfusion_ros.ros.sync import fit_to_depth

    labels = np.kron(np.arange(12).reshape(3, 4), np.ones((2, 2), np.int64))  # (6, 8): each id a 2x2 block
    half = fit_to_depth(labels, (3, 4), nearest=True)
    assert half.dtype == np.int64 and np.array_equal(half, np.arange(12).reshape(3, 4))  # ids, never blends
    twice = fit_to_depth(np.arange(12).reshape(3, 4), (6, 8), nearest=True)
    assert np.array_equal(twice, labels)
    conf = fit_to_depth(np.full((6, 8), 0.5, np.float32), (3, 4), nearest=True)
    assert conf.shape == (3, 4) and conf.dtype == np.float32
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[:, 4:] = 200
    small = fit_to_depth(rgb, (3, 4), nearest=False)  # area averaging of each 2x2 block
    assert small.shape == (3, 4, 3) and (small[:, :2] == 0).all() and (small[:, 2:] == 200).all()
    assert fit_to_depth(rgb, (480, 640), nearest=False).shape == (480, 640, 3)
    assert fit_to_depth(np.zeros((720, 1280, 3), np.uint8), (480, 848), nearest=False) is None  # 16:9 vs 53:30
    assert fit_to_depth(np.zeros((480, 640, 3), np.uint8), (480, 848), nearest=False) is None


def test_the_dispatcher_warns_once_about_scaled_and_unregistered_images():
    from jointfusion_ros.ros.dispatch import FrameDispatcher

    lines = []
    sync = FrameSynchronizer(10, 1000, 8, want=("color",))
    sync.add_info(np.eye(3), 4, 3)
    dispatch = FrameDispatcher(None, sync, PoseJumpFilter(1.0), warn=lines.append, throttle_s=0.0)
    depth = np.ones((3, 4), np.float32)
    for i, shape in enumerate([(6, 8), (6, 8), (5, 5), (5, 5)]):
        t = 100 * (i + 1)
        sync.add("pose", t, np.eye(4))
        sync.add("pose", t + 5, np.eye(4))
        sync.add("color", t + 1, np.zeros((*shape, 3), np.uint8))
        sync.add("color", t + 30, np.zeros((3, 4, 3), np.uint8))
        sync.add_depth(t, depth)
        assert len(dispatch.poll()) == 1
    scaled = [line for line in lines if "scaled to the depth image's size" in line]
    left_out = [line for line in lines if "left the color image out" in line]
    assert len(scaled) == 1 and len(left_out) == 2, lines
    assert dispatch.all_errors()["size_mismatch_color"] == 2 and not dispatch.all_drops()
