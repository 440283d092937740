"""Turntable bundle adjustment: all views at once, constrained to the table's motion.

Every view is the same object turned about one fixed axis, so the relative pose of any two
views is a rotation about that axis by the difference of their table angles. Instead of a free
6-DOF ICP per pair (which slides along planes and, with views that lose points at grazing
incidence, underestimates rotations by a few percent), the axis (direction 2 DOF, position
across it 2 DOF) and either the angle scale or each view's angle offset are fitted to every
overlapping pair's point-to-plane distances at once: symmetric correspondences (both clouds move
with the parameters), a Huber weight, Gauss-Newton, correspondences found anew each iteration.
Millimetres and degrees; camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import ndtri
from scipy.spatial.transform import Rotation

from fitting.unit_vectors import tangent_basis

from .clouds import to_o3d, transform

__all__ = ["ViewCloud", "view_cloud", "AdjustmentResult", "adjust_turntable", "axis_turn",
           "angle_error_inflation", "correction_threshold", "shared_stds"]


@dataclass
class ViewCloud:
    """A view's points for adjustment: (n, 3) camera frame, their normals, the subsample used
    as correspondence queries."""

    points: np.ndarray
    normals: np.ndarray
    queries: np.ndarray

    @cached_property
    def tree(self) -> cKDTree:
        """KD-tree of the points in their own frame: built once for every iteration and every
        adjustment of this view (the other views' queries are brought into its frame)."""
        return cKDTree(self.points)


def view_cloud(points: np.ndarray, above: tuple[np.ndarray, float] | None = None,
               min_height_mm: float = 2.0, queries: int = 1500, seed: int = 0) -> ViewCloud:
    """A view's clean points (camera frame, :func:`acquisition.clouds.clean_points`), optionally
    only those ``min_height_mm`` above a plane (n, d), with normals and a query subsample."""
    if above is not None:
        points = points[points @ above[0] - above[1] > min_height_mm]
    cloud = to_o3d(points, normal_radius_mm=2.5)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), min(len(points), queries), replace=False) if len(points) else \
        np.zeros(0, int)
    return ViewCloud(points, np.asarray(cloud.normals), pick)


def axis_turn(axis: np.ndarray, point: np.ndarray, angle_deg: float) -> np.ndarray:
    """4×4 rotation by ``angle_deg`` about the line (point, axis)."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    pose[:3, 3] = point - pose[:3, :3] @ point
    return pose


@dataclass
class AdjustmentResult:
    """The axis (unit direction, a point on it; camera frame), the angle scale, per-view angle
    offsets (deg; zero mean), the parameters' standard deviations, and the fit."""

    axis: np.ndarray
    point: np.ndarray
    scale: float
    offsets_deg: np.ndarray
    offsets_std_deg: np.ndarray
    axis_std_deg: float
    point_std_mm: float
    scale_std: float
    rms_mm: float
    residuals: int
    systematic: np.ndarray | None = None


