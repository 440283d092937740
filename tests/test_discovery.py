"""Relation discovery: designed relations found, tested and enforced; near misses rejected with
their reason; user constraints win; redundant ones not added."""

import numpy as np
import pytest

from fitting import Model
from fitting.discovery import discover
from hardware_sim.surface_samples import sample_cylinder, sample_plane

SIGMA = 0.1


def _model(rng, tilt_deg=2.0, systematic=None):
    """A plate 20 mm thick (S0 top, S1 bottom), a side face square to it (S2), a face tilted
    ``tilt_deg`` from square (S3) and a bore of radius 6 square to the plate (S4)."""
    t = np.radians(tilt_deg)
    model = Model(systematic=systematic)
    model.add_surface("S0", "plane", sample_plane(rng, [0, 0, 1], 20.0, 3000, size=(60, 60), sigma=SIGMA)[0])
    model.add_surface("S1", "plane", sample_plane(rng, [0, 0, -1], 0.0, 3000, size=(60, 60), sigma=SIGMA)[0])
    model.add_surface("S2", "plane", sample_plane(rng, [1, 0, 0], 30.0, 2000, centre=[30, 0, 10],
                                                  size=(20, 60), sigma=SIGMA)[0])
    model.add_surface("S3", "plane", sample_plane(rng, [0, -np.cos(t), np.sin(t)], 30.0, 2000,
                                                  centre=[0, -30, 10], size=(20, 60), sigma=SIGMA)[0])
    model.add_surface("S4", "cylinder", sample_cylinder(rng, [10, 5, 0], [0, 0, 1], 6.0, 3000,
                                                        length=20, sigma=SIGMA, inward=True)[0])
    model.solve()
    return model


def _found(model):
    return {(r.constraint.type, frozenset(r.constraint.surfaces), r.constraint.value)
            for r in model.records if r.constraint.source == "discovered"}


def test_designed_relations_found_and_a_two_degree_miss_rejected_with_its_reason():
    model = _model(np.random.default_rng(1))
    decisions = discover(model)
    found = _found(model)
    assert ("parallel", frozenset({"S0", "S1"}), None) in found
    # S2 square to the plate: enforced on the pair or through the bore (S2 ⊥ S4 ∥ S0)
    assert abs(np.dot(model.surface("S0").normal, model.surface("S2").normal)) < 1e-8
    assert ("distance", frozenset({"S0", "S1"}), 20.0) in found
    assert ("radius", frozenset({"S4"}), 6.0) in found
    # S3 is 2° off square to the plate and to S2: never made orthogonal
    assert not any(t == "orthogonal" and "S3" in s and ("S0" in s or "S1" in s) for t, s, _ in found)
    s3 = [d for d in decisions if d.type == "orthogonal" and set(d.surfaces) in ({"S0", "S3"}, {"S1", "S3"})]
    assert s3 and all(not d.accepted and ("χ²" in d.reason or "tolerance" in d.reason) for d in s3)
    # every relation enforced; the implied ones were not added twice
    assert all(r.residual < 1e-8 for r in model.records)
    assert sum(1 for r in model.records if r.constraint.type == "parallel"
               and set(r.constraint.surfaces) <= {"S0", "S1", "S4"}) <= 2
    implied = [d for d in decisions if d.reason.startswith("implied")]
    assert implied and not any(d.accepted for d in implied)


def test_the_fitted_dimension_is_the_designed_one_and_user_relations_win():
    model = _model(np.random.default_rng(2))
    model.add_constraint("distance", ["S0", "S1"], 20.5)      # the user says 20.5: it stays
    discover(model)
    user = [r for r in model.records if r.constraint.source == "user"]
    assert len(user) == 1 and user[0].residual < 1e-8
    assert not any(r.constraint.type == "distance" and set(r.constraint.surfaces) == {"S0", "S1"}
                   for r in model.records if r.constraint.source == "discovered")
    top, bottom = model.surface("S0"), model.surface("S1")
    sign = np.sign(np.dot(top.normal, bottom.normal))
    assert abs(abs(top.d - sign * bottom.d) - 20.5) < 1e-8


