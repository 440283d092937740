"""The constrained least-squares problem and its two solvers.

The problem (Werghi et al.): minimise the fitting error ``F(θ) = Σ_s Σ_i r(x_si; θ_s)²`` subject to
``c_k(θ) = 0``. Unit vectors are handled on their manifold (tangent charts, see
:mod:`fitting.unit_vectors`), so only the relations themselves are constraints. The objective is
normalised by ``N·s²`` (point count times the unconstrained mean square), and length-valued
constraint rows by a length scale of the data, so both are of order one.

* :func:`solve_penalty` — the paper's method: minimise ``F/(N s²) + λ Σ c_k²`` by Levenberg-
  Marquardt, raising λ tenfold per step, warm-started, until every ``|c_k|`` is within tolerance.
* :func:`solve_exact` — penalty steps to get close, the rank of the stacked constraint Jacobian
  there (redundant rows dropped), then an exact equality-constrained solve with nlopt's
  ``LD_SLSQP`` and analytic gradients, finished by constrained Gauss-Newton (KKT) steps that take
  the relations to round-off. When a few relations join a solved model (relation discovery adds
  them one at a time), the constrained Gauss-Newton steps alone are tried first: they converge in
  a handful of steps to the same point (the long way is kept for when they do not).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import nlopt
import numpy as np

from .constraints import Constraint
from .errors import ConflictingConstraintsError, FitError
from .primitives import Primitive
from .surface_data import SurfaceData

__all__ = ["Problem", "SolveReport", "solve_penalty", "solve_exact", "TOLERANCE"]

TOLERANCE = 1e-10        # |c_k| target: unitless for directions, mm for lengths
MIN_SCALE_MM = 1e-6      # floor of the noise scale (exact synthetic data has none)
CONFLICT_TOLERANCE = 1e-4  # scaled residual that a feasible set never keeps at λ = 1e8
RANK_TOLERANCE = 1e-5    # relative size below which a constraint row is implied by earlier ones
CONVERGED_STEP = 1e-9    # tangent step (mm, rad) below which the KKT steps have converged
FIT_RESOLUTION = 1e-12   # relative change of the objective a KKT step must beat to count
WARM_STEPS = 25          # KKT steps tried before the long way (penalty warm-up, SLSQP)
BACKTRACKS = 6           # halvings of a refused KKT step before the step is given up


def objective_scale(data: list[SurfaceData], thetas: list[np.ndarray]) -> float:
    """``N·s²``: the point count times the mean square distance at ``thetas`` (floored at
    MIN_SCALE_MM², exact synthetic data having none), the objective's normalisation."""
    n = sum(d.n_points for d in data)
    sq = sum(float(np.sum(d.rows(t) ** 2)) for d, t in zip(data, thetas))
    return n * max(sq / n, MIN_SCALE_MM ** 2)


@dataclass
class SolveReport:
    """What a solve did: solver name, iterations, the λ reached, rows dropped as redundant."""

    solver: str
    iterations: int = 0
    lambda_max: float = 0.0
    dropped_rows: dict[int, list[int]] = field(default_factory=dict)
    slsqp_result: int | None = None
    polish_steps: int = 0
    warm: bool = False         # converged by KKT steps alone (no penalty warm-up, no SLSQP)


