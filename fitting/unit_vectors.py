"""Unit vectors as points on the sphere S²: a 2-D tangent chart and its retraction.

Normals and axes are optimised in the tangent plane of their current value and mapped back to the
sphere by normalisation (the retraction), as GTSAM's ``Unit3`` and Ceres' ``SphereManifold`` do.
"""

from __future__ import annotations

import numpy as np

__all__ = ["tangent_basis", "retract", "retract_jacobian", "skew", "cross"]


def tangent_basis(u: np.ndarray) -> np.ndarray:
    """Orthonormal basis (3, 2) of the plane orthogonal to the unit vector ``u``."""
    u = np.asarray(u, dtype=float)
    helper = np.eye(3)[int(np.argmin(np.abs(u)))]
    b1 = cross(u, helper)
    b1 /= np.linalg.norm(b1)
    b2 = cross(u, b1)
    return np.column_stack([b1, b2])


def retract(u: np.ndarray, basis: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The unit vector reached from ``u`` by the tangent step ``delta`` (2,) in ``basis``."""
    v = u + basis @ delta
    return v / np.linalg.norm(v)


def retract_jacobian(u: np.ndarray, basis: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Derivative (3, 2) of :func:`retract` with respect to ``delta``."""
    v = u + basis @ delta
    norm = np.linalg.norm(v)
    w = v / norm
    return (np.eye(3) - np.outer(w, w)) @ basis / norm


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (numpy's ``np.cross`` is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
