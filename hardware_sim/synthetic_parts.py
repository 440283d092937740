"""Synthetic parts with exact truth for the fitter: surfaces sampled by
:mod:`hardware_sim.surface_samples` and the relations their designer intended, in an arbitrary pose.

Each part is a function of ``(rng, sigma, pose)`` returning a :class:`SyntheticPart`; the pose
(4×4, part → world) is applied to truth and points alike, so nothing is axis-aligned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from fitting import Cone, Constraint, Cylinder, Plane, Primitive, Sphere
from fitting.unit_vectors import tangent_basis

from .surface_samples import sample_cone, sample_cylinder, sample_plane, sample_sphere

__all__ = ["SyntheticPart", "random_pose", "stepped_block", "bored_block", "boss_with_cap",
           "chamfered_block", "PARTS"]


@dataclass
class SyntheticPart:
    """Noisy points, noise-free points, normals and true surface per id; designed relations."""

    truth: dict[str, Primitive]
    points: dict[str, np.ndarray]
    true_points: dict[str, np.ndarray]
    normals: dict[str, np.ndarray]
    constraints: list[Constraint]
    sigma: float
    quantities: dict[str, object] = field(default_factory=dict)  # name -> f(surfaces) -> float


def random_pose(rng) -> np.ndarray:
    """A rotation drawn uniformly and a translation of a few tens of millimetres."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.uniform(-50, 50, 3)
    return pose


def _moved(p: Primitive, pose: np.ndarray) -> Primitive:
    r, t = pose[:3, :3], pose[:3, 3]
    if isinstance(p, Plane):
        n = r @ np.asarray(p.normal)
        return Plane(tuple(n), p.d + n @ t)
    if isinstance(p, Sphere):
        return Sphere(tuple(r @ p.center + t), p.radius)
    if isinstance(p, Cylinder):
        return Cylinder(tuple(r @ p.axis_point + t), tuple(r @ p.axis_direction), p.radius)
    return Cone(tuple(r @ p.apex + t), tuple(r @ p.axis_direction), p.half_angle)


class _Builder:
    def __init__(self, rng, sigma, pose):
        self.rng, self.sigma, self.pose = rng, sigma, pose
        self.part = SyntheticPart({}, {}, {}, {}, [], sigma)

    def add(self, sid, primitive, sample):
        noisy, true, normals = sample
        r, t = self.pose[:3, :3], self.pose[:3, 3]
        self.part.truth[sid] = _moved(primitive, self.pose)
        self.part.points[sid] = noisy @ r.T + t
        self.part.true_points[sid] = true @ r.T + t
        self.part.normals[sid] = normals @ r.T

    def relate(self, ctype, *sids, value=None):
        self.part.constraints.append(Constraint(ctype, tuple(sids), value))


# --- quantities: smooth, sign-invariant functions of fitted surfaces ------------------------------
def plane_gap(a: str, b: str):
    """Distance between two (parallel) planes, mm."""
    def q(s):
        na, nb = np.asarray(s[a].normal), np.asarray(s[b].normal)
        return abs(s[a].d - (na @ nb) * s[b].d)
    return q


def radius(a: str):
    return lambda s: s[a].radius


def half_angle_deg(a: str):
    return lambda s: np.degrees(s[a].half_angle)


def direction_component(a: str, truth: Primitive, k: int):
    """Component k (0, 1) of the fitted direction across the true one (radians, small)."""
    true_dir = np.asarray(truth.normal if isinstance(truth, Plane) else truth.axis_direction)
    basis = tangent_basis(true_dir)

    def q(s):
        u = np.asarray(s[a].normal if isinstance(s[a], Plane) else s[a].axis_direction)
        u = u * np.sign(u @ true_dir)
        return basis[:, k] @ u
    return q


def axis_offset(a: str, truth: Primitive, k: int):
    """Where the fitted axis crosses the plane through the true axis point across the true axis."""
    p0 = np.asarray(truth.axis_point if isinstance(truth, Cylinder) else truth.apex)
    a0 = np.asarray(truth.axis_direction)
    basis = tangent_basis(a0)

    def q(s):
        p = np.asarray(s[a].axis_point if isinstance(s[a], Cylinder) else s[a].apex)
        u = np.asarray(s[a].axis_direction)
        t = -(a0 @ (p - p0)) / (a0 @ u)
        return basis[:, k] @ (p + t * u - p0)
    return q


