"""Ground truth as the fitter's objects: truth dicts (model.json field names) to primitives and
relation dicts (constraint TOML fields) to constraints, and rigid transforms of both."""

from __future__ import annotations

import numpy as np

from fitting import Constraint, Primitive
from fitting.primitives import from_fields

__all__ = ["truth_primitive", "truth_constraints", "relation_value", "transform_surface"]

def truth_primitive(surface: dict) -> Primitive:
    """A truth surface dict as a fitting primitive."""
    return from_fields(surface)


def relation_value(relation: dict) -> float | None:
    """A relation dict's value as the fitter takes it: mm from ``value``, radians from
    ``value_deg`` (truth relations and model.json constraints alike), None without one."""
    if "value_deg" in relation:
        return float(np.radians(relation["value_deg"]))
    return relation.get("value")


def truth_constraints(relations: list[dict]) -> list[Constraint]:
    """Truth relation dicts as constraints (values in mm, or radians from ``value_deg``)."""
    return [Constraint(r["type"], tuple(r["surfaces"]), relation_value(r), source="truth")
            for r in relations]


def transform_surface(surface: dict, pose: np.ndarray) -> dict:
    """The truth surface dict moved by the 4×4 rigid ``pose``."""
    r, t = pose[:3, :3], pose[:3, 3]
    out = dict(surface)
    if surface["type"] == "plane":
        n = r @ np.asarray(surface["normal"], float)
        out.update(normal=n.tolist(), d=float(surface["d"] + n @ t))
    for key in ("axis_direction",):
        if key in surface:
            out[key] = (r @ np.asarray(surface[key], float)).tolist()
    for key in ("axis_point", "center", "apex"):
        if key in surface:
            out[key] = (r @ np.asarray(surface[key], float) + t).tolist()
    if "axis_point" in out:
        a = np.asarray(out["axis_direction"])
        p = np.asarray(out["axis_point"])
        out["axis_point"] = (p - (p @ a) * a).tolist()
    return out
