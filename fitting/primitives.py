"""Surface primitives: plane, sphere, cylinder, cone.

Each primitive is a dataclass of named parameters (millimetres, radians, in whatever frame the
points are given) and a set of class methods that work on its flat parameter vector ``theta``, which
is what the solvers use:

========  =====================================  ====  ===
type      theta                                  dim   dof
========  =====================================  ====  ===
plane     normal n (3), offset d                  4     3
sphere    centre c (3), radius ρ                  4     4
cylinder  axis a (3), axis point p (3), radius ρ  7     5
cone      apex v (3), axis a (3), half-angle α    7     6
========  =====================================  ====  ===

``distance`` is the signed geometric (orthogonal) distance of points to the surface and
``jacobian`` its analytic derivative with respect to ``theta``. The class methods also take stacks:
``theta`` (..., dim) with ``points`` (..., n, 3), one surface per stack entry (many small fits at
once, as segmentation scores its candidates). Unit vectors live on the sphere: a
chart at ``theta0`` maps a tangent step ``delta`` (``dof`` values) to parameters (``retract``); the
cylinder's axis point moves only across the axis, which pins its free slide along it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .unit_vectors import along, length, norm, retract, retract_jacobian, tangent_basis

__all__ = ["Primitive", "Plane", "Sphere", "Cylinder", "Cone", "PRIMITIVES", "FIELDS", "to_fields",
           "from_fields"]

_EPS = 1e-12


def _cat(*parts) -> np.ndarray:
    """Concatenate scalars and arrays into one parameter vector (faster than ``np.r_``)."""
    return np.concatenate([np.atleast_1d(p) for p in parts]).astype(float)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / norm(v)


def _ones(points: np.ndarray) -> np.ndarray:
    """A column of ones (..., n, 1) beside ``points`` (..., n, 3)."""
    return np.ones(points.shape[:-1] + (1,))


def _chart(theta0: np.ndarray, dim: int, dof: int) -> np.ndarray:
    """Zeros of a chart's Jacobian (..., dim, dof) for ``theta0`` (..., dim)."""
    return np.zeros(theta0.shape[:-1] + (dim, dof))


def _height_radius(w: np.ndarray, a: np.ndarray):
    """Offsets ``w`` (..., n, 3) from a point of an axis of unit direction ``a`` (..., 3): the
    height along the axis h (..., n), the radial offset (..., n, 3) and its length ρ (..., n)."""
    h = along(w, a)
    q = w - h[..., None] * a[..., None, :]
    return h, q, length(q)


def _about_axis(w: np.ndarray, a: np.ndarray):
    """``w`` taken apart about the axis (:func:`_height_radius`): ``w``, the height h, the unit
    radial direction (..., n, 3) and the radial distance ρ."""
    h, q, rho = _height_radius(w, a)
    return w, h, q / np.maximum(rho, _EPS)[..., None], rho