def test_every_accepted_relation_carries_its_statistics():
    assert discover(Model()) == []           # no surfaces: nothing to decide, and no error
    model = _model(np.random.default_rng(3))
    discover(model)
    entries = [c for c in model.to_dict()["constraints"] if c["source"] == "discovered"]
    assert entries and all({"chi2", "dof", "p_value", "stage"} <= set(c["test"]) for c in entries)


def test_relations_are_sought_within_one_object_only():
    """Two cans on a table: each stands on it (its axis parallel to the table's normal), but
    nothing relates one can to the other (no equal radius, no parallel axes, no distance)."""
    rng = np.random.default_rng(5)
    model = Model()
    model.add_surface("S0", "plane", sample_plane(rng, [0, 0, 1], 0.0, 8000, size=(400, 400),
                                                  sigma=SIGMA)[0])
    for sid, x in (("S1", -120.0), ("S2", 120.0)):
        model.add_surface(sid, "cylinder", sample_cylinder(rng, [x, 0, 0], [0, 0, 1], 30.0, 3000,
                                                           length=100, sigma=SIGMA)[0])
    model.solve()
    decisions = discover(model)
    assert not [d for d in decisions if {"S1", "S2"} <= set(d.surfaces)]
    found = {(d.type, d.surfaces) for d in decisions if d.accepted}
    assert {("parallel", ("S0", "S1")), ("parallel", ("S0", "S2"))} <= \
        {(t, tuple(sorted(s))) for t, s in found}


def test_a_precise_sensor_keeps_the_drafted_blocks_near_misses_and_finds_its_design():
    """The drafted block (a 1.5° draft, a face turned 0.7°, a bore 0.2 mm off radius 6, a
    counterbore 0.4 mm off coaxial ...) seen by a sensor without the static stereo error and a
    profile to match: every near-miss the data resolve (≥ 5 σ) stays a near-miss, every one
    enforced is one the data could not resolve, and the designed relations are found."""
    from fitting import Systematic
    from hardware_sim.depth_camera import DepthPhysics
    from hardware_sim.evaluate import near_miss_scores, relation_scores
    from hardware_sim.labelled_clouds import labelled_cloud, labelled_model

    physics = DepthPhysics(static_share=0.0, long_range_share=0.0)
    cloud = labelled_cloud("drafted_block", angles_deg=np.arange(12) * 30.0, physics=physics)
    profile = Systematic(surface_mm=0.02, surface_deg=0.06)
    model = labelled_model(cloud, profile)
    discover(model)
    mapping = {sid: sid for sid in model.surface_ids}
    misses = near_miss_scores(model, cloud.part, mapping)
    resolvable = [m for m in misses if m["resolvable"]]
    assert len(resolvable) >= 4, misses
    assert not any(m["enforced"] for m in resolvable), misses
    scores = relation_scores({sid: model.surface(sid) for sid in model.surface_ids},
                             model.to_dict()["constraints"], cloud.part, mapping)
    recalled = len(scores["recalled"]) / (len(scores["recalled"]) + len(scores["missed"]))
    assert recalled >= 0.95, scores["missed"]


