"""The simulated OAK-D: analytic depth of known planes, the z² noise law, minimum depth, holes,
flying pixels, genuine depthai frames and calibration, and the camera fault knobs."""

import datetime
import time

import depthai as dai
import numpy as np
import pytest

from hardware_sim.depth_camera import (REFERENCE_SOCKET, RIGHT_SOCKET, CameraFaults, DepthPhysics,
                                       SimDepthCamera, oak_d_calibration, render_depth)
from hardware_sim.parts import make_part
from hardware_sim.world import World

PHYSICS = DepthPhysics()
K = np.array(oak_d_calibration(PHYSICS).getCameraIntrinsics(REFERENCE_SOCKET, 640, 400))


class Scene:
    """A stand-in world: fixed triangle meshes given directly in the camera frame (``seed``
    draws each view's static error, as a :class:`hardware_sim.world.World`'s does)."""

    seed = 0

    def __init__(self, *meshes):
        self.meshes = list(meshes)

    def scene_in_camera(self, table_angle_deg):
        return self.meshes


def wall(z, size=4000.0, tilt_deg=0.0):
    """A square facing the camera at depth z (mm), turned by tilt_deg about the y axis."""
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * size / 2
    v = np.column_stack([corners[:, 0] * c, corners[:, 1], z + corners[:, 0] * s])
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def box(x0, x1, y0, y1, z0, z1):
    v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f, np.int32)


def analytic_depth(z, tilt_deg=0.0):
    """Depth of the tilted wall at each pixel: the plane n·X = z cosθ through (0, 0, z)."""
    n = np.array([-np.sin(np.radians(tilt_deg)), 0.0, np.cos(np.radians(tilt_deg))])
    u, v = np.meshgrid(np.arange(640.0), np.arange(400.0))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return (n @ np.array([0, 0, z])) / (rays @ n)


@pytest.mark.parametrize("z,tilt", [(300.0, 0.0), (450.0, 35.0)])
def test_ideal_depth_of_a_plane_is_analytic(z, tilt):
    depth = render_depth(Scene(wall(z, tilt_deg=tilt)), 0, PHYSICS, K, np.random.default_rng(0),
                         ideal=True)
    truth = analytic_depth(z, tilt)
    assert (depth > 0).all()
    assert np.abs(depth - truth).max() <= 0.5 + 1e-3          # uint16 millimetres


def predicted_depth_moments(z, physics):
    """Mean and std of the depth output at true depth z, from the model: Gaussian disparity
    noise, rounding to 1/2^k px, z = f·B/d, rounding to whole millimetres (uint16)."""
    from scipy.stats import norm
    fb = physics.focal_px() * physics.baseline_mm
    d, steps = fb / z, 2 ** physics.subpixel_bits
    k = np.arange(np.floor((d - 8 * physics.disparity_noise_px) * steps),
                  np.ceil((d + 8 * physics.disparity_noise_px) * steps) + 1)
    sd = physics.disparity_noise_px
    p = norm.cdf((k + 0.5) / steps, d, sd) - norm.cdf((k - 0.5) / steps, d, sd)
    out = np.round(fb / (k / steps))
    mean = p @ out / p.sum()
    return mean - z, np.sqrt(p @ (out - mean) ** 2 / p.sum())


@pytest.mark.parametrize("z", [300.0, 350.0, 500.0])
def test_noisy_depth_has_the_predicted_bias_and_spread(z):
    depth = render_depth(Scene(wall(z)), 0, PHYSICS, K, np.random.default_rng(1))
    err = (depth.astype(float) - analytic_depth(z))[depth > 0]
    bias, spread = predicted_depth_moments(z, PHYSICS)
    assert abs(err.mean() - bias) < 0.02
    assert err.std() == pytest.approx(spread, rel=0.05)
    # and the spread is dominated by the disparity noise: σ_z ≈ z²σ_d/(fB)
    assert spread == pytest.approx(PHYSICS.depth_sigma_mm(z), rel=0.5)


def test_depth_noise_grows_as_z_squared():
    zs = np.array([600.0, 700.0, 800.0, 900.0, 1000.0, 1100.0])  # σ_z ≥ 1 mm: rounding corrects
    rng = np.random.default_rng(2)
    fine = DepthPhysics(subpixel_bits=5)        # keep quantisation small against the noise
    var = []
    for z in zs:
        depth = render_depth(Scene(wall(z)), 0, fine, K, rng)
        err = (depth.astype(float) - analytic_depth(z))[depth > 0]
        step = z ** 2 / (fine.focal_px() * fine.baseline_mm) / 2 ** fine.subpixel_bits
        var.append(err.var() - step ** 2 / 12 - 1 / 12)
    slope = np.polyfit(np.log(zs), 0.5 * np.log(var), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.1)
    # with the exponent fixed at 2, the coefficient gives back the configured disparity noise
    sigma_d = np.mean(np.sqrt(var) / zs ** 2) * fine.focal_px() * fine.baseline_mm
    assert sigma_d == pytest.approx(fine.disparity_noise_px, rel=0.05)


