"""Fitter speed: time against points per surface and against model size, for both solvers, with
scipy's ``least_squares`` on the same unconstrained problem (every point a residual) as the
baseline, as ratios measured in this process.

    python bench/fit_speed.py [--quick]

Target: a 20-surface, 39-relation model on 10⁶ points: the constrained solve ≤ 0.1 s after the
reduction to sufficient statistics and ≤ 0.25 s with it, ≥ 10× faster than the scipy baseline;
the cost after the reduction (the iterations) does not grow with the point count.

Last, relation discovery on the same 20-surface model (target ≤ 1 s): its seconds, candidates
tested, relations enforced, and against the fit of the same surfaces given the
relations it found (one ``add_constraints``), in this process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares

from fitting import ConstraintRecord, Model
from fitting.solver import solve_exact, solve_penalty
from hardware_sim.synthetic_parts import plate_array, random_pose


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def _surfaces_only(part, systematic=None) -> Model:
    model = Model(systematic=systematic)
    for sid, points in part.points.items():
        model.add_surface(sid, part.truth[sid].kind, points)
    return model


def scipy_unconstrained(model: Model) -> float:
    """least_squares over every point (no reduction) from the same start, analytic Jacobian."""
    start = [s.theta.copy() for s in model._surfaces.values()]
    for s, theta in zip(model._surfaces.values(), start):
        s.theta = theta + 1e-3  # move off the optimum so that there is work to do
    problem = model._problem(model.surface_ids, [])
    points = [s.points[s.inliers] for s in model._surfaces.values()]

    def residuals(delta):
        return np.concatenate([k.distance(t, p) for k, t, p in
                               zip(problem.kinds, problem.thetas_at(delta), points)])

    def jacobian(delta):
        blocks = [k.jacobian(t, p) @ g for k, t, p, g in
                  zip(problem.kinds, problem.thetas_at(delta), points, problem.chart_jacobians(delta))]
        jac = np.zeros((sum(len(p) for p in points), problem.dof))
        row = 0
        for i, b in enumerate(blocks):
            jac[row:row + len(b), problem.offsets[i]:problem.offsets[i + 1]] = b
            row += len(b)
        return jac

    seconds, _ = _timed(lambda: least_squares(residuals, np.zeros(problem.dof), jac=jacobian,
                                              method="lm", xtol=1e-12, ftol=1e-12))
    for s, theta in zip(model._surfaces.values(), start):
        s.theta = theta
    return seconds


def _ours_unconstrained(model: Model) -> float:
    for s in model._surfaces.values():
        s.theta = s.theta + 1e-3
    problem = model._problem(model.surface_ids, [])
    return _timed(lambda: solve_penalty(problem))[0]


def _constrained(part, solver: str) -> dict:
    """Whole fit (surfaces alone, then all relations) and its split: reduction vs iterations."""
    total_start = time.perf_counter()
    model = _surfaces_only(part)
    model.solver = solver
    t_surfaces = time.perf_counter() - total_start
    t_constraints, _ = _timed(lambda: model.add_constraints(part.constraints))
    total = time.perf_counter() - total_start
    # the solve alone, on the reduced data, from the unconstrained start
    fresh = _surfaces_only(part)
    for s in fresh._surfaces.values():
        s.reduced = None       # the model caches each surface's reduction: time it afresh
    t_reduce, problem = _timed(lambda: fresh._problem(
        fresh.surface_ids, [ConstraintRecord(fresh._make(c)) for c in part.constraints]))
    t_solve, _ = _timed(lambda: (solve_exact if solver == "slsqp" else solve_penalty)(problem))
    worst = max(r.residual for r in model.records)
    return dict(total=total, surfaces=t_surfaces, constraints=t_constraints, reduce=t_reduce,
                solve=t_solve, worst=worst)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sweeps")
    args = parser.parse_args()
    rng = np.random.default_rng(0)

    print("== time against points per surface (one plate: 5 surfaces, 6 relations)")
    print(f"{'points/surf':>11} {'solver':>7} {'total s':>8} {'reduce s':>9} {'iterate s':>9}"
          f" {'scipy lsq s':>11} {'ours/scipy':>10} {'max |c|':>9}")
    sizes = [10 ** 3, 10 ** 4, 10 ** 5] + ([] if args.quick else [10 ** 6])
    for n in sizes:
        part = plate_array(rng, 1, n=n, pose=random_pose(rng))
        model = _surfaces_only(part)
        t_scipy = scipy_unconstrained(model)
        t_ours = _ours_unconstrained(model)
        for solver in ("slsqp", "penalty"):
            r = _constrained(part, solver)
            print(f"{n:>11} {solver:>7} {r['total']:8.3f} {r['reduce']:9.3f} {r['solve']:9.3f}"
                  f" {t_scipy:11.3f} {t_ours / t_scipy:10.3f} {r['worst']:9.1e}")

    print("\n== time against model size (2000 points per surface)")
    print(f"{'surfaces':>8} {'relations':>9} {'solver':>7} {'total s':>8} {'iterate s':>9}"
          f" {'max |c|':>9}")
    for plates in [1, 2, 4] + ([] if args.quick else [6, 10]):
        part = plate_array(rng, plates, n=2000, pose=random_pose(rng))
        for solver in ("slsqp", "penalty"):
            r = _constrained(part, solver)
            print(f"{len(part.truth):>8} {len(part.constraints):>9} {solver:>7} {r['total']:8.3f}"
                  f" {r['solve']:9.3f} {r['worst']:9.1e}")

    print("\n== target: 20 surfaces, 39 relations, 10⁶ points in all: the constrained solve "
          "≤ 0.1 s after the reduction, ≤ 0.25 s with it, ≥ 10× faster than scipy")
    part = plate_array(rng, 4, n=50_000, pose=random_pose(rng))
    t_scipy = scipy_unconstrained(_surfaces_only(part))
    for solver in ("slsqp", "penalty"):
        r = _constrained(part, solver)
        met = (r["solve"] <= 0.1 and r["solve"] + r["reduce"] <= 0.25
               and 10 * (r["solve"] + r["reduce"]) <= t_scipy)
        print(f"{solver:>7}: reduction {r['reduce']:.3f} s, iterations {r['solve']:.3f} s "
              f"(scipy unconstrained {t_scipy:.2f} s: ×{t_scipy / (r['solve'] + r['reduce']):.0f}); "
              f"whole fit {r['total']:.3f} s (surfaces alone {r['surfaces']:.3f} s, relations "
              f"{r['constraints']:.3f} s), max |c| {r['worst']:.1e}: "
              f"{'meets' if met else 'MISSES'} the target")

    print("\n== target: discovery on the 20-surface model ≤ 1 s")
    discovery_speed(part)


def discovery_speed(part) -> None:
    """Discovery on ``part``'s surfaces (fitted alone, the simulated camera's systematic error
    in the tests), against fitting the same surfaces with the relations it found."""
    from acquisition.config import DEFAULT_CONFIG
    from acquisition.sensor_profile import read_sensor_profile
    from fitting.discovery import discover

    systematic = read_sensor_profile(DEFAULT_CONFIG.parent / "sensors" / "sim_oak_d.toml")
    model = _surfaces_only(part, systematic)
    model.solve()
    seconds, decisions = _timed(lambda: discover(model))
    found = [r.constraint for r in model.records]
    given = _surfaces_only(part, systematic)
    given.solve()
    fit_s, _ = _timed(lambda: given.add_constraints(found))
    print(f"discovery {seconds:.2f} s: {len(decisions)} candidates decided, {len(found)} relations "
          f"enforced; the same relations given, one solve {fit_s:.2f} s "
          f"(discovery ×{seconds / fit_s:.0f}): {'meets' if seconds <= 1.0 else 'MISSES'} the target")


if __name__ == "__main__":
    main()