def test_a_plane_relation_not_proposed_is_one_its_first_test_refuses_as_far_off():
    """Equal distances and mirror planes are dropped from their pairs alone: the bound from the
    pairs is never above the relation's own first χ² (so each one dropped is one its first test
    refuses as FAR_OFF, and discovery decides as if it had tested them all), and it drops most
    of them. The planes: a stack of parallel ones facing either way (at 0, 10, 25, 35, 50 mm:
    equal distances and a mirror among them), and two faces across them."""
    from fitting.discovery import (FAR_OFF, DiscoverySettings, _candidates, _chi2_lower_bound,
                                   _chi2_quantile, _measured_settings, _not_far_off, _test)

    rng = np.random.default_rng(3)
    model = Model()
    for k, (sign, d) in enumerate([(1, 0.0), (-1, 10.0), (1, 25.0), (-1, 35.0), (1, 50.0)]):
        model.add_surface(f"P{k}", "plane", sample_plane(rng, [0, 0, sign], sign * d, 1500,
                                                         centre=[0, 0, d], size=(60, 60), sigma=SIGMA)[0])
    for k, normal in enumerate([[1, 0, 0], [0, -1, 0]]):
        centre = 30.0 * np.abs(normal) * np.sum(normal) + [0, 0, 25.0]
        model.add_surface(f"F{k}", "plane", sample_plane(rng, normal, float(np.dot(normal, centre)),
                                                         1500, centre=centre, size=(50, 60), sigma=SIGMA)[0])
    model.solve()
    settings = _measured_settings(model, model.surface_ids, DiscoverySettings())
    every = list(_candidates(model, model.surface_ids, ("symmetric", "equal_distance"), settings))
    bound = _chi2_lower_bound(model)
    for constraint in every:
        first = _test(model, constraint).chi2
        assert bound(constraint) <= first * (1 + 1e-9), constraint
    kept = list(_not_far_off(model, every, settings))
    assert len(kept) < len(every) / 2
    limit = FAR_OFF * _chi2_quantile(settings.confidence, 5)
    assert all(_test(model, c).chi2 > limit for c in every if c not in kept)
    designed = {("equal_distance", frozenset({frozenset({"P0", "P1"}), frozenset({"P2", "P3"})})),
                ("symmetric", frozenset({frozenset({"P0", "P4"}), frozenset({"P2"})}))}
    assert designed <= {(c.type, frozenset({frozenset(c.surfaces[:2]), frozenset(c.surfaces[2:])}))
                        for c in kept}


def test_a_relation_followed_to_first_order_tests_the_next_as_its_solve_would():
    """Within a stage discovery follows the solution to first order (no solve per relation):
    after parallel(S0, S1) added so, the test of orthogonal(S0, S2) is the one at the model
    re-solved with it (χ² and σ to second order: 1e-3 of them), with and without a systematic
    error model; and distance(S0, S1), whose parallel rows the first relation now implies, is
    seen to be (it is decided after the stage's solve)."""
    from fitting.constraints import Constraint
    from fitting.discovery import _Linear, _test, _test_from
    from fitting.error_model import Systematic

    for seed, systematic in ((1, None), (2, Systematic(surface_mm=0.02, surface_deg=0.05,
                                                       depth_scale=1e-3))):
        model = _model(np.random.default_rng(seed), systematic=systematic)
        first, then = Constraint("parallel", ("S0", "S1")), Constraint("orthogonal", ("S0", "S2"))
        linear = _Linear.at(model)
        r, _, jac = model.constraint_rows(first)
        linear = linear.with_rows(r, jac)[0]
        r, units, jac = model.constraint_rows(then)
        followed = _test_from(linear.residual(r, jac), units, *linear.covariances(jac))
        assert not linear.collapses(jac)
        distance = Constraint("distance", ("S0", "S1"), 20.0)
        assert linear.collapses(model.constraint_rows(distance)[2])
        model.add_constraints([first])
        solved = _test(model, then)
        assert abs(followed.chi2 - solved.chi2) <= 1e-3 * solved.chi2
        for part in ("total", "statistical", "systematic"):
            assert abs(followed.sigma_angle_deg[part] - solved.sigma_angle_deg[part]) <= \
                1e-3 * solved.sigma_angle_deg["total"]


