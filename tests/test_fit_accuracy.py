"""Constrained fits reach the constrained Cramér-Rao bound and satisfy every relation.

Each trial draws a synthetic part in a random pose with Gaussian noise along the normals, fits it
with its designed relations, and divides each quantity's error by that trial's constrained CRB
(at the true parameters, with the true σ). Over the trials the RMS of these normalised errors
estimates error / CRB: 1 for an efficient estimator. With T trials its sampling spread is about
1/√(2T) per quantity.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from fitting import Constraint, Model
from hardware_sim.synthetic_parts import PARTS, plate_array, random_pose

# The surfaces of a self-calibrated 36-view scan of the simulated flange as relation discovery had
# them (each surface's inlier points, evenly thinned to at most 500; key "kind:id") and the
# relations in the order they were enforced ("relations", JSON): the last, equal_radius(S4, S13),
# joins 22 that hold, S13 a bolt hole of 100 points typed a sphere.
FLANGE_AT_DISCOVERY = Path(__file__).parent / "data" / "flange_surfaces_at_discovery.npz"
TRIALS = 24
SPREAD = 1 / np.sqrt(2 * TRIALS)


def _fitted(part, solver="slsqp") -> Model:
    """``part``'s surfaces fitted with all its designed relations, in one solve by ``solver``."""
    model = Model(solver=solver)
    for sid, points in part.points.items():
        model.add_surface(sid, part.truth[sid].kind, points)
    model.add_constraints(part.constraints)
    return model


def _normalised_errors(part_name, sigma, solver, trials, seed):
    rng = np.random.default_rng(seed)
    z, worst = {}, 0.0
    for _ in range(trials):
        part = PARTS[part_name](rng, sigma=sigma, pose=random_pose(rng))
        model = _fitted(part, solver)
        worst = max([worst] + [r.residual for r in model.records])
        fitted = {sid: model.surface(sid) for sid in model.surface_ids}
        bound = Model.at_truth({s: (part.truth[s], part.true_points[s]) for s in part.truth},
                               part.constraints)
        for name, q in part.quantities.items():
            crb = bound.quantity_std(q, sigma2=sigma ** 2)
            z.setdefault(name, []).append((q(fitted) - q(part.truth)) / crb)
    ratios = {name: float(np.sqrt(np.mean(np.square(v)))) for name, v in z.items()}
    return ratios, worst


@pytest.mark.parametrize("part_name,sigma", [("stepped_block", 0.3), ("bored_block", 0.1),
                                             ("boss_with_cap", 0.5), ("chamfered_block", 0.2)])
def test_slsqp_reaches_the_constrained_crb(part_name, sigma):
    ratios, worst = _normalised_errors(part_name, sigma, "slsqp", TRIALS, seed=11)
    assert worst < 1e-8, f"a relation is off by {worst:.2e}"
    mean_ratio = np.mean(list(ratios.values()))
    assert mean_ratio < 1.2, ratios
    # no single quantity may be far off either (1.2 plus four sampling spreads)
    assert max(ratios.values()) < 1.2 + 4 * SPREAD, ratios
    # and the bound is not loose: an estimator cannot beat it by much
    assert mean_ratio > 1 - 4 * SPREAD / np.sqrt(len(ratios)), ratios


def test_penalty_method_reaches_the_same_accuracy():
    ratios, worst = _normalised_errors("bored_block", 0.2, "penalty", 12, seed=12)
    assert worst < 1e-8
    assert np.mean(list(ratios.values())) < 1.2, ratios


def test_both_solvers_agree_on_one_part():
    rng = np.random.default_rng(4)
    part = PARTS["boss_with_cap"](rng, sigma=0.2, pose=random_pose(rng))
    fits = {solver: _fitted(part, solver) for solver in ("slsqp", "penalty")}
    for sid in fits["slsqp"].surface_ids:
        a = fits["slsqp"].surface(sid).to_vector()
        b = fits["penalty"].surface(sid).to_vector()
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("n_plates,seed", [(2, 7), (4, 9)])
def test_a_drawings_relations_at_once_are_met_by_kkt_steps_alone(n_plates, seed):
    """A constraint file's relations enforced in one solve (some of them redundant across the
    plates) converge by KKT steps from the unconstrained fit, with no penalty warm-up or SLSQP,
    to the optimum the penalty method reaches the long way."""
    rng = np.random.default_rng(seed)
    part = plate_array(rng, n_plates, n=5000, pose=random_pose(rng))
    models = {solver: _fitted(part, solver) for solver in ("slsqp", "penalty")}
    assert models["slsqp"].last_report.warm, models["slsqp"].last_report
    assert max(r.residual for r in models["slsqp"].records) < 1e-9
    for sid in models["penalty"].surface_ids:
        np.testing.assert_allclose(models["slsqp"].surface(sid).to_vector(),
                                   models["penalty"].surface(sid).to_vector(), atol=1e-7)


def test_a_relation_moving_a_weakly_determined_surface_is_met_by_kkt_steps_alone():
    """Where the fit of a small surface a relation moves is far from quadratic over the full
    KKT step (the step makes the fit worse), shorter steps still gain: the relation is met by
    KKT steps alone, no penalty warm-up and SLSQP (0.07 s where those took 1 s), at the
    penalty method's optimum (the fit to 1e-11; the bolt hole, whose centre is known to 0.1 mm,
    within 1e-4 mm of where the penalty method stops)."""
    data = np.load(FLANGE_AT_DISCOVERY)
    relations = json.loads(str(data["relations"]))
    models = {}
    for solver in ("slsqp", "penalty"):
        model = Model(solver=solver)
        for key in data.files:
            if key != "relations":
                kind, sid = key.split(":")
                model.add_surface(sid, kind, data[key].astype(float))
        model.add_constraints([Constraint(kind, tuple(sids)) for kind, sids in relations[:-1]])
        assert model.last_report.warm or solver == "penalty"
        model.add_constraint(Constraint(relations[-1][0], tuple(relations[-1][1])))
        models[solver] = model
    assert models["slsqp"].last_report.warm, models["slsqp"].last_report
    assert max(r.residual for r in models["slsqp"].records) < 1e-9
    np.testing.assert_allclose(models["slsqp"].rms(), models["penalty"].rms(), rtol=1e-11)
    for sid in models["penalty"].surface_ids:
        np.testing.assert_allclose(models["slsqp"].surface(sid).to_vector(),
                                   models["penalty"].surface(sid).to_vector(), atol=1e-4)


