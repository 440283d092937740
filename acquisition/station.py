"""The station's modelling and re-scan decisions, and the deliverables of a session.

After a sweep is registered, the merged cloud (platter cropped) is segmented, fitted and its
relations discovered (:func:`fitting.reconstruction.reconstruct`); then the loop looks at the
uncertainty of every surface and chooses the next table angles where the uncertain surfaces face
the camera best, until the targets of ``[scan]`` are met or its view budget is spent
(:func:`next_views`). The session receives ``model.json``, ``merged.ply`` with labels,
``model.stl``, ``model.step`` and ``report.html`` (:func:`deliver`). Part frame, millimetres.
"""

from __future__ import annotations

import importlib
import json
import time
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fitting import Systematic, view_share
from fitting.discovery import DiscoverySettings
from fitting.reconstruction import Reconstruction, reconstruct
from fitting.segmentation import SegmentationSettings

from .cloud_io import ply_columns
from .clouds import rz
from .config import StationConfig, load_config
from .registration import write_merged_ply
from .sensor_profile import read_lateral_scale, read_sensor_profile
from .data_files import read_json
from .durable import atomic_write
from .errors import ConfigError
from .session import ScanSession

__all__ = ["Merged", "model_cloud", "station_systematic", "camera_view_shift_mm",
           "config_systematic", "worst_uncertainty", "next_views", "deliver", "merged_as_stored",
           "read_merged", "rewrite_report"]


@dataclass
class Merged:
    """The merged cloud of a session: points, normals, index of the view that gave each point
    (the first of those that did), and how many views each point averages (None: one)."""

    points: np.ndarray
    normals: np.ndarray
    view_index: np.ndarray
    view_count: np.ndarray | None = None


def station_systematic(registration: dict, calibration: dict, repeatability_deg: float,
                       sensor: Systematic | None = None) -> Systematic:
    """The station's systematic errors, as measured: each view's table angle — known to the
    std of its registration estimate where registration corrected it, else to the table's
    ``repeatability_deg`` (the registration found it consistent with the commanded angle) —,
    the turntable calibration's axis direction, axis position and angle scale (its
    ``axis_std_deg``, ``point_std_mm``, ``scale_std``), and the camera's own per surface
    (``sensor``, its profile). ``registration``: registration.json's structure (per view its
    index, table angle, angle offset applied and angle std). The views' points were turned by
    −angle about the axis into the part frame."""
    sensor = sensor or Systematic()
    views = [v["view"] for v in registration["views"]]
    angles_deg = [v["table_angle_deg"] for v in registration["views"]]
    angle_std_deg = [v["angle_std_deg"] if v["offset_deg"] else repeatability_deg
                     for v in registration["views"]]
    return replace(sensor, axis_deg=float(calibration.get("axis_std_deg", 0.0)),
                   axis_point_mm=float(calibration.get("point_std_mm", 0.0)),
                   angle_scale=float(calibration.get("scale_std", 0.0)),
                   view_angle_deg={int(v): -float(a) for v, a in zip(views, angles_deg)},
                   view_std_deg={int(v): float(e) for v, e in zip(views, angle_std_deg)},
                   source="the station: turntable calibration and per-view registration"
                          + (f"; the camera's {sensor.source}" if sensor.source else ""))


def _camera_profile(config: StationConfig) -> Systematic | None:
    """The camera's sensor profile (``[camera] sensor_profile``), None if the config has none."""
    path = config.sensor_profile_path
    if not path:
        return None
    profile = read_sensor_profile(path)
    if read_lateral_scale(path) != 1.0 or profile.lateral_scale:
        raise ConfigError(f"sensor profile {path}: [calibration] and [systematic] lateral_scale "
                          "are for clouds fitted with 'scan2model fit' in their camera's frame; "
                          "a scan deprojects with the camera's own calibration and models in "
                          "the part's frame, so remove them from the station's profile")
    return profile


def camera_view_shift_mm(config: StationConfig) -> float:
    """The camera's systematic error per view along its optical axis, for the turntable
    calibration: its sensor profile's ``surface_mm`` (0 without a profile)."""
    sensor = _camera_profile(config)
    return sensor.surface_mm if sensor else 0.0


def config_systematic(config: StationConfig, registration: dict, calibration: dict) -> Systematic:
    """:func:`station_systematic` of a session modelled with ``config``: its table's
    repeatability and its camera's sensor profile (``[camera] sensor_profile``)."""
    return station_systematic(registration, calibration, config.turntable.repeatability_deg,
                              _camera_profile(config))


