"""Reading point clouds, labels and constraint files for ``scan2model fit``.

Clouds: PLY through plyfile; PCD (organized ones with NaN points too), XYZ, XYZN (with
normals), PTS through open3d; E57 (a registered scan from a commercial scanner, every scan in the file in the file's
frame) through pye57; LAS and LAZ through laspy. The unit of the file is taken from where the
format says it (E57 and LAS are in metres; a PLY comment such as ``comment units mm``), else
from ``--units``, else millimetres — and a cloud whose size or point spacing is implausible for
millimetres is refused with a message naming ``--units m``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitting import CONSTRAINT_TYPES, PRIMITIVES, FitError
from fitting.constraints import ANGLE_VALUED

from .data_files import read_toml

__all__ = ["Cloud", "SURFACE_LABELS", "read_cloud", "read_labels", "read_constraint_file",
           "ConstraintFile", "write_cloud_ply", "write_labels", "ply_columns", "CLOUD_FORMATS"]

UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
UNIT_WORDS = {"mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm",
              "millimetres": "mm", "cm": "cm", "m": "m", "meter": "m", "meters": "m",
              "metre": "m", "metres": "m"}
CLOUD_FORMATS = "PLY, PCD, XYZ, XYZN, PTS, E57, LAS, LAZ"
MIN_EXTENT_MM = 5.0        # a cloud smaller than this across is not a part in millimetres ...
MIN_SPACING_MM = 0.005     # ... nor one whose points are closer than 5 µm (median neighbour)
LOCAL_POINTS = 1000        # ... among this many points around one of them


SURFACE_LABELS = "labels surfaces"     # a PLY comment: each label is one surface (scan2model's)


@dataclass
class Cloud:
    """Points (n, 3, mm), optional normals (n, 3) and optional per-point labels (n,);
    ``kept`` (m,) marks which of the file's m points these are (the others had NaN
    coordinates); ``units``: the file's unit and where it came from; ``surface_labels``: the
    file says its labels are surfaces (a PLY :func:`write_cloud_ply` wrote with labels)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    labels: np.ndarray | None = None
    kept: np.ndarray | None = None
    units: str = "mm (assumed)"
    surface_labels: bool = False


def read_cloud(path: str | Path, units: str | None = None) -> Cloud:
    """Read a cloud of any of :data:`CLOUD_FORMATS`, keeping a ``label`` field (PLY, PCD).

    Points with NaN or infinite coordinates (invalid depth) are dropped. ``units``: the unit
    of the file ("mm", "cm", "m"), over what the file says; None: the file's own, else
    millimetres after a check that the cloud is plausible in millimetres. Points come back in
    millimetres.
    """
    path = Path(path)
    if not path.is_file():
        raise FitError(f"cloud file {path} does not exist")
    if units is not None and units not in UNIT_SCALE:
        raise FitError(f"unknown units {units!r}; use one of {', '.join(UNIT_SCALE)}")
    suffix = path.suffix.lower()
    surfaces = False
    try:
        if suffix == ".e57":
            points, normals, labels, declared = _read_e57(path), None, None, "m"
        elif suffix in (".las", ".laz"):
            points, normals, labels, declared = _read_las(path), None, None, "m"
        elif suffix == ".ply":
            points, normals, labels, declared, surfaces = _read_ply(path)
        else:
            points, normals, labels = _read_open3d(path)
            declared = None
    except FitError:
        raise
    except Exception as exc:         # each reader's own error: the file is not what it says
        raise FitError(f"{path}: cannot be read as a {suffix.lstrip('.').upper() or 'point'} "
                       f"cloud ({type(exc).__name__}: {exc})") from exc
    keep = np.isfinite(points).all(axis=1)
    if not keep.any():
        raise FitError(f"{path}: every point has NaN or infinite coordinates")
    unit = units or declared or "mm"
    if not keep.all():           # (a copy of 10⁶ points costs more than the test)
        points, normals, labels = (None if a is None else a[keep] for a in (points, normals, labels))
    if UNIT_SCALE[unit] != 1.0:
        points = points * UNIT_SCALE[unit]
    if units is None and declared is None:
        _check_millimetres(path, points)
    source = "given" if units else ("from the file" if declared else "assumed")
    return Cloud(points, normals, labels, keep, f"{unit} ({source})", surfaces)


def _read_open3d(path: Path):
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        raise FitError(f"{path}: no points could be read (formats: {CLOUD_FORMATS})")
    points = pcd.point.positions.numpy().astype(float)
    normals = pcd.point.normals.numpy().astype(float) if "normals" in pcd.point else None
    labels = pcd.point.label.numpy().ravel().astype(int) if "label" in pcd.point else None
    return points, normals, labels


def _read_e57(path: Path) -> np.ndarray:
    """Every scan of an E57 file, each moved by its pose into the file's frame (metres)."""
    import pye57

    e57 = pye57.E57(str(path))
    clouds = []
    for k in range(e57.scan_count):
        data = e57.read_scan(k, ignore_missing_fields=True)
        if "cartesianX" not in data:
            raise FitError(f"{path}: scan {k} has no cartesian coordinates")
        xyz = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]])
        if "cartesianInvalidState" in data:
            xyz = xyz[np.asarray(data["cartesianInvalidState"]) == 0]
        clouds.append(xyz.astype(float))
    if not clouds or not sum(len(c) for c in clouds):
        raise FitError(f"{path}: the E57 file holds no points")
    return np.vstack(clouds)


