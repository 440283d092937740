"""A surface's points reduced to what the solver needs, so an iteration costs the same for 10³ or
10⁶ points.

* Planes: the exact 4×4 scatter ``M = Σ [x;1][x;1]ᵀ``, factored as ``M = SᵀS``, so that
  ``Σ (n·x − d)² = ‖S [n; −d]‖²``: four residual rows stand for all points, with no approximation.
* Spheres, cylinders, cones: a weighted coreset, the centroids of occupied voxels with their point
  counts. Averaging within a voxel of size h shifts a curved surface inwards by about h²/(24ρ); the
  voxel size is chosen from the budget, and clouds under the budget are used point by point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .primitives import Plane, Primitive

__all__ = ["SurfaceData", "reduce_points", "voxel_index", "CORESET_BUDGET"]

CORESET_BUDGET = 3000  # coreset points per curved surface; below it every point is used


def voxel_index(points: np.ndarray, budget: int = CORESET_BUDGET) -> np.ndarray | None:
    """Voxel number (n,) of each point, voxels sized so that at most ``budget`` are occupied;
    None when the points are few enough to be used one by one."""
    if len(points) <= budget:
        return None
    offset = points - points.min(axis=0)
    size = max(float(np.linalg.norm(np.ptp(points, axis=0))) / np.sqrt(budget), 1e-9)
    for _ in range(16):
        keys = np.floor(offset / size).astype(np.int64)
        flat = np.ravel_multi_index(keys.T, keys.max(axis=0) + 1)
        occupied, inverse = np.unique(flat, return_inverse=True)
        if len(occupied) <= budget:
            return inverse
        size *= 1.05 * np.sqrt(len(occupied) / budget)
    return inverse


@dataclass
class SurfaceData:
    """Residual rows of one surface: ``rows(theta)`` has ``‖·‖² = Σ_i r(x_i; theta)²``.

    ``scatter_factor`` (4, 4) for planes; ``points`` (m, 3) and ``weights`` (m,) otherwise.
    ``n_points`` is the number of measured points represented.
    """

    primitive: type[Primitive]
    n_points: int
    scatter_factor: np.ndarray | None = None
    points: np.ndarray | None = None
    weights: np.ndarray | None = None

    def rows(self, theta: np.ndarray) -> np.ndarray:
        if self.scatter_factor is not None:
            return self.scatter_factor @ np.r_[theta[:3], -theta[3]]
        return np.sqrt(self.weights) * self.primitive.distance(theta, self.points)

    def rows_jacobian(self, theta: np.ndarray) -> np.ndarray:
        if self.scatter_factor is not None:
            return self.scatter_factor * np.array([1.0, 1.0, 1.0, -1.0])
        return np.sqrt(self.weights)[:, None] * self.primitive.jacobian(theta, self.points)


def reduce_points(primitive: type[Primitive], points: np.ndarray,
                  voxels: np.ndarray | None = None) -> SurfaceData:
    """Reduce ``points`` (n, 3, mm, working frame) of one surface to its :class:`SurfaceData`.

    ``voxels``: the :func:`voxel_index` of these points (curved surfaces with many points).
    """
    n = len(points)
    if primitive is Plane:
        h = np.column_stack([points, np.ones(n)])
        eigval, eigvec = np.linalg.eigh(h.T @ h)
        return SurfaceData(primitive, n, scatter_factor=np.sqrt(np.maximum(eigval, 0))[:, None] * eigvec.T)
    if voxels is None:
        return SurfaceData(primitive, n, points=points, weights=np.ones(n))
    counts = np.bincount(voxels)
    used = counts > 0
    sums = np.column_stack([np.bincount(voxels, weights=points[:, k], minlength=len(counts))
                            for k in range(3)])
    return SurfaceData(primitive, n, points=sums[used] / counts[used, None],
                       weights=counts[used].astype(float))
