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

from fitting.unit_vectors import cross, skew, tangent_basis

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
        matches = _matches(clouds, poses, pairs, distance_mm)
        if not any(len(m[2]) for m in matches):
            raise ValueError(f"no two views have points within {distance_mm:g} mm of each other: "
                             "nothing to adjust the table's angles to (is the object on the "
                             "table, and in view?)")
        rows = _rows(clouds, poses, matches)
        r0 = np.einsum("ij,ij->i", rows.ni, rows.xj - rows.xi)
        if held is None:
            turns = [-(scale * a + o) for a, o in zip(angles, offsets)]
            shared = _shared_columns(rows, state, turns, None if per_view else angles)
        else:                                      # the axis is held in a re-scan: no columns
            shared = np.zeros((len(r0), 4))
        offset = _offset_columns(rows, axis, point) if per_view else None
        sigma = 1.4826 * np.median(np.abs(r0))
        w = np.sqrt(np.minimum(1.0, 2 * sigma / np.maximum(np.abs(r0), 1e-12)))
        shared *= w[:, None]                       # weighted rows, in place
        if per_view:
            offset *= w[:, None]
            if held is not None:                   # the settled views stay
                offset *= np.column_stack([free[rows.vi], free[rows.vj]])
        info, rhs = _normal_equations(rows, shared, offset, r0 * w, n_params)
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
        b = _view_shift_products(rows, shared, w, poses, n)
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
    within ``distance_mm`` with the views at ``poses``: each view's queries brought into the
    common frame once, view j's into view i's own frame, all of a view's pairs in one query of
    its tree."""
    by_view: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(pairs):
        by_view.setdefault(i, []).append(k)
    common = {j: transform(poses[j], clouds[j].points[clouds[j].queries])
              for j in {j for _, j in pairs}}
    matches = [None] * len(pairs)
    for i, ks in by_view.items():
        js = [pairs[k][1] for k in ks]
        queries = transform(np.linalg.inv(poses[i]), np.vstack([common[j] for j in js]))
        dist, idx = clouds[i].tree.query(queries, distance_upper_bound=distance_mm)
        ends = np.cumsum([len(common[j]) for j in js])
        for k, j, d, n in zip(ks, js, np.split(dist, ends[:-1]), np.split(idx, ends[:-1])):
            ok = np.isfinite(d)
            matches[k] = (i, j, clouds[j].queries[ok], n[ok])
    return matches


@dataclass
class _Rows:
    """One iteration's correspondences, every pair's rows stacked: per pair with any, its views
    (i, j) and where its rows start; per row its two views, view i's point and view j's matched
    point in the common frame, and view i's normal turned with it (mm)."""

    i: np.ndarray
    j: np.ndarray
    starts: np.ndarray
    vi: np.ndarray
    vj: np.ndarray
    xi: np.ndarray
    xj: np.ndarray
    ni: np.ndarray

    @property
    def sizes(self) -> np.ndarray:
        return np.diff(np.append(self.starts, len(self.vi)))

    def segments(self) -> list[slice]:
        """Each pair's rows."""
        return [slice(a, b) for a, b in zip(self.starts, np.append(self.starts[1:], len(self.vi)))]

    def per_pair(self, values: np.ndarray) -> np.ndarray:
        """Sums of ``values`` (per row, first axis) over each pair's rows."""
        return np.add.reduceat(values, self.starts, axis=0)


def _rows(clouds: list[ViewCloud], poses: list[np.ndarray], matches) -> _Rows:
    """:class:`_Rows` of the matches (:func:`_matches`) with the views at ``poses``: each view's
    points and normals moved whole, the matched rows then taken from them at once."""
    matches = [m for m in matches if len(m[2])]
    sizes = np.array([len(m[2]) for m in matches])
    i, j = np.array([m[0] for m in matches]), np.array([m[1] for m in matches])
    first = np.cumsum([0] + [len(c.points) for c in clouds])      # each view's in the stack
    moved, turned = np.empty((first[-1], 3)), np.empty((first[-1], 3))
    for view in set(i) | set(j):
        seg, pose = slice(first[view], first[view + 1]), poses[view]
        moved[seg] = transform(pose, clouds[view].points)
        turned[seg] = clouds[view].normals @ pose[:3, :3].T
    at_i = np.concatenate([first[a] + ii for a, _, _, ii in matches])
    at_j = np.concatenate([first[b] + jj for _, b, jj, _ in matches])
    xi, xj, ni = (np.take(values, at, axis=0)          # (2.4 × the speed of values[at] here)
                  for values, at in ((moved, at_i), (moved, at_j), (turned, at_i)))
    return _Rows(i, j, np.concatenate([[0], np.cumsum(sizes)[:-1]]), np.repeat(i, sizes),
                 np.repeat(j, sizes), xi, xj, ni)


def _normal_equations(rows: _Rows, shared: np.ndarray, offset: np.ndarray | None,
                      weighted_r: np.ndarray, n_params: int) -> tuple[np.ndarray, np.ndarray]:
    """JᵀJ and −Jᵀr of the weighted rows, J being the ``shared`` columns (axis, point[, scale];
    every row) beside the per-view offset columns, two per row (``offset``: ∂r/∂o_i, ∂r/∂o_j),
    summed pair by pair instead of formed (36 views: a 200 000 × 40 matrix, 64 MB, per
    iteration)."""
    ns = shared.shape[1]
    info, rhs = np.zeros((n_params, n_params)), np.zeros(n_params)
    info[:ns, :ns] = shared.T @ shared
    rhs[:ns] = -shared.T @ weighted_r
    if offset is None:
        return info, rhs
    ci, cj, cs = 4 + rows.i, 4 + rows.j, np.arange(ns)
    oi, oj = offset[:, 0], offset[:, 1]
    for ca, a in ((ci, oi), (cj, oj)):
        mixed = rows.per_pair(shared * a[:, None])
        np.add.at(info, (ca[:, None], cs), mixed)
        np.add.at(info, (cs, ca[:, None]), mixed)
        np.add.at(info, (ca, ca), rows.per_pair(a * a))
        np.add.at(rhs, ca, -rows.per_pair(a * weighted_r))
    both = rows.per_pair(oi * oj)
    np.add.at(info, (ci, cj), both)
    np.add.at(info, (cj, ci), both)
    return info, rhs


