"""How correlated a surface's residuals are: κ², the variance inflation of residual sums over
cells, and the effective number of independent samples ``n / κ²``.

Depth-sensor noise is not independent from point to point: stereo block matching and structured
light share one matching window between neighbouring pixels, and a sensor's depth distortion
bends a whole plane by a millimetre or more. Measured on real scans (a Kinect-class table, a
stereo table, RealSense box faces), the residuals of a plane sum over a cell as if every point in
the cell carried the same error, up to cells 25-50 mm across. A test or an information
criterion that counts points as independent then believes in a precision the data do not have.

κ² over cells ``g`` of side ``cell_mm``: ``Σ_g (Σ_{i∈g} r_i)² / Σ_i r_i²``. For independent
residuals its expectation is 1; when every point of a cell carries the same error it is the
number of points per cell. Millimetres, any frame.
"""

from __future__ import annotations

import numpy as np

__all__ = ["correlation_inflation", "patch_cell_mm", "effective_samples"]

CELLS_ACROSS = 4      # a patch is cut into about this many cells along each of its sides


def correlation_inflation(points: np.ndarray, residuals: np.ndarray, cell_mm: float) -> float:
    """κ² (≥ 1) of ``residuals`` (n,) at ``points`` (n, 3, mm) over cubic cells of ``cell_mm``
    laid from the points' lowest corner (the same in any frame the points are shifted to)."""
    residuals = np.asarray(residuals, float)
    den = float(residuals @ residuals)
    if den <= 0.0 or len(residuals) < 2:
        return 1.0
    points = np.asarray(points, float)
    cells = np.floor((points - points.min(axis=0)) / cell_mm).astype(np.int64)   # from its corner
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(float))) <= 8.0 * len(cells):
        # few cells in the box: each cell's number is its index (one pass, no sort)
        group = np.ravel_multi_index(cells.T, dims)
    else:
        group = np.unique(cells, axis=0, return_inverse=True)[1].ravel()
    sums = np.bincount(group, weights=residuals)
    return max(float(sums @ sums) / den, 1.0)


def patch_cell_mm(points: np.ndarray) -> float:
    """A cell side (mm) that cuts a patch into about ``CELLS_ACROSS``² cells: the side of the
    patch's footprint (its two largest principal spreads, taken as uniform: side = √12·std)
    over ``CELLS_ACROSS``."""
    centred = np.asarray(points, float) - np.mean(points, axis=0)
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred / len(centred))[1:], 0.0))
    return max(float(np.sqrt(12.0 * spread[0] * spread[1])) / CELLS_ACROSS, 1e-6)


def effective_samples(points: np.ndarray, residuals: np.ndarray) -> float:
    """``n / κ²``: how many independent samples the residuals of a patch are worth, κ² measured
    over cells of :func:`patch_cell_mm` (at least one sample per cell)."""
    n = len(residuals)
    if n < 2:
        return float(n)
    return n / correlation_inflation(points, residuals, patch_cell_mm(points))
