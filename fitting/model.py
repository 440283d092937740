"""The incremental constrained model: surfaces and relations added one at a time.

Each surface enters with an unconstrained robust fit of its own points; each relation added
re-solves the whole model warm from the last solution (Werghi et al.'s incremental framework) and
records what it cost in fitting error. Everything is in the frame of the points given (the part
frame for a scan), millimetres and radians; internally the solve runs in a frame centred on the
data.

>>> model = Model()
>>> model.add_surface("S0", "plane", top_points)          # doctest: +SKIP
>>> model.add_surface("S1", "plane", bottom_points)       # doctest: +SKIP
>>> model.add_constraint("distance", ["S0", "S1"], 20.0)  # doctest: +SKIP
>>> model.surface("S0").normal                            # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .constraints import ANGLE_VALUED, Constraint, make_constraint
from .error_model import SAMPLE_POINTS, SurfaceSample, Systematic, systematic_covariance
from .errors import DegenerateSurfaceError, FitError
from .initial import cone_along_axis, initial_theta
from .noise_correlation import correlation_inflation, patch_cell_mm
from .primitives import PRIMITIVES, Plane, Primitive, to_fields
from .solver import (MAX_ITERATIONS, MIN_SCALE_MM, Problem, SolveReport, objective_scale,
                     solve_exact, solve_penalty)
from .surface_data import CORESET_BUDGET, SurfaceData, reduce_points, voxel_index
from .uncertainty import information_blocks, projection, sandwich_covariance, tangent_covariance

__all__ = ["Model", "ConstraintRecord", "COVARIANCE_PARTS"]

COVARIANCE_PARTS = ("total", "statistical", "systematic", "floor")

SOLVERS = {"slsqp": solve_exact, "penalty": solve_penalty}


@dataclass
class ConstraintRecord:
    """A relation in the model, with its residual and what adding it cost.

    ``cost_rms``: increase of the model's RMS distance (mm) when the relation was added; for
    constraints added together, the group's joint cost. ``note``: e.g. why rows were dropped.
    """

    constraint: Constraint
    residual: float = 0.0
    cost_rms: float = 0.0
    note: str | None = None
    test: dict | None = None      # discovered relations: the statistics that admitted them


@dataclass
class _Surface:
    kind: type[Primitive]
    points: np.ndarray            # working frame
    normals: np.ndarray | None
    theta: np.ndarray             # working frame
    inliers: np.ndarray
    voxels: np.ndarray | None = None  # coreset voxel of each point (curved surfaces, many points)
    sq_norm: float = 0.0              # Σ‖x‖² of the points, for the problem's length scale
    views: np.ndarray | None = None   # the view each point came from (a scan), or None
    view_weights: np.ndarray | None = None    # share of its view's error each point carries
    kappa2: tuple[int, float] | None = None   # (inlier count it was measured on, κ²)
    reduced: tuple[np.ndarray, SurfaceData] | None = None   # (inlier array, its reduction)
    square_sum: tuple[np.ndarray, np.ndarray, float] | None = None   # (theta, inliers, Σ r²)
    distances: tuple[np.ndarray, np.ndarray] | None = None   # (theta, every point's distance)
    sampled: tuple[np.ndarray, int, np.ndarray] | None = None   # (inliers, count, a sample)
    centroid: tuple[np.ndarray, np.ndarray] | None = None            # (inliers, their centroid)

    def data(self) -> SurfaceData:
        """The inliers reduced for the solver, computed once per inlier set (a new set is a new
        array: ``inliers`` is replaced, never changed in place)."""
        if self.reduced is None or self.reduced[0] is not self.inliers:
            voxels = None if self.voxels is None else self.voxels[self.inliers]
            self.reduced = (self.inliers, reduce_points(self.kind, self.points[self.inliers], voxels))
        return self.reduced[1]

    def inlier_centroid(self) -> np.ndarray:
        """The inliers' centroid (working frame, mm), computed once per inlier set."""
        if self.centroid is None or self.centroid[0] is not self.inliers:
            self.centroid = (self.inliers, self.points[self.inliers].mean(axis=0))
        return self.centroid[1]

    def inlier_square_sum(self) -> float:
        """Σ r² (mm²) of the inliers at the current parameters, computed once per state."""
        cached = self.square_sum
        if cached is None or cached[1] is not self.inliers or not np.array_equal(cached[0], self.theta):
            cached = self.square_sum = (self.theta.copy(), self.inliers,
                                        self.square_sum_of(self.inliers))
        return cached[2]

    def square_sum_of(self, keep: np.ndarray) -> float:
        """Σ r² (mm²) of the points ``keep`` (an inlier mask, now or before) at the current
        parameters: for a plane and the inliers it was reduced for, from the reduction (a
        plane's Σ r² is a quadratic form in its points' moments: exact, and no pass over the
        points), else from the points."""
        if self.kind is Plane and self.reduced is not None and self.reduced[0] is keep:
            rows = self.reduced[1].rows(self.theta)
            return float(rows @ rows)
        r = self.all_distances()[keep]
        return float(r @ r)

    def sample(self) -> tuple[int, np.ndarray]:
        """The inlier count and at most ``SAMPLE_POINTS`` of the inliers' indices (a fixed random
        draw) for the systematic propagation, drawn once per inlier set."""
        if self.sampled is None or self.sampled[0] is not self.inliers:
            index = np.flatnonzero(self.inliers)
            take = index if len(index) <= SAMPLE_POINTS else \
                np.random.default_rng(0).choice(index, SAMPLE_POINTS, replace=False)
            self.sampled = (self.inliers, len(index), take)
        return self.sampled[1], self.sampled[2]

    def all_distances(self) -> np.ndarray:
        """Signed distances (mm) of all the surface's points at the current parameters,
        computed once per state (a solve's trim and the sums after it share them); read-only."""
        if self.distances is None or not np.array_equal(self.distances[0], self.theta):
            r = self.kind.distance(self.theta, self.points)
            r.flags.writeable = False
            self.distances = (self.theta.copy(), r)
        return self.distances[1]


