"""Choosing a patch's surface type by an information criterion on its geometric residuals.

Every candidate type is fitted alone; the one with the lowest Bayesian information criterion
``n·log(RSS/n) + k·log(n)`` wins, so a plane is not promoted to a huge-radius cylinder (two more
parameters buy almost nothing) and a bore is not a plane (its residuals are far too large).
"""

from __future__ import annotations

import numpy as np

from .errors import FitError
from .model import Model
from .primitives import PRIMITIVES

__all__ = ["select_type"]


def select_type(points: np.ndarray, normals: np.ndarray | None = None,
                candidates: tuple[str, ...] = ("plane", "sphere", "cylinder", "cone")) -> str:
    """The surface type among ``candidates`` that explains ``points`` (n, 3, mm) best."""
    scores = {}
    for kind in candidates:
        model = Model()
        try:
            model.add_surface("patch", kind, points, normals)
        except FitError:
            continue
        r = model.residuals("patch")[model.inliers("patch")]
        n = len(r)
        rss = max(float(r @ r), 1e-300)
        scores[kind] = n * np.log(rss / n) + PRIMITIVES[kind].dof * np.log(n)
    if not scores:
        raise FitError("no surface type fits these points")
    return min(scores, key=scores.get)