def test_nothing_closer_than_the_minimum_depth():
    min_depth = PHYSICS.min_depth_mm()
    assert min_depth == pytest.approx(440 * 75 / 190)
    near = render_depth(Scene(wall(0.95 * min_depth)), 0, PHYSICS, K, np.random.default_rng(3))
    assert (near == 0).all()
    standard = DepthPhysics(extended_disparity=False)
    mid = render_depth(Scene(wall(1.2 * min_depth)), 0, standard, K, np.random.default_rng(3))
    assert (mid == 0).all()                  # 95 px of search: twice the minimum depth
    ok = render_depth(Scene(wall(1.2 * min_depth)), 0, PHYSICS, K, np.random.default_rng(3))
    assert (ok > 0).mean() > 0.99
    assert ok[ok > 0].min() >= 0.99 * min_depth


def test_grazing_incidence_makes_holes():
    rng = np.random.default_rng(4)
    steep = render_depth(Scene(wall(400.0, tilt_deg=86.0)), 0, PHYSICS, K, rng)
    mild = render_depth(Scene(wall(400.0, tilt_deg=40.0)), 0, PHYSICS, K, rng)
    assert (steep > 0).mean() < 0.05
    assert (mild > 0).mean() > 0.95


def test_occlusion_and_flying_pixels_at_a_depth_edge():
    scene = Scene(wall(500.0), box(-40, 40, -40, 40, 300, 320))
    depth = render_depth(scene, 0, PHYSICS, K, np.random.default_rng(5)).astype(float)
    row = depth[200]
    # the right camera (at +x) cannot see the wall just left of the box: a hole there, as wide
    # as the disparity difference between the box and the wall
    fb = PHYSICS.focal_px() * PHYSICS.baseline_mm
    box_left = int(np.ceil(K[0, 2] - 40 / 300 * K[0, 0]))
    shadow = fb / 300 - fb / 500
    assert shadow > 10
    assert (row[box_left - int(shadow) + 2: box_left - 2] == 0).all()
    assert (row[: box_left - int(shadow) - 2] > 0).mean() > 0.9
    box_right = int(K[0, 2] + 40 / 300 * K[0, 0])
    assert (row[box_right + 3:] > 0).mean() > 0.9          # no hole on the right side
    # flying pixels: depths between the box and the wall at its edges
    between = (depth > 330) & (depth < 480)
    assert between.sum() > 20
    assert between.sum() < 0.05 * (depth > 0).sum()


def test_calibration_describes_an_oak_d():
    calib = oak_d_calibration()
    np.testing.assert_allclose(calib.getCameraIntrinsics(REFERENCE_SOCKET, 640, 400),
                               [[440, 0, 320], [0, 440, 200], [0, 0, 1]])
    np.testing.assert_allclose(calib.getCameraIntrinsics(RIGHT_SOCKET, 1280, 800),
                               [[880, 0, 640], [0, 880, 400], [0, 0, 1]])
    assert calib.getBaselineDistance(REFERENCE_SOCKET, RIGHT_SOCKET) == pytest.approx(7.5)
    assert not any(calib.getDistortionCoefficients(REFERENCE_SOCKET))
    assert isinstance(calib, dai.CalibrationHandler)


def _camera(**faults):
    world = World(make_part("stepped_block"))
    return SimDepthCamera(world, lambda: 0.0, physics=DepthPhysics(fps=20.0),
                          faults=CameraFaults(**faults))


def test_frames_arrive_as_depthai_frames_through_a_depthai_queue():
    with _camera() as cam:
        frames = [cam.queue.get() for _ in range(4)]
    assert all(isinstance(f, dai.ImgFrame) for f in frames)
    assert all(f.getType() == dai.ImgFrame.Type.RAW16 for f in frames)
    seqs = [f.getSequenceNum() for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 4
    stamps = [f.getTimestamp() for f in frames]
    assert stamps == sorted(stamps)
    image = frames[0].getFrame()
    assert image.dtype == np.uint16 and image.shape == (400, 640)
    assert 0.02 < (image > 0).mean() < 0.9


def test_try_get_is_non_blocking():
    cam = _camera(stall_after_frames=0, stall_s=2.0)
    with cam:
        start = time.monotonic()
        assert cam.queue.tryGet() is None
        assert time.monotonic() - start < 0.05


def test_stalled_stream_times_out():
    with _camera(stall_after_frames=2, stall_s=3.0) as cam:
        cam.queue.get()
        cam.queue.get()
        start = time.monotonic()
        assert cam.queue.get(datetime.timedelta(seconds=0.5)) is None
        assert 0.45 < time.monotonic() - start < 1.0


def test_dropped_frames_leave_gaps_in_the_sequence():
    with _camera(drop_probability=0.5) as cam:
        seqs = [cam.queue.get().getSequenceNum() for _ in range(10)]
    assert max(np.diff(seqs)) > 1


def test_all_zero_frames_knob():
    with _camera(zero_probability=1.0) as cam:
        assert not cam.queue.get().getFrame().any()