def shared_stds(cov: np.ndarray) -> tuple[float, float, float]:
    """Standard deviations of a covariance of the adjustment's parameters: the axis direction
    (deg) and the axis point across the axis (mm), each per component of its 2-D tangent
    (the root mean of the two variances), and the angle scale (its fifth parameter)."""
    return (float(np.degrees(np.sqrt(max(cov[0, 0] + cov[1, 1], 0) / 2))),
            float(np.sqrt(max(cov[2, 2] + cov[3, 3], 0) / 2)),
            float(np.sqrt(max(cov[4, 4], 0))))


def _view_shift_products(rows: _Rows, shared: np.ndarray, w: np.ndarray, poses, n: int
                         ) -> np.ndarray:
    """Jᵀ(C·w) for the weighted ``shared`` columns J and C = ∂r/∂(each view's shift along its
    camera's optical axis ĉ), per row: the static, long-range part of a stereo camera's depth
    error moves what one view sees as a whole. For r = n_i·(X_j − X_i): ∂r/∂τ_j = n_i·ĉ_j,
    ∂r/∂τ_i = −n_i·ĉ_i. (shared columns × views)"""
    optical = np.array([pose[:3, 2] for pose in poses])
    out = np.zeros((n, shared.shape[1]))
    for views, per_row, sign in ((rows.j, rows.vj, 1.0), (rows.i, rows.vi, -1.0)):
        along = np.einsum("ij,ij->i", rows.ni, optical[per_row]) * w
        np.add.at(out, views, sign * rows.per_pair(shared * along[:, None]))
    return out.T


def _shared_columns(rows: _Rows, state, turns_deg, angles_deg) -> np.ndarray:
    """∂r/∂(axis tangent u, point tangent t[, scale s]) of every row (rows × 4 or 5),
    analytically.

    A view's point is X = R(x − c) + c with R = exp([φa]×), φ = (π/180)·turn; the scale column
    (``angles_deg`` given) has φ = −(π/180)(s·θ + o). With the left Jacobian J of SO(3) at φa and
    the chart a' ∝ a + Bu, c' = c + Bt: ∂X/∂u = −[X − c]× J φ B, ∂X/∂t = (I − R) B,
    ∂X/∂s = −(π/180) θ a × (X − c); the normal n' = R n turns with R (no t term). For
    r = n_i'·(X_j − X_i), with m_q = J φ B_q of each view and ν = n_i' × (X_j − c):
    ∂r/∂u_q = (m_q,i − m_q,j)·ν, ∂r/∂t = n_i'·(R_i − R_j) B, ∂r/∂s = (π/180)(θ_j − θ_i) a·ν."""
    axis, point, _, _, basis = state
    k = np.pi / 180.0
    rot, lever = [], []
    for turn in turns_deg:
        phi = k * turn
        rot.append(Rotation.from_rotvec(phi * axis).as_matrix())
        lever.append(_left_jacobian(phi * axis) @ basis * phi)
    turned, lever = np.array(rot) @ basis, np.array(lever)     # (views, 3, 2) each
    nu = _lever_normals(rows, point)
    jac = np.empty((len(nu), 4 if angles_deg is None else 5))
    for a, b, seg in zip(rows.i, rows.j, rows.segments()):      # a pair's rows: its views'
        jac[seg, :2] = nu[seg] @ (lever[a] - lever[b])         # matrices, no gather per row
        jac[seg, 2:4] = rows.ni[seg] @ (turned[a] - turned[b])
    if angles_deg is not None:
        angles = np.asarray(angles_deg, float)
        jac[:, 4] = k * np.repeat(angles[rows.j] - angles[rows.i], rows.sizes) * (nu @ axis)
    return jac


def _lever_normals(rows: _Rows, point: np.ndarray) -> np.ndarray:
    """ν = n_i × (X_j − c) of every row: a turn dφ of view j about the axis (a, c) moves its
    residual by dφ·a·ν (and one of view i by −dφ·a·ν: turning both changes nothing)."""
    return cross(rows.ni, rows.xj - point)


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    """SO(3)'s left Jacobian at the rotation vector ``omega``: exp([ω + dω]×) ≈ exp([J dω]×) exp([ω]×)."""
    theta = float(np.linalg.norm(omega))
    w = skew(omega)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * w + w @ w / 6.0
    return (np.eye(3) + (1 - np.cos(theta)) / theta ** 2 * w
            + (theta - np.sin(theta)) / theta ** 3 * w @ w)


def _offset_columns(rows: _Rows, axis: np.ndarray, point: np.ndarray) -> np.ndarray:
    """∂r/∂o_i and ∂r/∂o_j of every row (rows × 2), analytically: a view turned by −offset
    (degrees) about the axis moves its points by −(π/180)·a × (x − c) and turns its normals
    with them, so for r = n_i·(x_j − x_i): ∂r/∂o_j = k·a·ν = −∂r/∂o_i, k = π/180, ν the row's
    :func:`_lever_normals`."""
    along = (np.pi / 180.0) * (_lever_normals(rows, point) @ axis)
    return np.column_stack([-along, along])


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
