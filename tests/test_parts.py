"""Each library part's ground truth agrees with its mesh, and its designed relations hold."""

import numpy as np
import pytest
import trimesh

from fitting import PRIMITIVES, Model
from hardware_sim.evaluate import relation_rows
from hardware_sim.parts import PART_LIBRARY, load_mesh, load_part, make_part
from hardware_sim.truth import relation_value, truth_constraints, truth_primitive

RNG = np.random.default_rng(0)


def _surface_samples(part, n=30000):
    tri = part.vertices[part.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = RNG.choice(len(tri), n, p=area / area.sum())
    r1, r2 = RNG.random((2, n))
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * tri[idx, 0] + (s * (1 - r2))[:, None] * tri[idx, 1]
            + (s * r2)[:, None] * tri[idx, 2])


def _chord_error(part):
    """Largest tessellation error allowed: 1.5× the chord sagitta r·(1 − cos(π/192)) of the
    largest curved radius (a triangle's centre lies farther off a doubly curved surface than its
    edges' midpoints), plus float32 rounding of the vertices. Cones count with the largest radius
    the part gives them."""
    radii = [s["radius"] for s in part.surfaces if "radius" in s] + [0.0]
    for s in part.surfaces:
        if s["type"] == "cone":
            pts = part.vertices - np.asarray(s["apex"])
            a = np.asarray(s["axis_direction"])
            near = np.abs(truth_primitive(s).distances(part.vertices)) < 1e-3
            radii.append(np.linalg.norm(pts[near] - np.outer(pts[near] @ a, a), axis=1).max())
    return 1.5 * max(radii) * (1 - np.cos(np.pi / 192)) + 1e-5


@pytest.mark.parametrize("name", list(PART_LIBRARY))
def test_mesh_points_lie_on_the_stated_surfaces(name):
    part = make_part(name)
    points = _surface_samples(part)
    dist = np.array([np.abs(truth_primitive(s).distances(points)) for s in part.surfaces])
    assert dist.min(axis=0).max() <= _chord_error(part)
    owners = np.bincount(dist.argmin(axis=0), minlength=len(part.surfaces))
    unused = [s["id"] for s, count in zip(part.surfaces, owners) if count == 0]
    assert not unused, f"surfaces in the truth that the mesh does not have: {unused}"


@pytest.mark.parametrize("name", list(PART_LIBRARY))
def test_mesh_is_a_closed_solid(name):
    part = make_part(name)
    mesh = trimesh.Trimesh(part.vertices, part.triangles, process=True)
    assert mesh.is_watertight and mesh.volume > 0
    assert part.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("name", list(PART_LIBRARY))
def test_designed_relations_hold_on_the_truth(name):
    part = make_part(name)
    surfaces = {s["id"]: truth_primitive(s) for s in part.surfaces}
    ids = {sid for r in part.relations for sid in r["surfaces"]}
    assert ids <= set(surfaces)
    model = Model.at_truth({sid: (p, np.zeros((1, 3))) for sid, p in surfaces.items()},
                           truth_constraints(part.relations))
    worst = max(float(np.abs(r).max()) for r in model._solved.constraint_residuals())
    assert worst < 1e-9


def test_every_part_exercises_the_fitter():
    kinds = {s["type"] for name in PART_LIBRARY for s in make_part(name).surfaces}
    assert kinds == set(PRIMITIVES)
    assert len(PART_LIBRARY) >= 6


def test_any_mesh_file_stands_in(tmp_path):
    part = make_part("flange")
    paths = part.save(tmp_path)
    loaded = load_part(str(paths["mesh"]))
    assert loaded.surfaces == [] and len(loaded.triangles) == len(part.triangles)
    with pytest.raises(ValueError, match="does not exist"):
        load_mesh(tmp_path / "missing.stl")
    with pytest.raises(ValueError, match="unknown part 'teapot'.*library parts"):
        load_part("teapot")


def test_near_misses_miss_on_the_truth_by_their_design():
    """The drafted block's near-misses do not hold on its truth: the draft by 1.5°, the turned
    face by 0.7°, the bore 0.2 mm off radius 6, the counterbore 0.4 mm off coaxial ..."""
    part = make_part("drafted_block")
    surfaces = {s["id"]: truth_primitive(s) for s in part.surfaces}
    misses = {}
    for r in part.near_misses:
        rows, units = relation_rows(r["type"], r["surfaces"], relation_value(r), surfaces)
        misses[f"{r['type']}({', '.join(r['surfaces'])})"] = max(
            np.degrees(np.arcsin(abs(x))) if u == "angle" else abs(x) for x, u in zip(rows, units))
    assert misses["orthogonal(top, right)"] == pytest.approx(1.5, abs=1e-6)
    assert misses["parallel(front, back)"] == pytest.approx(0.7, abs=1e-6)
    assert misses["radius(bore)"] == pytest.approx(0.2, abs=1e-9)
    assert misses["coaxial(bore, cbore)"] == pytest.approx(0.4, abs=1e-9)
    assert misses["distance(top, bottom)"] == pytest.approx(0.3, abs=1e-6)
    assert min(misses.values()) >= 0.1