def adjust_turntable(clouds: list[ViewCloud], angles_deg: list[float], axis: np.ndarray,
                     point: np.ndarray, scale: float = 1.0, per_view: bool = False,
                     max_turn_deg: float = 45.0, distance_mm: float = 1.0,
                     iterations: int = 8, offset_prior_deg: float = 0.05,
                     held: np.ndarray | None = None,
                     view_shift_mm: float = 0.0) -> AdjustmentResult:
    """Fit the axis and the angle scale (``per_view=False``, calibration) or each view's angle
    offset (``per_view=True``, registration; the scale is then held) to all view pairs turned by
    at most ``max_turn_deg`` relative to each other.

    ``offset_prior_deg``: how far a view's angle is expected to be off the commanded one (the
    table's repeatability, about a microstep); views whose data say little stay near it, views
    with clear evidence (missed steps) move as far as the data say. ``held`` (per view; with
    ``per_view``): the offsets of views already settled, NaN for the views to fit: the axis and
    the settled views stay, only the pairs that involve a view to fit count (a re-scan adds
    views to a registered scan). ``view_shift_mm`` (calibration only): the std of each view's
    systematic shift along its camera's optical axis, whose covariance through the fit is
    returned as ``systematic`` (the fit's parameters: axis tangent 2, point tangent 2, scale)."""
    angles = np.asarray(angles_deg, float)
    n = len(clouds)
    free = np.ones(n, bool) if held is None else np.isnan(held)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)
             if 1.0 < abs(_wrap(angles[j] - angles[i])) <= max_turn_deg and (free[i] or free[j])]
    if not pairs:
        raise ValueError("no pair of views within the allowed turn of each other")
    offsets = np.zeros(n) if held is None else np.where(free, 0.0, held)
    n_params = 4 + (n if per_view else 1)
    for _ in range(iterations):
        basis = tangent_basis(axis)
        state = (axis, point, scale, offsets, basis)
        poses = _poses(state, np.zeros(n_params), angles, per_view)
        moved = [transform(p, c.points) for p, c in zip(poses, clouds)]
        matches = _matches(clouds, poses, pairs, distance_mm)

        terms = [(moved[i][ii], moved[j][jj], clouds[i].normals[ii] @ poses[i][:3, :3].T)
                 for i, j, jj, ii in matches]
        r0 = np.concatenate([np.einsum("ij,ij->i", ni, xj - xi) for xi, xj, ni in terms])
        jac = np.zeros((len(r0), n_params))
        if held is None:                           # the axis is held in a re-scan: no columns
            turns = [-(scale * a + o) for a, o in zip(angles, offsets)]
            _shared_columns(jac, terms, matches, state, turns, None if per_view else angles)
        if per_view:
            _offset_columns(jac, terms, matches, axis, point)
        sigma = 1.4826 * np.median(np.abs(r0))
        w = np.sqrt(np.minimum(1.0, 2 * sigma / np.maximum(np.abs(r0), 1e-12)))
        jac *= w[:, None]                          # weighted rows, in place
        if held is not None:                       # the axis (no columns) and the settled views stay
            jac[:, 4:][:, ~free] = 0.0
        info, rhs = jac.T @ jac, -jac.T @ (r0 * w)  # the data's normal equations
        if per_view and held is None:              # gauge: offsets sum to zero (columns projected)
            gauge = np.eye(n_params)
            gauge[4:, 4:] -= 1.0 / n
            info, rhs = gauge @ info @ gauge, gauge @ rhs
        normal = info.copy()
        if per_view:                               # prior rows: offsets near the commanded angles
            weight = (sigma / offset_prior_deg) ** 2
            normal[4:, 4:] += weight * np.eye(n)
            rhs[4:] -= weight * np.where(free, offsets, 0.0)
        step = np.linalg.lstsq(normal, rhs, rcond=None)[0]
        if per_view and held is None:
            step[4:] -= step[4:].mean()
        axis, point, scale, offsets = _apply(state, step, per_view)
        # converged once no parameter moves by a tenth of its own standard deviation
        std = np.sqrt(np.maximum(np.diag(np.linalg.pinv(normal)), 0.0) * float(np.mean((r0 * w) ** 2)))
        if np.all(np.abs(step) <= 0.1 * std + 1e-12):
            break
    inverse = np.linalg.pinv(info)
    cov = inverse * float(np.mean((r0 * w) ** 2))
    systematic = None
    if view_shift_mm and not per_view:
        b = jac.T @ (_view_shift_columns(terms, matches, poses, n) * w[:, None])
        systematic = view_shift_mm ** 2 * inverse @ b @ b.T @ inverse
    axis_std, point_std, scale_std = shared_stds(cov)
    return AdjustmentResult(
        axis=axis, point=point, scale=scale, offsets_deg=offsets,
        offsets_std_deg=np.sqrt(np.maximum(np.diag(cov)[4:], 0)) if per_view else np.zeros(n),
        axis_std_deg=axis_std, point_std_mm=point_std,
        scale_std=scale_std if not per_view else 0.0,
        rms_mm=float(np.sqrt(np.mean(r0 ** 2))), residuals=len(r0), systematic=systematic)


