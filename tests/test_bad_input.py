"""Degenerate and contradictory inputs give a clear error that names the surface or the
constraints, never a traceback from deep inside numpy or nlopt."""

import numpy as np
import pytest

from fitting import (ConflictingConstraintsError, ConstraintError, DegenerateSurfaceError, FitError,
                     Model)
from hardware_sim.surface_samples import sample_plane

RNG = np.random.default_rng(9)


def _plane(normal, d, n=500):
    return sample_plane(RNG, normal, d, n, sigma=0.1)[0]


def test_too_few_points_names_the_surface():
    with pytest.raises(DegenerateSurfaceError, match="surface top: has 3 points, a plane needs"):
        Model().add_surface("top", "plane", _plane([0, 0, 1], 0)[:3])


def test_collinear_points_for_a_plane():
    line = np.outer(np.linspace(0, 10, 50), [1.0, 2.0, 0.5])
    with pytest.raises(DegenerateSurfaceError, match="surface S2: its points are collinear"):
        Model().add_surface("S2", "plane", line)


def test_coplanar_points_for_a_cylinder():
    with pytest.raises(DegenerateSurfaceError, match="S1: its points are coplanar.*fit it as a plane"):
        flat = sample_plane(RNG, [0, 0, 1], 3, 200, sigma=0.0)[0]
        Model().add_surface("S1", "cylinder", flat)


def test_nan_and_inf_coordinates():
    pts = _plane([0, 0, 1], 0)
    pts[5, 1] = np.nan
    pts[7, 0] = np.inf
    with pytest.raises(DegenerateSurfaceError, match="S0: 2 of 500 points have NaN or infinite"):
        Model().add_surface("S0", "plane", pts)


def test_empty_surface():
    with pytest.raises(DegenerateSurfaceError, match="S4: has no points"):
        Model().add_surface("S4", "sphere", np.zeros((0, 3)))


def test_wrong_shape():
    with pytest.raises(DegenerateSurfaceError, match=r"shape \(10, 2\)"):
        Model().add_surface("S0", "plane", np.zeros((10, 2)))


def test_unknown_surface_in_constraint():
    model = Model()
    model.add_surface("S0", "plane", _plane([0, 0, 1], 0))
    with pytest.raises(ConstraintError, match="no surface S7 in the model"):
        model.add_constraint("parallel", ["S0", "S7"])


def test_parallel_and_orthogonal_on_one_pair_are_refused_naming_both():
    model = Model()
    model.add_surface("S0", "plane", _plane([0, 0, 1], 0))
    model.add_surface("S1", "plane", _plane([0, 0.05, 1], 10))
    model.add_constraint("parallel", ["S0", "S1"])
    before = model.surface("S1")
    with pytest.raises(ConflictingConstraintsError) as err:
        model.add_constraint("orthogonal", ["S0", "S1"])
    assert "parallel(S0, S1)" in str(err.value) and "orthogonal(S0, S1)" in str(err.value)
    # the refused constraint is not kept, and the model is as it was
    assert [r.constraint.type for r in model.records] == ["parallel"]
    model.solve()
    np.testing.assert_allclose(model.surface("S1").to_vector(), before.to_vector(), atol=1e-9)


def test_two_different_distances_on_one_pair_are_refused():
    model = Model()
    model.add_surface("A", "plane", _plane([0, 0, 1], 0))
    model.add_surface("B", "plane", _plane([0, 0, 1], 10))
    with pytest.raises(ConflictingConstraintsError, match="distance\\(A, B\\) = 10 mm.*distance\\(A, B\\) = 12 mm"):
        model.add_constraints([_c("distance", "A", "B", value=10.0), _c("distance", "A", "B", value=12.0)])


def test_redundant_constraint_is_dropped_with_a_note():
    model = Model()
    for i, d in enumerate([0, 10, 20]):
        model.add_surface(f"S{i}", "plane", _plane([0, 0.01 * i, 1], d))
    model.add_constraint("parallel", ["S0", "S1"])
    model.add_constraint("parallel", ["S1", "S2"])
    record = model.add_constraint("parallel", ["S0", "S2"])
    assert record.note and record.note.startswith("redundant")
    assert record.residual < 1e-8


def _c(ctype, *sids, value=None):
    from fitting import Constraint
    return Constraint(ctype, tuple(sids), value)


def test_a_refused_or_undone_relation_leaves_the_model_as_it_was():
    """After a relation the solve refuses (a conflict), or one taken back with ``undo``, every
    surface has its parameters and inliers from before, and the same uncertainty."""
    model = Model()
    model.add_surface("S0", "plane", _plane([0, 0, 1], 0))
    model.add_surface("S1", "plane", _plane([0, 0.05, 1], 10))
    model.add_surface("S2", "plane", _plane([1, 0, 0.02], 5))
    model.add_constraint("parallel", ["S0", "S1"])

    def state():
        return ({sid: (model.surface(sid).to_vector(), model.inliers(sid).copy())
                 for sid in model.surface_ids}, model.parameter_std())

    before = state()

    def same_as_before():
        now = state()
        for sid, (theta, inliers) in before[0].items():
            np.testing.assert_array_equal(now[0][sid][0], theta)
            np.testing.assert_array_equal(now[0][sid][1], inliers)
            np.testing.assert_array_equal(now[1][sid], before[1][sid])

    with pytest.raises(ConflictingConstraintsError):
        model.add_constraint("orthogonal", ["S0", "S1"])
    same_as_before()
    model.add_constraint("orthogonal", ["S0", "S2"])
    assert not np.array_equal(model.surface("S2").to_vector(), before[0]["S2"][0])
    assert [r.constraint.type for r in model.undo()] == ["orthogonal"]
    assert [r.constraint.type for r in model.records] == ["parallel"]
    same_as_before()
    with pytest.raises(FitError, match="nothing to undo"):
        model.undo()


def test_a_removed_relation_leaves_the_fit_of_the_others():
    """``remove_constraint`` takes one relation out and re-solves: the model is the one fitted
    with the others alone (to the solver's tolerance), and its records are the others."""
    clouds = {"S0": _plane([0, 0, 1], 0), "S1": _plane([0, 0.05, 1], 10), "S2": _plane([1, 0, 0.02], 5)}

    def fitted(relations):
        model = Model()
        for sid, points in clouds.items():
            model.add_surface(sid, "plane", points)
        for relation in relations:
            model.add_constraint(relation, ["S0", "S1"] if relation == "parallel" else ["S0", "S2"])
        return model

    model = fitted(["parallel", "orthogonal"])
    removed = model.remove_constraint(0)
    assert removed.constraint.type == "parallel"
    assert [r.constraint.type for r in model.records] == ["orthogonal"]
    alone = fitted(["orthogonal"])
    for sid in model.surface_ids:
        np.testing.assert_allclose(model.surface(sid).to_vector(), alone.surface(sid).to_vector(),
                                   atol=1e-7)
    # and S1 is free again: the 2.9° it was tilted from S0 before the parallel came in
    tilt = np.degrees(np.arccos(abs(np.dot(model.surface("S0").normal, model.surface("S1").normal))))
    assert 2.5 < tilt < 3.3
