"""Noise statistics against each model's parameters, measured on planes."""

import numpy as np
import pytest

from jointfusion_ros.data import analytic, noise

SIZE = 160
K = analytic.pinhole(SIZE, SIZE, 50.0)


def _plane_depth(z=2.0, tilt_deg=0.0):
    n = np.array([0.0, np.sin(np.radians(tilt_deg)), -np.cos(np.radians(tilt_deg))])
    scene = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, z), tuple(n)),))
    T = np.eye(4)  # camera at the origin looking down +z at the plane
    depth, _ = scene.render(K, T, SIZE, SIZE)
    return depth


def _centre(a):
    return a[10:-10, 10:-10]


def test_kinect_axial_spread_matches_nguyen():
    depth = _plane_depth(2.0)
    rng = np.random.default_rng(0)
    noisy = noise.add_axial(depth, noise.kinect_axial_sigma(depth, noise.incidence_angles(depth, K)), rng)
    err = _centre(noisy - depth)
    expected = 0.0012 + 0.0019 * (2.0 - 0.4) ** 2  # 6.06 mm at 2 m, fronto-parallel
    assert abs(err.mean()) < 0.0003
    assert err.std() == pytest.approx(expected, rel=0.05)


def test_routedfusion_multiplicative_noise_and_outliers():
    depth = _plane_depth(3.0)
    model = noise.noise_preset("routedfusion")
    noisy = model.apply(depth, K, np.random.default_rng(1))
    rel = _centre((noisy - depth) / depth)
    inliers = np.abs(rel) < 0.03
    assert rel[inliers].std() == pytest.approx(0.005, rel=0.05)
    # outlier pixels alone: about 1 % of the pixels move, by N(0, 1 cm)
    out = noise.outlier_pixels(depth, 0.01, 0.01, np.random.default_rng(2))
    moved = out != depth
    assert moved.mean() == pytest.approx(0.01, rel=0.15)
    assert (out - depth)[moved].std() == pytest.approx(0.01, rel=0.15)


def test_disparity_quantisation_puts_depth_on_the_disparity_grid():
    depth = _plane_depth(2.5, tilt_deg=30.0)
    q = noise.quantise_disparity(depth, 580.0, 0.075, 0.125)
    valid = q > 0
    disp = 580.0 * 0.075 / q[valid]
    assert np.allclose(disp * 8, np.round(disp * 8), atol=1e-3)
    step = depth[valid] ** 2 * 0.125 / (580 * 0.075)  # the depth step of 1/8 px: ~1.8 cm at 2.5 m
    assert (np.abs(q[valid] - depth[valid]) <= step / 2 * 1.05 + 1e-4).all()
    assert np.abs(q[valid] - depth[valid]).max() > 0.25 * step.min()  # it does quantise


def test_tof_noise_grows_with_range_and_incidence_and_grazing_views_drop_out():
    rng = np.random.default_rng(2)
    model = noise.NoiseModel(tof_sigma_m=0.002, tof_sigma_per_m2=0.0015)
    spreads = []
    for z in (1.0, 3.0):
        d = _plane_depth(z)
        spreads.append(_centre(model.apply(d, K, rng) - d).std())
    assert spreads[0] == pytest.approx(0.002 + 0.0015, rel=0.1)
    assert spreads[1] == pytest.approx(0.002 + 0.0015 * 9, rel=0.1)
    tilted = _plane_depth(2.0, tilt_deg=60.0)
    s60 = _centre(model.apply(tilted, K, rng) - tilted)
    assert np.nanstd(s60) > 1.5 * spreads[0]
    grazing = _plane_depth(2.0, tilt_deg=70.0)
    dropped = noise.NoiseModel(grazing_max_deg=75.0).apply(grazing, K, rng)
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((SIZE, SIZE))], -1)
    normal = np.array([0.0, np.sin(np.radians(70.0)), -np.cos(np.radians(70.0))])
    theta = np.degrees(np.arccos(np.abs(rays @ normal) / np.linalg.norm(rays, axis=-1)))
    seen = _centre(grazing) > 0
    assert (_centre(dropped)[seen & (_centre(theta) > 76)] == 0).mean() > 0.95
    assert (_centre(dropped)[seen & (_centre(theta) < 74)] > 0).mean() > 0.95