def _matches(clouds: list[ViewCloud], poses: list[np.ndarray], pairs: list[tuple[int, int]],
             distance_mm: float) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """(i, j, query indices into view j, their nearest points in view i) of each pair, matched
    within ``distance_mm`` with the views at ``poses``: view j's queries brought into view i's
    own frame, all of a view's pairs in one query of its tree."""
    by_view: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(pairs):
        by_view.setdefault(i, []).append(k)
    matches = [None] * len(pairs)
    for i, ks in by_view.items():
        to_i = np.linalg.inv(poses[i])
        js = [pairs[k][1] for k in ks]
        queries = [transform(to_i @ poses[j], clouds[j].points[clouds[j].queries]) for j in js]
        dist, idx = clouds[i].tree.query(np.vstack(queries), distance_upper_bound=distance_mm)
        ends = np.cumsum([len(q) for q in queries])
        for k, j, d, n in zip(ks, js, np.split(dist, ends[:-1]), np.split(idx, ends[:-1])):
            ok = np.isfinite(d)
            matches[k] = (i, j, clouds[j].queries[ok], n[ok])
    return matches


def shared_stds(cov: np.ndarray) -> tuple[float, float, float]:
    """Standard deviations of a covariance of the adjustment's parameters: the axis direction
    (deg) and the axis point across the axis (mm), each per component of its 2-D tangent
    (the root mean of the two variances), and the angle scale (its fifth parameter)."""
    return (float(np.degrees(np.sqrt(max(cov[0, 0] + cov[1, 1], 0) / 2))),
            float(np.sqrt(max(cov[2, 2] + cov[3, 3], 0) / 2)),
            float(np.sqrt(max(cov[4, 4], 0))))


def _view_shift_columns(terms, matches, poses, n: int) -> np.ndarray:
    """∂r/∂(each view's shift along its camera's optical axis ĉ) for each pair's rows: the
    static, long-range part of a stereo camera's depth error moves what one view sees as a
    whole. For r = n_i·(X_j − X_i): ∂r/∂τ_j = n_i·ĉ_j, ∂r/∂τ_i = −n_i·ĉ_i."""
    cols = np.zeros((sum(len(t[0]) for t in terms), n))
    row = 0
    for (xi, xj, ni), (i, j, _, _) in zip(terms, matches):
        rows = slice(row, row + len(xi))
        cols[rows, j] += ni @ poses[j][:3, 2]
        cols[rows, i] -= ni @ poses[i][:3, 2]
        row += len(xi)
    return cols


def _shared_columns(jac: np.ndarray, terms, matches, state, turns_deg, angles_deg) -> None:
    """∂r/∂(axis tangent u, point tangent t[, scale s]) for each pair's rows, analytically.

    A view's point is X = R(x − c) + c with R = exp([φa]×), φ = (π/180)·turn; the scale column
    (``angles_deg`` given) has φ = −(π/180)(s·θ + o). With the left Jacobian J of SO(3) at φa and
    the chart a' ∝ a + Bu, c' = c + Bt: ∂X/∂u = −[X − c]× J φ B, ∂X/∂t = (I − R) B,
    ∂X/∂s = −(π/180) θ a × (X − c); the normal n' = R n turns with R (no t term). For
    r = n_i'·(X_j − X_i): ∂r = ∂n_i'·(X_j − X_i) + n_i'·(∂X_j − ∂X_i)."""
    axis, point, _, _, basis = state
    k = np.pi / 180.0
    per = {}
    for v in {i for i, _, _, _ in matches} | {j for _, j, _, _ in matches}:
        phi = k * turns_deg[v]
        rot = Rotation.from_rotvec(phi * axis).as_matrix()
        m = _left_jacobian(phi * axis) @ basis * phi
        per[v] = (rot, [_skew(m[:, 0]), _skew(m[:, 1])])     # y × m_q = y @ skew(m_q)
    about_axis = _skew(axis)
    row = 0
    for (xi, xj, ni), (i, j, _, _) in zip(terms, matches):
        rows = slice(row, row + len(xi))
        (ri, si), (rj, sj) = per[i], per[j]
        d, yi, yj = xj - xi, xi - point, xj - point
        for q in range(2):
            jac[rows, q] = (-np.einsum("ij,ij->i", ni @ si[q], d)
                            + np.einsum("ij,ij->i", ni, yi @ si[q] - yj @ sj[q]))
        jac[rows, 2:4] = ni @ ((ri - rj) @ basis)
        if angles_deg is not None:                 # a × y = −y @ skew(a)
            ti, tj = angles_deg[i], angles_deg[j]
            jac[rows, 4] = k * (ti * np.einsum("ij,ij->i", ni @ about_axis, d)
                                + np.einsum("ij,ij->i", ni, (tj * yj - ti * yi) @ about_axis))
        row += len(xi)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]×: skew(v) @ y = v × y, so y × v = y @ skew(v) for rows y."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    """SO(3)'s left Jacobian at the rotation vector ``omega``: exp([ω + dω]×) ≈ exp([J dω]×) exp([ω]×)."""
    theta = float(np.linalg.norm(omega))
    w = _skew(omega)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * w + w @ w / 6.0
    return (np.eye(3) + (1 - np.cos(theta)) / theta ** 2 * w
            + (theta - np.sin(theta)) / theta ** 3 * w @ w)


