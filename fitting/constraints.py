"""Geometric relations between surfaces, each a factor in the sense of GTSAM: the surfaces it
touches, a residual vector that is zero when the relation holds, and its analytic Jacobian.

Residuals are in minimal form, so that the stacked constraint Jacobian has full row rank at a
feasible point (what SQP needs): *parallel* is two rows (the cross product projected on a basis
orthogonal to the first direction, fixed when the constraint is ``prepare``-d at the current
estimate), *orthogonal* one row, *coaxial* four. Direction signs (a normal may point either way)
are also fixed at ``prepare``. Rows are in their natural units: cosines and sines for directions
(``"angle"``), millimetres for offsets and radii (``"length"``); ``value`` is millimetres for
lengths and radians for angles.

========================  =========================================  ====
type                      surfaces                                    rows
========================  =========================================  ====
parallel                  two with a direction (plane, cyl, cone)     2
orthogonal                two with a direction                        1
angle (value)             two with a direction; acute line angle      1
coplanar                  plane, plane                                3
distance (value)          plane-plane, cyl-cyl (parallel axes),       1-3
                          plane-sphere, plane-cyl (axis ∥ plane),
                          sphere-sphere
equal_distance            plane, plane, plane, plane (pairs ∥)        5
coaxial                   two of cylinder / cone                      4
concentric                sphere-sphere, or sphere and cyl / cone     2-3
axis_in_plane             plane, cylinder / cone                      2
equal_radius              two of sphere / cylinder                    1
radius (value)            sphere / cylinder                           1
half_angle (value)        cone                                        1
tangent                   plane-cyl, plane-sphere, cyl-cyl            1-3
symmetric                 (plane, plane, mirror plane) or             5 / 3
                          (sphere, sphere, mirror plane)
========================  =========================================  ====
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .errors import ConstraintError
from .primitives import PRIMITIVES, Primitive
from .unit_vectors import cross, skew, tangent_basis

__all__ = ["Constraint", "CONSTRAINT_TYPES", "make_constraint"]

# One block of residual rows: (residual (m,), {surface position: jacobian (m, dim)}, units).
Block = tuple[np.ndarray, dict[int, np.ndarray], list[str]]


@lru_cache(maxsize=None)
def _selection(primitive: type[Primitive], name: str) -> np.ndarray:
    """Selection matrix (rows, dim) of the feature ``name`` (DIRECTION, POINT, ...) of theta."""
    index = getattr(primitive, name)
    rows = np.atleast_1d(np.arange(primitive.dim)[index])
    sel = np.zeros((len(rows), primitive.dim))
    sel[np.arange(len(rows)), rows] = 1.0
    sel.flags.writeable = False
    return sel


class _Surfaces:
    """Feature access for the surfaces a constraint touches (their types and current vectors)."""

    def __init__(self, kinds: list[type[Primitive]], thetas: list[np.ndarray]):
        self.kinds, self.thetas = kinds, thetas

    def direction(self, i):
        p = self.kinds[i]
        return self.thetas[i][p.DIRECTION], _selection(p, "DIRECTION")

    def point(self, i):
        p = self.kinds[i]
        return self.thetas[i][p.POINT], _selection(p, "POINT")

    def scalar(self, i, name):
        """A scalar feature as a term: (value, {i: gradient})."""
        p = self.kinds[i]
        return self.thetas[i][getattr(p, name)], {i: _selection(p, name)[0]}


def _row(value: float, jac: dict[int, np.ndarray], unit: str) -> Block:
    return np.array([value]), {k: np.atleast_2d(v) for k, v in jac.items()}, [unit]


def _add(*terms: tuple[float, dict[int, np.ndarray]]) -> tuple[float, dict[int, np.ndarray]]:
    """Sum of scalar terms with their gradients."""
    value, jac = 0.0, {}
    for v, g in terms:
        value += v
        for k, gk in g.items():
            jac[k] = jac.get(k, 0) + gk
    return value, jac


def _scaled(term, factor: float):
    v, g = term
    return factor * v, {k: factor * gk for k, gk in g.items()}


def _const(value: float):
    return value, {}


def _parallel(s: _Surfaces, i: int, j: int, basis: np.ndarray) -> Block:
    ui, ei = s.direction(i)
    uj, ej = s.direction(j)
    r = basis.T @ cross(ui, uj)
    return r, {i: -basis.T @ skew(uj) @ ei, j: basis.T @ skew(ui) @ ej}, ["angle"] * 2


def _dot(s: _Surfaces, i: int, j: int, sign: float, target: float) -> Block:
    ui, ei = s.direction(i)
    uj, ej = s.direction(j)
    return (np.array([sign * ui @ uj - target]),
            {i: sign * (uj @ ei)[None], j: sign * (ui @ ej)[None]}, ["angle"])


def _plane_gap(s: _Surfaces, i: int, j: int, sign: float) -> tuple[float, dict[int, np.ndarray]]:
    """Signed gap ``sign·d_j − d_i`` between planes i and j (normals with n_i ≈ sign·n_j)."""
    return _add(_scaled(s.scalar(j, "OFFSET"), sign), _scaled(s.scalar(i, "OFFSET"), -1.0))


def _point_plane(s: _Surfaces, plane: int, j: int) -> tuple[float, dict[int, np.ndarray]]:
    """Signed distance ``n·P − d`` of surface j's point feature from the plane."""
    n, en = s.direction(plane)
    point, ep = s.point(j)
    return _add((n @ point, {plane: point @ en, j: n @ ep}),
                _scaled(s.scalar(plane, "OFFSET"), -1.0))


