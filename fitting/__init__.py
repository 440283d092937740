"""Constrained fitting of planes, spheres, cylinders and cones (pure numpy / scipy / nlopt).

Never imports ``acquisition`` or ``hardware_sim``.
"""

from .constraints import CONSTRAINT_TYPES, Constraint, make_constraint
from .error_model import Systematic, view_share
from .errors import ConflictingConstraintsError, ConstraintError, DegenerateSurfaceError, FitError
from .model import ConstraintRecord, Model
from .primitives import PRIMITIVES, Cone, Cylinder, Plane, Primitive, Sphere

__all__ = ["Model", "ConstraintRecord", "Constraint", "make_constraint", "CONSTRAINT_TYPES",
           "Plane", "Sphere", "Cylinder", "Cone", "Primitive", "PRIMITIVES", "FitError",
           "DegenerateSurfaceError", "ConstraintError", "ConflictingConstraintsError", "Systematic", "view_share"]
