"""Choosing a patch's surface type by an information criterion on its geometric residuals.

Every candidate type is fitted alone; the one with the lowest Bayesian information criterion
``n·log(RSS/n) + k·log(n)`` wins, so a plane is not promoted to a huge-radius cylinder (two more
parameters buy almost nothing) and a bore is not a plane (its residuals are far too large).

Scanner noise is not independent from point to point (correlated disparity noise, depth
quantisation), and BIC's ``k·log(n)`` undercharges a flexible type that bends to such structure:
a near-flat cone or a huge sphere can win on a plane by BIC alone. So a type with more
parameters is chosen only if it also lowers the RMS distance by at least ``min_gain`` (10 %)
against each simpler type it degenerates to (a plane for all, a cylinder for a cone).
"""

from __future__ import annotations

import numpy as np

from .errors import FitError
from .model import Model
from .primitives import PRIMITIVES

__all__ = ["select_type", "fit_types", "choose"]

KINDS = ("plane", "sphere", "cylinder", "cone")


def select_type(points: np.ndarray, normals: np.ndarray | None = None,
                candidates: tuple[str, ...] = KINDS, min_gain: float = 0.1) -> str:
    """The surface type among ``candidates`` that explains ``points`` (n, 3, mm) best."""
    return choose(fit_types(points, normals, candidates), min_gain)


def fit_types(points: np.ndarray, normals: np.ndarray | None = None,
              candidates: tuple[str, ...] = KINDS) -> dict[str, tuple[float, float]]:
    """(BIC, RMS mm) of each type in ``candidates`` that can be fitted to ``points`` alone."""
    out = {}
    for kind in candidates:
        model = Model()
        try:
            model.add_surface("patch", kind, points, normals)
        except FitError:
            continue
        r = model.residuals("patch")[model.inliers("patch")]
        n = len(r)
        rss = max(float(r @ r), 1e-300)
        out[kind] = (n * np.log(rss / n) + PRIMITIVES[kind].dof * np.log(n), float(np.sqrt(rss / n)))
    return out


# The simpler types each type tends to in a limit (infinite radius, half-angle to 90° or 0°).
LIMITS = {"plane": (), "sphere": ("plane",), "cylinder": ("plane",), "cone": ("plane", "cylinder")}


def choose(fits: dict[str, tuple[float, float]], min_gain: float = 0.1) -> str:
    """The lowest-BIC type, unless a type it degenerates to (:data:`LIMITS`) is within
    ``min_gain`` of its RMS (then the simplest such type)."""
    if not fits:
        raise FitError("no surface type fits these points")
    best = min(fits, key=lambda k: fits[k][0])
    simpler = [k for k in fits if k in LIMITS[best]
               and fits[k][1] <= (1 + min_gain) * fits[best][1]]
    return min(simpler, key=lambda k: (PRIMITIVES[k].dof, fits[k][0])) if simpler else best