def _point_on_line(s: _Surfaces, line: int, j: int, basis: np.ndarray) -> Block:
    a, ea = s.direction(line)
    p, ep = s.point(line)
    q, eq = s.point(j)
    w = q - p
    r = basis.T @ cross(a, w)
    jac = {line: -basis.T @ skew(w) @ ea - basis.T @ skew(a) @ ep}
    jac[j] = jac.get(j, 0) + basis.T @ skew(a) @ eq
    return r, jac, ["length"] * 2


def _axis_gap(s: _Surfaces, i: int, j: int) -> tuple[float, dict[int, np.ndarray]]:
    """Distance between the axis of i and the axis point of j (axes parallel)."""
    a, ea = s.direction(i)
    p, ep = s.point(i)
    q, eq = s.point(j)
    w = q - p
    c = cross(a, w)
    norm = max(np.linalg.norm(c), 1e-12)
    u = c / norm
    return norm, {i: -u @ skew(w) @ ea - u @ skew(a) @ ep, j: u @ skew(a) @ eq}


def _sign(x: float) -> float:
    return 1.0 if x >= 0 else -1.0


@dataclass
class Constraint:
    """One relation between surfaces.

    Parameters
    ----------
    type : name from :data:`CONSTRAINT_TYPES`.
    surfaces : surface ids, in the order the type expects.
    value : millimetres for lengths, radians for angles; None where the type takes none.
    source : ``"user"`` or ``"discovered"``.
    """

    type: str
    surfaces: tuple[str, ...]
    value: float | None = None
    source: str = "user"
    _frame: dict = field(default_factory=dict, repr=False, compare=False)

    # --- set-up -------------------------------------------------------------------------------
    def check(self, kinds: list[str]) -> None:
        """Raise :class:`ConstraintError` if the surface types or the value do not fit."""
        spec = CONSTRAINT_TYPES.get(self.type)
        if spec is None:
            raise ConstraintError(f"unknown constraint type {self.type!r}; known types: "
                                  + ", ".join(sorted(CONSTRAINT_TYPES)))
        signatures, needs_value = spec
        if tuple(kinds) not in signatures and tuple(kinds[::-1]) not in signatures:
            allowed = "; ".join(" + ".join(sig) for sig in signatures)
            raise ConstraintError(
                f"{self.describe()}: cannot relate surface types {' + '.join(kinds)}; "
                f"'{self.type}' takes {allowed}")
        if needs_value and self.value is None:
            raise ConstraintError(f"{self.describe()}: needs a value "
                                  "(value = millimetres, or value_deg = degrees)")
        if not needs_value and self.value is not None:
            raise ConstraintError(f"{self.describe()}: takes no value")
        if self.type == "angle" and not 0 < self.value < np.pi / 2:
            raise ConstraintError(f"{self.describe()}: angle must lie strictly between 0 and 90 "
                                  "degrees (use parallel or orthogonal for 0 and 90)")
        if self.type in ("distance", "radius") and self.value < 0:
            raise ConstraintError(f"{self.describe()}: a {self.type} cannot be negative")

    def describe(self) -> str:
        text = f"{self.type}({', '.join(self.surfaces)})"
        if self.value is not None:
            shown = np.degrees(self.value) if self.type in ANGLE_VALUED else self.value
            text += f" = {shown:g}" + (" deg" if self.type in ANGLE_VALUED else " mm")
        return text

    def prepare(self, kinds: list[type[Primitive]], thetas: list[np.ndarray],
                bases: list[np.ndarray | None] | None = None) -> None:
        """Take reference bases from the current estimate ``thetas`` (called at every chart), and
        the orientation signs (which way a normal points, which side a plane lies) the first time.
        ``bases``: the tangent bases of the surfaces' directions at ``thetas``, if already known.

        Bases orthogonal to the current directions keep the minimal forms exact: with ``B ⊥ u_a``,
        ``Bᵀ(u_a × u_b) = 0`` holds exactly when the directions are parallel.
        """
        self._kinds = kinds
        if bases is None:
            bases = [None if k.DIRECTION is None else tangent_basis(t[k.DIRECTION])
                     for k, t in zip(kinds, thetas)]
        bases = {f"basis{i}": b for i, b in enumerate(bases) if b is not None}
        if self._frame.get("oriented"):
            self._frame.update(bases)
            return
        frame = dict(bases, oriented=True)
        dirs = [thetas[i][k.DIRECTION] if k.DIRECTION is not None else None
                for i, k in enumerate(kinds)]
        if len(kinds) >= 2 and dirs[0] is not None and dirs[1] is not None:
            frame["s01"] = _sign(dirs[0] @ dirs[1])
        if len(kinds) >= 4:
            frame["s23"] = _sign(dirs[2] @ dirs[3])
        self._frame = frame
        for key, value in self._signed_terms(_Surfaces(kinds, thetas)).items():
            frame[key] = _sign(value)

    def _signed_terms(self, s: _Surfaces) -> dict[str, float]:
        t, k = self.type, [p.kind for p in self._kinds]
        f = self._frame
        if t in ("distance", "equal_distance", "tangent", "symmetric") and k[0] == k[1] == "plane":
            out = {"g01": _plane_gap(s, 0, 1, f["s01"])[0]}
            if t == "equal_distance":
                out["g23"] = _plane_gap(s, 2, 3, f["s23"])[0]
            if t == "symmetric":
                out["s02"] = s.direction(0)[0] @ s.direction(2)[0]
                out["s12"] = s.direction(1)[0] @ s.direction(2)[0]
            return out
        if t in ("distance", "tangent") and k[0] == "plane":
            return {"g01": _point_plane(s, 0, 1)[0]}
        if t == "tangent" and k == ["cylinder", "cylinder"]:
            ri, rj = s.scalar(0, "RADIUS")[0], s.scalar(1, "RADIUS")[0]
            gap = _axis_gap(s, 0, 1)[0]
            external = abs(gap - (ri + rj)) <= abs(gap - abs(ri - rj))
            # +1: the axes are ri + rj apart (outside each other); else ±(ri − rj) (one inside).
            return {"radii_sign": 1.0 if external else 2.0 * (ri >= rj) - 1.0,
                    "external": 1.0 if external else -1.0}
        return {}

    # --- evaluation ---------------------------------------------------------------------------
    def blocks(self, thetas: list[np.ndarray]) -> list[Block]:
        s = _Surfaces(self._kinds, thetas)
        f, t, v = self._frame, self.type, self.value
        k = [p.kind for p in self._kinds]
        b0 = f.get("basis0")
        if t == "parallel":
            return [_parallel(s, 0, 1, b0)]
        if t == "orthogonal":
            return [_dot(s, 0, 1, 1.0, 0.0)]
        if t == "angle":
            return [_dot(s, 0, 1, f["s01"], np.cos(v))]
        if t == "coplanar":
            return [_parallel(s, 0, 1, b0), _row(*_plane_gap(s, 0, 1, f["s01"]), "length")]
        if t == "distance":
            if k == ["plane", "plane"]:
                gap = _scaled(_plane_gap(s, 0, 1, f["s01"]), f["g01"])
                return [_parallel(s, 0, 1, b0), _row(*_add(gap, _const(-v)), "length")]
            if k[0] == "plane":
                gap = _add(_scaled(_point_plane(s, 0, 1), f["g01"]), _const(-v))
                rows = [_row(*gap, "length")]
                if k[1] != "sphere":
                    rows.insert(0, _dot(s, 0, 1, 1.0, 0.0))
                return rows
            if k == ["sphere", "sphere"]:
                c0, e0 = s.point(0)
                c1, e1 = s.point(1)
                w = c1 - c0
                u = w / max(np.linalg.norm(w), 1e-12)
                return [_row(np.linalg.norm(w) - v, {0: -u @ e0, 1: u @ e1}, "length")]
            return [_parallel(s, 0, 1, b0), _row(*_add(_axis_gap(s, 0, 1), _const(-v)), "length")]
        if t == "equal_distance":
            g01 = _scaled(_plane_gap(s, 0, 1, f["s01"]), f["g01"])
            g23 = _scaled(_plane_gap(s, 2, 3, f["s23"]), -f["g23"])
            return [_parallel(s, 0, 1, b0), _parallel(s, 2, 3, f["basis2"]),
                    _row(*_add(g01, g23), "length")]
        if t == "coaxial":
            return [_parallel(s, 0, 1, b0), _point_on_line(s, 0, 1, b0)]
        if t == "concentric":
            if k == ["sphere", "sphere"]:
                c0, e0 = s.point(0)
                c1, e1 = s.point(1)
                return [(c1 - c0, {0: -e0, 1: e1}, ["length"] * 3)]
            line, centre = (0, 1) if k[0] != "sphere" else (1, 0)
            return [_point_on_line(s, line, centre, f[f"basis{line}"])]
        if t == "axis_in_plane":
            return [_dot(s, 0, 1, 1.0, 0.0), _row(*_point_plane(s, 0, 1), "length")]
        if t == "equal_radius":
            return [_row(*_add(s.scalar(0, "RADIUS"), _scaled(s.scalar(1, "RADIUS"), -1.0)),
                         "length")]
        if t == "radius":
            return [_row(*_add(s.scalar(0, "RADIUS"), _const(-v)), "length")]
        if t == "half_angle":
            return [_row(*_add(s.scalar(0, "HALF_ANGLE"), _const(-v)), "angle")]
        if t == "tangent":
            if k[0] == "plane":
                gap = _add(_scaled(_point_plane(s, 0, 1), f["g01"]),
                           _scaled(s.scalar(1, "RADIUS"), -1.0))
                rows = [_row(*gap, "length")]
                if k[1] == "cylinder":
                    rows.insert(0, _dot(s, 0, 1, 1.0, 0.0))
                return rows
            # external: gap = r0 + r1; internal: gap = sign·(r0 − r1).
            radii = _scaled(_add(s.scalar(0, "RADIUS"),
                                 _scaled(s.scalar(1, "RADIUS"), f["external"])), f["radii_sign"])
            return [_parallel(s, 0, 1, b0),
                    _row(*_add(_axis_gap(s, 0, 1), _scaled(radii, -1.0)), "length")]
        if t == "symmetric":
            if k[0] == "plane":
                mid = _add(_scaled(_plane_gap(s, 2, 0, f["s02"]), 1.0),
                           _scaled(_plane_gap(s, 2, 1, f["s12"]), 1.0))
                return [_parallel(s, 2, 0, f["basis2"]), _parallel(s, 2, 1, f["basis2"]),
                        _row(*mid, "length")]
            return [self._mirrored_centres(s)]
        raise AssertionError(t)

    @staticmethod
    def _mirrored_centres(s: _Surfaces) -> Block:
        """Centre of sphere 1 minus the mirror image of sphere 0's centre in plane 2."""
        c0, e0 = s.point(0)
        c1, e1 = s.point(1)
        n, en = s.direction(2)
        d, gd = s.scalar(2, "OFFSET")
        gd = gd[2]
        h = n @ c0 - d
        r = c1 - c0 + 2 * h * n
        jac = {0: -(np.eye(3) - 2 * np.outer(n, n)) @ e0, 1: e1,
               2: 2 * (np.outer(n, c0) + h * np.eye(3)) @ en - 2 * np.outer(n, gd)}
        return r, jac, ["length"] * 3

    def evaluate(self, thetas: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
        """Residual rows, Jacobian blocks (rows, dim_s) per touched surface, and row units."""
        blocks = self.blocks(thetas)
        res = np.concatenate([b[0] for b in blocks])
        jac = [np.zeros((len(res), kind.dim)) for kind in self._kinds]
        row = 0
        for r, parts, _ in blocks:
            for i, g in parts.items():
                jac[i][row:row + len(r)] += g
            row += len(r)
        return res, jac, [u for b in blocks for u in b[2]]

    def residual(self, thetas: list[np.ndarray]) -> np.ndarray:
        """Residual rows at ``thetas`` (one ambient vector per touched surface)."""
        return np.concatenate([b[0] for b in self.blocks(thetas)])

    def jacobian(self, thetas: list[np.ndarray]) -> list[np.ndarray]:
        """Jacobian blocks (rows, dim_s), one per touched surface, in ``surfaces`` order."""
        return self.evaluate(thetas)[1]


_DIRECTED = ("plane", "cylinder", "cone")
_AXES = ("cylinder", "cone")
_ROUND = ("sphere", "cylinder")


def _pairs(first, second) -> set[tuple[str, ...]]:
    return {(a, b) for a in first for b in second}


ANGLE_VALUED = {"angle", "half_angle"}
# type -> (allowed surface-type signatures (either order for two), takes a value)
CONSTRAINT_TYPES: dict[str, tuple[set[tuple[str, ...]], bool]] = {
    "parallel": (_pairs(_DIRECTED, _DIRECTED), False),
    "orthogonal": (_pairs(_DIRECTED, _DIRECTED), False),
    "angle": (_pairs(_DIRECTED, _DIRECTED), True),
    "coplanar": ({("plane", "plane")}, False),
    "distance": ({("plane", "plane"), ("cylinder", "cylinder"), ("plane", "sphere"),
                  ("plane", "cylinder"), ("sphere", "sphere")}, True),
    "equal_distance": ({("plane",) * 4}, False),
    "coaxial": (_pairs(_AXES, _AXES), False),
    "concentric": ({("sphere", "sphere")} | _pairs(("sphere",), _AXES), False),
    "axis_in_plane": (_pairs(("plane",), _AXES), False),
    "equal_radius": (_pairs(_ROUND, _ROUND), False),
    "radius": ({("sphere",), ("cylinder",)}, True),
    "half_angle": ({("cone",)}, True),
    "tangent": ({("plane", "cylinder"), ("plane", "sphere"), ("cylinder", "cylinder")}, False),
    "symmetric": ({("plane", "plane", "plane"), ("sphere", "sphere", "plane")}, False),
}


def make_constraint(type: str, surfaces, kinds: dict[str, str], value: float | None = None,
                    source: str = "user") -> Constraint:
    """Build and check a constraint; ``kinds`` maps surface id -> type name.

    Two-surface constraints given in the other order (``tangent(cylinder, plane)``) are put in the
    order the residuals expect (plane first).
    """
    surfaces = tuple(surfaces)
    missing = [sid for sid in surfaces if sid not in kinds]
    if missing:
        raise ConstraintError(f"{type}({', '.join(surfaces)}): no surface {', '.join(missing)} "
                              f"in the model (surfaces: {', '.join(kinds) or 'none'})")
    if type in CONSTRAINT_TYPES and len(surfaces) == 2:
        sig = (kinds[surfaces[0]], kinds[surfaces[1]])
        if sig not in CONSTRAINT_TYPES[type][0] and sig[::-1] in CONSTRAINT_TYPES[type][0]:
            surfaces = surfaces[::-1]
    c = Constraint(type, surfaces, None if value is None else float(value), source)
    if type in CONSTRAINT_TYPES:
        sig_len = len(next(iter(CONSTRAINT_TYPES[type][0])))
        if len(surfaces) != sig_len:
            raise ConstraintError(f"{c.describe()}: takes {sig_len} surfaces, got {len(surfaces)}")
    c.check([kinds[sid] for sid in surfaces])
    assert all(k in PRIMITIVES for k in (kinds[sid] for sid in surfaces))
    return c