class Model:
    """A constrained multi-surface model.

    Parameters
    ----------
    solver : ``"slsqp"`` (penalty warm-up, nlopt SLSQP, exact) or ``"penalty"`` (the paper's).
    trim_sigma : points farther than this many robust standard deviations (1.4826·MAD) from their
        surface are left out of the fit; None keeps every point.
    coreset_budget : reduced points per curved surface.
    systematic : the measurement's systematic errors (:class:`fitting.error_model.Systematic`),
        carried into every covariance beside the statistical part; None: statistical only.
    correlation_cell_mm : cell size over which each surface's noise correlation κ² is measured;
        None: a quarter of the surface's footprint (:func:`fitting.noise_correlation.patch_cell_mm`).
    fit_iterations : Levenberg-Marquardt iterations of each solve of a surface fitted alone
        (between trims of its inliers).

    The statistical covariance is the sandwich of each surface's own noise variance (from its
    residuals) and κ² through the constrained solution (:mod:`fitting.uncertainty`); the total
    adds the systematic part.
    """

    def __init__(self, solver: str = "slsqp", trim_sigma: float | None = 3.0,
                 coreset_budget: int = CORESET_BUDGET, systematic: Systematic | None = None,
                 correlation_cell_mm: float | None = None, fit_iterations: int = MAX_ITERATIONS):
        if solver not in SOLVERS:
            raise FitError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        self.solver, self.trim_sigma, self.coreset_budget = solver, trim_sigma, coreset_budget
        self.fit_iterations = fit_iterations
        self.systematic = systematic if systematic is not None else Systematic()
        self.correlation_cell_mm = correlation_cell_mm
        self._surfaces: dict[str, _Surface] = {}
        self.records: list[ConstraintRecord] = []
        self.origin: np.ndarray | None = None
        self.seconds = 0.0
        self.last_report: SolveReport | None = None
        self._solved: Problem | None = None
        self._covariance: dict[str, np.ndarray] | None = None   # per part, at _solved
        self._before: tuple | None = None       # the state before the last add_constraints

    @classmethod
    def at_truth(cls, surfaces: dict[str, tuple[Primitive, np.ndarray]],
                 constraints: list[Constraint]) -> "Model":
        """A model held at given true parameters (no fit), with each surface's noise-free points.

        Its ``quantity_std(q, sigma2=σ²)`` is the constrained Cramér-Rao bound of ``q`` for
        Gaussian noise of variance σ² along the surface normals.
        """
        model = cls(trim_sigma=None)
        for sid, (primitive, points) in surfaces.items():
            points = np.asarray(points, dtype=float)
            if model.origin is None:
                model.origin = points.mean(axis=0)
            theta = primitive.shifted(primitive.to_vector(), model.origin)
            local = points - model.origin
            model._surfaces[sid] = _Surface(type(primitive), local, None, theta,
                                            np.ones(len(points), bool), None,
                                            float(np.sum(local ** 2)))
        model.records = [ConstraintRecord(model._make(c)) for c in constraints]
        model._solved = model._problem(model.surface_ids, model.records)
        return model

    # --- surfaces -----------------------------------------------------------------------------
    @property
    def surface_ids(self) -> list[str]:
        return list(self._surfaces)

    def kind(self, sid: str) -> str:
        return self._surfaces[sid].kind.kind

    def add_surface(self, sid: str, kind: str, points: np.ndarray,
                    normals: np.ndarray | None = None, views: np.ndarray | None = None,
                    view_weights: np.ndarray | None = None) -> Primitive:
        """Add surface ``sid`` of type ``kind`` through ``points`` (n, 3, mm); fit it alone.
        ``views``: the index of the view each point came from, for the systematic errors per
        view; ``view_weights``: how much of that view's error each point carries (a merged
        point that averages n views: 1/√n).

        Raises :class:`DegenerateSurfaceError` naming the surface when the points cannot
        determine it.
        """
        start = time.perf_counter()
        if sid in self._surfaces:
            raise FitError(f"surface {sid} is already in the model")
        if kind not in PRIMITIVES:
            raise FitError(f"surface {sid}: unknown type {kind!r}; types: {', '.join(PRIMITIVES)}")
        primitive = PRIMITIVES[kind]
        points = _checked_points(sid, primitive, points)
        if self.origin is None:
            self.origin = points.mean(axis=0)
        local = points - self.origin
        if normals is not None:
            normals = np.asarray(normals, dtype=float)
        theta = primitive.canonical(initial_theta(kind, local, normals))
        voxels = None if primitive.kind == "plane" else voxel_index(local, self.coreset_budget)
        per_point = []
        for name, values in (("view indices", views), ("view weights", view_weights)):
            if values is not None:
                values = np.asarray(values).reshape(-1)
                if len(values) != len(local):
                    raise FitError(f"surface {sid}: {len(values)} {name} for {len(local)} points")
            per_point.append(values)
        views = None if per_point[0] is None else per_point[0].astype(np.int64)
        weights = None if per_point[1] is None else per_point[1].astype(float)
        surface = _Surface(primitive, local, normals, theta, np.ones(len(local), bool), voxels,
                           float(np.sum(local ** 2)), views, weights)
        self._surfaces[sid] = surface
        self._solved, self._before = None, None
        try:
            self._fit_alone(sid)
        except Exception:
            del self._surfaces[sid]
            raise
        self.seconds += time.perf_counter() - start
        return self.surface(sid)

    def unconstrained(self) -> "Model":
        """A new model of the same surfaces (points, views, settings), each fitted alone, with no
        relation: what the data alone say, to test a relation against."""
        free = Model(self.solver, self.trim_sigma, self.coreset_budget, self.systematic,
                     self.correlation_cell_mm, self.fit_iterations)
        for sid, s in self._surfaces.items():
            free.add_surface(sid, self.kind(sid), s.points + self.origin, s.normals, s.views,
                             s.view_weights)
        free.solve()
        return free

    def _fit_alone(self, sid: str) -> None:
        """Fit one surface alone, trimming its outliers between solves. A cone whose solve ran
        out of the full budget of iterations (:data:`fitting.solver.MAX_ITERATIONS`) goes on
        from the floor of the valley it crawled along (:func:`fitting.initial.cone_along_axis`:
        a cone of half-angle 0.3° needed 100-250 iterations, and the budget left its
        half-angle's error 1.6 times its std). A scoring fit with a smaller budget (the type
        choice's) stops where its budget leaves it: going on cost a real cloud's segmentation
        10-20 % more, and changed no type."""
        surface = self._surfaces[sid]
        for _ in range(6):
            problem = self._problem([sid], [])
            report = solve_penalty(problem, max_iter=self.fit_iterations)
            surface.theta = problem.theta0[0]
            if not np.all(np.isfinite(surface.theta)):
                raise DegenerateSurfaceError(sid, f"its points do not determine a {self.kind(sid)}",
                                             "check the labels or give the surface another type")
            moved = (report.iterations >= self.fit_iterations >= MAX_ITERATIONS
                     and self._to_valley_floor(sid))
            if not self._retrim(sid) and not moved:
                break

    def _to_valley_floor(self, sid: str) -> bool:
        """For a cone: move to :func:`fitting.initial.cone_along_axis` of its inliers where that
        lies closer to them; True if it moved."""
        surface = self._surfaces[sid]
        if surface.kind.kind != "cone":
            return False
        points = surface.points[surface.inliers]
        floor = surface.kind.canonical(cone_along_axis(surface.theta, points))
        if not (np.mean(surface.kind.distance(floor, points) ** 2)
                < np.mean(surface.kind.distance(surface.theta, points) ** 2)):
            return False
        surface.theta = floor
        return True

    def _retrim(self, sid: str, min_change: float = 0.0) -> bool:
        """Recompute the inlier set of one surface; True if it changed (in more than
        ``min_change`` of the points: smaller changes are not taken, so the inlier set stays
        the one the parameters were solved with)."""
        if self.trim_sigma is None:
            return False
        s = self._surfaces[sid]
        r = np.abs(s.all_distances())
        scale = max(1.4826 * np.median(r[s.inliers]), MIN_SCALE_MM)
        inliers = r <= self.trim_sigma * scale
        if inliers.sum() < max(s.kind.dof + 1, 0.5 * len(r)):
            return False
        changed = np.count_nonzero(inliers != s.inliers)
        if changed == 0 or changed <= min_change * len(r):
            return False
        s.inliers = inliers
        return True

    # --- constraints --------------------------------------------------------------------------
    def add_constraint(self, constraint: Constraint | str, surfaces=None, value: float | None = None,
                       source: str = "user") -> ConstraintRecord:
        """Add one relation and re-solve warm; returns its record (residual, cost).

        ``constraint`` is a :class:`Constraint` or a type name with ``surfaces`` and ``value``
        (mm, or radians for angles).
        """
        return self.add_constraints([self._make(constraint, surfaces, value, source)])[0]

    def add_constraints(self, constraints: list[Constraint]) -> list[ConstraintRecord]:
        """Add several relations and re-solve once (:meth:`undo` takes them back). If the solve
        fails, the model is left as it was and the error raised."""
        start = time.perf_counter()
        constraints = [self._make(c) for c in constraints]
        rms_before = self.rms()
        before = self._state()
        new = [ConstraintRecord(c) for c in constraints]
        self.records.extend(new)
        try:
            self.solve()
        except Exception:
            self._restore(before)
            raise
        self._before = before
        cost = self.rms() - rms_before
        for record in new:
            record.cost_rms = cost
        self.seconds += time.perf_counter() - start
        return new

    def _make(self, constraint, surfaces=None, value=None, source="user") -> Constraint:
        kinds = {sid: s.kind.kind for sid, s in self._surfaces.items()}
        if isinstance(constraint, Constraint):
            return make_constraint(constraint.type, constraint.surfaces, kinds, constraint.value,
                                   constraint.source)
        return make_constraint(constraint, surfaces, kinds, value, source)

    # --- solving ------------------------------------------------------------------------------
    def _problem(self, sids: list[str], records: list[ConstraintRecord]) -> Problem:
        index = {sid: i for i, sid in enumerate(sids)}
        surfaces = [self._surfaces[sid] for sid in sids]
        data = [s.data() for s in surfaces]
        thetas = [s.theta for s in surfaces]
        length = max(np.sqrt(sum(s.sq_norm for s in surfaces) / sum(len(s.points) for s in surfaces)), 1.0)
        cons = [(r.constraint, tuple(index[sid] for sid in r.constraint.surfaces)) for r in records]
        return Problem([s.kind for s in surfaces], thetas, data, cons, length_scale=length,
                       objective_scale=objective_scale(data, thetas))

    def solve(self) -> SolveReport:
        """Solve all surfaces with all relations (warm from the current parameters)."""
        sids = self.surface_ids
        for _ in range(3):
            problem = self._problem(sids, self.records)
            report = SOLVERS[self.solver](problem)
            for sid, theta in zip(sids, problem.theta0):
                self._surfaces[sid].theta = theta
            changed = [self._retrim(sid, min_change=0.005) for sid in sids]
            if not any(changed):
                break
        self.last_report, self._solved, self._covariance = report, problem, None
        residuals = problem.constraint_residuals()
        for k, record in enumerate(self.records):
            record.residual = float(np.abs(residuals[k]).max(initial=0.0))
            dropped = report.dropped_rows.get(k, [])
            total = len(residuals[k])
            if dropped:
                record.note = ("redundant: implied by the constraints before it, not enforced again"
                               if len(dropped) == total else
                               f"{len(dropped)} of {total} residual rows implied by earlier constraints")
            else:
                record.note = None
        return report

    # --- results ------------------------------------------------------------------------------
    def surface(self, sid: str) -> Primitive:
        """The fitted surface ``sid`` in the frame of the input points."""
        s = self._surfaces[sid]
        return s.kind.from_vector(s.kind.shifted(s.theta, -self.origin))

    def residuals(self, sid: str) -> np.ndarray:
        """Signed distances (mm) of all of the surface's points (inliers and trimmed)."""
        return self._surfaces[sid].all_distances().copy()

    def points(self, sid: str) -> np.ndarray:
        """The surface's points (n, 3, mm) in the frame of the input."""
        return self._surfaces[sid].points + self.origin

    def inliers(self, sid: str) -> np.ndarray:
        return self._surfaces[sid].inliers.copy()

    def inlier_square_sums(self) -> dict[str, tuple[np.ndarray, float]]:
        """Each surface's inlier mask and Σ r² (mm²) over it at the current parameters: a
        snapshot to measure a later solve's rise on the same points (:meth:`square_sums_over`;
        the masks are the model's own, replaced by a solve, never changed)."""
        return {sid: (s.inliers, s.inlier_square_sum()) for sid, s in self._surfaces.items()}

    def square_sums_over(self, snapshot: dict[str, tuple[np.ndarray, float]]) -> dict[str, float]:
        """Each surface's Σ r² (mm²) at the current parameters over the inliers of an
        :meth:`inlier_square_sums` snapshot."""
        return {sid: self._surfaces[sid].square_sum_of(keep) for sid, (keep, _) in snapshot.items()}

    def rms(self) -> float:
        """RMS distance (mm) of every inlier point to its surface."""
        if not self._surfaces:
            return 0.0
        surfaces = self._surfaces.values()
        return float(np.sqrt(sum(s.inlier_square_sum() for s in surfaces) /
                             sum(int(s.inliers.sum()) for s in surfaces)))

    def _solution_problem(self) -> Problem:
        """The chart of the last solve (solved anew if a surface came in since)."""
        if self._solved is None:
            self.solve()
        return self._solved

    def noise_variance(self) -> float:
        """σ² (mm²) estimated from the residuals, with the constrained degrees of freedom."""
        problem = self._solution_problem()
        rank = np.linalg.matrix_rank(problem.constraint_terms(np.zeros(problem.dof))[1]) \
            if self.records else 0
        n = sum(int(s.inliers.sum()) for s in self._surfaces.values())
        sq = sum(float(np.sum(self.residuals(sid)[s.inliers] ** 2))
                 for sid, s in self._surfaces.items())
        return sq / max(n - (problem.dof - rank), 1)

    def surface_noise(self) -> dict[str, tuple[float, float]]:
        """Per surface, its noise variance σ² (mm², from its inliers' residuals with its own
        degrees of freedom) and its correlation inflation κ² (measured once per inlier set)."""
        out = {}
        for sid, s in self._surfaces.items():
            count = int(s.inliers.sum())
            if s.kappa2 is None or s.kappa2[0] != count:
                pts = s.points[s.inliers]
                cell = self.correlation_cell_mm or patch_cell_mm(pts)
                s.kappa2 = (count, correlation_inflation(pts, self.residuals(sid)[s.inliers], cell))
            out[sid] = (s.inlier_square_sum() / max(count - s.kind.dof, 1), s.kappa2[1])
        return out

    def tangent_covariance(self, sigma2: float | None = None, part: str = "total"
                           ) -> tuple[Problem, np.ndarray]:
        """The solution's chart and its tangent covariance: ``part`` of the error model
        (``"total"``, ``"statistical"`` or ``"systematic"``, kept until the next solve), or, with
        ``sigma2``, that of independent noise of that variance on every point (the Cramér-Rao
        bound at true parameters). ``"floor"``: the part of the systematic one that more views
        would not average away."""
        problem = self._solution_problem()
        if sigma2 is not None:
            return problem, tangent_covariance(problem, sigma2)
        if self._covariance is None:
            blocks = information_blocks(problem)
            proj = projection(problem, blocks)
            noise = self.surface_noise()
            stat = sandwich_covariance(proj, blocks,
                                       [noise[sid][0] * noise[sid][1] for sid in self.surface_ids])
            sys, floor = ((np.zeros_like(stat),) * 2 if self.systematic.empty else
                          systematic_covariance(self._samples(problem), proj, self.systematic))
            self._covariance = {"statistical": stat, "systematic": sys, "total": stat + sys,
                                "floor": floor, "projection": proj, "information": blocks}
        if part not in COVARIANCE_PARTS:
            raise FitError(f"unknown covariance part {part!r}; choose one of "
                           f"{', '.join(COVARIANCE_PARTS)}")
        return problem, self._covariance[part]

    def _samples(self, problem: Problem) -> list[SurfaceSample]:
        """Each surface's inliers, sampled, for the systematic propagation."""
        charts = problem.chart_jacobians(np.zeros(problem.dof))
        out = []
        for i, (sid, s) in enumerate(self._surfaces.items()):
            count, take = s.sample()
            local, theta = s.points[take], problem.theta0[i]
            out.append(SurfaceSample(local + self.origin, s.kind.normals(theta, local),
                                     s.kind.jacobian(theta, local) @ charts[i],
                                     None if s.views is None else s.views[take],
                                     None if s.view_weights is None else s.view_weights[take],
                                     count / len(take),
                                     slice(problem.offsets[i], problem.offsets[i + 1]),
                                     s.kind.kind != "plane"))
        return out

    def constraint_test(self, constraint: Constraint
                        ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
        """A relation not (yet) in the model, at the current solution: its residual rows
        (natural units: mm, or cosines/sines), their units, and their covariance (m, m) from the
        parameters' statistical and systematic covariances — what a χ² test of the relation
        needs."""
        r, units, jac = self.constraint_rows(constraint)
        _, stat = self.tangent_covariance(part="statistical")
        _, sys = self.tangent_covariance(part="systematic")
        return r, units, jac @ stat @ jac.T, jac @ sys @ jac.T

    def constraint_rows(self, constraint: Constraint) -> tuple[np.ndarray, list[str], np.ndarray]:
        """A relation not (yet) in the model, at the current solution: its residual rows
        (natural units), their units, and their Jacobian (m, dof) in the solution's tangent
        coordinates (those of :meth:`tangent_covariance` and :meth:`linearisation`)."""
        constraint = self._make(constraint)
        problem = self._solution_problem()
        index = [self.surface_ids.index(sid) for sid in constraint.surfaces]
        kinds = [problem.kinds[i] for i in index]
        thetas = [problem.theta0[i] for i in index]
        constraint.prepare(kinds, thetas, [problem.bases[i] for i in index])
        r, blocks, units = constraint.evaluate(thetas)
        jac = np.zeros((len(r), problem.dof))
        for i, block in zip(index, blocks):
            kind = problem.kinds[i]
            chart = kind.retract_jacobian(problem.theta0[i], problem.bases[i], np.zeros(kind.dof))
            jac[:, problem.offsets[i]:problem.offsets[i + 1]] += block @ chart
        return np.asarray(r, float), list(units), jac

    def linearisation(self) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """The fit at the current solution, to second order in the tangent coordinates δ of
        :meth:`constraint_rows`: the projection P (dof, dof) of the constrained solution
        (:func:`fitting.uncertainty.projection`; relations ``J δ = −r`` added to the model move
        it by ``δ = −P Jᵀ (J P Jᵀ)⁺ r``), each surface's information ``J_sᵀJ_s`` and half
        gradient ``J_sᵀ r_s`` (mm units): its Σ r² becomes ``Σ r² + 2 gᵀδ_s + δ_sᵀ I δ_s``."""
        problem, _ = self.tangent_covariance(part="statistical")
        _, gradient, _ = problem.data_terms(np.zeros(problem.dof))
        return (self._covariance["projection"], self._covariance["information"],
                0.5 * problem.objective_scale * gradient)

    def undo(self) -> list[ConstraintRecord]:
        """Take back the last :meth:`add_constraints`: its relations leave, and every surface
        returns to its parameters and inliers from before (no re-solve: a solve that went wrong
        leaves nothing behind). Returns the records taken out."""
        if self._before is None:
            raise FitError("nothing to undo: no relations were added since the last undo")
        taken = self.records[self._before[0]:]
        self._restore(self._before)
        return taken

    def _state(self) -> tuple:
        """What a solve changes: the relation count, each surface's parameters and inliers, the
        records' residuals and notes, and the solution's chart and covariance."""
        return (len(self.records),
                {sid: (s.theta.copy(), s.inliers) for sid, s in self._surfaces.items()},
                [(r.residual, r.note) for r in self.records],
                self._solved, self._covariance, self.last_report)

    def _restore(self, state: tuple) -> None:
        count, surfaces, records, self._solved, self._covariance, self.last_report = state
        del self.records[count:]
        for sid, (theta, inliers) in surfaces.items():
            # an inlier mask is replaced, never changed: the same array comes back, and with
            # it what was reduced and summed over it
            self._surfaces[sid].theta, self._surfaces[sid].inliers = theta.copy(), inliers
        for record, (residual, note) in zip(self.records, records):
            record.residual, record.note = residual, note
        if self._solved is not None:
            self._solved.prepare_constraints()     # the relations' reference bases at its chart
        self._before = None

    def remove_constraint(self, index: int) -> ConstraintRecord:
        """Take relation ``index`` out of the model and re-solve; returns its record."""
        record = self.records.pop(index)
        self._before = None
        self.solve()
        return record

    def quantity_std(self, quantity, sigma2: float | None = None, part: str = "total") -> float:
        """Standard deviation of ``quantity(model_surfaces: dict[id, Primitive]) -> float``
        (``part`` and ``sigma2`` as for :meth:`tangent_covariance`)."""
        problem, cov = self.tangent_covariance(sigma2, part)
        grad = _tangent_gradient(problem, self.surface_ids, self.origin, quantity)
        return float(np.sqrt(max(grad @ cov @ grad, 0.0)))

    def parameter_covariance(self, part: str = "total") -> dict[str, np.ndarray]:
        """Per surface, the covariance of its parameter vector in the part frame (mm, and the
        vector's own units); ``part`` of the error model as for :meth:`tangent_covariance`."""
        problem, cov = self.tangent_covariance(part=part)
        out = {}
        for i, sid in enumerate(self.surface_ids):
            kind = self._surfaces[sid].kind
            sl = slice(problem.offsets[i], problem.offsets[i + 1])
            g = _to_part_jacobian(kind, problem.theta0[i], self.origin) @ \
                kind.retract_jacobian(problem.theta0[i], problem.bases[i], np.zeros(kind.dof))
            out[sid] = g @ cov[sl, sl] @ g.T
        return out

    def parameter_std(self, part: str = "total") -> dict[str, np.ndarray]:
        """Per surface, the standard deviation of each entry of its parameter vector."""
        return {sid: np.sqrt(np.maximum(np.diag(c), 0.0))
                for sid, c in self.parameter_covariance(part).items()}

    def error_model(self) -> dict:
        """What the standard deviations stand for (model.json's ``error_model``)."""
        statistical = ("each surface's fit covariance from its residuals' variance, inflated by "
                       "their correlation from point to point (kappa2), through the relations")
        if self.systematic.empty:
            return {"statistical": statistical, "systematic": None, "statistical_only": True,
                    "note": "no systematic errors given: the error bars are statistical only "
                            "and understate what a sensor's calibration and distortion add"}
        return {"statistical": statistical, "systematic": self.systematic.to_dict(),
                "statistical_only": False}

    def location_std(self, covariances: dict[str, np.ndarray] | None = None) -> dict[str, float]:
        """Per surface, how well its position is known where its points are (mm, the worst
        direction): the foot of its points' centroid on the plane, on the axis of a cylinder or
        cone, or a sphere's centre. Unlike ``d`` or ``axis_point`` (taken at the part origin),
        it carries no lever arm of the direction's error over the distance to the origin."""
        covariances = covariances or self.parameter_covariance()
        out = {}
        for sid, cov in covariances.items():
            kind = self._surfaces[sid].kind
            theta = self.surface(sid).to_vector()
            centroid = self._surfaces[sid].inlier_centroid() + self.origin
            h = 1e-6
            jac = np.column_stack([(_anchor(kind.kind, theta + e, centroid) -
                                    _anchor(kind.kind, theta - e, centroid)) / (2 * h)
                                   for e in h * np.eye(kind.dim)])
            out[sid] = float(np.sqrt(max(np.linalg.eigvalsh(jac @ cov @ jac.T).max(), 0.0)))
        return out

    def to_dict(self, seconds: float | None = None) -> dict:
        """The model as model.json: units and frame, the surfaces with their parameters, point
        counts, RMS and standard deviations (``std``: total; ``std_statistical`` and
        ``std_systematic``: its two parts; ``std_floor``: what of the systematic part more views
        would not average away; each with ``location_mm``, see :meth:`location_std`), the
        relations, the fit, and the ``error_model`` behind the stds."""
        stds = {}
        for part in COVARIANCE_PARTS if self._surfaces else ():
            covariances = self.parameter_covariance(part)
            location = self.location_std(covariances)
            for sid, s in self._surfaces.items():
                std = to_fields(s.kind.kind, np.sqrt(np.maximum(np.diag(covariances[sid]), 0.0)))
                std["location_mm"] = location[sid]
                stds[sid, part] = std
        noise = self.surface_noise() if self._surfaces else {}
        surfaces = []
        for sid, s in self._surfaces.items():
            entry = {"id": sid, "type": s.kind.kind}
            entry.update(to_fields(s.kind.kind, self.surface(sid).to_vector()))
            count = int(s.inliers.sum())
            entry.update(points=int(len(s.points)), inliers=count,
                         rms=float(np.sqrt(s.inlier_square_sum() / count)), kappa2=noise[sid][1],
                         std=stds[sid, "total"], std_statistical=stds[sid, "statistical"],
                         std_systematic=stds[sid, "systematic"], std_floor=stds[sid, "floor"])
            surfaces.append(entry)
        constraints = []
        for rec in self.records:
            c = rec.constraint
            entry = {"type": c.type, "surfaces": list(c.surfaces)}
            if c.value is not None:
                if c.type in ANGLE_VALUED:
                    entry["value_deg"] = float(np.degrees(c.value))
                else:
                    entry["value"] = c.value
            entry.update(residual=rec.residual, source=c.source, cost_rms=rec.cost_rms)
            if rec.note:
                entry["note"] = rec.note
            if rec.test:
                entry["test"] = rec.test
                entry["resolved"] = rec.test["resolved"]
            constraints.append(entry)
        return {"units": "mm", "frame": "part", "surfaces": surfaces, "constraints": constraints,
                "error_model": self.error_model(),
                "fit": {"rms": self.rms(), "solver": self.solver,
                        "seconds": self.seconds if seconds is None else seconds,
                        "sigma": float(np.sqrt(self.noise_variance())) if self._surfaces else None}}


def _checked_points(sid: str, primitive: type[Primitive], points) -> np.ndarray:
    try:
        points = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise DegenerateSurfaceError(sid, "its points are not numbers", "pass an (n, 3) array")
    if points.ndim != 2 or points.shape[1] != 3:
        raise DegenerateSurfaceError(sid, f"points have shape {points.shape}, not (n, 3)",
                                     "pass one row of x, y, z per point")
    if len(points) == 0:
        raise DegenerateSurfaceError(sid, "has no points", "drop it or check its label")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DegenerateSurfaceError(
            sid, f"{int(bad.sum())} of {len(points)} points have NaN or infinite coordinates",
            "remove invalid points (invalid depth) before fitting")
    need = primitive.dof + 1
    if len(points) < need:
        raise DegenerateSurfaceError(sid, f"has {len(points)} points, a {primitive.kind} needs at "
                                     f"least {need}", "merge it into a neighbour or drop it")
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    spread = sv / max(sv[0], 1e-300)
    if sv[0] < 1e-9 or spread[1] < 1e-9:
        raise DegenerateSurfaceError(sid, "its points are collinear (or all the same)",
                                     f"a {primitive.kind} needs points spread over an area")
    if primitive.kind != "plane" and spread[2] < 1e-9:
        raise DegenerateSurfaceError(sid, "its points are coplanar",
                                     f"a {primitive.kind} needs points off a plane; "
                                     "fit it as a plane instead")
    return points


def _anchor(kind: str, theta: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """Where a surface (part-frame parameter vector) is at its points' centroid: the foot of the
    centroid on the plane or on the axis, or the centre (mm)."""
    if kind == "plane":
        n = theta[:3] / np.linalg.norm(theta[:3])
        return centroid - (n @ centroid - theta[3]) * n
    if kind == "sphere":
        return theta[:3]
    axis, point = (theta[:3], theta[3:6]) if kind == "cylinder" else (theta[3:6], theta[:3])
    axis = axis / np.linalg.norm(axis)
    return point + ((centroid - point) @ axis) * axis


def _to_part_jacobian(kind: type[Primitive], theta: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """∂θ_part/∂θ_working by central differences (a small affine-like map)."""
    h = 1e-7
    cols = []
    for j in range(kind.dim):
        e = np.zeros(kind.dim)
        e[j] = h
        cols.append((kind.shifted(theta + e, -origin) - kind.shifted(theta - e, -origin)) / (2 * h))
    return np.column_stack(cols)


def _tangent_gradient(problem: Problem, sids: list[str], origin: np.ndarray, quantity) -> np.ndarray:
    def value(delta):
        thetas = problem.thetas_at(delta)
        surfaces = {sid: k.from_vector(k.shifted(t, -origin))
                    for sid, k, t in zip(sids, problem.kinds, thetas)}
        return quantity(surfaces)

    h = 1e-6
    grad = np.zeros(problem.dof)
    for j in range(problem.dof):
        e = np.zeros(problem.dof)
        e[j] = h
        grad[j] = (value(e) - value(-e)) / (2 * h)
    return grad
