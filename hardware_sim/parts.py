"""The simulated bench's test parts: parametric solids built by CSG with manifold3d, each with its
ground truth — every designed surface (type and parameters, part mesh frame, mm) and every
designed relation (parallel, orthogonal, coaxial, equal radius, distances, angles), and for
parts designed with near-misses (a draft, a bore a little off a round radius) the relations the
designer did *not* intend although the part comes close (``near_misses``: a fitter that enforces
one it can resolve has snapped a design feature away).

Mesh frame: millimetres, z up, the part's underside at z = 0 (it stands on the platter there).
Truth surfaces use model.json's field names (``normal``/``d``, ``axis_point``/``axis_direction``/
``radius``, ``center``/``radius``, ``apex``/``axis_direction``/``half_angle_deg``); relations use
the constraint TOML's (``type``, ``surfaces``, ``value`` mm or ``value_deg``).

Any mesh file (STL, PLY, OBJ) can stand in as a part through :func:`load_mesh` (no truth).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import manifold3d as m3
import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["Part", "PART_LIBRARY", "make_part", "load_mesh", "load_part"]

SEGMENTS = 192  # circle segments: chord error r·(1 − cos(π/192)) ≈ 1.3e-4·r


@dataclass
class Part:
    """A part: triangle mesh (mesh frame, mm) and, for library parts, its ground truth."""

    name: str
    vertices: np.ndarray                      # (n, 3) float64
    triangles: np.ndarray                     # (m, 3) int32
    surfaces: list[dict] = field(default_factory=list)
    relations: list[dict] = field(default_factory=list)
    near_misses: list[dict] = field(default_factory=list)

    def truth(self) -> dict:
        return {"part": self.name, "units": "mm", "frame": "mesh", "surfaces": self.surfaces,
                "relations": self.relations, "near_misses": self.near_misses}

    def save(self, directory: str | Path) -> dict[str, Path]:
        """Write ``<name>.stl`` and ``<name>_truth.json`` into ``directory``."""
        import trimesh

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        paths = {"mesh": directory / f"{self.name}.stl",
                 "truth": directory / f"{self.name}_truth.json"}
        trimesh.Trimesh(self.vertices, self.triangles, process=False).export(paths["mesh"])
        paths["truth"].write_text(json.dumps(self.truth(), indent=2))
        return paths


def _plane(sid, normal, point):
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    return {"id": sid, "type": "plane", "normal": n.tolist(), "d": float(n @ np.asarray(point, float))}


def _cyl(sid, point, axis, radius):
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    p = np.asarray(point, float)
    p = p - (p @ a) * a
    return {"id": sid, "type": "cylinder", "axis_point": p.tolist(), "axis_direction": a.tolist(),
            "radius": float(radius)}


def _sphere(sid, centre, radius):
    return {"id": sid, "type": "sphere", "center": [float(c) for c in centre], "radius": float(radius)}


def _cone(sid, apex, axis, half_angle_deg):
    a = np.asarray(axis, float)
    return {"id": sid, "type": "cone", "apex": [float(c) for c in apex],
            "axis_direction": (a / np.linalg.norm(a)).tolist(), "half_angle_deg": float(half_angle_deg)}


def _rel(rtype, *surfaces, value=None, value_deg=None):
    r = {"type": rtype, "surfaces": list(surfaces)}
    if value is not None:
        r["value"] = float(value)
    if value_deg is not None:
        r["value_deg"] = float(value_deg)
    return r


def _box_faces(prefix, lo, hi, skip=()):
    """The six faces of an axis-aligned box, outward normals; names bottom/top/left/right/front/back."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    faces = {"bottom": ([0, 0, -1], lo), "top": ([0, 0, 1], hi), "left": ([-1, 0, 0], lo),
             "right": ([1, 0, 0], hi), "front": ([0, -1, 0], lo), "back": ([0, 1, 0], hi)}
    return [_plane(prefix + k, n, p) for k, (n, p) in faces.items() if k not in skip]


