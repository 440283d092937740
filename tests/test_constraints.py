"""Every constraint: zero residual where the relation holds, non-zero where it does not, and an
analytic Jacobian equal to the numeric one."""

import numpy as np
import pytest

from fitting import CONSTRAINT_TYPES, PRIMITIVES, ConstraintError, make_constraint
from fitting.primitives import Cylinder

RNG = np.random.default_rng(3)
Z = np.array([0.0, 0.0, 1.0])
X = np.array([1.0, 0.0, 0.0])
DIAG = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)


def plane(n, d):
    n = np.asarray(n, float)
    return ("plane", np.r_[n / np.linalg.norm(n), d])


def cyl(p, a, r):
    a = np.asarray(a, float)
    return ("cylinder", Cylinder.canonical(np.r_[a / np.linalg.norm(a), p, r]))


def sph(c, r):
    return ("sphere", np.r_[c, r])


def cone(v, a, alpha):
    a = np.asarray(a, float)
    return ("cone", np.r_[v, a / np.linalg.norm(a), alpha])


# (type, value, surfaces that satisfy it exactly)
SATISFIED = [
    ("parallel", None, [plane(Z, 1), plane(-Z, 4)]),
    ("parallel", None, [plane(Z, 1), cyl([1, 2, 0], Z, 3)]),
    ("orthogonal", None, [plane(Z, 1), plane(X, 4)]),
    ("orthogonal", None, [plane(Z, 1), cone([0, 0, 0], X, 0.5)]),
    ("angle", np.radians(45), [plane(Z, 1), plane([1, 0, 1], 2)]),
    ("angle", np.radians(30), [cyl([0, 0, 0], Z, 2), plane([np.sin(np.pi / 6), 0, -np.cos(np.pi / 6)], 0)]),
    ("coplanar", None, [plane(Z, 2), plane(-Z, -2)]),
    ("distance", 12.0, [plane(Z, 2), plane(-Z, -14)]),
    ("distance", 12.0, [cyl([0, 0, 0], Z, 3), cyl([12, 0, 5], -Z, 4)]),
    ("distance", 5.0, [plane(Z, 2), sph([1, 1, 7], 2)]),
    ("distance", 5.0, [plane(Z, 2), cyl([0, 0, -3], X, 2)]),
    ("distance", 5.0, [sph([0, 0, 0], 1), sph([3, 4, 0], 2)]),
    ("equal_distance", None, [plane(Z, 0), plane(Z, 10), plane(X, 3), plane(-X, 7)]),
    ("coaxial", None, [cyl([1, 1, 0], Z, 3), cyl([1, 1, 9], -Z, 5)]),
    ("coaxial", None, [cyl([1, 1, 0], Z, 3), cone([1, 1, 4], Z, 0.7)]),
    ("concentric", None, [sph([1, 2, 3], 4), sph([1, 2, 3], 6)]),
    ("concentric", None, [sph([1, 2, 7], 4), cyl([1, 2, 0], Z, 2)]),
    ("axis_in_plane", None, [plane(Z, 2), cyl([0, 5, 2], X, 1)]),
    ("equal_radius", None, [cyl([0, 0, 0], Z, 3), sph([5, 5, 5], 3)]),
    ("radius", 3.0, [cyl([0, 0, 0], Z, 3)]),
    ("half_angle", np.radians(45), [cone([0, 0, 0], Z, np.radians(45))]),
    ("tangent", None, [plane(Z, 2), cyl([0, 0, 5], X, 3)]),
    ("tangent", None, [plane(Z, 2), sph([0, 0, -1], 3)]),
    ("tangent", None, [cyl([0, 0, 0], Z, 3), cyl([5, 0, 0], Z, 2)]),
    ("tangent", None, [cyl([0, 0, 0], Z, 5), cyl([3, 0, 0], Z, 2)]),
    ("symmetric", None, [plane(X, -4), plane(-X, -6), plane(X, 1)]),
    ("symmetric", None, [sph([-3, 1, 2], 1), sph([5, 1, 2], 1), plane(X, 1)]),
]


def _setup(case, perturb=0.0):
    ctype, value, surfaces = case
    ids = [f"S{i}" for i in range(len(surfaces))]
    kinds = {sid: k for sid, (k, _) in zip(ids, surfaces)}
    c = make_constraint(ctype, ids, kinds, value)
    by_id = {sid: (PRIMITIVES[k], t) for sid, (k, t) in zip(ids, surfaces)}
    classes = [by_id[sid][0] for sid in c.surfaces]
    thetas = [by_id[sid][1] + perturb * RNG.normal(size=len(by_id[sid][1])) for sid in c.surfaces]
    thetas = [k.canonical(t) for k, t in zip(classes, thetas)]
    c.prepare(classes, thetas)
    return c, classes, thetas


def test_every_type_is_exercised():
    assert {case[0] for case in SATISFIED} == set(CONSTRAINT_TYPES)


@pytest.mark.parametrize("case", SATISFIED, ids=[c[0] for c in SATISFIED])
def test_residual_is_zero_where_the_relation_holds(case):
    c, _, thetas = _setup(case)
    np.testing.assert_allclose(c.residual(thetas), 0.0, atol=1e-12)


@pytest.mark.parametrize("case", SATISFIED, ids=[c[0] for c in SATISFIED])
def test_residual_is_nonzero_where_it_does_not(case):
    c, classes, thetas = _setup(case)
    moved = [k.canonical(t + 0.05 * RNG.normal(size=len(t))) for k, t in zip(classes, thetas)]
    assert np.abs(c.residual(moved)).max() > 1e-4


@pytest.mark.parametrize("case", SATISFIED, ids=[c[0] for c in SATISFIED])
def test_jacobian_matches_numeric(case):
    c, classes, thetas = _setup(case, perturb=0.05)
    blocks = c.jacobian(thetas)
    h = 1e-6
    for i, (k, t) in enumerate(zip(classes, thetas)):
        assert blocks[i].shape == (len(c.residual(thetas)), k.dim)
        for j in range(k.dim):
            e = np.zeros(k.dim)
            e[j] = h
            up = [x + e if m == i else x for m, x in enumerate(thetas)]
            down = [x - e if m == i else x for m, x in enumerate(thetas)]
            numeric = (c.residual(up) - c.residual(down)) / (2 * h)
            np.testing.assert_allclose(blocks[i][:, j], numeric, atol=1e-6,
                                       err_msg=f"{c.describe()} surface {i} param {j}")


def test_wrong_surface_types_are_named():
    with pytest.raises(ConstraintError, match="coaxial.*plane \\+ plane"):
        make_constraint("coaxial", ["A", "B"], {"A": "plane", "B": "plane"})


def test_unknown_type_and_missing_surface_and_value():
    with pytest.raises(ConstraintError, match="unknown constraint type 'perpendicular'"):
        make_constraint("perpendicular", ["A", "B"], {"A": "plane", "B": "plane"})
    with pytest.raises(ConstraintError, match="no surface S9"):
        make_constraint("parallel", ["A", "S9"], {"A": "plane"})
    with pytest.raises(ConstraintError, match="needs a value"):
        make_constraint("distance", ["A", "B"], {"A": "plane", "B": "plane"})
    with pytest.raises(ConstraintError, match="strictly between 0 and 90"):
        make_constraint("angle", ["A", "B"], {"A": "plane", "B": "plane"}, np.radians(90))
