"""``scan2model fit``: a cloud (labelled or not) and an optional constraint file in, model.json
out. Unlabelled clouds are segmented; relations are discovered unless ``--no-discover``."""

from __future__ import annotations

import json
import time
from pathlib import Path

from tqdm import tqdm

from fitting import Systematic
from fitting.reconstruction import Reconstruction, reconstruct

from .cloud_io import read_cloud, read_constraint_file, read_labels, write_labels
from .durable import atomic_write

__all__ = ["run_fit"]


def run_fit(cloud: str, labels: str | None, constraints: str | None, out: str,
            units: str = "mm", solver: str = "slsqp", discover: bool = True,
            progress: bool = True, labels_out: str | None = None,
            report: str | None = None, systematic: Systematic | None = None) -> dict:
    """The ``fit`` command: read, (segment,) fit, discover, write model.json; returns its dict.

    Labels come from ``labels`` (.npy), else from the PLY's ``label`` property when any point
    carries one (≥ 0), else the cloud is segmented. ``labels_out``: where to write the label of
    every point (:func:`acquisition.cloud_io.write_labels`, .npy or a labelled .ply);
    ``report``: an HTML report of the fit (surfaces, deviation map, residuals, relations);
    ``systematic``: the sensor's systematic errors (:mod:`acquisition.sensor_profile`), None for
    statistical error bars only."""
    start = time.perf_counter()
    data = read_cloud(cloud, units)
    read_seconds = time.perf_counter() - start
    if labels is not None:
        point_labels = read_labels(labels, len(data.points))
    elif data.labels is not None and (data.labels >= 0).any():
        point_labels = data.labels
    else:
        point_labels = None
    spec = read_constraint_file(constraints) if constraints else None
    bar = tqdm(desc="fit", bar_format="{desc}: {postfix}", disable=not progress)
    try:
        result = reconstruct(data.points, data.normals, point_labels,
                             spec.surface_types if spec else None,
                             spec.constraints if spec else None, discover_relations=discover,
                             solver=solver, progress=lambda stage: bar.set_postfix_str(stage),
                             systematic=systematic)
    finally:
        bar.close()
    model = write_model(result, out, read_seconds)
    if labels_out:
        write_labels(labels_out, data, result.labels)
    if report:
        from .report import write_report

        write_report(report, model, data.points, result.labels, None, {},
                     {"cloud": str(cloud), "points": len(data.points),
                      "seconds": result.seconds})
    return model


def write_model(result: Reconstruction, out: str | Path, read_seconds: float | None = None) -> dict:
    """Write model.json atomically (temp file + rename); returns the dict. ``read_seconds``:
    how long reading the cloud took, recorded beside the reconstruction's stages."""
    model = result.to_dict()
    if read_seconds is not None:
        model["fit"]["stage_seconds"] = {"read": read_seconds, **model["fit"]["stage_seconds"]}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(Path(out), json.dumps(model, indent=2).encode())
    return model