def _box_relations(size) -> list[dict]:
    """A box's designed relations: opposite faces parallel at its size, three faces orthogonal."""
    x, y, z = size
    return [_rel("parallel", "top", "bottom"), _rel("distance", "top", "bottom", value=z),
            _rel("parallel", "left", "right"), _rel("distance", "left", "right", value=x),
            _rel("parallel", "front", "back"), _rel("distance", "front", "back", value=y),
            _rel("orthogonal", "top", "left"), _rel("orthogonal", "top", "front"),
            _rel("orthogonal", "left", "front")]


def _hole(x, y, z0, z1, r):
    """A cylinder along z from z0 to z1 at (x, y), to subtract."""
    return m3.Manifold.cylinder(z1 - z0, r, r, SEGMENTS).translate([x, y, z0])


def _mesh_of(solid: m3.Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = solid.to_mesh()
    return (np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3],
            np.asarray(mesh.tri_verts, dtype=np.int32))


def stepped_block() -> Part:
    """60×40×30 block with a 12 mm step down over its right half."""
    solid = m3.Manifold.cube([60, 40, 30]) - m3.Manifold.cube([30, 41, 13]).translate([30, -0.5, 18])
    surfaces = _box_faces("", [0, 0, 0], [60, 40, 30]) + [_plane("step", [0, 0, 1], [45, 20, 18]),
                                                          _plane("riser", [1, 0, 0], [30, 20, 24])]
    relations = _box_relations((60, 40, 30)) + [
        _rel("parallel", "step", "bottom"), _rel("distance", "step", "bottom", value=18),
        _rel("parallel", "riser", "left"), _rel("distance", "left", "riser", value=30),
    ]
    return Part("stepped_block", *_mesh_of(solid), surfaces, relations)


def countersunk_block() -> Part:
    """50×50×20 block with a through bore of radius 6 and a 90° countersink to radius 10."""
    sink_depth = 4.0
    solid = (m3.Manifold.cube([50, 50, 20]) - _hole(25, 25, -1, 21, 6)
             - m3.Manifold.cylinder(sink_depth + 0.5, 6, 10.5, SEGMENTS).translate([25, 25, 20 - sink_depth]))
    apex_z = 20 - sink_depth - 6.0
    surfaces = _box_faces("", [0, 0, 0], [50, 50, 20]) + [
        _cyl("bore", [25, 25, 0], [0, 0, 1], 6), _cone("sink", [25, 25, apex_z], [0, 0, 1], 45)]
    relations = _box_relations((50, 50, 20)) + [
        _rel("parallel", "top", "bore"), _rel("coaxial", "bore", "sink"),
        _rel("radius", "bore", value=6), _rel("half_angle", "sink", value_deg=45),
        _rel("distance", "left", "bore", value=25), _rel("distance", "front", "bore", value=25),
    ]
    return Part("countersunk_block", *_mesh_of(solid), surfaces, relations)


