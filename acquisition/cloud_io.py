"""Reading point clouds, labels and constraint files for ``scan2model fit`` (DESIGN.md §6)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitting import CONSTRAINT_TYPES, PRIMITIVES, FitError
from fitting.constraints import ANGLE_VALUED

__all__ = ["Cloud", "read_cloud", "read_labels", "read_constraint_file", "ConstraintFile",
           "write_cloud_ply", "write_labels"]

UNIT_SCALE = {"mm": 1.0, "m": 1000.0}


@dataclass
class Cloud:
    """Points (n, 3, mm), optional normals (n, 3) and optional per-point labels (n,);
    ``kept`` (m,) marks which of the file's m points these are (the others had NaN
    coordinates)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    labels: np.ndarray | None = None
    kept: np.ndarray | None = None


def read_cloud(path: str | Path, units: str = "mm") -> Cloud:
    """Read any cloud open3d reads (PLY, PCD, XYZ, PTS), keeping a PLY's ``label`` property.

    Points with NaN or infinite coordinates (invalid depth) are dropped. ``units`` is the unit of
    the file; points come back in millimetres.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FitError(f"cloud file {path} does not exist")
    if units not in UNIT_SCALE:
        raise FitError(f"unknown units {units!r}; use one of {', '.join(UNIT_SCALE)}")
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        raise FitError(f"{path}: no points could be read (is it a PLY, PCD, XYZ or PTS cloud?)")
    points = pcd.point.positions.numpy().astype(float) * UNIT_SCALE[units]
    normals = pcd.point.normals.numpy().astype(float) if "normals" in pcd.point else None
    labels = pcd.point.label.numpy().ravel().astype(int) if "label" in pcd.point else None
    keep = np.isfinite(points).all(axis=1)
    if not keep.any():
        raise FitError(f"{path}: every point has NaN or infinite coordinates")
    return Cloud(points[keep], None if normals is None else normals[keep],
                 None if labels is None else labels[keep], keep)


def write_cloud_ply(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None,
                    labels: np.ndarray | None = None, views: np.ndarray | None = None,
                    view_counts: np.ndarray | None = None) -> None:
    """Binary PLY, written atomically: positions (mm), and where given normals, ``label``
    (−1 unassigned), ``view`` and ``views_seen`` (how many views a merged point averages) per
    point."""
    import tempfile

    import open3d as o3d

    from .durable import atomic_write

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, np.float32)))
    if normals is not None:
        cloud.point.normals = o3d.core.Tensor(np.asarray(normals, np.float32))
    for name, values in (("label", labels), ("view", views), ("views_seen", view_counts)):
        if values is not None:
            setattr(cloud.point, name, o3d.core.Tensor(np.asarray(values, np.int32)[:, None]))
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp) / "cloud.ply"
        o3d.t.io.write_point_cloud(str(tmp_path), cloud)
        atomic_write(Path(path), tmp_path.read_bytes())


def write_labels(path: str | Path, cloud: Cloud, labels: np.ndarray) -> None:
    """The segmentation of a cloud for a person to look at: ``.npy``, one integer per point of
    the file (−1: unassigned, or a NaN point), in the file's order; or ``.ply``, the valid
    points (mm) with their ``label``."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        write_cloud_ply(path, cloud.points, cloud.normals, labels)
        return
    if path.suffix.lower() != ".npy":
        raise FitError(f"--labels-out {path}: give a .npy (labels per point) or .ply (labelled cloud)")
    full = np.full(len(cloud.kept), -1, np.int64)
    full[cloud.kept] = labels
    with open(path, "wb") as fh:
        np.save(fh, full)


def read_labels(path: str | Path, n_points: int) -> np.ndarray:
    """One integer label per point from a ``.npy`` file (−1: unassigned)."""
    labels = np.load(path, allow_pickle=False).ravel()
    if len(labels) != n_points:
        raise FitError(f"{path}: {len(labels)} labels for {n_points} points; "
                       "the label file must hold one integer per point of the cloud")
    if not np.issubdtype(labels.dtype, np.integer):
        raise FitError(f"{path}: labels must be integers, not {labels.dtype}")
    return labels.astype(int)


@dataclass
class ConstraintFile:
    """The contents of a constraint TOML: surface types and constraints (values in mm / rad)."""

    surface_types: dict[str, str]
    constraints: list[dict]


def read_constraint_file(path: str | Path) -> ConstraintFile:
    """Parse and check a constraint TOML (DESIGN.md §6); angles given as ``value_deg``."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise FitError(f"constraint file {path} does not exist")
    except tomllib.TOMLDecodeError as exc:
        raise FitError(f"{path}: not valid TOML ({exc})")
    unknown = set(doc) - {"surfaces", "constraint"}
    if unknown:
        raise FitError(f"{path}: unknown section(s) {', '.join(sorted(unknown))}; "
                       "expected [surfaces] and [[constraint]]")
    types = dict(doc.get("surfaces", {}))
    for sid, kind in types.items():
        if kind not in PRIMITIVES:
            raise FitError(f"{path}: surface {sid} has unknown type {kind!r}; "
                           f"types: {', '.join(PRIMITIVES)}")
    constraints = []
    for i, entry in enumerate(doc.get("constraint", [])):
        where = f"{path}: constraint #{i + 1}"
        extra = set(entry) - {"type", "surfaces", "value", "value_deg"}
        if extra:
            raise FitError(f"{where}: unknown key(s) {', '.join(sorted(extra))}")
        if entry.get("type") not in CONSTRAINT_TYPES:
            raise FitError(f"{where}: unknown type {entry.get('type')!r}; "
                           f"types: {', '.join(sorted(CONSTRAINT_TYPES))}")
        if "value" in entry and "value_deg" in entry:
            raise FitError(f"{where}: give value (mm) or value_deg (degrees), not both")
        angle = entry["type"] in ANGLE_VALUED
        if angle and "value" in entry or not angle and "value_deg" in entry:
            raise FitError(f"{where}: '{entry['type']}' takes "
                           + ("value_deg (degrees)" if angle else "value (millimetres)"))
        value = entry.get("value")
        if "value_deg" in entry:
            value = float(np.radians(entry["value_deg"]))
        if not isinstance(entry.get("surfaces"), list):
            raise FitError(f"{where}: surfaces must be a list of surface ids like [\"S0\", \"S1\"]")
        constraints.append({"type": entry["type"], "surfaces": entry["surfaces"], "value": value})
    return ConstraintFile(types, constraints)
