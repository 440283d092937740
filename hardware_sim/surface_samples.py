"""Points sampled on ideal surfaces with Gaussian noise along the surface normal.

A perfect-scanner stand-in for fitter tests and benchmarks, where the truth must be exact and the
noise model must be the one the Cramér-Rao bound assumes. Millimetres and radians; patches can be
partial (an arc of a cylinder, a cap of a sphere, a band of a cone).
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_plane", "sample_cylinder", "sample_sphere", "sample_cone", "orthonormal_frame"]


def orthonormal_frame(axis) -> np.ndarray:
    """(3, 3) columns e1, e2, axis: a right-handed frame around the unit ``axis``."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(a, e1), a])


def _noisy(rng, surface_points, normals, sigma):
    return surface_points + rng.normal(0.0, sigma, len(surface_points))[:, None] * normals


def sample_plane(rng, normal, d, n, centre=None, size=(40.0, 40.0), sigma=0.1):
    """n points on the rectangle ``size`` (mm) of plane ``normal·x = d`` around ``centre``.

    Returns (noisy points, true points, unit normals), each (n, 3).
    """
    frame = orthonormal_frame(normal)
    nrm = frame[:, 2]
    base = nrm * d if centre is None else np.asarray(centre, float) - (nrm @ centre - d) * nrm
    uv = rng.uniform(-0.5, 0.5, (n, 2)) * np.asarray(size)
    true = base + uv @ frame[:, :2].T
    normals = np.tile(nrm, (n, 1))
    return _noisy(rng, true, normals, sigma), true, normals


def sample_cylinder(rng, point, axis, radius, n, length=30.0, arc=(0.0, 2 * np.pi), sigma=0.1,
                    inward=False):
    """n points on a cylinder from ``point`` along ``axis`` over ``length`` and the angle range
    ``arc`` (radians). Normals point away from the axis (towards it when ``inward``, a bore)."""
    frame = orthonormal_frame(axis)
    phi = rng.uniform(arc[0], arc[1], n)
    h = rng.uniform(0.0, length, n)
    radial = np.cos(phi)[:, None] * frame[:, 0] + np.sin(phi)[:, None] * frame[:, 1]
    true = np.asarray(point, float) + h[:, None] * frame[:, 2] + radius * radial
    normals = -radial if inward else radial
    return _noisy(rng, true, normals, sigma), true, normals


def sample_sphere(rng, centre, radius, n, axis=(0, 0, 1), max_polar=np.pi / 2, sigma=0.1):
    """n points on the cap of polar angle ≤ ``max_polar`` around ``axis`` (area-uniform)."""
    frame = orthonormal_frame(axis)
    cos_t = rng.uniform(np.cos(max_polar), 1.0, n)
    sin_t = np.sqrt(1 - cos_t ** 2)
    phi = rng.uniform(0, 2 * np.pi, n)
    u = (sin_t * np.cos(phi))[:, None] * frame[:, 0] + (sin_t * np.sin(phi))[:, None] * frame[:, 1] \
        + cos_t[:, None] * frame[:, 2]
    true = np.asarray(centre, float) + radius * u
    return _noisy(rng, true, u, sigma), true, u


def sample_cone(rng, apex, axis, half_angle, n, heights=(5.0, 15.0), arc=(0.0, 2 * np.pi),
                sigma=0.1):
    """n points on the cone band between ``heights`` (mm along the axis from the apex)."""
    frame = orthonormal_frame(axis)
    phi = rng.uniform(arc[0], arc[1], n)
    # area-uniform in height: density grows linearly with h
    h = np.sqrt(rng.uniform(heights[0] ** 2, heights[1] ** 2, n))
    radial = np.cos(phi)[:, None] * frame[:, 0] + np.sin(phi)[:, None] * frame[:, 1]
    true = np.asarray(apex, float) + h[:, None] * frame[:, 2] + (h * np.tan(half_angle))[:, None] * radial
    normals = np.cos(half_angle) * radial - np.sin(half_angle) * frame[:, 2]
    return _noisy(rng, true, normals, sigma), true, normals