def l_bracket() -> Part:
    """An L-bracket: 60×40×8 base and a 60×8×40 upright, two Ø6 holes in each leg."""
    base = m3.Manifold.cube([60, 40, 8])
    upright = m3.Manifold.cube([60, 8, 40])
    holes_base = _hole(15, 26, -1, 9, 3) + _hole(45, 26, -1, 9, 3)
    along_y = m3.Manifold.cylinder(10, 3, 3, SEGMENTS).rotate([-90, 0, 0])
    holes_up = along_y.translate([15, -1, 26]) + along_y.translate([45, -1, 26])
    solid = base + upright - holes_base - holes_up
    surfaces = [
        _plane("bottom", [0, 0, -1], [0, 0, 0]), _plane("base_top", [0, 0, 1], [30, 25, 8]),
        _plane("upright_top", [0, 0, 1], [30, 4, 40]), _plane("front", [0, -1, 0], [30, 0, 20]),
        _plane("upright_back", [0, 1, 0], [30, 8, 25]), _plane("base_end", [0, 1, 0], [30, 40, 4]),
        _plane("left", [-1, 0, 0], [0, 20, 10]), _plane("right", [1, 0, 0], [60, 20, 10]),
        _cyl("hole_b1", [15, 26, 0], [0, 0, 1], 3), _cyl("hole_b2", [45, 26, 0], [0, 0, 1], 3),
        _cyl("hole_u1", [15, 0, 26], [0, 1, 0], 3), _cyl("hole_u2", [45, 0, 26], [0, 1, 0], 3),
    ]
    relations = [
        _rel("orthogonal", "base_top", "front"), _rel("parallel", "base_top", "bottom"),
        _rel("distance", "base_top", "bottom", value=8), _rel("parallel", "front", "upright_back"),
        _rel("distance", "front", "upright_back", value=8), _rel("parallel", "left", "right"),
        _rel("distance", "left", "right", value=60), _rel("orthogonal", "left", "front"),
        _rel("parallel", "hole_b1", "base_top"), _rel("parallel", "hole_b2", "base_top"),
        _rel("parallel", "hole_u1", "front"), _rel("parallel", "hole_u2", "front"),
        _rel("equal_radius", "hole_b1", "hole_b2"), _rel("equal_radius", "hole_u1", "hole_u2"),
        _rel("equal_radius", "hole_b1", "hole_u1"), _rel("radius", "hole_b1", value=3),
        _rel("distance", "hole_b1", "hole_b2", value=30), _rel("distance", "hole_u1", "hole_u2", value=30),
    ]
    return Part("l_bracket", *_mesh_of(solid), surfaces, relations)


def flange() -> Part:
    """A flange: Ø80×10 disc with a Ø24 bore and six Ø8 holes on a 56 mm bolt circle."""
    solid = m3.Manifold.cylinder(10, 40, 40, SEGMENTS).translate([0, 0, 0]) - _hole(0, 0, -1, 11, 12)
    centres = [(28 * np.cos(k * np.pi / 3), 28 * np.sin(k * np.pi / 3)) for k in range(6)]
    for x, y in centres:
        solid = solid - _hole(x, y, -1, 11, 4)
    surfaces = [_plane("top", [0, 0, 1], [0, 0, 10]), _plane("bottom", [0, 0, -1], [0, 0, 0]),
                _cyl("rim", [0, 0, 0], [0, 0, 1], 40), _cyl("bore", [0, 0, 0], [0, 0, 1], 12)]
    surfaces += [_cyl(f"bolt{k}", [x, y, 0], [0, 0, 1], 4) for k, (x, y) in enumerate(centres)]
    relations = [_rel("parallel", "top", "bottom"), _rel("distance", "top", "bottom", value=10),
                 _rel("coaxial", "rim", "bore"), _rel("parallel", "top", "bore"),
                 _rel("radius", "bore", value=12), _rel("radius", "rim", value=40)]
    for k in range(6):
        relations.append(_rel("parallel", f"bolt{k}", "bore"))
        relations.append(_rel("distance", f"bolt{k}", "bore", value=28))
        if k:
            relations.append(_rel("equal_radius", f"bolt{k}", "bolt0"))
            relations.append(_rel("distance", f"bolt{k}", f"bolt{k - 1}", value=28))
    return Part("flange", *_mesh_of(solid), surfaces, relations)


def ball_end_shaft() -> Part:
    """A Ø20 shaft 50 mm long standing on a Ø50×8 base, ending in a hemisphere of radius 10."""
    base = m3.Manifold.cylinder(8, 25, 25, SEGMENTS)
    shaft = m3.Manifold.cylinder(50, 10, 10, SEGMENTS).translate([0, 0, 8])
    ball = m3.Manifold.sphere(10, SEGMENTS).translate([0, 0, 58])
    solid = base + shaft + ball
    surfaces = [_plane("bottom", [0, 0, -1], [0, 0, 0]), _plane("base_top", [0, 0, 1], [0, 0, 8]),
                _cyl("base_rim", [0, 0, 0], [0, 0, 1], 25), _cyl("shaft", [0, 0, 0], [0, 0, 1], 10),
                _sphere("ball", [0, 0, 58], 10)]
    relations = [_rel("parallel", "base_top", "bottom"), _rel("distance", "base_top", "bottom", value=8),
                 _rel("coaxial", "shaft", "base_rim"), _rel("parallel", "shaft", "base_top"),
                 _rel("concentric", "ball", "shaft"), _rel("equal_radius", "ball", "shaft"),
                 _rel("radius", "shaft", value=10), _rel("radius", "base_rim", value=25)]
    return Part("ball_end_shaft", *_mesh_of(solid), surfaces, relations)