class Problem:
    """Surfaces with their reduced data and the constraints between them, in one tangent chart.

    ``kinds``: primitive class per surface; ``thetas``: ambient parameter vectors (working frame,
    mm); ``data``: reduced points per surface; ``constraints``: (constraint, surface indices).
    """

    def __init__(self, kinds: list[type[Primitive]], thetas: list[np.ndarray],
                 data: list[SurfaceData], constraints: list[tuple[Constraint, tuple[int, ...]]],
                 length_scale: float, objective_scale: float):
        self.kinds, self.data, self.constraints = kinds, data, constraints
        self.length_scale, self.objective_scale = length_scale, objective_scale
        self.offsets = np.r_[0, np.cumsum([k.dof for k in kinds])].astype(int)
        self.row_mask: dict[int, np.ndarray] = {}
        self.set_chart([k.canonical(t) for k, t in zip(kinds, thetas)])
        self.prepare_constraints()

    # --- charts -------------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return int(self.offsets[-1])

    def set_chart(self, thetas: list[np.ndarray]) -> None:
        self.theta0 = thetas
        self.bases = [k.chart_basis(t) for k, t in zip(self.kinds, thetas)]

    def thetas_at(self, delta: np.ndarray) -> list[np.ndarray]:
        return [k.retract(t, b, delta[self.offsets[i]:self.offsets[i + 1]])
                for i, (k, t, b) in enumerate(zip(self.kinds, self.theta0, self.bases))]

    def chart_jacobians(self, delta: np.ndarray) -> list[np.ndarray]:
        return [k.retract_jacobian(t, b, delta[self.offsets[i]:self.offsets[i + 1]])
                for i, (k, t, b) in enumerate(zip(self.kinds, self.theta0, self.bases))]

    def recenter(self, delta: np.ndarray) -> None:
        """Move the chart (and the constraints' reference bases) to the point reached by ``delta``."""
        self.set_chart([k.canonical(t) for k, t in zip(self.kinds, self.thetas_at(delta))])
        self.prepare_constraints()

    def without(self, k: int) -> "Problem":
        """The same problem at the same point, less constraint ``k``."""
        return Problem(self.kinds, self.theta0, self.data,
                       self.constraints[:k] + self.constraints[k + 1:], self.length_scale,
                       self.objective_scale)

    def reweighted(self, factor: float) -> "Problem":
        """The same problem at the same point, its objective normalised by ``factor`` times
        more (the data weigh that much less against the constraints' penalty)."""
        return Problem(self.kinds, self.theta0, self.data, self.constraints, self.length_scale,
                       self.objective_scale * factor)

    def blocks(self) -> list[tuple[list[int], list[int]]]:
        """The independent parts of the problem: (surface indices, constraint indices) of each
        set of surfaces joined through relations, in surface order."""
        n = len(self.kinds)
        part = list(range(n))          # union-find over the relations' surfaces

        def root(i: int) -> int:
            while part[i] != i:
                i = part[i]
            return i

        for _, idx in self.constraints:
            for i in idx[1:]:
                part[root(i)] = root(idx[0])
        part = [root(i) for i in range(n)]
        order = list(dict.fromkeys(part))
        return [([i for i in range(n) if part[i] == p],
                 [k for k, (_, idx) in enumerate(self.constraints) if part[idx[0]] == p])
                for p in order]

    def subproblem(self, surfaces: list[int], constraints: list[int]) -> "Problem":
        """The problem of some surfaces and the relations among them, at the same point; its
        objective normalised by its own points (:func:`objective_scale`)."""
        data = [self.data[i] for i in surfaces]
        thetas = [self.theta0[i] for i in surfaces]
        index = {i: j for j, i in enumerate(surfaces)}
        cons = [(self.constraints[k][0], tuple(index[i] for i in self.constraints[k][1]))
                for k in constraints]
        return Problem([self.kinds[i] for i in surfaces], thetas, data, cons, self.length_scale,
                       objective_scale(data, thetas))

    def prepare_constraints(self) -> None:
        for c, idx in self.constraints:
            c.prepare([self.kinds[i] for i in idx], [self.theta0[i] for i in idx],
                      [self.bases[i] for i in idx])

    # --- terms --------------------------------------------------------------------------------
    def data_terms(self, delta: np.ndarray, want_hessian: bool = False):
        """Normalised objective f, its tangent gradient, and (optionally) blocks of JᵀJ."""
        thetas, charts = self.thetas_at(delta), self.chart_jacobians(delta)
        f, grad, blocks = 0.0, np.zeros(self.dof), []
        for i, (d, t, g) in enumerate(zip(self.data, thetas, charts)):
            r = d.rows(t)
            jac = d.rows_jacobian(t) @ g
            f += r @ r
            grad[self.offsets[i]:self.offsets[i + 1]] = 2 * jac.T @ r
            if want_hessian:
                blocks.append(2 * jac.T @ jac)
        scale = 1.0 / self.objective_scale
        return f * scale, grad * scale, [b * scale for b in blocks]

    def objective(self, delta: np.ndarray) -> float:
        """The normalised objective f alone, without its derivatives (to judge a trial step)."""
        rows = (d.rows(t) for d, t in zip(self.data, self.thetas_at(delta)))
        return sum(float(r @ r) for r in rows) / self.objective_scale

    def constraint_terms(self, delta: np.ndarray, active_only: bool = True):
        """Stacked constraint residuals (m,) and tangent Jacobian (m, dof), scaled to order one:
        of the rows kept as independent (``active_only``), or of all."""
        res, jac, active = self.all_constraint_terms(delta)
        return (res[active], jac[active]) if active_only else (res, jac)

    def all_constraint_terms(self, delta: np.ndarray):
        """Every constraint row's residual and tangent Jacobian, scaled to order one, and which
        rows are kept as independent (``row_mask``)."""
        if not self.constraints:
            return np.zeros(0), np.zeros((0, self.dof)), np.zeros(0, bool)
        thetas, charts = self.thetas_at(delta), self.chart_jacobians(delta)
        res, jac, active = [], [], []
        for k, (c, idx) in enumerate(self.constraints):
            r, blocks, units = c.evaluate([thetas[i] for i in idx])
            j = np.zeros((len(r), self.dof))
            for i, b in zip(idx, blocks):
                j[:, self.offsets[i]:self.offsets[i + 1]] += b @ charts[i]
            w = self._row_weights(units)
            res.append(r * w)
            jac.append(j * w[:, None])
            active.append(self.row_mask.get(k, np.ones(len(r), bool)))
        return np.concatenate(res), np.vstack(jac), np.concatenate(active)

    def _row_weights(self, units: list[str]) -> np.ndarray:
        return np.array([1.0 if u == "angle" else 1.0 / self.length_scale for u in units])

    def scaled_residuals(self) -> list[np.ndarray]:
        """Residual rows of every constraint at the chart point, scaled to order one."""
        out = []
        for c, idx in self.constraints:
            r, _, units = c.evaluate([self.theta0[i] for i in idx])
            out.append(r * self._row_weights(units))
        return out

    def constraint_residuals(self) -> list[np.ndarray]:
        """Residual rows of every constraint at the chart point, in natural units."""
        thetas = self.theta0
        return [c.residual([thetas[i] for i in idx]) for c, idx in self.constraints]

    def row_owner(self) -> list[int]:
        """Index of the constraint that owns each stacked constraint row."""
        return [k for k, r in enumerate(self.constraint_residuals()) for _ in r]


