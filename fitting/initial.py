"""Initial estimates of each primitive from its points alone (closed forms on a subsample).

These start the geometric refinement; they need only be in the right basin. Normals, when not
given, come from a PCA of each point's nearest neighbours. Units: millimetres, radians.
"""

from __future__ import annotations

import numpy as np

from .primitives import PRIMITIVES
from .unit_vectors import along, length, tangent_basis

__all__ = ["estimate_normals", "neighbourhood_normals", "neighbourhood_scatter", "initial_theta",
           "fit_circle", "quick_fit", "cone_along_axis"]

_INIT_SAMPLE = 4000  # points used for an initial estimate


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals (n, 3) by PCA of the ``k`` nearest neighbours (sign arbitrary)."""
    k = min(k, len(points))
    from scipy.spatial import cKDTree      # imported here: a labelled fit does not need it

    return neighbourhood_normals(points, cKDTree(points).query(points, k=k, workers=-1)[1])


def neighbourhood_normals(points: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3) by PCA of each point's ``neighbours`` (n, k indices into ``points``;
    sign arbitrary)."""
    return np.linalg.eigh(neighbourhood_scatter(points, neighbours)[1])[1][:, :, 0]


def neighbourhood_scatter(points: np.ndarray, neighbours: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The points of each neighbourhood (``neighbours``: n, k indices into ``points``) about
    their centroid (n, k, 3, mm), and their scatter matrices (n, 3, 3, mm²; by ``matmul``,
    twice ``einsum``'s speed)."""
    nb = points[neighbours]
    nb -= nb.mean(axis=1, keepdims=True)
    return nb, nb.swapaxes(1, 2) @ nb


def _lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares solution (..., k) of ``a`` (..., m, k) x = ``b`` (..., m), minimum-norm where
    ``a`` is rank-deficient (stacks solved at once; a zero row counts for nothing)."""
    return (np.linalg.pinv(a) @ b[..., None])[..., 0]


def _mean(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Mean over the last axis of ``v`` (..., n), over the points where the 0/1 weights ``w``
    (n,) or (..., n) are 1."""
    return np.sum(v * w, axis=-1) / np.sum(w, axis=-1)


def _centroid(points: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Centroid (..., 3) of ``points`` (..., n, 3) where the 0/1 weights ``w`` (..., n) are 1."""
    return np.sum(points * w[..., None], axis=-2) / np.sum(w, axis=-1)[..., None]


def _median(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Median over the last axis of ``v`` (..., n), over the points where ``w`` is 1: where all
    are, ``np.median``; else over those whose ``v`` is not NaN either, as ``np.nanmedian``
    (which is 5 times slower on these small stacks)."""
    if w.all():
        return np.median(v, axis=-1)
    counted = (w > 0) & ~np.isnan(v)
    ordered = np.sort(np.where(counted, v, np.inf), axis=-1)       # the counted ones first
    k = counted.sum(axis=-1)[..., None]
    lo = np.take_along_axis(ordered, np.maximum(k - 1, 0) // 2, axis=-1)[..., 0]
    hi = np.take_along_axis(ordered, np.minimum(k // 2, v.shape[-1] - 1), axis=-1)[..., 0]
    with np.errstate(invalid="ignore"):
        return np.where(k[..., 0] > 0, (lo + hi) / 2, np.nan)


def fit_circle(xy: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Algebraic (Kåsa) circle fit to 2-D points (n, 2): centre (2,), radius; for stacks
    (..., n, 2), centres (..., 2) and radii (...). ``w``: 0/1 weights of the points (all 1)."""
    w = np.ones(xy.shape[:-1]) if w is None else w
    a = np.concatenate([2 * xy, np.ones(xy.shape[:-1] + (1,))], axis=-1) * w[..., None]
    sol = _lstsq(a, np.sum(xy ** 2, axis=-1) * w)
    centre = sol[..., :2]
    return centre, np.sqrt(np.maximum(sol[..., 2] + np.sum(centre ** 2, axis=-1), 0.0))


def _plane(points, normals, w):
    centroid = _centroid(points, w)
    x = (points - centroid[..., None, :]) * w[..., None]
    n = np.linalg.eigh(x.swapaxes(-1, -2) @ x)[1][..., 0]
    return np.concatenate([n, np.sum(n * centroid, axis=-1, keepdims=True)], axis=-1)


def _sphere(points, normals, w):
    a = np.concatenate([2 * points, np.ones(points.shape[:-1] + (1,))], axis=-1) * w[..., None]
    sol = _lstsq(a, np.sum(points ** 2, axis=-1) * w)
    c = sol[..., :3]
    radius = np.sqrt(np.maximum(sol[..., 3] + np.sum(c ** 2, axis=-1), 0.0))
    return np.concatenate([c, radius[..., None]], axis=-1)


def _cylinder_for_axis(points, normals, w, axis):
    basis = tangent_basis(axis)
    centre2, radius = fit_circle(points @ basis, w)
    return np.concatenate([axis, (basis @ centre2[..., None])[..., 0], radius[..., None]], axis=-1)


def _cone_for_axis(points, normals, w, axis):
    # Tangent planes pass through the apex: n_i · v = n_i · x_i.
    apex = _lstsq(normals * w[..., None], np.sum(normals * points, axis=-1) * w)
    v = points - apex[..., None, :]
    axis = np.where(_mean(along(v, axis), w)[..., None] < 0, -axis, axis)
    h = along(v, axis)
    rho = length(v - h[..., None] * axis[..., None, :])
    angle = np.arctan2(_median(rho, w), _median(h, w))
    return np.concatenate([apex, axis, angle[..., None]], axis=-1)


def _best_axis(kind, for_axis):
    """An estimator trying each principal direction of the normals as the axis, keeping the one
    whose surface lies closest to the points."""
    def estimate(points, normals, w):
        weighted = normals * w[..., None]
        eigvec = np.linalg.eigh(weighted.swapaxes(-1, -2) @ weighted)[1]
        candidates = np.stack([for_axis(points, normals, w, eigvec[..., i]) for i in range(3)])
        cost = _mean(PRIMITIVES[kind].distance(candidates, points) ** 2, w)
        best = np.argmin(np.where(np.isnan(cost), np.inf, cost), axis=0)
        return np.take_along_axis(candidates, best[None, ..., None], axis=0)[0]
    return estimate


_ESTIMATORS = {"plane": _plane, "sphere": _sphere,
               "cylinder": _best_axis("cylinder", _cylinder_for_axis),
               "cone": _best_axis("cone", _cone_for_axis)}


def cone_along_axis(theta: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The cone on ``theta``'s axis line (a cone's parameters, mm) whose half-angle and apex
    along the axis come from the straight line of ``points``' radius against their height
    (least squares): where a nearly cylindrical cone's fit crawls along the valley of
    half-angle against apex distance (its apex metres off), the line is the valley's floor.
    ``theta`` as it is when the radius does not grow along the axis."""
    apex, axis = theta[:3], theta[3:6]
    v = points - apex
    h = v @ axis
    rho = length(v - np.outer(h, axis))
    slope, intercept = np.polyfit(h, rho, 1)
    if not slope > 0:
        return theta
    return np.concatenate([apex - intercept / slope * axis, axis, [np.arctan(slope)]])


def initial_theta(kind: str, points: np.ndarray, normals: np.ndarray | None = None,
                  seed: int = 0, w: np.ndarray | None = None) -> np.ndarray:
    """Initial parameter vector of a ``kind`` surface through ``points`` (n, 3); for stacks of
    point sets (..., n, 3) with their normals, the stack of vectors (..., dim). ``w``: 0/1
    weights (..., n) of the points that count (all of them when None)."""
    n = points.shape[-2]
    if n > _INIT_SAMPLE:
        pick = np.random.default_rng(seed).choice(n, _INIT_SAMPLE, replace=False)
        points = points[..., pick, :]
        normals = None if normals is None else normals[..., pick, :]
        w = None if w is None else w[..., pick]
    if normals is None and kind in ("cylinder", "cone"):
        normals = estimate_normals(points)
    return _ESTIMATORS[kind](points, normals, np.ones(points.shape[:-1]) if w is None else w)


def quick_fit(kind: str, points: np.ndarray, normals: np.ndarray | None = None,
              iterations: int = 6, valid: np.ndarray | None = None) -> np.ndarray:
    """A fast robust fit of a small patch: the closed-form start, damped Gauss-Newton steps on the
    geometric distances, one 3σ-MAD trim, more steps (a plane: its closed form, the least-squares
    plane, before and after the trim). For scoring candidate surfaces (segmentation),
    where :class:`fitting.Model`'s full robust fit would cost too much. Frame of ``points``, mm.

    ``points`` (n, 3) give one parameter vector (dim,). A stack of point sets (b, n, 3), with their
    normals, gives one per set (b, dim), fitted together: the same steps as one at a time, without
    Python's cost per set. ``valid`` (b, n) marks which of a set's rows are its points, for sets
    of fewer than n (the other rows are padding, ignored). A set whose fit fails comes out NaN."""
    single = points.ndim == 2
    if single:
        points = points[None]
        normals = None if normals is None else normals[None]
    prim = PRIMITIVES[kind]
    given = np.ones(points.shape[:2]) if valid is None else np.asarray(valid, float)
    origin = _centroid(points, given)
    x = points - origin[:, None, :]
    with np.errstate(all="ignore"):
        theta = prim.canonical(initial_theta(kind, x, normals, w=given))
        weight = given                               # 1 for the points kept, 0 for those trimmed
        done = np.zeros(len(x), bool)
        for stage in range(2):
            if kind == "plane":      # the closed form (PCA) is the least-squares plane itself
                if stage:
                    theta = np.where(done[:, None], theta, prim.canonical(_plane(x, None, weight)))
                r = prim.distance(theta, x)
            else:
                theta, r = _steps(prim, theta, x, weight, done, iterations)
            if stage == 0:
                centre = _median(r, given)[:, None]
                deviation = np.abs(r - centre)
                spread = 1.4826 * _median(deviation, given)[:, None]
                weight = given * (deviation <= 3 * np.maximum(spread, 1e-9))
                done = weight.sum(axis=-1) <= prim.dof + 1   # too few left to refit
        theta = prim.shifted(theta, -origin)
    return theta[0] if single else theta


def _steps(prim, theta, x, weight, done, iterations):
    """Damped Gauss-Newton steps of :func:`quick_fit` on the weighted squared distances of the
    point sets ``x`` (b, n, 3) to the surfaces ``theta`` (b, dim), for the sets not ``done``
    (b,); each stops where a step lowers its cost by under 10⁻⁹ of it. Where no set moved, the
    next step is damped more on the same normal equations (a cone's fit: 89 of 492 steps).
    Returns the parameters and their distances (b, n)."""
    done = done.copy()
    mu = np.full(len(x), 1e-3)
    r = prim.distance(theta, x)
    cost = np.sum(weight * r ** 2, axis=-1)
    jac = None
    for _ in range(iterations):
        if jac is None:      # the first step, or some set moved: the normal equations anew
            basis = prim.chart_basis(theta)
            jac = prim.jacobian(theta, x) @ prim.retract_jacobian(theta, basis,
                                                                  np.zeros((len(x), prim.dof)))
            jw = jac * weight[..., None]
            a = jw.swapaxes(-1, -2) @ jac
            g = jw.swapaxes(-1, -2) @ r[..., None]
        damped = a + (mu[:, None] * np.diagonal(a, axis1=-2, axis2=-1))[..., None] \
            * np.eye(prim.dof) + 1e-12 * np.eye(prim.dof)
        step = -_solve(damped, g)[..., 0]
        trial = prim.canonical(prim.retract(theta, basis, step))
        r_trial = prim.distance(trial, x)
        trial_cost = np.sum(weight * r_trial ** 2, axis=-1)
        better = ~done & (trial_cost < cost)
        gain = cost - trial_cost
        theta = np.where(better[:, None], trial, theta)
        r = np.where(better[:, None], r_trial, r)
        cost = np.where(better, trial_cost, cost)
        mu = np.where(better, mu / 3, mu * 10)
        done |= better & (gain <= 1e-9 * trial_cost)   # converged: further steps change nothing
        if done.all():
            break
        if better.any():
            jac = None
    return theta, r


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve`` of stacks, with NaN for a singular system (not an error for all)."""
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.nan)
        for k in range(len(a)):
            try:
                out[k] = np.linalg.solve(a[k], b[k])
            except np.linalg.LinAlgError:
                pass
        return out