@pytest.mark.parametrize("part_name", ["stepped_block", "boss_with_cap", "chamfered_block"])
def test_relations_added_one_at_a_time_reach_the_all_at_once_solution(part_name):
    """Discovery's path: each relation joins a solved model and is met by KKT steps alone
    (no penalty warm-up, no SLSQP); the result is the optimum of the full problem."""
    rng = np.random.default_rng(7)
    part = PARTS[part_name](rng, sigma=0.2, pose=random_pose(rng))
    models = {}
    for way in ("together", "one by one"):
        model = Model()
        for sid, points in part.points.items():
            model.add_surface(sid, part.truth[sid].kind, points)
        if way == "together":
            model.add_constraints(part.constraints)
        else:
            warm = [model.add_constraint(c) is not None and model.last_report.warm
                    for c in part.constraints]
            assert all(warm), warm
        models[way] = model
    for sid in models["together"].surface_ids:
        np.testing.assert_allclose(models["one by one"].surface(sid).to_vector(),
                                   models["together"].surface(sid).to_vector(), atol=1e-7)
    assert max(r.residual for r in models["one by one"].records) < 1e-9
    # and the same uncertainty (the relations' rows chosen where the solution is)
    cov = {way: m.parameter_covariance() for way, m in models.items()}
    for sid, together in cov["together"].items():
        np.testing.assert_allclose(cov["one by one"][sid], together, atol=1e-6 * np.abs(together).max())



def test_independent_parts_are_solved_apart_to_the_same_optimum():
    """Two parts in one model, no relation between them: each is solved as a problem of its
    own (a weak surface of one cannot drift in the other's solve). The result is each part's
    own optimum, with the same uncertainty, and a relation implied by others in the second part
    is reported as such on that relation."""
    rng = np.random.default_rng(8)
    parts = {"a": PARTS["stepped_block"](rng, sigma=0.2, pose=random_pose(rng)),
             "b": PARTS["bored_block"](rng, sigma=0.2, pose=random_pose(rng))}
    shift = {"a": np.zeros(3), "b": np.array([300.0, 0.0, 0.0])}

    def build(names):
        model = Model()
        for name in names:
            for sid, points in parts[name].points.items():
                model.add_surface(f"{name}{sid}", parts[name].truth[sid].kind, points + shift[name])
        return model

    def renamed(name, c):
        return Constraint(c.type, tuple(f"{name}{sid}" for sid in c.surfaces), c.value)

    redundant = Constraint("parallel", ("bottom", "bore"))   # top ∥ bottom and top ∥ bore
    relations = {name: [renamed(name, c) for c in part.constraints] for name, part in parts.items()}
    relations["b"].append(renamed("b", redundant))
    both = build(["a", "b"])
    both.add_constraints(relations["a"] + relations["b"])
    assert max(r.residual for r in both.records) < 1e-9
    assert both.records[-1].note.startswith("redundant"), both.records[-1].note
    assert all(r.note is None for r in both.records[:-1])
    # the same uncertainty (each surface's noise is measured on its own residuals)
    std = both.parameter_std()
    for name in parts:
        alone = build([name])
        alone.add_constraints(relations[name])
        alone_std = alone.parameter_std()
        for sid in alone.surface_ids:
            np.testing.assert_allclose(both.surface(sid).to_vector(), alone.surface(sid).to_vector(),
                                       atol=1e-7)
            np.testing.assert_allclose(std[sid], alone_std[sid], rtol=1e-5)


@pytest.mark.parametrize("sigma", [0.0, 1e-3])
def test_relations_hold_on_micron_precise_data(sigma):
    """Exact (or 1 µm) samples of two plates 0.17° off parallel: "parallel" is enforced, not
    refused as conflicting, and the common tilt is the least-squares one, the plates' tilts
    weighted by their points' spread along the tilt (Σ (x − x̄)²), to within 5 σ/√Σ and the
    small-angle approximation's relative error (tilt²)."""
    rng = np.random.default_rng(11)
    x, y = (g.ravel() for g in np.meshgrid(np.linspace(0, 60, 40), np.linspace(0, 40, 30)))
    tilt = 0.003
    top = np.column_stack([x, y, 20.0 + tilt * x + rng.normal(0, sigma, len(x))])
    bottom = np.column_stack([x[::2], y[::2], rng.normal(0, sigma, len(x[::2]))])
    model = Model()
    model.add_surface("top", "plane", top)
    model.add_surface("bottom", "plane", bottom)
    record = model.add_constraint("parallel", ["top", "bottom"])
    assert record.residual < 1e-9
    spread = [float(np.sum((p[:, 0] - p[:, 0].mean()) ** 2)) for p in (top, bottom)]
    expected = tilt * spread[0] / sum(spread)
    normal = np.asarray(model.surface("top").normal)
    assert abs(-normal[0] / normal[2] - expected) <= 5 * sigma / np.sqrt(sum(spread)) + tilt ** 2 * expected