MAX_ITERATIONS = 50     # Levenberg-Marquardt iterations of one penalised minimisation


def block_diagonal(blocks: list[np.ndarray]) -> np.ndarray:
    """The square ``blocks`` (one per surface) on the diagonal of one matrix, zeros elsewhere.
    (Here rather than scipy.linalg.block_diag: importing scipy.linalg costs ``fit`` 0.2-0.3 s of
    its 0.5 s start-up, and the solver needs nothing else of it.)"""
    size = sum(len(b) for b in blocks)
    out = np.zeros((size, size))
    at = 0
    for b in blocks:
        out[at:at + len(b), at:at + len(b)] = b
        at += len(b)
    return out


def _lm_step(problem: Problem, lam: float, mu: float) -> tuple[np.ndarray, float]:
    """One damped Gauss-Newton step of ``f + λ‖c‖²``, solved as a small stacked least squares
    (without constraints, its damped normal equations directly: the same step)."""
    zero = np.zeros(problem.dof)
    f, g, blocks = problem.data_terms(zero, want_hessian=True)
    h = block_diagonal(blocks)
    h = 0.5 * h  # f ≈ ‖Lᵀδ + L⁻¹g/2‖² + const with ½∇²f = L Lᵀ
    h += mu * np.diag(np.maximum(np.diag(h), 1e-12)) + 1e-12 * np.eye(problem.dof)
    if not problem.constraints:       # the same least squares, of its square upper block alone
        return -np.linalg.solve(h, 0.5 * g), f
    chol = np.linalg.cholesky(h)
    top_rhs = -np.linalg.solve(chol, 0.5 * g)
    c, cj = problem.constraint_terms(zero)
    a = np.vstack([chol.T, np.sqrt(lam) * cj])
    b = np.r_[top_rhs, -np.sqrt(lam) * c]
    step = np.linalg.lstsq(a, b, rcond=None)[0]
    return step, f + lam * c @ c


def _penalised(problem: Problem, delta: np.ndarray, lam: float) -> float:
    f = problem.objective(delta)
    c = problem.constraint_terms(delta)[0]
    return f + lam * c @ c


