"""``scan2model fit``: a cloud (labelled or not) and an optional constraint file in, model.json
out. Unlabelled clouds are segmented; relations are discovered unless ``--no-discover``."""

from __future__ import annotations

import json
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import numpy as np

from fitting import FitError, Systematic
from fitting.reconstruction import Reconstruction, reconstruct

from .cloud_io import read_cloud, read_constraint_file, read_labels, write_labels
from .figure_process import figure_process
from .progress import StageProgress
from .durable import atomic_write
from .sensor_profile import pinhole_focal_px, rescaled_laterally

__all__ = ["run_fit", "summary_lines"]


def run_fit(cloud: str, labels: str | None, constraints: str | None, out: str,
            units: str | None = None, solver: str = "slsqp", discover: bool = True,
            progress: str | None = None, labels_out: str | None = None,
            report: str | None = None, systematic: Systematic | None = None,
            lateral_scale: float = 1.0) -> dict:
    """The ``fit`` command: read, (segment,) fit, discover, write model.json; returns its dict.

    ``labels``: a .npy with one integer per point of the file (−1: unassigned); "none": segment
    the cloud even if the file has a ``label`` field; "file": the file's ``label`` field (PLY,
    PCD), one surface per label; None: that field when any point carries one (≥ 0) and the
    file says its labels are surfaces (scan2model wrote it) or each label's points lie on one
    surface (:func:`fitting.segmentation.stray_labels`: not a data set's labels per object),
    else segment. ``units``: the file's unit, over what
    the file says (:func:`acquisition.cloud_io.read_cloud`). ``progress``: "bar", "lines" or
    "quiet" (:class:`acquisition.progress.StageProgress`; None: by whether stderr is a
    terminal). ``labels_out``: where to write the label of every point
    (:func:`acquisition.cloud_io.write_labels`, .npy or a labelled .ply); ``report``: an HTML
    report of the fit (surfaces, deviation map, residuals, relations; half its figures drawn in
    a process of its own, :mod:`acquisition.figure_process`, so that a script calling this with
    a report does so under ``if __name__ == "__main__":``); ``systematic``: the
    sensor's systematic errors (:mod:`acquisition.sensor_profile`), None for statistical error
    bars only; ``lateral_scale``: the profile's deprojection correction, x and y × it before
    fitting (:func:`acquisition.sensor_profile.rescaled_laterally`; the model, labelled cloud
    and report are in the corrected frame). A cloud on the pixel rays of a pinhole at the origin
    (:func:`acquisition.sensor_profile.pinhole_focal_px`) has its focal length noted and
    recorded (``cloud.pinhole_focal_px``)."""
    # the report's figure process starts (and imports matplotlib) while the cloud is fitted
    helper = figure_process() if report else nullcontext()
    with helper, StageProgress("fit", progress) as stages:
        stages.stage(f"reading {Path(cloud).name}")
        start = time.perf_counter()
        data = read_cloud(cloud, units)
        focal = pinhole_focal_px(data.points)
        if focal is not None and lateral_scale == 1.0:
            stages.note(f"the points lie on the pixel rays of a {focal:.1f} px pinhole at the "
                        "origin (a depth image deprojected with that focal length); if it is "
                        "not your camera's, a sensor profile's [calibration] lateral_scale = "
                        f"{focal:.1f} / (its focal length in px) mends the cloud (`scan2model "
                        "sensor-profile` measures it on the camera's clouds of boxes)")
        if lateral_scale != 1.0:
            data = replace(data, **dict(zip(("points", "normals"), rescaled_laterally(
                data.points, data.normals, lateral_scale))))
        read_seconds = time.perf_counter() - start
        point_labels = _labels(labels, data, stages)
        spec = read_constraint_file(constraints) if constraints else None
        result = reconstruct(data.points, data.normals, point_labels,
                             spec.surface_types if spec else None,
                             spec.constraints if spec else None, discover_relations=discover,
                             solver=solver, progress=stages.stage, systematic=systematic)
        stages.stage(f"writing {Path(out).name}")
        model = write_model(result, out, read_seconds,
                            {"file": str(cloud), "points": len(data.points), "units": data.units,
                             "lateral_scale": lateral_scale, "pinhole_focal_px": focal})
        if labels_out:
            stages.stage(f"writing {Path(labels_out).name}")
            write_labels(labels_out, data, result.labels)
        if report:
            from .report import write_report

            stages.stage(f"writing {Path(report).name}")
            write_report(report, model, data.points, result.labels, None, {},
                         {"cloud": str(cloud), "points": len(data.points),
                          "units": data.units, "seconds": result.seconds}, helper)
    return model