def model_cloud(merged: Merged, config: StationConfig,
                earlier: tuple[np.ndarray, Reconstruction] | None = None,
                systematic: Systematic | None = None) -> tuple[np.ndarray, Reconstruction]:
    """Segment, fit and discover on the part's points (those above the platter); returns the
    indices used and the reconstruction. ``earlier``: the part's points and the reconstruction
    of the round before (the model grows warm: its surfaces and relations first);
    ``systematic``: the station's systematic errors (:func:`station_systematic`)."""
    keep = np.flatnonzero(merged.points[:, 2] > config.registration.min_height_mm)
    min_points = max(30, int(config.model.min_patch_mm2 / config.registration.voxel_mm ** 2))
    result = reconstruct(merged.points[keep], merged.normals[keep],
                         discover_relations=config.model.discover,
                         segmentation=SegmentationSettings(min_points=min_points),
                         discovery=DiscoverySettings(min_points=min_points), earlier=earlier,
                         systematic=systematic, views=merged.view_index[keep],
                         view_weights=None if merged.view_count is None else
                         view_share(merged.view_count[keep]))
    return keep, result


_LENGTH_KEYS = ("location_mm", "radius")     # where the surface is, at its own points; its size
_ANGLE_KEYS = ("normal", "axis_direction")


def worst_uncertainty(model: dict, part: str = "std") -> tuple[float, float, str]:
    """The largest standard deviation of any surface's position where its points are, or size
    (mm), and of directions (degrees, from the unit vectors' component deviations), and the
    surface holding the worst length. ``part``: ``"std"`` (total), ``"std_floor"`` (what
    no number of views averages away) or ``"std_statistical"``."""
    worst_mm, worst_deg, where = 0.0, 0.0, ""
    for s in model["surfaces"]:
        std = s[part]
        mm = max((float(np.max(std[k])) for k in _LENGTH_KEYS if k in std), default=0.0)
        deg = max((float(np.degrees(np.max(std[k]))) for k in _ANGLE_KEYS if k in std), default=0.0)
        if "half_angle_deg" in std:
            deg = max(deg, float(std["half_angle_deg"]))
        if mm > worst_mm:
            worst_mm, where = mm, s["id"]
        worst_deg = max(worst_deg, deg)
    return worst_mm, worst_deg, where


def next_views(model: dict, points: np.ndarray, normals: np.ndarray, labels: np.ndarray,
               camera_at_zero: np.ndarray, captured_deg: list[float], config: StationConfig) -> list[float]:
    """Table angles (degrees) to capture next: on a 7.5° grid, not yet captured, scored by how
    many points of each surface still above the uncertainty target would face the camera
    (within 65° of its line of sight), weighted by how far above the target the surface is;
    a surface whose systematic part alone is above the target gets no weight (no view helps).
    ``camera_at_zero``: the camera centre in the part frame at table angle 0."""
    scan = config.scan
    weights = np.zeros(len(model["surfaces"]))
    for i, s in enumerate(model["surfaces"]):
        mm, deg, _ = worst_uncertainty({"surfaces": [s]})
        floor_mm, floor_deg, _ = worst_uncertainty({"surfaces": [s]}, "std_floor")
        if floor_mm < scan.target_std_mm and floor_deg < scan.target_std_deg:
            weights[i] = max(mm / scan.target_std_mm, deg / scan.target_std_deg)
    weights = np.where(weights > 1.0, weights, 0.0)
    if not weights.any():
        return []
    taken = np.asarray(captured_deg, float)
    options = [a for a in np.arange(0.0, 360.0, 7.5)
               if np.min(np.abs((taken - a + 180.0) % 360.0 - 180.0), initial=360.0) > 3.0]
    scores = []
    for angle in options:
        eye = rz(-angle)[:3, :3] @ camera_at_zero
        sight = eye - points
        facing = np.einsum("ij,ij->i", normals, sight) / np.linalg.norm(sight, axis=1) > np.cos(np.radians(65))
        per_surface = np.bincount(labels[facing & (labels >= 0)], minlength=len(weights))
        scores.append(float(per_surface @ weights))
    chosen = []
    for k in np.argsort(scores)[::-1]:
        if scores[k] <= 0 or len(chosen) == scan.rescan_batch:
            break
        if all(abs((options[k] - c + 180.0) % 360.0 - 180.0) >= 15.0 for c in chosen):
            chosen.append(float(options[k]))
    return chosen