def _read_las(path: Path) -> np.ndarray:
    """A LAS or LAZ file's points (its scaled coordinates, metres)."""
    import laspy

    las = laspy.read(str(path))
    if not len(las.points):
        raise FitError(f"{path}: the file holds no points")
    return np.column_stack([las.x, las.y, las.z]).astype(float)


def _read_ply(path: Path):
    """A PLY's vertices: positions, normals and ``label`` where it has them, the unit its
    header's comments declare (``comment units mm``, ``comment unit: m``, ``obj_info units =
    meters``) or None, and whether they say the labels are surfaces (:data:`SURFACE_LABELS`).
    plyfile reads it in a few milliseconds of start-up (open3d's import alone takes most of a
    second)."""
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    if "vertex" not in ply or not len(ply["vertex"].data):
        raise FitError(f"{path}: the PLY has no vertices")
    vertex = ply["vertex"].data
    names = vertex.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise FitError(f"{path}: the PLY's vertices have no x, y, z")
    points = ply_columns(vertex, ("x", "y", "z"))
    normals = ply_columns(vertex, ("nx", "ny", "nz")) if {"nx", "ny", "nz"} <= set(names) else None
    labels = np.asarray(vertex["label"]).astype(int) if "label" in names else None
    declared = None
    comments = [*ply.comments, *ply.obj_info, *(c for e in ply.elements for c in e.comments)]
    for line in comments:
        match = re.match(r"\s*units?\s*[:=]?\s*([A-Za-z]+)", line, re.I)
        if match and match.group(1).lower() in UNIT_WORDS:
            declared = UNIT_WORDS[match.group(1).lower()]
    return points, normals, labels, declared, labels is not None and SURFACE_LABELS in comments


def ply_columns(vertex: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """Fields of a PLY's (memory-mapped) vertex records as one float (n, len(names)) array,
    written in place (stacking the fields, then converting, copies 10⁶ points twice)."""
    out = np.empty((len(vertex), len(names)))
    for k, name in enumerate(names):
        out[:, k] = vertex[name]
    return out


def _nearest_spacing(points: np.ndarray, block: int = 250) -> np.ndarray:
    """Each point's distance (mm) to its nearest other point among ``points`` (a thousand or
    so), by brute force in blocks of rows: 30 ms, where importing a KD-tree, which a labelled
    fit needs nowhere else, takes 150 ms."""
    out = np.empty(len(points))
    for start in range(0, len(points), block):
        rows = points[start:start + block]
        diff = rows[:, None, :] - points[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        d2[np.arange(len(rows)), np.arange(start, start + len(rows))] = np.inf   # itself
        out[start:start + len(rows)] = np.sqrt(d2.min(axis=1))
    return out


def _check_millimetres(path: Path, points: np.ndarray) -> None:
    """Refuse a cloud taken as millimetres that cannot be: under MIN_EXTENT_MM across, or its
    points closer than MIN_SPACING_MM (a cloud in metres read as millimetres)."""
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    spacing = 0.0
    if extent >= MIN_EXTENT_MM and len(points) > 1:
        # the points around one of them, at the cloud's full density: their median spacing
        offset = points - points[len(points) // 2]
        near = np.einsum("ij,ij->i", offset, offset)
        local = points[np.argpartition(near, min(LOCAL_POINTS, len(points) - 1))[:LOCAL_POINTS]]
        distances = _nearest_spacing(local)
        spacing = float(np.median(distances[distances > 0])) if (distances > 0).any() else 0.0
    if extent < MIN_EXTENT_MM or 0.0 < spacing < MIN_SPACING_MM:
        size = f"{extent:.3g} mm across" if extent < MIN_EXTENT_MM else \
            f"its points {spacing * 1000:.3g} µm apart"
        raise FitError(f"{path}: read as millimetres the cloud is {size}; if the file is in "
                       "metres give --units m (--units mm if it really is this small)")


def write_cloud_ply(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None,
                    labels: np.ndarray | None = None, views: np.ndarray | None = None,
                    view_counts: np.ndarray | None = None) -> None:
    """Binary little-endian PLY, written atomically, its unit declared (``comment units mm``):
    positions (mm, float32), and where given normals, ``label`` (−1 unassigned; the header
    then says they are surfaces, :data:`SURFACE_LABELS`), ``view`` and ``views_seen`` (how many
    views a merged point averages) per point (int32)."""
    import io

    from plyfile import PlyData, PlyElement

    from .durable import atomic_write

    floats = {name: points[:, k] for k, name in enumerate("xyz")}
    if normals is not None:
        floats |= {name: normals[:, k] for k, name in enumerate(("nx", "ny", "nz"))}
    ints = {name: values for name, values in
            (("label", labels), ("view", views), ("views_seen", view_counts)) if values is not None}
    vertex = np.empty(len(points), [(name, "<f4") for name in floats]
                      + [(name, "<i4") for name in ints])
    for name, values in {**floats, **ints}.items():
        vertex[name] = values
    out = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<",
            comments=["units mm"] + ([SURFACE_LABELS] if labels is not None else [])).write(out)
    atomic_write(Path(path), out.getvalue())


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
    """Parse and check a constraint TOML: ``[surfaces]`` (id = "plane" | "cylinder" | ...) and
    ``[[constraint]]`` tables (``type``, ``surfaces``, ``value`` in mm or ``value_deg``)."""
    try:
        doc = read_toml(path, FitError)
    except FileNotFoundError:
        raise FitError(f"constraint file {path} does not exist")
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