# --- the parts ------------------------------------------------------------------------------------
def stepped_block(rng, sigma=0.1, pose=None, n=1500) -> SyntheticPart:
    """A 60×40×20 block with a step 8 mm down: six planes, parallels and orthogonals."""
    b = _Builder(rng, sigma, np.eye(4) if pose is None else pose)
    z, x, y = np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    b.add("top", Plane(tuple(z), 20.0), sample_plane(rng, z, 20, n, [15, 20, 20], (30, 40), sigma))
    b.add("step", Plane(tuple(z), 12.0), sample_plane(rng, z, 12, n, [45, 20, 12], (30, 40), sigma))
    b.add("bottom", Plane(tuple(-z), 0.0), sample_plane(rng, -z, 0, n, [30, 20, 0], (60, 40), sigma))
    b.add("left", Plane(tuple(-x), 0.0), sample_plane(rng, -x, 0, n, [0, 20, 10], (40, 20), sigma))
    b.add("right", Plane(tuple(x), 60.0), sample_plane(rng, x, 60, n, [60, 20, 6], (40, 12), sigma))
    b.add("front", Plane(tuple(-y), 0.0), sample_plane(rng, -y, 0, n, [30, 0, 10], (60, 20), sigma))
    b.relate("parallel", "top", "bottom")
    b.relate("parallel", "step", "top")
    b.relate("parallel", "left", "right")
    b.relate("orthogonal", "top", "left")
    b.relate("orthogonal", "top", "front")
    b.relate("orthogonal", "left", "front")
    t = b.part.truth
    b.part.quantities = {
        "thickness": plane_gap("top", "bottom"), "step height": plane_gap("top", "step"),
        "length": plane_gap("left", "right"),
        "top tilt 1": direction_component("top", t["top"], 0),
        "top tilt 2": direction_component("top", t["top"], 1),
        "left tilt": direction_component("left", t["left"], 0),
    }
    return b.part


def bored_block(rng, sigma=0.1, pose=None, n=1500) -> SyntheticPart:
    """A plate with a through bore (r 6, half of it seen) and a 45° countersink, coaxial."""
    b = _Builder(rng, sigma, np.eye(4) if pose is None else pose)
    z = np.array([0, 0, 1.0])
    b.add("top", Plane(tuple(z), 15.0), sample_plane(rng, z, 15, n, [20, 0, 15], (30, 40), sigma))
    b.add("bottom", Plane(tuple(-z), 0.0), sample_plane(rng, -z, 0, n, [20, 0, 0], (30, 40), sigma))
    b.add("bore", Cylinder((0, 0, 0), tuple(z), 6.0),
          sample_cylinder(rng, [0, 0, 0], z, 6.0, n, length=11.0, arc=(0, np.pi), sigma=sigma,
                          inward=True))
    # countersink: apex below the bore, opening upwards, from r = 6 at z = 11 to r = 10 at z = 15
    b.add("sink", Cone((0, 0, 5.0), tuple(z), np.radians(45)),
          sample_cone(rng, [0, 0, 5.0], z, np.radians(45), n, heights=(6.0, 10.0),
                      arc=(0, np.pi), sigma=sigma))
    b.relate("parallel", "top", "bottom")
    b.relate("parallel", "top", "bore")
    b.relate("coaxial", "bore", "sink")
    t = b.part.truth
    b.part.quantities = {
        "thickness": plane_gap("top", "bottom"), "bore radius": radius("bore"),
        "sink angle (deg)": half_angle_deg("sink"),
        "bore x": axis_offset("bore", t["bore"], 0), "bore y": axis_offset("bore", t["bore"], 1),
        "axis tilt": direction_component("bore", t["bore"], 0),
    }
    return b.part


def boss_with_cap(rng, sigma=0.1, pose=None, n=1500) -> SyntheticPart:
    """A cylindrical boss (r 8, a 90° arc seen) on a base plate, ending in a spherical cap
    centred on its axis; the boss axis is along the plate normal."""
    b = _Builder(rng, sigma, np.eye(4) if pose is None else pose)
    z = np.array([0, 0, 1.0])
    b.add("base", Plane(tuple(z), 0.0), sample_plane(rng, z, 0, n, [25, 0, 0], (20, 40), sigma))
    b.add("boss", Cylinder((0, 0, 0), tuple(z), 8.0),
          sample_cylinder(rng, [0, 0, 0], z, 8.0, n, length=20.0, arc=(0, np.pi / 2), sigma=sigma))
    b.add("cap", Sphere((0, 0, 14.0), 10.0),
          sample_sphere(rng, [0, 0, 14.0], 10.0, n, axis=z, max_polar=np.radians(50), sigma=sigma))
    b.relate("parallel", "base", "boss")
    b.relate("concentric", "cap", "boss")
    t = b.part.truth
    b.part.quantities = {
        "boss radius": radius("boss"), "cap radius": radius("cap"),
        "boss x": axis_offset("boss", t["boss"], 0), "boss y": axis_offset("boss", t["boss"], 1),
        "boss tilt": direction_component("boss", t["boss"], 0),
    }
    return b.part


