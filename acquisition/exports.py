"""CAD exports of a fitted model: each surface trimmed to where the scan supports it.

Every surface gets a chart: plane (u, v along two in-plane axes, mm), cylinder (u angle about the
axis, v along it), cone (u angle, v slant distance from the apex), sphere (u longitude, v
latitude), the parameterisations Open CASCADE uses for the same surfaces. The surface's points,
mapped to the chart, mark the cells (about ``cell_mm`` across) where the data support it:

- ``model.stl``: those cells as triangles on the exact fitted surface (trimesh);
- ``model.step``: one trimmed face per surface, bounded by the supported parameter range, on the
  analytic surface (gp_Pln / gp_Cylinder / gp_Cone / gp_Sphere), via OCP's STEP writer.

Part frame, millimetres.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from fitting.unit_vectors import tangent_basis

from .durable import written_by

__all__ = ["SurfaceChart", "chart_for", "write_stl", "write_step"]


@dataclass
class SurfaceChart:
    """A fitted surface with its chart: ``kind``, the frame (origin, axis, e1, e2), the shape
    parameters (radius or half-angle), and the supported parameter box and cells."""

    sid: str
    kind: str
    origin: np.ndarray
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    radius: float = 0.0
    half_angle: float = 0.0
    u0: float = 0.0                  # angle offset so the data's u range does not wrap

    def uv(self, x: np.ndarray) -> np.ndarray:
        w = x - self.origin
        a, b, h = w @ self.e1, w @ self.e2, w @ self.axis
        if self.kind == "plane":
            return np.column_stack([a, b])
        u = np.mod(np.arctan2(b, a) - self.u0, 2 * np.pi) + self.u0
        if self.kind == "cylinder":
            return np.column_stack([u, h])
        if self.kind == "cone":
            return np.column_stack([u, h / np.cos(self.half_angle)])
        return np.column_stack([u, np.arcsin(np.clip(h / np.linalg.norm(w, axis=1), -1, 1))])

    def xyz(self, uv: np.ndarray) -> np.ndarray:
        u, v = uv[:, 0], uv[:, 1]
        if self.kind == "plane":
            return self.origin + u[:, None] * self.e1 + v[:, None] * self.e2
        radial = np.cos(u)[:, None] * self.e1 + np.sin(u)[:, None] * self.e2
        if self.kind == "cylinder":
            return self.origin + self.radius * radial + v[:, None] * self.axis
        if self.kind == "cone":
            h = v * np.cos(self.half_angle)
            return self.origin + (h * np.tan(self.half_angle))[:, None] * radial + h[:, None] * self.axis
        return self.origin + self.radius * (np.cos(v)[:, None] * radial + np.sin(v)[:, None] * self.axis)

    def cell_sizes(self, cell_mm: float) -> tuple[float, float]:
        """Parameter steps that are about ``cell_mm`` long on the surface."""
        if self.kind == "plane":
            return cell_mm, cell_mm
        if self.kind == "sphere":
            return cell_mm / self.radius, cell_mm / self.radius
        radius = self.radius if self.kind == "cylinder" else self.mean_radius
        return cell_mm / max(radius, 1e-3), cell_mm

    mean_radius: float = 1.0          # a cone's mean radius over its data (for its cell size)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e1 ⊥ axis and e2 = axis × e1 (right-handed, as Open CASCADE's gp_Ax3)."""
    e1 = tangent_basis(axis)[:, 0]
    return e1, np.cross(axis, e1)


def chart_for(sid: str, surface: dict, points: np.ndarray) -> SurfaceChart:
    """The chart of a model.json surface entry, oriented and offset to its ``points``."""
    kind = surface["type"]
    if kind == "plane":
        n = np.asarray(surface["normal"], float)
        centroid = points.mean(axis=0)
        origin = centroid - (n @ centroid - surface["d"]) * n
        return SurfaceChart(sid, kind, origin, n, *_frame(n))
    if kind == "sphere":
        origin = np.asarray(surface["center"], float)
        mean = (points - origin).mean(axis=0)
        axis = mean / max(np.linalg.norm(mean), 1e-12)
        chart = SurfaceChart(sid, kind, origin, axis, *_frame(axis), radius=surface["radius"])
    else:
        axis = np.asarray(surface["axis_direction"], float)
        origin = np.asarray(surface["apex"] if kind == "cone" else surface["axis_point"], float)
        chart = SurfaceChart(sid, kind, origin, axis, *_frame(axis),
                             radius=surface.get("radius", 0.0),
                             half_angle=np.radians(surface.get("half_angle_deg", 0.0)))
        if kind == "cone":
            w = points - origin
            chart.mean_radius = float(np.mean(np.linalg.norm(w - np.outer(w @ axis, axis), axis=1)))
    u = np.sort(np.mod(chart.uv(points)[:, 0], 2 * np.pi))
    gaps = np.diff(np.r_[u, u[0] + 2 * np.pi])
    chart.u0 = float(u[(np.argmax(gaps) + 1) % len(u)]) if len(u) else 0.0   # start after the widest gap
    return chart


