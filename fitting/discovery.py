"""Relation discovery: the designer's relations found in the data, tested, then enforced.

Candidates between well-supported surfaces come in four stages, each building on the ones before:

1. orientation: parallel, orthogonal, or a round angle (multiples of ``angle_step_deg`` and the
   configured values) between planes' normals and cylinders' / cones' axes;
2. incidence: coplanar planes, coaxial axes, concentric spheres, an axis lying in a plane,
   tangency, mirror symmetry about a third plane;
3. equality: equal radii, equal distances between two pairs of parallel planes;
4. dimensions: radii, cone half-angles, distances (parallel planes, plane to axis or centre,
   parallel axes, centres) that sit on a round value (multiples of the steps, or configured).

Each candidate is tested against the model's total error model (:meth:`Model.constraint_test`:
the statistical covariance with each surface's own noise and its correlation κ², plus the
systematic part, both through the constrained solution): at the current solution the linearised
``χ² = cᵀ (C Σ_total Cᵀ)⁻¹ c`` must be within the χ² quantile at ``confidence``; then the
relation is enforced, and kept only if the re-solved fit of the points does not reject it — the
likelihood-ratio statistic, the fit's rise ``Σ_s ΔRSS_s / (κ_s² σ_s²)`` (in independent
samples), counted against the total error model (scaled by ``χ²_total / χ²_statistical``, the
share of the deviation the systematic errors can explain), within the same quantile. The
practical tolerances (``angle_tolerance_deg``, ``length_tolerance_mm``) only ever refuse: where
the data resolve them (``z σ_total`` within the tolerance) a larger deviation is refused. Where
the data cannot resolve the tolerance, a relation they do not reject is enforced only where they
favour it ``round_value_odds`` to 1 over the next round value, a step away in any direction of its
rows (:func:`_round_value_log_odds`). Any accepted relation whose data cannot rule out a
designed near-miss (``near_miss_deg``, ``near_miss_mm``: a 0.5° draft, a bore 0.1 mm off) is
recorded as unresolved — consistent with both the exact relation and the near-miss — so that a
reader knows the data did not decide. A candidate that already holds to 1e-6 (mm, or the sine
of an angle: implied by the relations before it, far below anything a scan resolves) is not
added. Candidates are decided one at a time: within a stage the plainer relation first (parallel
and orthogonal before a round angle: two angles of 30° and 60° to two orthogonal faces imply
orthogonality only to second order, a degenerate intersection the solver should not be asked to
find), then the most certain (smallest χ² per row) first, each tested at the solution the
relations accepted before it give. Within a stage that solution is followed to first order (the
constrained solution's projection and both covariances updated by each accepted relation's rows,
no re-solve), the stage's accepted relations are enforced in one solve, and each must pass the
likelihood-ratio test on its share of that solve's fit rise; a candidate the stage's accepted
relations imply in whole or in part (a first-order test of it would be second-order noise), or
whose likelihood ratio, from its second-order fit rise, comes near its quantile, is decided
after that solve, at its solution, one at a time (a solve for each one accepted). If the solve
fails or rejects one of them, the stage is decided again one relation and one solve at a time.
Every decision is returned with its statistic and reason, except for the equal distances and
mirror planes whose pairs of planes alone show that their first test would refuse them
(:func:`_not_far_off`), which are not proposed. Units: millimetres and degrees in the settings and records.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import chdtrc, chdtri, gammaln, ive

from .constraints import ANGLE_VALUED, CONSTRAINT_TYPES, Constraint
from .errors import FitError
from .model import Model

__all__ = ["DiscoverySettings", "Decision", "discover", "STAGES"]

FAR_OFF = 100.0     # a candidate whose first χ² is this many times its quantile is refused then
# Relations on four / three planes made of pairs of planes (positions in the relation, the first
# of each pair as ``coplanar`` takes it: its reference basis and sign), each pair parallel and
# their gaps, signed s·d_b − d_a, adding to ±(one another) (equal_distance: |g_01| − |g_23|;
# symmetric: g_20 + g_21, opposite gaps from the mirror), and their row count.
PLANE_PAIRS = {"equal_distance": ((0, 1), (2, 3), True, 5), "symmetric": ((2, 0), (2, 1), False, 5)}

STAGES = {
    "orientation": ("parallel", "orthogonal", "angle"),
    "incidence": ("coplanar", "coaxial", "concentric", "axis_in_plane", "tangent", "symmetric"),
    "equality": ("equal_radius", "equal_distance"),
    "dimension": ("radius", "half_angle", "distance"),
}
CLOSE = 0.8           # a likelihood ratio, to second order, past this share of its quantile is
# left to the re-solved fit (within a stage: :func:`_stage`)
IMPLIED = 1e-6        # a relation whose residual is this small already holds (mm, or a sine)


@dataclass
class DiscoverySettings:
    """Knobs of :func:`discover` (mm, degrees).

    angle_step_deg, angles_deg : round angles tried (multiples of the step, and these values).
    distance_step_mm, radius_step_mm, values_mm : round lengths tried.
    angle_tolerance_deg, length_tolerance_mm : the largest deviation accepted where the data
        resolve it (they only refuse: the error model decides what is accepted within them; a
        relation the data cannot resolve to the tolerance is decided by the error model and
        recorded as unresolved).
    near_miss_deg, near_miss_mm : the smallest miss a designer means (a draft, a bore off a
        round radius): an accepted relation whose data cannot rule out a miss this large is
        recorded as unresolved, "consistent with both".
    confidence : of the χ² tests.
    round_value_odds : where the data do not resolve the tolerance, how many times likelier
        than under the next round value (a step away, in any direction of the relation's rows)
        the data must be under the relation for it to be enforced.
    min_points : surfaces with fewer inliers take part in no candidate.
    """

    angle_step_deg: float = 15.0
    angles_deg: tuple[float, ...] = ()
    distance_step_mm: float = 1.0
    radius_step_mm: float = 0.5
    values_mm: tuple[float, ...] = ()
    angle_tolerance_deg: float = 2.0
    length_tolerance_mm: float = 0.1
    near_miss_deg: float = 0.5
    near_miss_mm: float = 0.1
    confidence: float = 0.999
    round_value_odds: float = 20.0
    min_points: int = 300

    @property
    def z(self) -> float:
        """Two-sided normal quantile of ``confidence`` (3.29 at 0.999)."""
        return float(np.sqrt(_chi2_quantile(self.confidence, 1)))


@dataclass
class Decision:
    """One candidate relation and what became of it."""

    type: str
    surfaces: tuple[str, ...]
    value: float | None               # mm, or radians for angle-valued types
    accepted: bool
    reason: str
    chi2: float | None = None
    dof: int = 0
    deviation: float | None = None    # largest residual row, mm or degrees
    stage: str = ""
    std_mm: float | None = None       # total σ of the deviation of its length rows, mm
    std_deg: float | None = None      # ... and of its angle rows, degrees (None: no such rows)

    def to_dict(self) -> dict:
        out = {"type": self.type, "surfaces": list(self.surfaces), "stage": self.stage,
               "accepted": self.accepted, "reason": self.reason}
        if self.value is not None:
            if self.type in ANGLE_VALUED:
                out["value_deg"] = float(np.degrees(self.value))
            else:
                out["value"] = float(self.value)
        if self.chi2 is not None:
            out.update(chi2=float(self.chi2), dof=self.dof,
                       p_value=float(chdtrc(self.dof, self.chi2)))
        if self.deviation is not None:
            out["deviation"] = float(self.deviation)
        out.update({k: float(v) for k, v in (("std_mm", self.std_mm), ("std_deg", self.std_deg))
                    if v is not None})
        return out


@dataclass
class _Test:
    """A candidate's linearised test: χ² against the total and the statistical covariance, its
    rows, its largest deviations, and the standard deviation of the deviation (total,
    statistical, systematic) along the residual, for the angle rows (°) and the length rows
    (mm)."""

    chi2: float
    chi2_statistical: float
    dof: int
    deviation_angle_deg: float
    deviation_mm: float
    implied: bool
    sigma_angle_deg: dict
    sigma_mm: dict
    residual: np.ndarray      # the rows tested (natural units)
    angle_rows: np.ndarray    # which of them are angles (sines), the others lengths (mm)


def discover(model: Model, settings: DiscoverySettings | None = None,
             progress=None, carried: list[Constraint] | None = None) -> list[Decision]:
    """Find, test and add relations to ``model`` (solved, with its user constraints already in);
    returns every decision, accepted and rejected, in the order taken. ``progress``: optional
    callable taking the stage name. ``carried``: relations found before (on this model's
    surfaces), tested and enforced first, together (see :func:`_carry`)."""
    settings = settings or DiscoverySettings()
    supported = [sid for sid in model.surface_ids
                 if int(model.inliers(sid).sum()) >= settings.min_points]
    settings = _measured_settings(model, supported, settings)
    decisions: list[Decision] = _carry(model, [c for c in carried or []
                                               if set(c.surfaces) <= set(supported)], settings)
    for stage, types in STAGES.items():
        if progress:
            progress(stage)
        proposed = _not_far_off(model, _candidates(model, supported, types, settings), settings)
        candidates = sorted(_tested(model, proposed, settings),
                            key=lambda c: (types.index(c[0].type), c[1].chi2 / max(c[1].dof, 1)))
        decisions += _stage(model, candidates, settings, stage)
    return decisions


def _far_off(constraint: Constraint, first: "_Test", s: "_Settings", stage: str) -> Decision | None:
    """The refusal of a candidate whose first χ² is :data:`FAR_OFF` times its quantile, or None:
    ten times the deviation the test admits, which relations added meanwhile (they shrink the
    covariance and move the surfaces by their σ) cannot bring within it."""
    if first.chi2 <= FAR_OFF * _chi2_quantile(s.confidence, first.dof):
        return None
    return _decision(constraint, False, _verdict(constraint, first, s)[1], first, stage)


def _stage(model: Model, candidates: list, s: "_Settings", stage: str) -> list[Decision]:
    """One stage's candidates ((constraint, first test, its rows) at the stage's start, in the
    order taken), decided as one at a time would, with one solve for the stage: each is tested
    at the solution the relations accepted before it would give, to first order
    (:class:`_Linear`), and the accepted ones are enforced together (:func:`_enforce_batch`).
    A candidate those relations imply, in whole or in part (its rows' variance all but gone: a
    first-order test would be second-order noise), or whose fit rise, to second order, puts its
    likelihood ratio past :data:`CLOSE` of its quantile (the re-solved fit may reject it), is
    decided after the solve, at its solution, one at a time (:func:`_decide`). If the batch's
    solve fails, or its fit rejects a relation, nothing of it is kept and the stage is decided
    one relation and one solve at a time."""
    if not candidates:
        return []
    linear, decisions, batch, deferred = _Linear.at(model), [], [], []
    for constraint, first, rows in candidates:
        refused = _far_off(constraint, first, s, stage)
        if refused is not None:
            decisions.append(refused)
            continue
        test = first
        if batch and not first.implied:
            if linear.collapses(rows[2]):
                deferred.append(constraint)
                continue
            test = _test_from(linear.residual(rows[0], rows[2]), rows[1],
                              *linear.covariances(rows[2]))
        accepted, reason = _verdict(constraint, test, s)
        if accepted:
            after, rise = linear.with_rows(test.residual, rows[2])
            if _likelihood_ratio(rise, [test]) > CLOSE * _chi2_quantile(s.confidence, test.dof):
                deferred.append(constraint)     # the re-solved fit may reject it: see it do so
                continue
            linear = after
            batch.append((constraint, test, reason, rise, len(decisions)))
        decisions.append(_decision(constraint, accepted, reason, test, stage))
    if batch and not _enforce_batch(model, batch, decisions, s, stage):
        return _one_at_a_time(model, candidates, s, stage)
    return decisions + [_decide(model, constraint, s, stage) for constraint in deferred]


def _one_at_a_time(model: Model, candidates: list, s: "_Settings", stage: str) -> list[Decision]:
    """A stage's candidates (as :func:`_stage` takes them) decided with a test at the current
    solution and a solve for each accepted one."""
    return [_far_off(constraint, first, s, stage) or _decide(model, constraint, s, stage)
            for constraint, first, _ in candidates]


def _enforce_batch(model: Model, batch: list, decisions: list[Decision], s: "_Settings",
                   stage: str) -> bool:
    """Enforce a stage's accepted relations (constraint, linearised test, reason, linearised fit
    rise, index of its decision) in one solve; each is kept if its share of the solve's fit rise
    (the rise split as the linearised rises are) passes the likelihood-ratio test it would have
    met alone (:func:`_decide`), and all of them if their sum passes it on all their rows.
    Returns False, with the model as it was, if the solve fails or any of them is rejected."""
    try:
        records, rise = _enforce(model, [constraint for constraint, *_ in batch])
    except FitError:
        return False
    tests = [test for _, test, *_ in batch]
    if _likelihood_ratio(rise, tests) > _chi2_quantile(s.confidence, sum(t.dof for t in tests)):
        model.undo()
        return False
    predicted = sum(max(linear_rise, 0.0) for *_, linear_rise, _ in batch)
    shares = [rise * max(linear_rise, 0.0) / predicted if predicted > 0 else rise / len(batch)
              for *_, linear_rise, _ in batch]
    ratios = [_likelihood_ratio(share, [test]) for share, test in zip(shares, tests)]
    if any(lr > _chi2_quantile(s.confidence, test.dof) for lr, test in zip(ratios, tests)):
        model.undo()
        return False
    for record, (constraint, test, reason, _, index), share, lr in zip(records, batch, shares,
                                                                      ratios):
        unresolved = _unresolved(test, s)
        _record_test(record, test, share, lr, unresolved, stage)
        decisions[index] = _decision(constraint, True, "; ".join([reason] + unresolved), test,
                                     stage)
    return True


@dataclass
class _Linear:
    """The model's solution moved, to first order, by the relations enforced since its last
    solve (:meth:`Model.linearisation`, in its tangent coordinates): the move δ, the projection
    P and both covariances through the added relations (each added ``J δ = −r`` maps them by
    ``A = I − K J``, ``K = P Jᵀ (J P Jᵀ)⁺``), and what the fit's rise is made of."""

    start: np.ndarray          # P at the solve
    projection: np.ndarray
    statistical: np.ndarray
    systematic: np.ndarray
    delta: np.ndarray
    information: list
    gradient: np.ndarray
    slices: list
    weights: list              # 1 / (κ² σ²) per surface, as the fit's rise counts it

    @classmethod
    def at(cls, model: Model) -> "_Linear":
        projection, information, gradient = model.linearisation()
        problem, stat = model.tangent_covariance(part="statistical")
        _, sys = model.tangent_covariance(part="systematic")
        weights = _rise_weights(model)
        offsets = problem.offsets
        return cls(projection, projection, stat, sys, np.zeros(len(gradient)), information,
                   gradient, [slice(offsets[i], offsets[i + 1]) for i in range(len(information))],
                   [weights[sid] for sid in model.surface_ids])

    def residual(self, r: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """A candidate's rows (``r``, ``jac`` at the solve) after the move."""
        return r + jac @ self.delta

    def covariances(self, jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The statistical and systematic covariance of a candidate's rows after the move."""
        return jac @ self.statistical @ jac.T, jac @ self.systematic @ jac.T

    def collapses(self, jac: np.ndarray, left: float = 1e-2) -> bool:
        """Whether the relations added since the solve take away all but ``left`` of the
        variance of some combination of a candidate's rows that had variance at the solve:
        they imply it, or nearly, to first order, and its residual there is of second order."""
        before = jac @ self.start @ jac.T
        values, vectors = np.linalg.eigh(0.5 * (before + before.T))
        keep = values > 1e-10 * max(values.max(initial=0.0), 1e-300)
        if not keep.any():
            return False
        white = vectors[:, keep] / np.sqrt(values[keep])
        after = white.T @ jac @ self.projection @ jac.T @ white
        return bool(np.linalg.eigvalsh(0.5 * (after + after.T)).min() < left)

    def with_rows(self, r: np.ndarray, jac: np.ndarray) -> tuple["_Linear", float]:
        """The move with the rows ``jac δ = −r`` (after the move) added, and the fit's rise they
        cause, ``Σ_s (Δ Σ r²)_s / (κ_s² σ_s²)``, to second order."""
        p = self.projection
        gain = p @ jac.T @ np.linalg.pinv(jac @ p @ jac.T, rcond=1e-10, hermitian=True)
        a = np.eye(len(p)) - gain @ jac
        projection = p - gain @ jac @ p
        after = replace(self, delta=self.delta - gain @ r,
                        projection=0.5 * (projection + projection.T),
                        statistical=a @ self.statistical @ a.T,
                        systematic=a @ self.systematic @ a.T)
        return after, after._fit() - self._fit()

    def _fit(self) -> float:
        """``Σ_s (2 g_sᵀδ_s + δ_sᵀ I_s δ_s) / (κ_s² σ_s²)``: the fit's change by the move."""
        d = self.delta
        return float(sum(w * (2 * self.gradient[sl] @ d[sl] + d[sl] @ info @ d[sl])
                         for sl, info, w in zip(self.slices, self.information, self.weights)))


@dataclass
class _Settings(DiscoverySettings):
    objects: dict = field(default_factory=dict)


def _measured_settings(model: Model, sids: list[str], s: DiscoverySettings) -> _Settings:
    """The settings with the object each surface belongs to (:func:`_objects`)."""
    points = {sid: model.points(sid)[model.inliers(sid)] for sid in sids}
    return _Settings(**{f: getattr(s, f) for f in DiscoverySettings.__dataclass_fields__},
                     objects=_objects(points))


def _objects(points: dict[str, np.ndarray]) -> dict[str, int]:
    """Which object each surface belongs to, so that relations are sought within one object
    only (a can's axis is not designed parallel to another can's on the same table). Objects
    are the groups of surfaces whose bounding boxes, grown by a twentieth of their diagonals,
    overlap, merged while a group's box overlaps another's (a bore inside a block joins the
    block's faces); the largest surface (a table, a platter, a part's main face) is on every
    object (-1). ``points``: each surface's inliers (n, 3, mm)."""
    if not points:
        return {}
    largest = max(points, key=lambda sid: len(points[sid]))
    groups = []
    for sid, pts in points.items():
        if sid == largest:
            continue
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        reach = 0.05 * float(np.linalg.norm(hi - lo))
        groups.append(({sid}, lo - reach, hi + reach))
    merged = True
    while merged:
        merged = False
        for a, b in itertools.combinations(range(len(groups)), 2):
            (sa, la, ha), (sb, lb, hb) = groups[a], groups[b]
            if np.all(la <= hb) and np.all(lb <= ha):
                groups[a] = (sa | sb, np.minimum(la, lb), np.maximum(ha, hb))
                del groups[b]
                merged = True
                break
    objects = {sid: k for k, (members, _, _) in enumerate(groups) for sid in members}
    objects[largest] = -1
    return objects


def _one_object(combo, objects: dict[str, int]) -> bool:
    """Whether the surfaces of ``combo`` are all on one object."""
    return len({objects.get(sid, -1) for sid in combo} - {-1}) <= 1


def _already(model: Model, c: Constraint) -> bool:
    """The same type on the same surfaces is in the model (user constraints always win)."""
    return any(r.constraint.type == c.type and set(r.constraint.surfaces) == set(c.surfaces)
               for r in model.records)


def _tested(model: Model, constraints, s: "_Settings"):
    """(constraint, its test, its rows: residual, units, tangent Jacobian) for those not
    already in the model and testable at all, at the current solution."""
    for constraint in constraints:
        if _already(model, constraint):
            continue
        try:
            r, units, jac = model.constraint_rows(constraint)
        except FitError:
            continue
        _, stat = model.tangent_covariance(part="statistical")     # kept until the next solve
        _, sys = model.tangent_covariance(part="systematic")
        test = _test_from(r, units, jac @ stat @ jac.T, jac @ sys @ jac.T)
        yield constraint, test, (r, units, jac)


def _not_far_off(model: Model, constraints, s: "_Settings"):
    """The candidates less the relations of :data:`PLANE_PAIRS` that their first test would
    refuse as :data:`FAR_OFF`, told from their pairs alone (:func:`_chi2_lower_bound`). Among a
    model's many pairs of planes these equal distances and mirror planes, O(n⁴) and O(n³), would
    otherwise be most of discovery's tests."""
    bound = _chi2_lower_bound(model)
    limits = {t: FAR_OFF * _chi2_quantile(s.confidence, rows)
              for t, (_, _, _, rows) in PLANE_PAIRS.items()}
    for constraint in constraints:
        if bound(constraint) > limits.get(constraint.type, np.inf):
            continue
        yield constraint


def _chi2_lower_bound(model: Model):
    """A function giving, for a relation of :data:`PLANE_PAIRS` on planes, a lower bound of its
    linearised χ² from its two pairs of planes (0 for any other): the whole relation's χ² is at
    least each pair's parallel rows' χ² (a subset of its rows) and at least its gap row's square
    over ``(σ_a + σ_b)²``, the largest variance two pair gaps of stds σ_a, σ_b can sum to — each
    with a ridge (:func:`_chi2`) no smaller than the whole relation's. Each pair is tested once,
    as ``coplanar`` (its parallel rows and its signed gap), at the model's current solution."""
    pairs: dict[tuple[str, str], tuple] = {}

    def pair(a: str, b: str) -> tuple:
        """(parallel rows, their total covariance, signed gap mm, its total std mm) of a, b."""
        if (a, b) not in pairs:
            r, _, stat, sys = model.constraint_test(Constraint("coplanar", (a, b)))
            total = 0.5 * (stat + stat.T) + 0.5 * (sys + sys.T)
            pairs[a, b] = (r[:2], total[:2, :2], float(r[2]), float(np.sqrt(max(total[2, 2], 0.0))))
        return pairs[a, b]

    def bound(constraint: Constraint) -> float:
        sids = constraint.surfaces
        if constraint.type not in PLANE_PAIRS or any(model.kind(sid) != "plane" for sid in sids):
            return 0.0
        first, second, absolute, _ = PLANE_PAIRS[constraint.type]
        (r_0, cov_0, gap_0, std_0), (r_1, cov_1, gap_1, std_1) = (pair(sids[i], sids[j])
                                                                  for i, j in (first, second))
        gap = abs(gap_0) - abs(gap_1) if absolute else gap_0 + gap_1
        gap_var = (std_0 + std_1) ** 2
        ridge = _ridge([*np.diag(cov_0), *np.diag(cov_1), gap_var])
        return max(_chi2(r_0, cov_0, ridge), _chi2(r_1, cov_1, ridge),
                   gap ** 2 / max(gap_var + ridge, 1e-300))

    return bound


def _decision(constraint: Constraint, accepted: bool, reason: str, test: "_Test | None",
              stage: str) -> Decision:
    if test is None:
        return Decision(constraint.type, constraint.surfaces, constraint.value, accepted, reason,
                        stage=stage)
    std_mm, std_deg = (sigma["total"] if sigma["total"] > 0 else None
                       for sigma in (test.sigma_mm, test.sigma_angle_deg))
    return Decision(constraint.type, constraint.surfaces, constraint.value, accepted, reason,
                    test.chi2, test.dof, max(test.deviation_angle_deg, test.deviation_mm), stage,
                    std_mm, std_deg)


def _verdict(constraint: Constraint, test: "_Test", s: "_Settings",
             tolerances: bool = True) -> tuple[bool, str]:
    """Whether the linearised test admits the candidate, and why (before it is enforced);
    without ``tolerances`` only whether the data reject it (a relation admitted before)."""
    if test.implied:
        return False, "implied by the relations already enforced"
    limit = _chi2_quantile(s.confidence, test.dof)
    if test.chi2 > limit:
        return False, (f"χ² = {test.chi2:.3g} above the {100 * s.confidence:g} % quantile "
                       f"{limit:.3g} ({test.dof} rows)")
    if not tolerances:
        return True, "still consistent with the data"
    step_mm = s.radius_step_mm if constraint.type in ("radius", "equal_radius") else s.distance_step_mm
    z = s.z
    for (deviation, sigma, tolerance, step, unit), angles in zip(_by_unit(test, s, step_mm),
                                                                (True, False)):
        if z * sigma <= tolerance:          # the data resolve the tolerance: it decides
            if deviation > tolerance:
                return False, (f"off by {deviation:.3g}{unit}, more than the tolerance "
                               f"{tolerance:g}{unit} (σ = {sigma:.2g}{unit})")
            continue
        size, rows = _deviation_size(test, angles)
        odds = _round_value_log_odds(size, sigma, step, rows)
        if odds < np.log(s.round_value_odds):   # nor do they tell the next round value apart
            return False, (f"off by {deviation:.3g}{unit} with σ = {sigma:.2g}{unit}: the data "
                           f"cannot tell it from the next round value, {step:g}{unit} away "
                           f"(odds {np.exp(odds):.3g} to 1, below {s.round_value_odds:g})")
    return True, "consistent with the data"


def _by_unit(test: "_Test", s: "_Settings", step_mm: float = 0.0):
    """Per unit of the candidate's rows (angles, lengths): its largest deviation, the total σ
    of it, the tolerance, the round step and the unit's name."""
    return ((test.deviation_angle_deg, test.sigma_angle_deg["total"], s.angle_tolerance_deg,
             s.angle_step_deg, "°"),
            (test.deviation_mm, test.sigma_mm["total"], s.length_tolerance_mm, step_mm, " mm"))


def _deviation_size(test: "_Test", angles: bool) -> tuple[float, int]:
    """The length of the candidate's deviation over its angle rows (degrees) or its length rows
    (mm), and how many rows that is."""
    rows = test.residual[test.angle_rows if angles else ~test.angle_rows]
    norm = float(np.linalg.norm(rows))
    return (float(np.degrees(np.arcsin(min(norm, 1.0)))) if angles else norm), len(rows)


def _round_value_log_odds(deviation: float, sigma: float, step: float, rows: int) -> float:
    """log of how many times likelier a deviation of this size is under the relation exactly
    (none) than under the next round value: one ``step`` off in any direction of the ``rows``
    (both signs of one row; a circle of two, for a direction's tilt; a sphere of three), its
    Gaussian likelihood at the deviation's σ averaged over them:
    ``step²/2σ² − log A_k(deviation·step/σ²)``, ``A_k`` the mean of ``exp(x cos θ)`` over the
    sphere in ``k = rows`` dimensions (cosh x, I₀(x), sinh x / x, ...).

    A step outside ``z σ`` of the deviation is what a confidence interval asks; the odds ask
    where the deviation sits too (met to 0.2 σ with the next value 3.2 σ from it: 261 to 1;
    off by 2.4 σ with the next value 3.2 σ from it: 19 to 1 on one row), and a tilt has a whole
    circle of next values to tell apart, all but one farther than the nearest (the same 2.4 σ
    tilt on two rows: 85 to 1)."""
    if sigma <= 0.0:
        return np.inf
    x = deviation * step / sigma ** 2
    nu = rows / 2.0 - 1.0
    log_mean = 0.0 if x < 1e-12 else float(gammaln(nu + 1.0) - nu * np.log(x / 2.0)
                                           + np.log(ive(nu, x)) + x)
    return step ** 2 / (2.0 * sigma ** 2) - log_mean


def _unresolved(test: "_Test", s: "_Settings") -> list[str]:
    """Why an accepted relation is unresolved, per unit where its data cannot rule out a
    designed near-miss (``near_miss_deg``, ``near_miss_mm``); empty when they can."""
    z = s.z
    return [f"unresolved: off by {deviation:.3g}{unit} with σ = {sigma:.2g}{unit}, consistent "
            f"with both the exact relation and a miss of up to {z * sigma:.2g}{unit} (a designed "
            f"near-miss is {near_miss:g}{unit} or more)"
            for (deviation, sigma, _, _, unit), near_miss in zip(_by_unit(test, s),
                                                                  (s.near_miss_deg, s.near_miss_mm))
            if sigma > 0 and z * sigma > near_miss]


def _record_test(record, test: "_Test", rise: float, lr: float, unresolved: list[str],
                 stage: str) -> None:
    record.test = {"chi2": test.chi2, "chi2_statistical": test.chi2_statistical, "dof": test.dof,
                   "p_value": float(chdtrc(test.dof, test.chi2)),
                   "fit_increase_sigma2": float(rise), "likelihood_ratio": float(lr),
                   "resolved": not unresolved, "stage": stage}
    for name, sigma, deviation in (("angle_deg", test.sigma_angle_deg, test.deviation_angle_deg),
                                   ("mm", test.sigma_mm, test.deviation_mm)):
        if sigma["total"] > 0:
            record.test[f"deviation_{name}"] = deviation
            record.test[f"std_{name}"] = dict(sigma)
    if unresolved:
        record.test["unresolved"] = "; ".join(unresolved)


def _likelihood_ratio(rise: float, tests: list["_Test"]) -> float:
    """The re-solved fit's rise (in independent samples, against the statistical noise) counted
    against the total error model: scaled by the share χ²_total / χ²_statistical of the
    linearised tests (the systematic errors explain the rest)."""
    stat = sum(t.chi2_statistical for t in tests)
    return rise * (sum(t.chi2 for t in tests) / stat if stat > 1e-12 else 1.0)


def _decide(model: Model, constraint: Constraint, s: "_Settings", stage: str) -> Decision:
    test = _test(model, constraint)       # at the current solution (earlier additions moved it)
    accepted, reason = _verdict(constraint, test, s)
    if not accepted:
        return _decision(constraint, False, reason, test, stage)
    try:
        (record,), rise = _enforce(model, [constraint])
    except FitError as error:
        return _decision(constraint, False, f"not enforceable with the relations before it: {error}",
                         test, stage)
    lr, limit = _likelihood_ratio(rise, [test]), _chi2_quantile(s.confidence, test.dof)
    if lr > limit:
        model.undo()
        return _decision(constraint, False, f"the re-solved fit rejects it: likelihood ratio "
                                            f"{lr:.3g} above the quantile {limit:.3g} (fit rise "
                                            f"{rise:.3g} σ²)", test, stage)
    unresolved = _unresolved(test, s)
    _record_test(record, test, rise, lr, unresolved, stage)
    return _decision(constraint, True, "; ".join([reason] + unresolved), test, stage)


def _carry(model: Model, carried: list[Constraint], s: "_Settings") -> list[Decision]:
    """The relations of the model before the last views, tested anew at the current solution
    and the ones the new data do not reject (χ²; the practical tolerances were applied when
    they were admitted) enforced in one solve (a warm start: no re-solve per relation), kept if
    the likelihood ratio of the batch is within the quantile for all their rows. If the batch
    does not hold (a solve failure, or a rejected fit), nothing is added and discovery proposes
    them one by one as before."""
    admitted, decisions = [], []
    for constraint, test, _ in _tested(model, carried, s):
        accepted, reason = _verdict(constraint, test, s, tolerances=False)
        if accepted:
            admitted.append((constraint, test, reason))
        else:
            decisions.append(_decision(constraint, False, reason, test, "carried"))
    if not admitted:
        return decisions
    try:
        records, rise = _enforce(model, [c for c, _, _ in admitted])
    except FitError:
        return decisions
    tests = [t for _, t, _ in admitted]
    lr = _likelihood_ratio(rise, tests)
    if lr > _chi2_quantile(s.confidence, sum(t.dof for t in tests)):
        model.undo()
        return decisions
    for record, (constraint, test, reason) in zip(records, admitted):
        unresolved = _unresolved(test, s)
        _record_test(record, test, rise / len(records), lr / len(records), unresolved, "carried")
        decisions.append(_decision(constraint, True, "; ".join(
            [reason + " (carried over from the model before the last views)"] + unresolved),
            test, "carried"))
    return decisions


def _chi2_quantile(confidence: float, dof: int) -> float:
    """The χ² quantile of ``confidence`` with ``dof`` degrees of freedom (scipy.special's, which
    scipy.stats' chi2.ppf calls, without importing all of scipy.stats)."""
    return float(chdtri(dof, 1.0 - confidence))


def _enforce(model: Model, constraints: list[Constraint]) -> tuple[list, float]:
    """Enforce ``constraints`` as discovered relations, in one solve; returns their records and
    how much the fit rose, ``Σ_s ΔRSS_s / (κ_s² σ_s²)`` (each surface's rise in independent
    samples' worth of its own noise), over each surface's inliers before (the solve re-trims,
    and a sum over other points would not compare). Raises FitError if they cannot be
    enforced."""
    weights = _rise_weights(model)
    before = model.inlier_square_sums()
    records = model.add_constraints([Constraint(c.type, c.surfaces, c.value, "discovered")
                                     for c in constraints])
    after = model.square_sums_over(before)
    return records, sum((after[sid] - before[sid][1]) * weights[sid] for sid in before)


def _rise_weights(model: Model) -> dict[str, float]:
    """Per surface, ``1 / (κ_s² σ_s²)`` (mm⁻²): what one mm² of its fit's rise counts as in
    independent samples' worth of its own noise."""
    return {sid: 1.0 / max(variance * kappa2, 1e-300)
            for sid, (variance, kappa2) in model.surface_noise().items()}


def _test(model: Model, constraint: Constraint) -> _Test:
    """A candidate's linearised test at the model's current solution."""
    return _test_from(*model.constraint_test(constraint))


def _test_from(r: np.ndarray, units: list[str], stat: np.ndarray, sys: np.ndarray) -> _Test:
    """The test of residual rows ``r`` (their ``units``) of statistical and systematic
    covariances ``stat``, ``sys``."""
    angle = np.array([u == "angle" for u in units])
    stat, sys = 0.5 * (stat + stat.T), 0.5 * (sys + sys.T)
    total = stat + sys
    return _Test(_chi2(r, total), _chi2(r, stat), len(r),
                 float(np.degrees(np.arcsin(np.minimum(np.abs(r[angle]).max(initial=0.0), 1.0)))),
                 float(np.abs(r[~angle]).max(initial=0.0)),
                 bool(np.abs(r).max(initial=0.0) < IMPLIED),
                 {part: _sigma_along(r[angle], cov[np.ix_(angle, angle)], np.degrees(1.0))
                  for part, cov in (("total", total), ("statistical", stat), ("systematic", sys))},
                 {part: _sigma_along(r[~angle], cov[np.ix_(~angle, ~angle)], 1.0)
                  for part, cov in (("total", total), ("statistical", stat), ("systematic", sys))},
                 r, angle)


def _chi2(r: np.ndarray, cov: np.ndarray, ridge: float | None = None) -> float:
    """``rᵀ cov⁻¹ r``; a row the covariance gives no variance counts as exact (a tiny ridge,
    :func:`_ridge` unless given, so a residual there is refused rather than ignored)."""
    ridge = _ridge(np.diag(cov)) if ridge is None else ridge
    return max(float(r @ np.linalg.solve(cov + ridge * np.eye(len(r)), r)), 0.0)


def _ridge(variances) -> float:
    """The ridge :func:`_chi2` adds to a covariance with these diagonal variances."""
    return 1e-12 * max(float(np.max(variances, initial=0.0)), 1e-300)


def _sigma_along(r: np.ndarray, cov: np.ndarray, unit: float) -> float:
    """Standard deviation of the residual rows ``r`` along their own direction (``unit`` per
    residual unit): the size a deviation like this one has from noise alone."""
    norm = float(np.linalg.norm(r))
    if norm == 0.0:
        return 0.0
    along = r / norm
    return unit * float(np.sqrt(max(along @ cov @ along, 0.0)))


# --- candidates -----------------------------------------------------------------------------
def _candidates(model: Model, sids: list[str], types: tuple[str, ...], s: "_Settings"):
    kinds = {sid: model.kind(sid) for sid in sids}
    surfaces = {sid: model.surface(sid) for sid in sids}
    for rtype in types:
        signatures, needs_value = CONSTRAINT_TYPES[rtype]
        arity = len(next(iter(signatures)))
        for combo in _combinations(sids, arity, rtype):
            if not _one_object(combo, s.objects):
                continue
            sig = tuple(kinds[c] for c in combo)
            if sig not in signatures and not (arity == 2 and sig[::-1] in signatures):
                continue
            if arity == 2 and sig not in signatures:
                combo = combo[::-1]
            if not needs_value:
                yield Constraint(rtype, combo)
                continue
            value = _round_value(rtype, [surfaces[c] for c in combo], s)
            if value is not None:
                yield Constraint(rtype, combo, value)


def _combinations(sids, arity, rtype):
    if rtype == "symmetric":              # (a, b, mirror): a, b unordered, the mirror any third
        for a, b in itertools.combinations(sids, 2):
            for m in sids:
                if m not in (a, b):
                    yield (a, b, m)
    elif rtype == "equal_distance":       # two disjoint pairs, each unordered, pairs unordered
        pairs = list(itertools.combinations(sids, 2))
        for p, q in itertools.combinations(pairs, 2):
            if not set(p) & set(q):
                yield p + q
    else:
        yield from itertools.combinations(sids, arity)


def _round_value(rtype: str, prims, s: DiscoverySettings) -> float | None:
    """The round value nearest the measured quantity (mm, or radians), or None; whether it is
    close enough is for the test to say."""
    if rtype == "angle":
        u, v = (np.asarray(_direction(p)) for p in prims)
        measured = np.degrees(np.arccos(np.clip(abs(u @ v), 0.0, 1.0)))
        value = _nearest(measured, s.angle_step_deg, s.angles_deg)
        if value is None or not 0.0 < value < 90.0:
            return None
        return float(np.radians(value))
    if rtype == "half_angle":
        measured = np.degrees(prims[0].half_angle)
        value = _nearest(measured, s.angle_step_deg, s.angles_deg)
        if value is None or value <= 0:
            return None
        return float(np.radians(value))
    measured = prims[0].radius if rtype == "radius" else _distance(*prims)
    if measured is None:
        return None
    value = _nearest(measured, s.radius_step_mm if rtype == "radius" else s.distance_step_mm,
                     s.values_mm)
    if value is None or value <= 0:
        return None
    return float(value)


def _nearest(measured: float, step: float, values) -> float | None:
    options = list(values)
    if step > 0:
        options.append(step * round(measured / step))
    return min(options, key=lambda v: abs(v - measured)) if options else None


def _direction(p):
    return p.normal if p.kind == "plane" else p.axis_direction


def _distance(a, b, max_angle_deg: float = 2.0) -> float | None:
    """The distance the ``distance`` relation measures between two fitted surfaces (mm), or None
    where it is not defined (planes, or plane and axis, or axes, that are not parallel)."""
    parallel = np.cos(np.radians(max_angle_deg))
    if a.kind != "sphere" and b.kind != "sphere":
        cos = abs(np.asarray(_direction(a)) @ np.asarray(_direction(b)))
        if (a.kind == "plane") != (b.kind == "plane"):      # plane and axis: axis ∥ plane
            if cos > np.sin(np.radians(max_angle_deg)):
                return None
        elif cos < parallel:
            return None
    if a.kind == "plane" and b.kind == "plane":
        n1, n2 = np.asarray(a.normal), np.asarray(b.normal)
        return float(abs(a.d - np.sign(n1 @ n2) * b.d))
    if a.kind == "plane":
        point = b.center if b.kind == "sphere" else b.axis_point
        return float(abs(np.asarray(a.normal) @ np.asarray(point) - a.d))
    if a.kind == "sphere" and b.kind == "sphere":
        return float(np.linalg.norm(np.asarray(a.center) - np.asarray(b.center)))
    if a.kind == "cylinder" and b.kind == "cylinder":
        u = np.asarray(a.axis_direction)
        w = np.asarray(b.axis_point) - np.asarray(a.axis_point)
        return float(np.linalg.norm(w - (w @ u) * u))
    return None