def chamfered_block(rng, sigma=0.1, pose=None, n=1500) -> SyntheticPart:
    """A block whose top edge is cut by a 30° chamfer (angle between chamfer and top face)."""
    b = _Builder(rng, sigma, np.eye(4) if pose is None else pose)
    z, x = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    c = np.array([np.sin(np.radians(30)), 0, np.cos(np.radians(30))])
    b.add("top", Plane(tuple(z), 20.0), sample_plane(rng, z, 20, n, [15, 0, 20], (30, 30), sigma))
    b.add("side", Plane(tuple(x), 40.0), sample_plane(rng, x, 40, n, [40, 0, 8], (30, 16), sigma))
    b.add("chamfer", Plane(tuple(c), float(c @ [35, 0, 20])),
          sample_plane(rng, c, float(c @ [35, 0, 20]), n, [37, 0, 18.8], (30, 5), sigma))
    b.add("bottom", Plane(tuple(-z), 0.0), sample_plane(rng, -z, 0, n, [20, 0, 0], (40, 30), sigma))
    b.add("front", Plane((0, -1.0, 0), 15.0), sample_plane(rng, [0, -1, 0], 15, n, [20, -15, 10],
                                                             (40, 20), sigma))
    b.relate("orthogonal", "top", "side")
    b.relate("parallel", "top", "bottom")
    b.relate("orthogonal", "front", "top")
    b.relate("orthogonal", "front", "side")
    b.relate("orthogonal", "front", "chamfer")
    t = b.part.truth
    b.part.quantities = {
        "chamfer angle (deg)": lambda s: np.degrees(np.arccos(abs(np.asarray(s["chamfer"].normal)
                                                                 @ np.asarray(s["top"].normal)))),
        "thickness": plane_gap("top", "bottom"),
        "side tilt": direction_component("side", t["side"], 0),
    }
    return b.part


def plate_array(rng, n_plates=4, n=1500, sigma=0.1, pose=None) -> SyntheticPart:
    """``n_plates`` plates side by side, each with top, bottom, two ends and a bore (5 surfaces),
    and 10 relations each: within a plate parallels, orthogonals, thickness and length; across
    plates coplanar tops and bottoms, equal bores, parallel ends, bore spacing. A large model for
    speed measurements (some cross-plate relations are redundant, as in a real drawing)."""
    b = _Builder(rng, sigma, np.eye(4) if pose is None else pose)
    z, x = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    for i in range(n_plates):
        x0 = 70.0 * i
        b.add(f"top{i}", Plane(tuple(z), 10.0), sample_plane(rng, z, 10, n, [x0 + 25, 0, 10], (30, 40), sigma))
        b.add(f"bottom{i}", Plane(tuple(-z), 0.0), sample_plane(rng, -z, 0, n, [x0 + 25, 0, 0], (30, 40), sigma))
        b.add(f"left{i}", Plane(tuple(-x), -x0), sample_plane(rng, -x, -x0, n, [x0, 0, 5], (40, 10), sigma))
        b.add(f"right{i}", Plane(tuple(x), x0 + 50), sample_plane(rng, x, x0 + 50, n, [x0 + 50, 0, 5], (40, 10), sigma))
        b.add(f"bore{i}", Cylinder((x0 + 25, 0, 0), tuple(z), 4.0),
              sample_cylinder(rng, [x0 + 25, 0, 0], z, 4.0, n, length=10, arc=(0, np.pi), sigma=sigma, inward=True))
        b.relate("parallel", f"top{i}", f"bottom{i}")
        b.relate("distance", f"top{i}", f"bottom{i}", value=10.0)
        b.relate("parallel", f"left{i}", f"right{i}")
        b.relate("distance", f"left{i}", f"right{i}", value=50.0)
        b.relate("orthogonal", f"top{i}", f"left{i}")
        b.relate("parallel", f"top{i}", f"bore{i}")
        if i:
            b.relate("coplanar", f"top{i}", "top0")
            b.relate("coplanar", f"bottom{i}", "bottom0")
            b.relate("equal_radius", f"bore{i}", "bore0")
            b.relate("parallel", f"left{i}", "left0")
            b.relate("distance", f"bore{i}", f"bore{i - 1}", value=70.0)
    b.part.quantities = {"bore radius": radius("bore0"), "thickness": plane_gap("top0", "bottom0")}
    return b.part


PARTS = {"stepped_block": stepped_block, "bored_block": bored_block,
         "boss_with_cap": boss_with_cap, "chamfered_block": chamfered_block}