def test_a_stage_enforced_in_one_solve_ends_where_a_solve_per_relation_does(monkeypatch):
    """Two plates with bores, the simulated camera's systematic errors: discovery with a solve
    per stage and with a solve per accepted relation accept as many relations and end at the
    same parameters (to 1e-3 of their std), the first with fewer solves than relations."""
    import fitting.discovery as discovery
    from acquisition.config import DEFAULT_CONFIG
    from acquisition.sensor_profile import read_sensor_profile
    from hardware_sim.synthetic_parts import plate_array, random_pose

    systematic = read_sensor_profile(DEFAULT_CONFIG.parent / "sensors" / "sim_oak_d.toml")

    def plates():
        rng = np.random.default_rng(1)
        part = plate_array(rng, 2, n=5000, pose=random_pose(rng))
        model = Model(systematic=systematic)
        for sid, points in part.points.items():
            model.add_surface(sid, part.truth[sid].kind, points)
        model.solve()
        solves = []
        add = model.add_constraints

        def counted(constraints):
            solves.append(len(constraints))
            return add(constraints)

        model.add_constraints = counted
        return model, solves

    batched, solves = plates()
    accepted = sum(d.accepted for d in discover(batched))
    each, _ = plates()
    monkeypatch.setattr(discovery, "_stage", discovery._one_at_a_time)
    assert sum(d.accepted for d in discover(each)) == accepted >= 15
    assert len(solves) < accepted
    std = batched.parameter_std()
    for sid in batched.surface_ids:
        change = np.abs(batched.surface(sid).to_vector() - each.surface(sid).to_vector())
        assert np.all(change <= 1e-3 * std[sid]), sid


def test_a_relation_the_data_cannot_resolve_is_told_from_the_next_round_value_by_the_odds():
    """Where the data do not resolve the tolerance, a relation is enforced only where they favour
    it 20 to 1 over the next round value, a step away in any direction of its rows. The odds'
    closed forms (cosh, I₀, sinh x / x) against the likelihood averaged over directions by
    sampling; then cases met in simulated scans: a bore's short band 6.4° off its countersink's
    axis (σ 2.7°, the next value 15°) is parallel to it at 85 to 1, a whole circle of 15° tilts
    to tell apart (one row at the same numbers: 19 to 1, not enough); a face 0.2 mm from a
    mirror plane (σ 0.26 mm, the next value 1 mm) at 174 to 1, which the next value's lying
    outside 3.3 σ of the deviation (0.80 against 0.86 mm) refused; a length half-way between two
    round values is not (2 to 1)."""
    from fitting.constraints import Constraint
    from fitting.discovery import DiscoverySettings, _round_value_log_odds, _Test, _verdict

    rng = np.random.default_rng(0)
    deviation, sigma, step = 1.3, 0.8, 2.0
    for rows in (1, 2, 3):
        directions = rng.normal(size=(400_000, rows))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        at = np.zeros(rows)
        at[0] = deviation
        likelihood = np.exp(-np.sum((at - step * directions) ** 2, axis=1) / (2 * sigma ** 2))
        sampled = np.exp(-deviation ** 2 / (2 * sigma ** 2)) / likelihood.mean()
        assert np.exp(_round_value_log_odds(deviation, sigma, step, rows)) == \
            pytest.approx(sampled, rel=0.02)

    def verdict(kind, rows, angles):
        """The verdict on a deviation ``rows`` (sines, or mm) of total σ 2.7° or 0.26 mm."""
        r = np.asarray(rows, float)
        sig_deg, sig_mm = (2.7, 0.0) if angles else (0.0, 0.26)
        chi2 = float(np.sum((np.degrees(np.arcsin(r)) / sig_deg) ** 2) if angles
                     else np.sum((r / sig_mm) ** 2))
        test = _Test(chi2, chi2, len(r),
                     float(np.degrees(np.arcsin(np.abs(r).max()))) if angles else 0.0,
                     0.0 if angles else float(np.abs(r).max()), False,
                     {"total": sig_deg}, {"total": sig_mm}, r, np.full(len(r), angles))
        return _verdict(Constraint(kind, ("S0", "S1")), test, DiscoverySettings())

    tilt = np.sin(np.radians(6.41))
    assert verdict("parallel", [tilt * 0.6, tilt * 0.8], True)[0]
    accepted, reason = verdict("orthogonal", [tilt], True)
    assert not accepted and "cannot tell it from the next round value, 15° away" in reason
    assert verdict("distance", [0.198], False)[0]
    accepted, reason = verdict("distance", [0.5], False)
    assert not accepted and "odds 2 to 1" in reason
