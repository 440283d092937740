"""``scan2model fit``: a labelled cloud and a constraint file in, model.json out."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fitting import FitError, Model
from fitting.type_selection import select_type

from .cloud_io import read_cloud, read_constraint_file, read_labels

__all__ = ["fit_cloud", "run_fit"]


def fit_cloud(points: np.ndarray, labels: np.ndarray, normals: np.ndarray | None = None,
              surface_types: dict[str, str] | None = None, constraints: list[dict] | None = None,
              solver: str = "slsqp", progress: bool = True) -> Model:
    """Fit surface ``S<k>`` to the points labelled k (−1: unassigned), then add the constraints
    one at a time (each re-solved warm). Types not given in ``surface_types`` are chosen by BIC.
    """
    surface_types = dict(surface_types or {})
    ids = [int(k) for k in np.unique(labels) if k >= 0]
    if not ids:
        raise FitError("no point has a label ≥ 0: nothing to fit (label −1 means unassigned)")
    named = {f"S{k}" for k in ids}
    for sid in surface_types:
        if sid not in named:
            raise FitError(f"the constraint file types surface {sid}, but no point is labelled "
                           f"{sid[1:]}; labelled surfaces: {', '.join(sorted(named))}")
    model = Model(solver=solver)
    for k in tqdm(ids, desc="surfaces", unit="surface", disable=not progress):
        sid = f"S{k}"
        mask = labels == k
        pts = points[mask]
        nrm = None if normals is None else normals[mask]
        kind = surface_types.get(sid) or select_type(pts, nrm)
        model.add_surface(sid, kind, pts, nrm)
    for c in tqdm(constraints or [], desc="constraints", unit="relation", disable=not progress):
        model.add_constraint(c["type"], c["surfaces"], c["value"])
    if not constraints:
        model.solve()
    return model


def run_fit(cloud: str, labels: str | None, constraints: str | None, out: str,
            units: str = "mm", solver: str = "slsqp", discover: bool = True) -> dict:
    """The ``fit`` command: read, fit, write model.json; returns the model dict.

    ``discover`` (``--no-discover`` sets it False) is accepted so that scripts keep working when
    relation discovery arrives with segmentation; until then only the given relations are used.
    """
    data = read_cloud(cloud, units)
    if labels is not None:
        point_labels = read_labels(labels, len(data.points))
    elif data.labels is not None:
        point_labels = data.labels
    else:
        raise FitError(f"{cloud} has no per-point labels: give --labels FILE.npy (one integer "
                       "per point, −1 unassigned) or a PLY with a 'label' property")
    spec = read_constraint_file(constraints) if constraints else None
    start = time.perf_counter()
    model = fit_cloud(data.points, point_labels, data.normals,
                      spec.surface_types if spec else None, spec.constraints if spec else None,
                      solver=solver)
    result = model.to_dict(seconds=time.perf_counter() - start)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=2))
    return result