def import_delivery() -> None:
    """Load what :func:`deliver` uses (trimesh, Open CASCADE, matplotlib: 2.4 s on the station's
    2 cores) before it is called. A scan does it in a thread while the table homes, idle time
    on the serial port, instead of after its last view."""
    importlib.import_module(".report", __package__)
    importlib.import_module(".exports", __package__).import_step_writer()


def deliver(directory: Path, merged: Merged, keep: np.ndarray, result: Reconstruction,
            summary: dict, registration: dict, helper: Executor | None = None) -> dict:
    """Write model.json, merged.ply (with labels), model.stl, model.step and report.html into
    ``directory`` (a session's, or a refit's output); ``registration``: registration.json's
    structure (the views' table angles, for the report); ``helper``: a process drawing half of
    the report's figures (:func:`acquisition.figure_process.figure_process`)."""
    from .exports import chart_for, write_stl, write_step    # trimesh, OCP: only to deliver
    from .report import write_report                          # matplotlib: only to deliver

    directory = Path(directory)
    start = time.perf_counter()
    model = result.to_dict()
    model["scan"] = summary
    labels = np.full(len(merged.points), -1)
    labels[keep] = result.labels
    write_merged_ply(directory / "merged.ply", merged.points, merged.normals, merged.view_index,
                     labels, merged.view_count)
    ids = [s["id"] for s in model["surfaces"]]
    members = {sid: merged.points[labels == i] for i, sid in enumerate(ids)}
    charts = [chart_for(s["id"], s, members[s["id"]]) for s in model["surfaces"]]
    write_stl(directory / "model.stl", charts, members)
    faces = write_step(directory / "model.step", charts, members)
    model["exports"] = {"step": "model.step", "step_faces": faces, "stl": "model.stl",
                        "cloud": "merged.ply", "report": "report.html"}
    summary.setdefault("seconds", {})["exports"] = time.perf_counter() - start
    atomic_write(directory / "model.json", json.dumps(model, indent=2).encode())
    angles = {v["view"]: v["table_angle_deg"] for v in registration["views"]}
    write_report(directory / "report.html", model, merged.points[keep], result.labels,
                 merged.view_index[keep], angles, summary, helper)
    return model


def merged_as_stored(registration) -> Merged:
    """A registration's merged cloud as merged.ply stores it (float32 positions and normals):
    what the model is made of, so that a refit of the session's files finds the same model."""
    return Merged(*(np.asarray(a, np.float32).astype(float)
                    for a in (registration.points, registration.normals)),
                  registration.view_index, registration.view_count)


def read_merged(path: Path) -> tuple[Merged, np.ndarray | None]:
    """A session's merged.ply: the :class:`Merged` cloud and each point's surface label (−1
    unassigned; None before the session was modelled)."""
    from plyfile import PlyData

    vertex = PlyData.read(str(path))["vertex"].data

    def field(name):
        return np.asarray(vertex[name]).astype(int) if name in vertex.dtype.names else None

    return Merged(ply_columns(vertex, ("x", "y", "z")), ply_columns(vertex, ("nx", "ny", "nz")),
                  field("view"), field("views_seen")), field("label")


def rewrite_report(directory: str | Path) -> Path:
    """``scan2model report DIR``: report.html again from a session's model.json and merged.ply."""
    from .errors import SessionError
    from .report import write_report

    directory = Path(directory)
    for name in ("model.json", "merged.ply"):
        if not (directory / name).is_file():
            raise SessionError(f"{directory}: no {name}; run or resume the scan first "
                               f"(scan2model scan --resume {directory})")
    model = read_json(directory / "model.json", SessionError)
    merged, labels = read_merged(directory / "merged.ply")
    points, views = merged.points, merged.view_index
    registration = read_json(directory / "registration.json", SessionError) \
        if (directory / "registration.json").is_file() else {"views": []}
    angles = {v["view"]: v["table_angle_deg"] for v in registration["views"]}
    session = ScanSession.open(directory)
    config = load_config(session.manifest["config"]["source"])
    keep = points[:, 2] > config.registration.min_height_mm      # the part, not the platter
    return write_report(directory / "report.html", model, points[keep], labels[keep], views[keep],
                        angles, model.get("scan", {}))