def _offset_columns(jac: np.ndarray, terms, matches, axis: np.ndarray, point: np.ndarray) -> None:
    """∂r/∂offset for each pair's rows, analytically: a view turned by −offset (degrees) about
    the axis moves its points by −(π/180)·a × (x − c) and turns its normals with them, so for
    r = n_i·(x_j − x_i): ∂r/∂o_j = −k·n_i·(a × (x_j − c)) and
    ∂r/∂o_i = −k·((a × n_i)·(x_j − x_i) − n_i·(a × (x_i − c))), k = π/180."""
    k = np.pi / 180.0
    about_axis = _skew(axis)                       # a × y = −y @ skew(a)
    row = 0
    for (xi, xj, ni), (i, j, _, _) in zip(terms, matches):
        rows = slice(row, row + len(xi))
        jac[rows, 4 + j] = k * np.einsum("ij,ij->i", ni, (xj - point) @ about_axis)
        jac[rows, 4 + i] = k * (np.einsum("ij,ij->i", ni @ about_axis, xj - xi)
                                - np.einsum("ij,ij->i", ni, (xi - point) @ about_axis))
        row += len(xi)


def angle_error_inflation(offsets_deg: np.ndarray, offsets_std_deg: np.ndarray) -> float:
    """How much larger the errors of the views' angle estimates really are than the adjustment's
    covariance says (≥ 1): the robust spread (1.4826 × MAD) of the per-view offsets (a per-view
    :func:`adjust_turntable`'s, deg) over their median model standard deviation. A stepper
    table repeats to a microstep, so most views' true offsets are nil and their estimates'
    spread is the estimator's own error; the covariance assumes independent residuals, but a
    view's residuals share its correlated disparity noise and its artefacts (flying pixels on a
    hole's rim stay with the camera), by a factor of 3–6 in the simulator. Multiplies every
    standard deviation the adjustment reports."""
    spread = 1.4826 * float(np.median(np.abs(offsets_deg - np.median(offsets_deg))))
    return max(1.0, spread / max(float(np.median(offsets_std_deg)), 1e-9))


def correction_threshold(views: int, family_rate: float = 0.01) -> float:
    """z above which one of ``views`` angle estimates counts as a real table error: a false
    correction in at most ``family_rate`` of scans (two-sided, Bonferroni over the views)."""
    return float(-ndtri(family_rate / (2 * max(views, 1))))


def _wrap(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


def _apply(state, theta, per_view):
    axis, point, scale, offsets, basis = state
    new_axis = axis + basis @ theta[:2]
    new_axis /= np.linalg.norm(new_axis)
    new_point = point + basis @ theta[2:4]
    if per_view:
        return new_axis, new_point, scale, offsets + theta[4:]
    return new_axis, new_point, scale + theta[4], offsets


def _poses(state, theta, angles, per_view):
    """Each view's camera → common (view at table angle 0) transform."""
    axis, point, scale, offsets = _apply(state, theta, per_view)
    return [axis_turn(axis, point, -(scale * a + o)) for a, o in zip(angles, offsets)]
