"""Turntable self-calibration on the simulator: the axis against the sim's true mount, and the
angle scale: held at the firmware's 1 when the table turns as commanded (the sessions' tests),
measured and used when it does not (a table that falls 1 % short of every move: a wrong $100)."""

import numpy as np
import pytest

from acquisition.calibrate_command import run_calibration
from acquisition.config import load_config
from conftest import station_config
from hardware_sim.parts import load_part
from hardware_sim.world import World


def test_a_table_turning_short_is_measured_and_its_scale_used(tmp_path):
    config = station_config(tmp_path, time_scale=10.0)     # the sim clocks ×10: no timing here
    config.write_text(config.read_text() + "\n[sim.firmware_faults]\nmissed_steps_fraction = 0.01\n")
    cal = run_calibration(config, "l_bracket")
    # every error bar is the adjustment's covariance times the measured angle scatter (≥ 1)
    assert cal.error_inflation >= 1.0
    # measured within its error, and that error resolves the 1 % shortfall ten times over
    assert abs(cal.angle_scale - 0.99) < 3.5 * cal.scale_std and cal.scale_std < 0.01 / 10
    assert cal.angle_scale == cal.angle_scale_measured
    sim = load_config(config).sim
    true_axis = np.linalg.inv(World(load_part("l_bracket"), sim.world, seed=sim.seed).camera_to_table)[:3, 2]
    error_deg = np.degrees(np.arccos(min(1.0, np.asarray(cal.axis_direction_camera) @ true_axis)))
    # the axis within its error; that error, over the part's 30 mm radius, moves a point by
    # less than 0.13 mm (one view's depth noise at the station's distance: 0.25 mm). The
    # simulated views carry a static error bent over ~40 px, as real stereo depth does, so
    # the axis is known to ~0.15°, not to the 0.02° that independent noise would allow
    assert error_deg < 3.5 * cal.axis_std_deg and cal.axis_std_deg < np.degrees(0.13 / 30.0)


