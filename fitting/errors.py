"""Errors raised by the fitter: each names the surface or constraint at fault and the fix."""

from __future__ import annotations

__all__ = ["FitError", "DegenerateSurfaceError", "ConstraintError", "ConflictingConstraintsError"]


class FitError(ValueError):
    """Base class of every error the fitter raises on bad input."""


class DegenerateSurfaceError(FitError):
    """A surface's points cannot determine its parameters (too few, collinear, NaN, empty)."""

    def __init__(self, surface: str, problem: str, fix: str):
        self.surface = surface
        super().__init__(f"surface {surface}: {problem}; {fix}")


class ConstraintError(FitError):
    """A constraint is malformed: unknown type, wrong surface types, missing value."""


class ConflictingConstraintsError(FitError):
    """A set of constraints cannot hold together; `constraints` names them."""

    def __init__(self, constraints: list[str], detail: str):
        self.constraints = constraints
        super().__init__(
            "these constraints cannot hold together: " + "; ".join(constraints)
            + f" ({detail}); remove or correct one of them")