def _cells(chart: SurfaceChart, points: np.ndarray, cell_mm: float):
    uv = chart.uv(points)
    du, dv = chart.cell_sizes(cell_mm)
    lo = uv.min(axis=0)
    keys = np.floor((uv - lo) / [du, dv]).astype(np.int64)
    return np.unique(keys, axis=0), lo, (du, dv)


def surface_mesh(chart: SurfaceChart, points: np.ndarray, cell_mm: float = 2.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The cells of ``chart``'s parameter plane that hold points, as quads (two triangles each)
    on the fitted surface: vertices (mm, part frame) and triangle indices."""
    cells, lo, (du, dv) = _cells(chart, points, cell_mm)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    quads = lo + (cells[:, None, :] + corners[None]) * [du, dv]            # (cells, 4, 2)
    vertices = chart.xyz(quads.reshape(-1, 2))
    faces = (4 * np.arange(len(cells)))[:, None, None] + np.array([[0, 1, 2], [0, 2, 3]])
    return vertices, faces.reshape(-1, 3)


def write_stl(path: str | Path, charts: list[SurfaceChart], points: dict[str, np.ndarray],
              cell_mm: float = 2.0) -> trimesh.Trimesh:
    """The supported cells of every surface as triangles on the fitted surfaces (binary STL)."""
    vertices, faces = [], []
    for chart in charts:
        v, f = surface_mesh(chart, points[chart.sid], cell_mm)
        faces.append(f + sum(len(x) for x in vertices))
        vertices.append(v)
    mesh = trimesh.Trimesh(np.vstack(vertices), np.vstack(faces), process=True)
    written_by(Path(path), lambda tmp: mesh.export(tmp), ".stl")
    return mesh


def import_step_writer() -> None:
    """Load the Open CASCADE modules :func:`write_step` uses (1.5 s) before it is called: a
    scan does it while the table homes, which its last round would otherwise wait for."""
    for name in ("BRep", "BRepBuilderAPI", "gp", "IFSelect", "STEPControl", "TopoDS"):
        importlib.import_module(f"OCP.{name}")


def write_step(path: str | Path, charts: list[SurfaceChart], points: dict[str, np.ndarray]) -> int:
    """One face per surface on its analytic surface, bounded by the data's parameter range;
    written as a STEP AP214 compound. Returns the number of faces."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.gp import gp_Ax3, gp_Cone, gp_Cylinder, gp_Dir, gp_Pln, gp_Pnt, gp_Sphere
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
    from OCP.TopoDS import TopoDS_Compound

    builder, compound = BRep_Builder(), TopoDS_Compound()
    builder.MakeCompound(compound)
    count = 0
    for chart in charts:
        uv = chart.uv(points[chart.sid])
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
        frame = gp_Ax3(gp_Pnt(*map(float, chart.origin)), gp_Dir(*map(float, chart.axis)),
                       gp_Dir(*map(float, chart.e1)))
        if chart.kind == "plane":
            surface = gp_Pln(frame)
        elif chart.kind == "cylinder":
            surface = gp_Cylinder(frame, float(chart.radius))
        elif chart.kind == "cone":
            surface = gp_Cone(frame, float(chart.half_angle), 0.0)
        else:
            surface = gp_Sphere(frame, float(chart.radius))
        face = BRepBuilderAPI_MakeFace(surface, float(u0), float(u1), float(v0), float(v1))
        if face.IsDone():
            builder.Add(compound, face.Face())
            count += 1
    def write(tmp: Path) -> None:
        with _quiet_stdout():            # Open CASCADE prints transfer statistics on fd 1
            writer = STEPControl_Writer()
            writer.Transfer(compound, STEPControl_AsIs)
            status = writer.Write(str(tmp))
        if status != IFSelect_RetDone:
            raise OSError(f"Open CASCADE could not write the STEP file (status {status})")

    written_by(Path(path), write, ".step")
    return count


@contextlib.contextmanager
def _quiet_stdout():
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)
