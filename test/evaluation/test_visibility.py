"""Which ground-truth points a trajectory saw: frustum, depth range and occlusion."""

import numpy as np
import pytest

from jointfusion_ros.data.analytic import pinhole
from jointfusion_ros.evaluation.visibility import seen_mask


def _wall_with_occluder():
    K = pinhole(64, 64, 90.0)  # fx = 32, centre (31.5, 31.5)
    depth = np.full((64, 64), 2.0, np.float32)  # a wall 2 m ahead
    depth[24:40, 24:40] = 1.0  # a box 1 m ahead, hiding the wall's middle
    return K, depth


def test_frustum_range_and_occlusion():
    K, depth = _wall_with_occluder()
    pts = np.array([
        [0.0, 0.0, 2.0],    # wall behind the box: occluded
        [1.5, 0.0, 2.0],    # wall beside the box: seen
        [0.0, 0.0, 1.0],    # the box's face: seen
        [0.0, 0.0, -2.0],   # behind the camera
        [9.0, 0.0, 2.0],    # outside the image
        [1.5, 0.0, 2.3],    # 30 cm behind the wall: occluded by it
    ])
    seen = seen_mask(pts, K, [np.eye(4)], [depth], max_depth_m=5.0)
    assert seen.tolist() == [False, True, True, False, False, False]
    # the depth range: the wall is 2 m away
    assert seen_mask(pts, K, [np.eye(4)], [depth], max_depth_m=1.5).tolist() == [False, False, True, False, False,
                                                                                  False]


def test_any_frame_suffices_and_poses_are_camera_to_world():
    K, depth = _wall_with_occluder()
    T = np.eye(4)
    T[0, 3] = 1.5  # the second camera sits 1.5 m to the right, in the world frame
    pts = np.array([[-1.5, 0.0, 2.0], [1.5, 0.0, 2.0]])
    # from the moved camera, the second point is behind its box and the first beside it
    assert seen_mask(pts, K, [T], [depth], 5.0).tolist() == [False, False]
    assert seen_mask(pts, K, [np.eye(4), T], [depth, depth], 5.0).tolist() == [True, True]


def test_bad_shapes_are_errors():
    K, depth = _wall_with_occluder()
    with pytest.raises(ValueError, match="points_W"):
        seen_mask(np.zeros((3, 2)), K, [np.eye(4)], [depth], 5.0)
    with pytest.raises(ValueError, match="poses"):
        seen_mask(np.zeros((3, 3)), K, [np.eye(4)], [], 5.0)