def _minimise_penalised(problem: Problem, lam: float, max_iter: int = MAX_ITERATIONS) -> int:
    """Levenberg-Marquardt on ``f + λ‖c‖²`` from the current chart; returns iterations used."""
    mu = 1e-3
    for it in range(max_iter):
        step, e0 = _lm_step(problem, lam, mu)
        e1 = _penalised(problem, step, lam)
        if e1 <= e0:
            problem.recenter(step)
            mu = max(mu / 3, 1e-9)
            if e0 - e1 <= 1e-12 * max(e0, 1e-30) or np.linalg.norm(step) < 1e-12:
                return it + 1
        else:
            mu *= 10
            if mu > 1e8:
                return it + 1
    return max_iter


def _max_violation(problem: Problem) -> float:
    res = problem.constraint_residuals()
    return max((float(np.abs(r).max()) for r in res if len(r)), default=0.0)


def solve_penalty(problem: Problem, tol: float = TOLERANCE, lam0: float = 1.0,
                  lam_max: float = 1e14, report: SolveReport | None = None,
                  until: float | None = None, factor: float = 10.0,
                  max_iter: int = MAX_ITERATIONS) -> SolveReport:
    """The paper's penalty method: raise λ by ``factor``, warm-started, until ``|c_k| ≤ tol``
    (or ``until``, or λ reaches ``lam_max``); at most ``max_iter`` Levenberg-Marquardt
    iterations at each λ."""
    report = report or SolveReport("penalty")
    lam = lam0
    while True:
        report.iterations += _minimise_penalised(problem, lam, max_iter)
        report.lambda_max = lam
        if not problem.constraints:
            return report
        violation = _max_violation(problem)
        if violation <= tol or lam >= lam_max or (until is not None and violation <= until):
            return report
        lam *= factor


def _violated(problem: Problem) -> list[int]:
    return [k for k, r in enumerate(problem.scaled_residuals())
            if len(r) and np.abs(r).max() > CONFLICT_TOLERANCE]


RELAXED_DATA = 1e-10     # weight of the data, relative, when asking whether relations can hold


def _check_conflicts(problem: Problem) -> None:
    """Refuse a set the penalty method could not satisfy, naming the constraints that clash:
    the violated ones, and each one whose removal lets the violated ones hold. Before that, the
    relations are tried with the data weighing almost nothing: on very precise data (a micron
    of noise, or exact samples of a CAD model) the fit's curvature is so large that λ = 1e8
    does not pull the parameters onto relations that do hold together; then the problem
    continues from there."""
    violated = _violated(problem)
    if not violated:
        return
    relaxed = problem.reweighted(1.0 / RELAXED_DATA)
    solve_penalty(relaxed, lam0=1e2, factor=1e3, lam_max=1e8, until=1e-7)
    if not _violated(relaxed):
        problem.set_chart(relaxed.theta0)
        problem.prepare_constraints()
        return
    touched = {i for k in violated for i in problem.constraints[k][1]}
    culprits = set(violated)
    for k, (_, idx) in enumerate(problem.constraints):
        if k in culprits or not touched & set(idx):
            continue
        trial = problem.without(k)
        solve_penalty(trial, lam0=1e2, factor=1e3, lam_max=1e8, until=1e-7)
        if not _violated(trial):
            culprits.add(k)
    residuals = problem.scaled_residuals()
    names = [f"{problem.constraints[k][0].describe()} (off by {np.abs(residuals[k]).max():.3g})"
             for k in sorted(culprits)]
    raise ConflictingConstraintsError(names, "no parameters satisfy them all at once")


def _select_independent_rows(problem: Problem, report: SolveReport) -> None:
    """Keep the constraint rows that add rank, in order (earlier constraints win)."""
    problem.row_mask = {}
    _, cj = problem.constraint_terms(np.zeros(problem.dof), active_only=False)
    owners = problem.row_owner()
    basis = np.zeros((0, problem.dof))
    keep = np.zeros(len(owners), bool)
    for r, row in enumerate(cj):
        norm = np.linalg.norm(row)
        if norm == 0:
            continue
        v = row / norm
        rest = v - basis.T @ (basis @ v)
        if np.linalg.norm(rest) > RANK_TOLERANCE:
            keep[r] = True
            basis = np.vstack([basis, rest / np.linalg.norm(rest)])
    owners = np.array(owners)
    for k in range(len(problem.constraints)):
        mine = keep[owners == k]
        if not mine.all():
            problem.row_mask[k] = mine
            report.dropped_rows[k] = [int(i) for i in np.flatnonzero(~mine)]