def tapered_knob() -> Part:
    """A small turned part: a Ø30×10 base, on it a taper of 15° half-angle narrowing from radius
    12 over 20 mm, ending in a ball of radius 8 centred 34 mm up. Its only flat faces are the
    bottom and the 3 mm shoulder round the taper's foot."""
    half = np.radians(15.0)
    base = m3.Manifold.cylinder(10, 15, 15, SEGMENTS)
    taper = m3.Manifold.cylinder(20, 12, 12 - 20 * np.tan(half), SEGMENTS).translate([0, 0, 10])
    ball = m3.Manifold.sphere(8, SEGMENTS).translate([0, 0, 34])
    solid = base + taper + ball
    surfaces = [_plane("bottom", [0, 0, -1], [0, 0, 0]), _plane("shoulder", [0, 0, 1], [0, 0, 10]),
                _cyl("base_rim", [0, 0, 0], [0, 0, 1], 15),
                _cone("taper", [0, 0, 10 + 12 / np.tan(half)], [0, 0, -1], 15.0),
                _sphere("ball", [0, 0, 34], 8)]
    relations = [_rel("parallel", "shoulder", "bottom"),
                 _rel("distance", "shoulder", "bottom", value=10),
                 _rel("coaxial", "taper", "base_rim"), _rel("parallel", "base_rim", "shoulder"),
                 _rel("concentric", "ball", "taper"), _rel("radius", "base_rim", value=15),
                 _rel("radius", "ball", value=8), _rel("half_angle", "taper", value_deg=15),
                 _rel("distance", "shoulder", "ball", value=24)]
    return Part("tapered_knob", *_mesh_of(solid), surfaces, relations)


def chamfered_block() -> Part:
    """50×40×25 block whose top front edge is cut by a chamfer at 30° to the top face."""
    # The chamfer plane meets the top face 8 mm in from the front.
    normal = np.array([0.0, -np.sin(np.radians(30)), np.cos(np.radians(30))])
    point = np.array([25.0, 8.0, 25.0])
    solid = m3.Manifold.cube([50, 40, 25]) - _halfspace(normal, point)
    surfaces = _box_faces("", [0, 0, 0], [50, 40, 25]) + [_plane("chamfer", normal, point)]
    relations = _box_relations((50, 40, 25)) + [
        _rel("angle", "chamfer", "top", value_deg=30), _rel("orthogonal", "chamfer", "left")]
    return Part("chamfered_block", *_mesh_of(solid), surfaces, relations)


