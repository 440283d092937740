"""The simulated depth error has the structure measured on a real stereo scan (one estimator,
acquisition.depth_noise, on both), and its static part survives frame averaging."""

from pathlib import Path

import numpy as np
import pytest

from acquisition.depth_noise import measure_depth_noise, organized_from_depth
from bench.real_scans import load, table_of
from hardware_sim.depth_camera import DepthPhysics, render_depth
from test_depth_camera import K, PHYSICS, Scene, analytic_depth, wall

REAL = Path(__file__).parent / "data" / "real"


def _real_stereo_table():
    """PCL's textured stereo scan of a mug on a table (organized 640×480, metres): the cloud
    in mm and the pixels of its table (the largest RANSAC plane)."""
    points, labels, shape = load(REAL / "table_scene_mug_stereo_textured.pcd")
    return points.reshape(*shape, 3), table_of(points, labels).reshape(shape)


def _sim_wall(z_mm, physics=PHYSICS, seed=0):
    depth = render_depth(Scene(wall(z_mm)), 0, physics, K, np.random.default_rng(seed))
    return measure_depth_noise(organized_from_depth(depth, K), depth > 0, physics.focal_px(),
                               physics.baseline_mm)


def test_the_estimator_reads_back_the_simulated_noise_and_quantisation():
    # far enough that whole-millimetre rounding is small against the disparity steps
    steps = 1 / 2 ** PHYSICS.subpixel_bits
    stats = _sim_wall(1200.0)
    assert stats.disparity_step_px == pytest.approx(steps, rel=0.1)
    # the noise with the quantisation's own variance (uniform over a step), which a plane
    # fit cannot tell from noise
    expected = np.sqrt(PHYSICS.disparity_noise_px ** 2 + steps ** 2 / 12)
    assert stats.sigma_d_px == pytest.approx(expected, rel=0.1)


def test_simulated_error_structure_matches_the_real_stereo_scan():
    cloud, mask = _real_stereo_table()
    real = measure_depth_noise(cloud, mask, 575.0, 75.0)
    sim = _sim_wall(real.depth_mm)
    for lag, value in real.correlation.items():
        assert sim.correlation[lag] == pytest.approx(value, abs=0.07), f"lag {lag} px"
    assert sim.correlation_length_px == pytest.approx(real.correlation_length_px, rel=0.2)
    assert sim.fine_share == pytest.approx(real.fine_share, abs=0.06)


def test_frame_averaging_removes_only_the_temporal_part():
    """Frames of one view share the static part: the variance of their mean tends to the
    static share (long-range + static fine part), not to zero; another view's static part is
    its own."""
    physics = DepthPhysics(subpixel_bits=5)
    z, frames = 900.0, 16
    truth = analytic_depth(z)
    rng = np.random.default_rng(7)

    def error(angle):
        depth = render_depth(Scene(wall(z)), angle, physics, K, rng).astype(float)
        return np.where(depth > 0, depth - truth, np.nan)

    single = error(0.0)
    mean = np.nanmean([error(0.0) for _ in range(frames)], axis=0)
    static = physics.long_range_share + (1 - physics.long_range_share) * physics.static_share
    rounding = 1 / 12.0                                   # whole millimetres, per frame
    expected = static + (1 - static) / frames
    measured = (np.nanvar(mean) - rounding / frames) / (np.nanvar(single) - rounding)
    assert measured == pytest.approx(expected, abs=0.05)
    other = error(15.0)
    both = np.isfinite(single) & np.isfinite(other)
    assert np.corrcoef(single[both], other[both])[0, 1] < 0.05