def _slsqp(problem: Problem, report: SolveReport, max_eval: int = 400) -> None:
    n = problem.dof

    def objective(x, grad):
        f, g, _ = problem.data_terms(x)
        if grad.size:
            grad[:] = g
        return f

    def constraints(result, x, grad):
        c, cj = problem.constraint_terms(x)
        result[:] = c
        if grad.size:
            grad[:] = cj

    m = len(problem.constraint_terms(np.zeros(n))[0])
    opt = nlopt.opt(nlopt.LD_SLSQP, n)
    opt.set_min_objective(objective)
    if m:
        opt.add_equality_mconstraint(constraints, [TOLERANCE * 1e-2] * m)
    opt.set_ftol_rel(1e-14)
    opt.set_xtol_rel(1e-12)
    opt.set_maxeval(max_eval)
    try:
        x = opt.optimize(np.zeros(n))
        report.slsqp_result = int(opt.last_optimize_result())
    except nlopt.RoundoffLimited:
        x = np.zeros(n)  # keep the start; the KKT steps below finish the job
        report.slsqp_result = int(nlopt.ROUNDOFF_LIMITED)
    report.iterations += opt.get_numevals()
    if np.all(np.isfinite(x)):
        problem.recenter(x)


def _kkt_step(h: np.ndarray, g: np.ndarray, cj: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The step of [H Cᵀ; C 0] [δ; ν] = [−g; −c], by the null-space method: the relations'
    rows are met by the minimum-norm step of C alone, the fit is minimised in C's null space.
    The fit's curvature H (the points' count over their variance) and the relations' rows
    (order one) differ by many orders of magnitude; solved as one system, the relations would
    be met only to its conditioning."""
    if not len(c):
        return np.linalg.lstsq(h, -g, rcond=None)[0]
    met, null = _relations_step(cj, c)
    if not null.shape[1]:
        return met
    y = np.linalg.lstsq(null.T @ h @ null, -null.T @ (g + h @ met), rcond=None)[0]
    return met + null @ y


def _relations_step(cj: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The minimum-norm tangent step δ that meets the linearised relations, C δ = −c, and a
    basis (columns) of C's null space, the steps that leave them be (C to its numerical rank)."""
    u, sv, vt = np.linalg.svd(cj)
    rank = int(np.sum(sv > sv[0] * 1e-12))
    return -vt[:rank].T @ ((u[:, :rank].T @ c) / sv[:rank]), vt[rank:].T


def _kkt_polish(problem: Problem, report: SolveReport, max_steps: int = 8) -> bool:
    """Constrained Gauss-Newton: [H Cᵀ; C 0] [δ; ν] = [−g; −c] until the relations hold.

    Relations that hold within the tolerance are left as they are: the step only moves along
    them (a residual of 10⁻¹² through a nearly dependent row made a step of 10⁻⁴ that cost the
    fit). Where the relations' curvature over the step takes them off the tolerance (a linear
    step meets them only to first order: the Maratos effect of SQP; 10⁻⁹ off on the flange's
    bolt circle), a second-order correction brings the step back onto them (to 10⁻¹³ there),
    the minimum-norm move of the same rows.

    A step is taken only if it leaves every relation (the rows set aside as dependent too) no
    further from holding than before or than the tolerance, and makes the fit or the relations
    better: a linear step that gains on the fit can cost the relations at second order. A step
    refused is halved, up to ``BACKTRACKS`` times (a line search): where a weakly determined
    surface's fit is far from quadratic over the full step (a bolt hole of 100 points whose
    radius a relation moves), a shorter one still gains.
    Returns whether it converged: it stopped on a step too small to matter (taken or not: a
    step under ``CONVERGED_STEP``, or one whose predicted gain on the fit is below what the
    acceptance can see, with the relations holding), not on a large refused step or the step
    budget.
    """
    # the scaled rows' bound within which every relation holds to TOLERANCE in its own units
    holding = TOLERANCE / max(1.0, problem.length_scale)
    for _ in range(max_steps):
        zero = np.zeros(problem.dof)
        f, g, blocks = problem.data_terms(zero, want_hessian=True)
        c, cj, active = problem.all_constraint_terms(zero)
        h, rows = block_diagonal(blocks), cj[active]
        before = np.abs(c).max(initial=0)
        full = _kkt_step(h, g, rows, c[active] if before > holding else np.zeros(len(rows)))
        for shorter in range(BACKTRACKS + 1):
            step, after = _kept_on(problem, full / 2 ** shorter, rows, active, before)
            refused = after > max(before, TOLERANCE) or (
                after >= before and problem.objective(step) > f * (1 + FIT_RESOLUTION) + 1e-15)
            if not shorter:             # the full step says how close to converged the steps are
                gain = -(g @ step + 0.5 * step @ h @ step)        # the quadratic model's
                small = np.linalg.norm(step) < CONVERGED_STEP or (gain <= FIT_RESOLUTION * f
                                                                  and max(before, after) <= holding)
                if small and refused:
                    return True          # converged where it stands
            if not refused:
                break
        else:
            return False
        problem.recenter(step)
        report.polish_steps += 1
        if small:
            return True
    return False