@dataclass(frozen=True)
class Primitive:
    """Common interface of the four surface types (class methods on the vector ``theta``)."""

    kind: ClassVar[str]
    dim: ClassVar[int]
    dof: ClassVar[int]
    # Where the features that constraints act on sit in theta (None: the type has no such feature).
    DIRECTION: ClassVar[slice | None] = None
    POINT: ClassVar[slice | None] = None
    RADIUS: ClassVar[int | None] = None
    OFFSET: ClassVar[int | None] = None
    HALF_ANGLE: ClassVar[int | None] = None

    @classmethod
    def from_vector(cls, theta: np.ndarray) -> "Primitive":
        raise NotImplementedError

    def to_vector(self) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def distance(cls, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def normals(cls, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Unit normals (n, 3) at (near-surface) ``points``: the gradient of ``distance``."""
        raise NotImplementedError

    @classmethod
    def jacobian(cls, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def chart_basis(cls, theta: np.ndarray) -> np.ndarray | None:
        """Tangent basis (3, 2) of the unit vector at ``theta``, or None for a sphere."""
        return None if cls.DIRECTION is None else tangent_basis(theta[..., cls.DIRECTION])

    @classmethod
    def retract(cls, theta0: np.ndarray, basis, delta: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def retract_jacobian(cls, theta0: np.ndarray, basis, delta: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def canonical(cls, theta: np.ndarray) -> np.ndarray:
        """The same surface with unit vectors normalised and free slides pinned."""
        theta = np.array(theta, dtype=float)
        if cls.DIRECTION is not None:
            theta[..., cls.DIRECTION] = _unit(theta[..., cls.DIRECTION])
        return theta

    @classmethod
    def shifted(cls, theta: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Parameters of the same surface in a frame whose origin sits at ``origin`` (x' = x - origin)."""
        theta = np.array(theta, dtype=float)
        if cls.POINT is not None:
            theta[..., cls.POINT] -= origin
        if cls.OFFSET is not None:
            theta[..., cls.OFFSET] -= np.sum(theta[..., cls.DIRECTION] * origin, axis=-1)
        return cls.canonical(theta)

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Signed orthogonal distance (mm) of ``points`` (n, 3) to this surface."""
        return self.distance(self.to_vector(), np.asarray(points, dtype=float))


@dataclass(frozen=True)
class Plane(Primitive):
    """Plane ``n·x = d``: unit ``normal``, offset ``d`` (mm)."""

    normal: tuple
    d: float
    kind: ClassVar[str] = "plane"
    dim: ClassVar[int] = 4
    dof: ClassVar[int] = 3
    DIRECTION: ClassVar[slice] = slice(0, 3)
    OFFSET: ClassVar[int] = 3

    @classmethod
    def from_vector(cls, theta):
        return cls(tuple(_unit(theta[:3])), float(theta[3]))

    def to_vector(self):
        return _cat(_unit(self.normal), self.d)

    @classmethod
    def distance(cls, theta, points):
        return along(points, theta[..., :3]) - theta[..., 3:4]

    @classmethod
    def normals(cls, theta, points):
        return np.broadcast_to(theta[..., None, :3], points.shape)

    @classmethod
    def jacobian(cls, theta, points):
        return np.concatenate([points, -_ones(points)], axis=-1)

    @classmethod
    def retract(cls, theta0, basis, delta):
        return np.concatenate([retract(theta0[..., :3], basis, delta[..., :2]),
                               theta0[..., 3:4] + delta[..., 2:3]], axis=-1)

    @classmethod
    def retract_jacobian(cls, theta0, basis, delta):
        g = _chart(theta0, 4, 3)
        g[..., :3, :2] = retract_jacobian(theta0[..., :3], basis, delta[..., :2])
        g[..., 3, 2] = 1.0
        return g


@dataclass(frozen=True)
class Sphere(Primitive):
    """Sphere: ``center`` (mm), ``radius`` (mm)."""

    center: tuple
    radius: float
    kind: ClassVar[str] = "sphere"
    dim: ClassVar[int] = 4
    dof: ClassVar[int] = 4
    POINT: ClassVar[slice] = slice(0, 3)
    RADIUS: ClassVar[int] = 3

    @classmethod
    def from_vector(cls, theta):
        return cls(tuple(np.asarray(theta[:3], float)), float(theta[3]))

    def to_vector(self):
        return _cat(np.asarray(self.center, float), self.radius)

    @classmethod
    def distance(cls, theta, points):
        return length(points - theta[..., None, :3]) - theta[..., 3:4]

    @classmethod
    def normals(cls, theta, points):
        w = points - theta[..., None, :3]
        return w / np.maximum(norm(w), _EPS)

    @classmethod
    def jacobian(cls, theta, points):
        return np.concatenate([-cls.normals(theta, points), -_ones(points)], axis=-1)

    @classmethod
    def retract(cls, theta0, basis, delta):
        return theta0 + delta

    @classmethod
    def retract_jacobian(cls, theta0, basis, delta):
        return np.broadcast_to(np.eye(4), theta0.shape[:-1] + (4, 4))


@dataclass(frozen=True)
class Cylinder(Primitive):
    """Cylinder: ``axis_point`` (mm), unit ``axis_direction``, ``radius`` (mm)."""

    axis_point: tuple
    axis_direction: tuple
    radius: float
    kind: ClassVar[str] = "cylinder"
    dim: ClassVar[int] = 7
    dof: ClassVar[int] = 5
    DIRECTION: ClassVar[slice] = slice(0, 3)
    POINT: ClassVar[slice] = slice(3, 6)
    RADIUS: ClassVar[int] = 6

    @classmethod
    def from_vector(cls, theta):
        return cls(tuple(np.asarray(theta[3:6], float)), tuple(_unit(theta[:3])), float(theta[6]))

    def to_vector(self):
        return self.canonical(_cat(_unit(self.axis_direction), np.asarray(self.axis_point, float),
                                    self.radius))

    @classmethod
    def canonical(cls, theta):
        theta = super().canonical(theta)
        a = theta[..., :3]
        # the axis point closest to the frame's origin
        theta[..., 3:6] -= np.sum(theta[..., 3:6] * a, axis=-1, keepdims=True) * a
        return theta

    @classmethod
    def _radial(cls, theta, points):
        return _about_axis(points - theta[..., None, 3:6], theta[..., :3])

    @classmethod
    def distance(cls, theta, points):
        return _height_radius(points - theta[..., None, 3:6], theta[..., :3])[2] - theta[..., 6:7]

    @classmethod
    def normals(cls, theta, points):
        return cls._radial(theta, points)[2]

    @classmethod
    def jacobian(cls, theta, points):
        _, h, u, _ = cls._radial(theta, points)
        return np.concatenate([-h[..., None] * u, -u, -_ones(points)], axis=-1)

    @classmethod
    def retract(cls, theta0, basis, delta):
        return np.concatenate([retract(theta0[..., :3], basis, delta[..., :2]),
                               theta0[..., 3:6] + (basis @ delta[..., 2:4, None])[..., 0],
                               theta0[..., 6:7] + delta[..., 4:5]], axis=-1)

    @classmethod
    def retract_jacobian(cls, theta0, basis, delta):
        g = _chart(theta0, 7, 5)
        g[..., :3, :2] = retract_jacobian(theta0[..., :3], basis, delta[..., :2])
        g[..., 3:6, 2:4] = basis
        g[..., 6, 4] = 1.0
        return g


@dataclass(frozen=True)
class Cone(Primitive):
    """Cone: ``apex`` (mm), unit ``axis_direction`` pointing from the apex into the cone,
    ``half_angle`` (radians)."""

    apex: tuple
    axis_direction: tuple
    half_angle: float
    kind: ClassVar[str] = "cone"
    dim: ClassVar[int] = 7
    dof: ClassVar[int] = 6
    DIRECTION: ClassVar[slice] = slice(3, 6)
    POINT: ClassVar[slice] = slice(0, 3)
    HALF_ANGLE: ClassVar[int] = 6

    @classmethod
    def from_vector(cls, theta):
        return cls(tuple(np.asarray(theta[:3], float)), tuple(_unit(theta[3:6])), float(theta[6]))

    def to_vector(self):
        return _cat(np.asarray(self.apex, float), _unit(self.axis_direction), self.half_angle)

    @classmethod
    def _parts(cls, theta, points):
        return _about_axis(points - theta[..., None, :3], theta[..., 3:6])

    @classmethod
    def distance(cls, theta, points):
        h, _, rho = _height_radius(points - theta[..., None, :3], theta[..., 3:6])
        return rho * np.cos(theta[..., 6:7]) - h * np.sin(theta[..., 6:7])

    @classmethod
    def normals(cls, theta, points):
        u = cls._parts(theta, points)[2]
        alpha = theta[..., None, 6:7]
        return np.cos(alpha) * u - np.sin(alpha) * theta[..., None, 3:6]

    @classmethod
    def jacobian(cls, theta, points):
        w, h, u, rho = cls._parts(theta, points)
        ca, sa = np.cos(theta[..., 6:7]), np.sin(theta[..., 6:7])
        a = theta[..., None, 3:6]
        d_apex = -(ca[..., None] * u - sa[..., None] * a)
        d_axis = -ca[..., None] * h[..., None] * u - sa[..., None] * w
        d_alpha = -rho * sa - h * ca
        return np.concatenate([d_apex, d_axis, d_alpha[..., None]], axis=-1)

    @classmethod
    def retract(cls, theta0, basis, delta):
        return np.concatenate([theta0[..., :3] + delta[..., :3],
                               retract(theta0[..., 3:6], basis, delta[..., 3:5]),
                               theta0[..., 6:7] + delta[..., 5:6]], axis=-1)

    @classmethod
    def retract_jacobian(cls, theta0, basis, delta):
        g = _chart(theta0, 7, 6)
        g[..., :3, :3] = np.eye(3)
        g[..., 3:6, 3:5] = retract_jacobian(theta0[..., 3:6], basis, delta[..., 3:5])
        g[..., 6, 5] = 1.0
        return g


PRIMITIVES: dict[str, type[Primitive]] = {p.kind: p for p in (Plane, Sphere, Cylinder, Cone)}

# model.json's field names for each type, with where each sits in theta (angles in degrees there).
FIELDS: dict[str, list[tuple[str, slice | int]]] = {
    "plane": [("normal", slice(0, 3)), ("d", 3)],
    "sphere": [("center", slice(0, 3)), ("radius", 3)],
    "cylinder": [("axis_direction", slice(0, 3)), ("axis_point", slice(3, 6)), ("radius", 6)],
    "cone": [("apex", slice(0, 3)), ("axis_direction", slice(3, 6)), ("half_angle_deg", 6)],
}


def to_fields(kind: str, vector: np.ndarray) -> dict:
    """A parameter vector (or its standard deviations) as model.json's named fields. A cone of
    negative half-angle (a fit may end there: the same points, normals and signed distances)
    is given as the cone about the reversed axis, with a positive one."""
    if kind == "cone" and vector[6] < 0:
        vector = np.array(vector, dtype=float)
        vector[3:7] *= -1.0
    out = {}
    for name, index in FIELDS[kind]:
        value = vector[index]
        if name.endswith("_deg"):
            value = np.degrees(value)
        out[name] = value.tolist() if isinstance(value, np.ndarray) else float(value)
    return out


def from_fields(fields: dict) -> Primitive:
    """A primitive from model.json-style named fields (with ``type``)."""
    kind = PRIMITIVES[fields["type"]]
    theta = np.zeros(kind.dim)
    for name, index in FIELDS[fields["type"]]:
        value = np.asarray(fields[name], float)
        theta[index] = np.radians(value) if name.endswith("_deg") else value
    return kind.from_vector(kind.canonical(theta))