def _labels(labels: str | None, data, stages: StageProgress):
    """The per-point labels (of the points kept) from ``labels`` (see :func:`run_fit`)."""
    if labels == "none":
        return None
    has_field = data.labels is not None and (data.labels >= 0).any()
    if labels == "file":
        if not has_field:
            raise FitError("--labels file: the cloud file has no 'label' field with a label ≥ 0")
        return data.labels
    if labels is not None:
        return read_labels(labels, len(data.kept))[data.kept]
    if not has_field:
        return None
    count = len(np.unique(data.labels[data.labels >= 0]))
    if data.surface_labels:                # scan2model wrote them: one surface each
        stray = []
    else:                                  # labels of unknown meaning: the points tell
        from fitting.segmentation import stray_labels

        sigma, stray = stray_labels(data.points, data.labels)
    if stray:
        label, points, spread = max(stray, key=lambda s: s[1])
        stages.note(f"the file's 'label' field is not one surface per label: {len(stray)} of its "
                    f"{count} labels hold points no one surface explains (label {label}: 90 % of "
                    f"its {points} points within {spread:.3g} mm of their best surface, against "
                    f"a noise of {sigma:.2g} mm; labels per object?); segmenting the cloud "
                    "(--labels file fits one surface per label)")
        return None
    stages.note(f"using the file's own 'label' field: {count} surfaces "
                "(--labels none segments the cloud instead)")
    return data.labels


def summary_lines(model: dict) -> list[str]:
    """What ``fit`` found, for the terminal: one line per surface (type, points, RMS, and a
    curved one's size ± its total std, radius mm and half-angle degrees, or that a relation
    holds it), then the relations enforced (given or discovered, with their values)."""
    lines = []
    for s in model["surfaces"]:
        line = f"  {s['id']:<4} {s['type']:<9} {s['points']:>8} points  rms {s['rms']:.3g} mm"
        for key, unit in (("radius", " mm"), ("half_angle_deg", "°")):
            if key in s:
                name, std = key.removesuffix("_deg").replace("_", "-"), s["std"][key]
                line += f"  {name} {s[key]:.4g}{unit} " + (f"± {std:.2g}{unit}" if std > 0 else
                                                           "(a relation holds it)")
        lines.append(line)
    for c in model["constraints"]:
        value = (f" = {c['value_deg']:.4g}°" if "value_deg" in c else
                 f" = {c['value']:.4g} mm" if "value" in c else "")
        lines.append(f"  {c['type']}({', '.join(c['surfaces'])}){value}  [{c['source']}]")
    return lines


def write_model(result: Reconstruction, out: str | Path, read_seconds: float, cloud: dict) -> dict:
    """Write model.json atomically (temp file + rename); returns the dict. ``read_seconds``:
    how long reading the cloud took, recorded beside the reconstruction's stages; ``cloud``:
    what was read (file, points, units)."""
    model = result.to_dict()
    model["fit"]["stage_seconds"] = {"read": read_seconds, **model["fit"]["stage_seconds"]}
    model["cloud"] = cloud
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(Path(out), json.dumps(model, indent=2).encode())
    return model