def test_multipath_inflates_concave_corners_only():
    scene = analytic.demo_room()
    T = analytic.look_at(np.array([0.0, 0.0, 1.2]), np.array([2.0, 1.5, 1.2]))  # into a room corner
    depth, _ = scene.render(K, T, SIZE, SIZE)
    biased = noise.multipath_bias(depth, 1.0, 4)
    diff = biased - depth
    assert (diff >= 0).all() and diff.max() > 0.005
    flat = _plane_depth(2.0)
    assert np.abs(noise.multipath_bias(flat, 1.0, 4) - flat)[10:-10, 10:-10].max() < 1e-4


def test_holes_flying_pixels_and_seeds():
    scene = analytic.AnalyticScene((analytic.Plane((0.0, 0.0, 3.0), (0.0, 0.0, -1.0)),
                                    analytic.Box((0.0, 0.0, 1.5), (0.2, 0.2, 0.2))))
    depth, _ = scene.render(K, np.eye(4), SIZE, SIZE)
    harsh = noise.noise_preset("harsh")
    a = harsh.apply(depth, K, np.random.default_rng(7))
    b = harsh.apply(depth, K, np.random.default_rng(7))
    c = harsh.apply(depth, K, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.02 < ((a == 0) & (depth > 0)).mean() < 0.2
    fly = noise.flying_pixels(depth, 0.05, 1.0, np.random.default_rng(3))
    between = (fly > 1.35 + 0.02) & (fly < 2.9)  # neither the box front (1.3 m) nor the wall (3 m)
    assert between.sum() > 50
    with pytest.raises(ValueError, match="unknown noise preset"):
        noise.noise_preset("nope")


def _ranges(depth):
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    return depth * np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)


def test_surface_effects_bias_noise_and_dropout_act_on_their_class_only():
    depth = _plane_depth(2.0, tilt_deg=30.0)
    labels = np.zeros(depth.shape, np.int64)
    labels[:, : SIZE // 2] = 9  # left half: window
    labels[:, SIZE // 2:] = 6  # right half: sofa
    window_bias = noise.NoiseModel(surface=(noise.SurfaceEffect(9, bias_m=0.03),))
    out = window_bias.apply(depth, K, np.random.default_rng(0), labels)
    extra = _ranges(out) - _ranges(depth)  # the bias is along the viewing ray
    assert np.allclose(extra[:, : SIZE // 2], 0.03, atol=2e-5)
    assert np.array_equal(out[:, SIZE // 2:], depth[:, SIZE // 2:])
    sofa = noise.NoiseModel(surface=(noise.SurfaceEffect(6, sigma_m=0.004, dropout=0.25),))
    out = sofa.apply(depth, K, np.random.default_rng(1), labels)
    right, left = out[:, SIZE // 2:], out[:, : SIZE // 2]
    assert np.array_equal(left, depth[:, : SIZE // 2])
    assert (right == 0).mean() == pytest.approx(0.25, abs=0.02)
    kept = right > 0
    assert (right - depth[:, SIZE // 2:])[kept].std() == pytest.approx(0.004, rel=0.05)


def test_material_preset_needs_labels_and_other_presets_ignore_them():
    depth = _plane_depth(2.0)
    labels = np.full(depth.shape, 9, np.int64)
    material = noise.noise_preset("material")
    assert material.needs_labels and not noise.noise_preset("harsh").needs_labels
    with pytest.raises(ValueError, match="needs the label image"):
        material.apply(depth, K, np.random.default_rng(0))
    with pytest.raises(ValueError, match="do not match"):
        material.apply(depth, K, np.random.default_rng(0), labels[:-1])
    noisy = material.apply(depth, K, np.random.default_rng(0), labels)
    window = _centre(noisy)[_centre(noisy) > 0]
    assert 0.3 < (_centre(noisy) == 0).mean() < 0.5  # the window's 40 % dropout
    assert float(np.median(window - _centre(depth)[_centre(noisy) > 0])) == pytest.approx(0.03, abs=0.004)
    # presets without surface effects draw the same noise whether or not labels are passed, so
    # their figures do not move
    harsh = noise.noise_preset("harsh")
    assert np.array_equal(harsh.apply(depth, K, np.random.default_rng(7)),
                          harsh.apply(depth, K, np.random.default_rng(7), labels))