def drafted_block() -> Part:
    """A 60×40×25.3 block designed with near-misses: its right face drafted 1.5° (narrower at the
    top), its front face turned 0.7° about the vertical, a through bore of radius 6.2 (not 6)
    and a counterbore of radius 9, 6 deep, whose axis is 0.4 mm off the bore's; the height is
    25.3 (not 25), the bore's axis 20.12 mm from the front face (not 20), the counterbore's
    20.12 too."""
    height, draft, turn = 25.3, np.radians(1.5), np.radians(0.7)
    right_n = np.array([np.cos(draft), 0.0, np.sin(draft)])
    front_n = np.array([np.sin(turn), -np.cos(turn), 0.0])
    bore, cbore = (20.0, 20.0), (20.4, 20.0)
    floor = height - 6.0
    solid = (m3.Manifold.cube([62, 42, height]).translate([0, -2, 0])
             - _halfspace(right_n, [60, 0, 0]) - _halfspace(front_n, [30, 0, 0])
             - _hole(*bore, -1, height + 1, 6.2) - _hole(*cbore, floor, height + 1, 9.0))
    surfaces = _box_faces("", [0, 0, 0], [60, 40, height], skip=("right", "front")) + [
        _plane("right", right_n, [60, 0, 0]), _plane("front", front_n, [30, 0, 0]),
        _plane("cbore_floor", [0, 0, 1], [20, 20, floor]),
        _cyl("bore", [*bore, 0], [0, 0, 1], 6.2), _cyl("cbore", [*cbore, 0], [0, 0, 1], 9.0)]
    relations = [
        _rel("parallel", "top", "bottom"), _rel("parallel", "top", "cbore_floor"),
        _rel("distance", "top", "cbore_floor", value=6),
        _rel("orthogonal", "top", "left"), _rel("orthogonal", "top", "front"),
        _rel("orthogonal", "top", "back"), _rel("orthogonal", "left", "back"),
        _rel("orthogonal", "right", "back"),
        _rel("parallel", "top", "bore"), _rel("parallel", "bore", "cbore"),
        _rel("radius", "cbore", value=9), _rel("distance", "left", "bore", value=20),
        _rel("distance", "back", "bore", value=20), _rel("distance", "back", "cbore", value=20)]
    near_misses = [
        _rel("orthogonal", "top", "right"), _rel("parallel", "left", "right"),
        _rel("parallel", "front", "back"), _rel("orthogonal", "left", "front"),
        _rel("orthogonal", "front", "right"), _rel("coaxial", "bore", "cbore"),
        _rel("radius", "bore", value=6), _rel("distance", "top", "bottom", value=25),
        _rel("distance", "left", "cbore", value=20), _rel("distance", "front", "bore", value=20),
        _rel("distance", "front", "cbore", value=20)]
    return Part("drafted_block", *_mesh_of(solid), surfaces, relations, near_misses)


def _halfspace(normal, point, size=500.0) -> m3.Manifold:
    """A large box filling the side of the plane (normal, point) that the normal points into."""
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    box = m3.Manifold.cube([size, size, size]).translate([-size / 2, -size / 2, 0])
    # rotate +z onto n
    z = np.array([0.0, 0, 1])
    axis = np.cross(z, n)
    angle = np.degrees(np.arctan2(np.linalg.norm(axis), z @ n))
    if np.linalg.norm(axis) > 1e-12:
        rot = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(angle)).as_matrix()
        box = box.transform(np.column_stack([rot, np.zeros(3)]))
    return box.translate(list(point))


PART_LIBRARY: dict[str, Callable[[], Part]] = {
    "stepped_block": stepped_block, "countersunk_block": countersunk_block,
    "l_bracket": l_bracket, "flange": flange, "ball_end_shaft": ball_end_shaft,
    "chamfered_block": chamfered_block, "drafted_block": drafted_block,
    "tapered_knob": tapered_knob,
}


def make_part(name: str) -> Part:
    """A library part by name."""
    if name not in PART_LIBRARY:
        raise ValueError(f"unknown part {name!r}; library parts: {', '.join(PART_LIBRARY)} "
                         "(or give a mesh file: .stl, .ply, .obj)")
    return PART_LIBRARY[name]()


def load_mesh(path: str | Path) -> Part:
    """Any triangle mesh file (STL, PLY, OBJ) as a part without ground truth (mm)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"mesh file {path} does not exist")
    mesh = trimesh.load_mesh(path, force="mesh")
    if len(mesh.faces) == 0:
        raise ValueError(f"{path}: no triangles could be read (STL, PLY or OBJ expected)")
    return Part(path.stem, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32))


def load_part(name_or_path: str) -> Part:
    """A library part by name, or a mesh file by path."""
    if name_or_path in PART_LIBRARY:
        return make_part(name_or_path)
    if Path(name_or_path).suffix.lower() in (".stl", ".ply", ".obj"):
        return load_mesh(name_or_path)
    return make_part(name_or_path)
