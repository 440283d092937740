"""Initial estimates of each primitive from its points alone (closed forms on a subsample).

These start the geometric refinement; they need only be in the right basin. Normals, when not
given, come from a PCA of each point's nearest neighbours. Units: millimetres, radians.
"""

from __future__ import annotations

import numpy as np

from .primitives import PRIMITIVES, Cone, Cylinder
from .unit_vectors import tangent_basis

__all__ = ["estimate_normals", "initial_theta", "fit_circle", "quick_fit"]

_INIT_SAMPLE = 4000  # points used for an initial estimate


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals (n, 3) by PCA of the ``k`` nearest neighbours (sign arbitrary)."""
    k = min(k, len(points))
    from scipy.spatial import cKDTree      # imported here: a labelled fit does not need it

    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    return np.linalg.eigh(cov)[1][:, :, 0]


def fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kåsa) circle fit to 2-D points: centre (2,), radius."""
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    sol = np.linalg.lstsq(a, (xy ** 2).sum(axis=1), rcond=None)[0]
    centre = sol[:2]
    return centre, float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))


def _plane(points, normals):
    centroid = points.mean(axis=0)
    n = np.linalg.eigh(np.cov((points - centroid).T))[1][:, 0]
    return np.r_[n, n @ centroid]


def _sphere(points, normals):
    a = np.column_stack([2 * points, np.ones(len(points))])
    sol = np.linalg.lstsq(a, (points ** 2).sum(axis=1), rcond=None)[0]
    c = sol[:3]
    return np.r_[c, np.sqrt(max(sol[3] + c @ c, 0.0))]


def _cylinder_for_axis(points, axis):
    basis = tangent_basis(axis)
    centre2, radius = fit_circle(points @ basis)
    return np.r_[axis, basis @ centre2, radius]


def _cylinder(points, normals):
    eigvec = np.linalg.eigh(normals.T @ normals)[1]
    candidates = [_cylinder_for_axis(points, eigvec[:, i]) for i in range(3)]
    return min(candidates, key=lambda t: np.mean(Cylinder.distance(t, points) ** 2))


def _cone_for_axis(points, normals, axis):
    # Tangent planes pass through the apex: n_i · v = n_i · x_i.
    apex = np.linalg.lstsq(normals, np.einsum("ij,ij->i", normals, points), rcond=None)[0]
    if np.mean((points - apex) @ axis) < 0:
        axis = -axis
    w = points - apex
    h = w @ axis
    rho = np.linalg.norm(w - h[:, None] * axis, axis=1)
    return np.r_[apex, axis, np.arctan2(np.median(rho), np.median(h))]


def _cone(points, normals):
    eigvec = np.linalg.eigh(normals.T @ normals)[1]
    candidates = [_cone_for_axis(points, normals, eigvec[:, i]) for i in range(3)]
    return min(candidates, key=lambda t: np.mean(Cone.distance(t, points) ** 2))


_ESTIMATORS = {"plane": _plane, "sphere": _sphere, "cylinder": _cylinder, "cone": _cone}


def initial_theta(kind: str, points: np.ndarray, normals: np.ndarray | None = None,
                  seed: int = 0) -> np.ndarray:
    """Initial parameter vector of a ``kind`` surface through ``points`` (n, 3)."""
    if len(points) > _INIT_SAMPLE:
        pick = np.random.default_rng(seed).choice(len(points), _INIT_SAMPLE, replace=False)
        points = points[pick]
        normals = None if normals is None else normals[pick]
    if normals is None and kind in ("cylinder", "cone"):
        normals = estimate_normals(points)
    return _ESTIMATORS[kind](points, normals)


def quick_fit(kind: str, points: np.ndarray, normals: np.ndarray | None = None,
              iterations: int = 6) -> np.ndarray:
    """A fast robust fit of a small patch: the closed-form start, damped Gauss-Newton steps on the
    geometric distances, one 3σ-MAD trim, more steps. For scoring candidate surfaces (segmentation),
    where :class:`fitting.Model`'s full robust fit would cost too much. Frame of ``points``, mm."""
    prim = PRIMITIVES[kind]
    origin = points.mean(axis=0)
    x = points - origin
    theta = prim.canonical(initial_theta(kind, x, normals))
    keep = np.ones(len(x), bool)
    for stage in range(2):
        xs, mu = x[keep], 1e-3
        cost = float(np.sum(prim.distance(theta, xs) ** 2))
        for _ in range(iterations):
            basis = prim.chart_basis(theta)
            r = prim.distance(theta, xs)
            jac = prim.jacobian(theta, xs) @ prim.retract_jacobian(theta, basis, np.zeros(prim.dof))
            a = jac.T @ jac
            step = -np.linalg.solve(a + mu * np.diag(np.diag(a)) + 1e-12 * np.eye(prim.dof), jac.T @ r)
            trial = prim.canonical(prim.retract(theta, basis, step))
            trial_cost = float(np.sum(prim.distance(trial, xs) ** 2))
            if trial_cost < cost:
                gain = cost - trial_cost
                theta, cost, mu = trial, trial_cost, mu / 3
                if gain <= 1e-9 * cost:
                    break                   # converged: further steps change nothing that counts
            else:
                mu *= 10
        if stage == 0:
            r = prim.distance(theta, x)
            spread = 1.4826 * np.median(np.abs(r - np.median(r)))
            keep = np.abs(r - np.median(r)) <= 3 * max(spread, 1e-9)
            if keep.sum() <= prim.dof + 1:
                break
    return prim.shifted(theta, -origin)