def _kept_on(problem: Problem, step: np.ndarray, rows: np.ndarray, active: np.ndarray,
             before: float) -> tuple[np.ndarray, float]:
    """A KKT step, with the second-order correction where the relations' curvature over it
    takes them off the tolerance, and the relations' worst residual after it (all rows)."""
    off = problem.constraint_terms(step, active_only=False)[0]
    after = np.abs(off).max(initial=0)
    if after > max(before, TOLERANCE) and len(rows):
        step = step + _relations_step(rows, off[active])[0]
        after = np.abs(problem.constraint_terms(step, active_only=False)[0]).max(initial=0)
    return step, after


def solve_exact(problem: Problem) -> SolveReport:
    """Each independent part of the problem (surfaces joined by relations; a surface no relation
    touches stands alone) solved on its own by :func:`_solve_connected`, then put together: the
    optimum is the same, and a weakly determined surface (a hole seen in part) cannot drift in a
    quasi-Newton solve of relations it is not in."""
    blocks = problem.blocks()
    if len(blocks) == 1 or not problem.constraints:
        return _solve_connected(problem)
    report = SolveReport("slsqp", warm=True)
    thetas, row_mask = list(problem.theta0), {}
    for surfaces, constraints in blocks:
        part = problem.subproblem(surfaces, constraints)
        done = _solve_connected(part)
        for i, theta in zip(surfaces, part.theta0):
            thetas[i] = theta
        for k, mask in part.row_mask.items():
            row_mask[constraints[k]] = mask
        report.dropped_rows.update({constraints[k]: rows for k, rows in done.dropped_rows.items()})
        report.iterations += done.iterations
        report.polish_steps += done.polish_steps
        report.lambda_max = max(report.lambda_max, done.lambda_max)
        report.warm &= done.warm or not constraints
    problem.set_chart(thetas)
    problem.prepare_constraints()
    problem.row_mask = row_mask
    return report


def _solve_connected(problem: Problem) -> SolveReport:
    """KKT steps alone first; if they do not converge, penalty warm-up, redundancy analysis,
    nlopt SLSQP, KKT polish (see module docstring)."""
    report = SolveReport("slsqp")
    if not problem.constraints:
        solve_penalty(problem, report=report)
        report.solver = "slsqp"
        return report
    unmet = sum(np.abs(r).max(initial=0.0) > 1e-6 for r in problem.scaled_residuals())
    # Constrained Gauss-Newton steps alone first: from a solved model a relation joins, or from
    # surfaces fitted alone near relations that nearly hold, they converge in a few steps. If
    # they do not, back to the start and the long way.
    start = [t.copy() for t in problem.theta0]
    _select_independent_rows(problem, report)
    converged = _kkt_polish(problem, report, WARM_STEPS) and _max_violation(problem) <= TOLERANCE
    report.dropped_rows = {}
    if converged:
        # the rows that add rank where the solution is (the covariance uses them), not where
        # the steps started
        _select_independent_rows(problem, report)
        report.warm = True
        return report
    problem.set_chart(start)
    problem.prepare_constraints()
    problem.row_mask = {}
    report.polish_steps = 0
    if unmet:
        # Not yet near the relations: penalty steps to get close.
        solve_penalty(problem, lam0=1e2, factor=1e3, lam_max=1e8, until=1e-7, report=report)
        _check_conflicts(problem)
    for _ in range(2):      # a second pass from where the first ended, with its rows re-chosen
        _select_independent_rows(problem, report)
        _slsqp(problem, report)
        _kkt_polish(problem, report)
        if _max_violation(problem) <= 1e3 * TOLERANCE:
            break
    if _max_violation(problem) > 1e3 * TOLERANCE:
        raise FitError("the constrained solve did not converge to the relations "
                       f"(largest residual {_max_violation(problem):.3g}); check the constraints")
    return report