@pytest.mark.parametrize("per_view", [False, True])
def test_the_adjustment_jacobian_matches_central_differences(per_view):
    """The turntable adjustment's analytic columns (axis, point, scale or per-view offsets)
    against central differences of its point-to-plane residuals, on three views turned by
    15° and 30° about a tilted axis."""
    from acquisition import turntable_adjustment as ta

    rng = np.random.default_rng(0)
    points = rng.normal(size=(3000, 3)) * [20, 15, 10] + [0, 10, 300]
    normals = rng.normal(size=(3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    clouds = [ta.ViewCloud(points + rng.normal(scale=0.1, size=points.shape), normals, np.arange(3000))
              for _ in range(3)]
    angles = np.array([0.0, 15.0, 30.0])
    axis = np.array([0.01, -0.9, -0.42]) / np.linalg.norm([0.01, -0.9, -0.42])
    point = np.array([1.0, 20.0, 320.0])
    offsets = np.array([0.1, -0.2, 0.05]) if per_view else np.zeros(3)
    state = (axis, point, 1.003, offsets, ta.tangent_basis(axis))
    n_params = 4 + (3 if per_view else 1)
    matches = [(i, j, rng.choice(3000, 500, replace=False), rng.choice(3000, 500, replace=False))
               for i, j in [(0, 1), (0, 2), (1, 2)]]

    def residuals(theta):
        rows = ta._rows(clouds, ta._poses(state, theta, angles, per_view), matches)
        return np.einsum("ij,ij->i", rows.ni, rows.xj - rows.xi)

    rows = ta._rows(clouds, ta._poses(state, np.zeros(n_params), angles, per_view), matches)
    turns = [-(1.003 * a + o) for a, o in zip(angles, offsets)]
    shared = ta._shared_columns(rows, state, turns, None if per_view else angles)
    jac = np.zeros((len(rows.vi), n_params))
    jac[:, :shared.shape[1]] = shared
    if per_view:                             # a row's two offset columns: its views'
        offset = ta._offset_columns(rows, axis, point)
        every = np.arange(len(rows.vi))
        jac[every, 4 + rows.vi] += offset[:, 0]
        jac[every, 4 + rows.vj] += offset[:, 1]
    numeric = np.column_stack([(residuals(e) - residuals(-e)) / 2e-6
                               for e in np.eye(n_params) * 1e-6])
    np.testing.assert_allclose(jac, numeric, atol=1e-6 * np.abs(numeric).max())
    # the normal equations, summed pair by pair, are those of the matrix formed
    r = residuals(np.zeros(n_params))
    info, rhs = ta._normal_equations(rows, shared, offset if per_view else None, r, n_params)
    np.testing.assert_allclose(info, jac.T @ jac, rtol=1e-12, atol=1e-12 * np.abs(info).max())
    np.testing.assert_allclose(rhs, -jac.T @ r, rtol=1e-12, atol=1e-12 * np.abs(rhs).max())


def test_each_views_systematic_shift_is_carried_into_the_axis():
    """The camera's error per view (a shift along its optical axis: the static, long-range
    part of stereo depth error) through the turntable adjustment: over 40 draws of it on
    twelve views of a block, the axis point's scatter is the covariance the adjustment
    predicts for it."""
    from acquisition import turntable_adjustment as ta
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    axis = np.array([0.01, -0.88, -0.47]) / np.linalg.norm([0.01, -0.88, -0.47])
    point = np.array([0.0, 5.0, 320.0])
    # a 50 × 40 × 20 block's four sides and top around the axis (table frame: z up the axis)
    sides = []
    for normal, centre, u, v in [((1, 0, 0), (25, 0, 10), (0, 1, 0), (0, 0, 1)),
                                 ((-1, 0, 0), (-25, 0, 10), (0, 1, 0), (0, 0, 1)),
                                 ((0, 1, 0), (0, 20, 10), (1, 0, 0), (0, 0, 1)),
                                 ((0, -1, 0), (0, -20, 10), (1, 0, 0), (0, 0, 1)),
                                 ((0, 0, 1), (0, 0, 20), (1, 0, 0), (0, 1, 0))]:
        a, b = rng.uniform(-1, 1, (2, 600))
        sides.append((np.asarray(centre) + np.outer(a, u) * 18 + np.outer(b, v) * 9,
                      np.tile(normal, (600, 1)).astype(float)))
    table = np.vstack([p for p, _ in sides]), np.vstack([n for _, n in sides])
    to_camera = np.eye(4)                      # table frame → camera frame: z up onto the axis
    to_camera[:3, :3] = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0].as_matrix()
    to_camera[:3, 3] = point
    angles = np.arange(12) * 30.0
    views = []
    for angle in angles:
        pose = ta.axis_turn(axis, point, angle) @ to_camera        # the view's camera frame
        views.append((table[0] @ pose[:3, :3].T + pose[:3, 3], table[1] @ pose[:3, :3].T))
    shift_mm = 0.1
    scatter, predicted = [], None
    for _ in range(40):
        clouds = [ta.ViewCloud(points + [0.0, 0.0, rng.normal(0, shift_mm)], normals,
                               np.arange(0, 3000, 3)) for points, normals in views]
        fit = ta.adjust_turntable(clouds, angles, axis, point, view_shift_mm=shift_mm)
        off = fit.point - point
        scatter.append(ta.tangent_basis(axis).T @ (off - (off @ axis) * axis))
        predicted = fit.systematic[2:4, 2:4]
    observed = np.cov(np.array(scatter).T)
    # 40 draws of a 2-D scatter: its variance known to ±16 %, so within 0.6-1.5 (1.10-1.41 over
    # three seeds: the linearisation, its correspondences held, falls ~10 % short in std)
    assert 0.6 < np.trace(observed) / np.trace(predicted) < 1.5
    # and it matters: several times the adjustment's own covariance of these noise-free views
    assert np.trace(predicted) > 4 * fit.point_std_mm ** 2


@pytest.fixture(scope="module")
def eight_views(tmp_path_factory):
    """A part's sweep of eight views 45° apart with the station's config: (config, records),
    captured once per part for this module."""
    from acquisition.calibrate_command import capture_sweep

    swept = {}

    def sweep(part: str):
        if part not in swept:
            config = load_config(station_config(tmp_path_factory.mktemp(part), views=8,
                                                time_scale=10.0))      # the sim clocks ×10
            swept[part] = config, capture_sweep(config, part, progress=False)
        return swept[part]
    return sweep


@pytest.mark.parametrize("part,flagged", [("stepped_block", True), ("chamfered_block", False)])
def test_a_first_sweep_too_sparse_for_the_part_is_flagged(eight_views, part, flagged):
    """Eight views 45° apart pin the chamfered block's table angles to ~0.05°, and the stepped
    block's (broad faces slide past each other) only to ~1°: too little to check the table. The
    registration says so, naming the fix."""
    from acquisition.calibration import calibrate
    from acquisition.registration import LOOSE_ANGLE_STD_DEG, register_views

    config, records = eight_views(part)
    calibration = calibrate(records, min_correction_deg=config.registration.min_correction_deg)
    registration = register_views(records, calibration, config.registration)
    warning = registration.overlap_warning()
    median = float(np.median(registration.angle_std_deg))
    assert (median > LOOSE_ANGLE_STD_DEG) == flagged, median
    assert (warning is not None) == flagged
    if flagged:
        assert f"±{median:.2f}°" in warning and "[scan] views" in warning


def test_the_same_views_calibrate_to_the_same_axis_every_time(eight_views):
    """open3d's RANSAC stops at a good enough plane and its ICP sums over threads: on several
    threads both depend on how those are scheduled, and the same scan's self-calibration (and
    model) came out different from run to run. The platter plane is refined until its inliers
    stay the same, from whichever sample RANSAC ends on, and the ICP runs on one thread: the
    same views give the same plane from any seed, and the same calibration to the last digit."""
    from acquisition.calibration import calibrate
    from acquisition.clouds import back_project, plane_fit

    _, records = eight_views("chamfered_block")
    first = back_project(records[0].view)
    planes = [plane_fit(first, 1.0, seed=seed) for seed in range(4)]
    normal, offset, inliers = planes[0]
    for other in planes[1:]:
        assert np.array_equal(other[2], inliers), [p[:2] for p in planes]
        assert np.allclose(other[0], normal, atol=1e-12) and abs(other[1] - offset) < 1e-9
    assert calibrate(records) == calibrate(records)


def test_views_that_share_no_points_are_refused_with_the_reason():
    """Three views whose points lie a metre apart: no correspondence within the match distance,
    so nothing to fit the table's angles to; said, not a numpy error from an empty system."""
    from acquisition import turntable_adjustment as ta

    rng = np.random.default_rng(0)
    clouds = [ta.ViewCloud(rng.normal(size=(100, 3)) + [1000.0 * k, 0, 0], rng.normal(size=(100, 3)),
                           np.arange(100)) for k in range(3)]
    with pytest.raises(ValueError, match="no two views have points within 1 mm"):
        ta.adjust_turntable(clouds, [0.0, 15.0, 30.0], np.array([0.0, -1.0, 0.0]), np.zeros(3))
