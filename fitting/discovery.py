"""Relation discovery: the designer's relations found in the data, tested, then enforced.

Candidates between well-supported surfaces come in four stages, each building on the ones before:

1. orientation: parallel, orthogonal, or a round angle (multiples of ``angle_step_deg`` and the
   configured values) between planes' normals and cylinders' / cones' axes;
2. incidence: coplanar planes, coaxial axes, concentric spheres, an axis lying in a plane,
   tangency, mirror symmetry about a third plane;
3. equality: equal radii, equal distances between two pairs of parallel planes;
4. dimensions: radii, cone half-angles, distances (parallel planes, plane to axis or centre,
   parallel axes, centres) that sit on a round value (multiples of the steps, or configured).

Each candidate is tested at the current constrained solution with the fitted covariance Σ:
``χ² = cᵀ (κ² C Σ Cᵀ + F)⁻¹ c`` against the χ² quantile at ``confidence``, where F adds the
station's systematic accuracy floor (calibration, registration) that no amount of points averages
away — for a direction, the larger of the angular floor and the length floor over the surface's
half-extent, per surface involved — and κ² inflates Σ for noise that is not independent from
point to point (a stereo camera's disparity noise is correlated over pixels, a depth sensor bends
whole planes; Σ assumes independence): each surface's κ² (:mod:`fitting.noise_correlation`, the
variance inflation of its residuals' sums over cells of ``correlation_cell_mm``, by default a
quarter of the surface's footprint) scales the variance of its own parameters, and the fit's
rise on enforcing a relation is counted in independent samples (divided by the touched
surfaces' mean κ²). The
deviation must also be within the practical tolerance, unless the data cannot resolve that
tolerance but do rule out the nearest other round value (a poorly seen surface keeps the relation
the designer most probably meant, and the record says so). A candidate that already holds to
1e-8 (implied by the relations before it) is not added. Accepted candidates are added one at a
time: within a stage the plainer relation first (parallel and orthogonal before a round angle:
two angles of 30° and 60° to two orthogonal faces imply orthogonality only to second order, a
degenerate intersection the solver should not be asked to find), then the most certain (smallest
χ² per row) first; each is kept only if the re-solved fit is not significantly worse than the
linearised test predicted. Every decision is returned with its
statistic and reason. Units: millimetres and degrees in the settings and records.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from .constraints import ANGLE_VALUED, CONSTRAINT_TYPES, Constraint
from .errors import FitError
from .model import Model
from .noise_correlation import correlation_inflation, patch_cell_mm

__all__ = ["DiscoverySettings", "Decision", "discover", "STAGES"]

STAGES = {
    "orientation": ("parallel", "orthogonal", "angle"),
    "incidence": ("coplanar", "coaxial", "concentric", "axis_in_plane", "tangent", "symmetric"),
    "equality": ("equal_radius", "equal_distance"),
    "dimension": ("radius", "half_angle", "distance"),
}
IMPLIED = 1e-8        # a relation whose residual is this small already holds


@dataclass
class DiscoverySettings:
    """Knobs of :func:`discover` (mm, degrees).

    angle_step_deg, angles_deg : round angles tried (multiples of the step, and these values).
    distance_step_mm, radius_step_mm, values_mm : round lengths tried.
    angle_tolerance_deg, length_tolerance_mm : the largest deviation accepted as it stands.
    alternative_confidence : a larger deviation is still accepted where the data cannot resolve
        the tolerance (it lies within this confidence's z of σ) but do rule out, at the same
        confidence, the nearest other round value (one ``angle_step_deg``, ``distance_step_mm``
        or ``radius_step_mm`` away): a Ø8 hole seen over 3 mm of its depth is parallel to the
        bore within its 3° error, and not 15° off.
    angle_floor_deg, length_floor_mm : systematic accuracy of the station, added to Σ. The
        defaults are what the simulated OAK-D station shows: surfaces fitted to truth-labelled
        points of its clouds sit up to 0.07 mm off where the depth noise would allow 0.01 (a Ø8
        bore seen over 8 mm of its length comes out tilted by up to 1°).
    correlation_cell_mm : cell size over which noise correlation is measured (κ²); None: a
        quarter of each surface's footprint (residual correlation on real scans reaches across
        25-50 mm; a fixed 2 mm cell holds one or two points of a RealSense or Kinect cloud).
    confidence : of the χ² tests.
    min_points : surfaces with fewer inliers take part in no candidate.
    """

    angle_step_deg: float = 15.0
    angles_deg: tuple[float, ...] = ()
    distance_step_mm: float = 1.0
    radius_step_mm: float = 0.5
    values_mm: tuple[float, ...] = ()
    angle_tolerance_deg: float = 2.0
    length_tolerance_mm: float = 0.1
    alternative_confidence: float = 0.99
    angle_floor_deg: float = 0.2
    length_floor_mm: float = 0.08
    confidence: float = 0.999
    min_points: int = 300
    correlation_cell_mm: float | None = None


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
                       p_value=float(chi2.sf(self.chi2, self.dof)))
        if self.deviation is not None:
            out["deviation"] = float(self.deviation)
        return out


@dataclass
class _Test:
    chi2: float
    chi2_no_floor: float
    dof: int
    deviation_angle_deg: float
    deviation_mm: float
    implied: bool
    sigma_angle_deg: float
    sigma_mm: float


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
        candidates = [((types.index(constraint.type), test.chi2 / max(test.dof, 1)), constraint)
                      for constraint, test in _tested(model, _candidates(model, supported, types, settings),
                                                      settings)]
        candidates.sort(key=lambda c: c[0])
        for _, constraint in candidates:
            decisions.append(_decide(model, constraint, settings, stage))
    return decisions


@dataclass
class _Settings(DiscoverySettings):
    inflation: dict = field(default_factory=dict)
    extents: dict = field(default_factory=dict)
    objects: dict = field(default_factory=dict)


def _measured_settings(model: Model, sids: list[str], s: DiscoverySettings) -> _Settings:
    """The settings with what is measured on the model: each surface's κ² (see the module
    docstring), its half-extent, and the object it belongs to (:func:`_objects`)."""
    inliers = {sid: model.inliers(sid) for sid in sids}
    points = {sid: model.points(sid)[inliers[sid]] for sid in sids}
    inflation = {sid: correlation_inflation(points[sid], model.residuals(sid)[inliers[sid]],
                                            s.correlation_cell_mm or patch_cell_mm(points[sid]))
                 for sid in sids}
    return _Settings(**{f: getattr(s, f) for f in DiscoverySettings.__dataclass_fields__},
                     inflation=inflation,
                     extents={sid: _half_extent(model, sid, points[sid]) for sid in sids},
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


def _half_extent(model: Model, sid: str, pts: np.ndarray) -> float:
    """Half the shorter extent (mm) over which the surface's direction is measured, on its
    inliers ``pts``: along the axis for a cylinder or cone, the narrower in-plane side for a
    plane (uniform spread: length = √12·std)."""
    if model.kind(sid) == "sphere":
        return np.inf
    centred = pts - pts.mean(axis=0)
    if model.kind(sid) == "plane":
        spread = np.sqrt(np.linalg.eigvalsh(centred.T @ centred / len(pts))[1])
    else:
        axis = np.asarray(model.surface(sid).axis_direction)
        spread = float(np.std(centred @ axis))
    return max(0.5 * np.sqrt(12.0) * spread, 1e-3)


def _already(model: Model, c: Constraint) -> bool:
    """The same type on the same surfaces is in the model (user constraints always win)."""
    return any(r.constraint.type == c.type and set(r.constraint.surfaces) == set(c.surfaces)
               for r in model.records)


def _tested(model: Model, constraints, s: "_Settings"):
    """(constraint, its test) for those not already in the model and testable at all."""
    for constraint in constraints:
        if _already(model, constraint):
            continue
        try:
            yield constraint, _test(model, constraint, s)
        except FitError:
            continue


def _decision(constraint: Constraint, accepted: bool, reason: str, test: "_Test | None",
              stage: str) -> Decision:
    return Decision(constraint.type, constraint.surfaces, constraint.value, accepted, reason,
                    None if test is None else test.chi2, 0 if test is None else test.dof,
                    None if test is None else max(test.deviation_angle_deg, test.deviation_mm),
                    stage)


def _verdict(constraint: Constraint, test: "_Test", s: "_Settings",
             tolerances: bool = True) -> tuple[bool, str]:
    """Whether the test admits the candidate, and why (before it is enforced); without
    ``tolerances`` only whether the data contradict it (a relation admitted before)."""
    if test.implied:
        return False, "implied by the relations already enforced"
    limit = chi2.ppf(s.confidence, test.dof)
    if test.chi2 > limit:
        return False, (f"χ² = {test.chi2:.3g} above the {100 * s.confidence:g} % quantile "
                       f"{limit:.3g} ({test.dof} rows)")
    if not tolerances:
        return True, "still consistent with the data"
    unresolved = []         # beyond the tolerance, but the data cannot tell it from exact
    step_mm = s.radius_step_mm if constraint.type in ("radius", "equal_radius") else s.distance_step_mm
    for deviation, sigma, tolerance, step, unit in (
            (test.deviation_angle_deg, test.sigma_angle_deg, s.angle_tolerance_deg, s.angle_step_deg, "°"),
            (test.deviation_mm, test.sigma_mm, s.length_tolerance_mm, step_mm, " mm")):
        if deviation <= tolerance:
            continue
        # accepted still if the data cannot resolve the tolerance (it is within z σ of exact)
        # but do rule out the nearest other value the designer could have meant, a step away
        z_limit = _z(s.alternative_confidence)
        z = (step - deviation) / max(sigma, 1e-300)
        if tolerance >= z_limit * sigma or z < z_limit:
            return False, (f"off by {deviation:.3g}{unit}, more than the tolerance "
                           f"{tolerance:g}{unit} (σ = {sigma:.2g}{unit})")
        unresolved.append(f"off by {deviation:.3g}{unit} (σ = {sigma:.2g}{unit}): beyond the "
                          f"tolerance {tolerance:g}{unit}, but the next round value, {step:g}{unit} "
                          f"away, is {z:.1f} σ off")
    return True, "; ".join(["consistent with the data"] + unresolved)


def _record_test(record, test: "_Test", increase: float, stage: str) -> None:
    record.test = {"chi2": test.chi2, "dof": test.dof, "p_value": float(chi2.sf(test.chi2, test.dof)),
                   "fit_increase_sigma2": float(increase), "stage": stage}


def _decide(model: Model, constraint: Constraint, s: "_Settings", stage: str) -> Decision:
    test = _test(model, constraint, s)       # at the current solution (earlier additions moved it)
    accepted, reason = _verdict(constraint, test, s)
    if not accepted:
        return _decision(constraint, False, reason, test, stage)
    try:
        (record,), increase = _enforce(model, [constraint], s)
    except FitError as error:
        return _decision(constraint, False, f"not enforceable with the relations before it: {error}",
                         test, stage)
    allowed = _allowed_increase(test, s)
    if increase > allowed:
        model.undo()
        return _decision(constraint, False, f"the fit got worse by {increase:.3g} σ² (the test "
                                            f"allowed {allowed:.3g})", test, stage)
    _record_test(record, test, increase, stage)
    return _decision(constraint, True, reason, test, stage)


def _carry(model: Model, carried: list[Constraint], s: "_Settings") -> list[Decision]:
    """The relations of the model before the last views, tested anew at the current solution
    and the ones the new data do not contradict (χ²; the practical tolerances were applied when
    they were admitted) enforced in one solve (a warm start: no re-solve per relation).
    If the batch does not hold (a solve failure, or a fit worse than the tests together allow),
    nothing is added and discovery proposes them one by one as before."""
    admitted, decisions = [], []
    for constraint, test in _tested(model, carried, s):
        accepted, reason = _verdict(constraint, test, s, tolerances=False)
        if accepted:
            admitted.append((constraint, test, reason))
        else:
            decisions.append(_decision(constraint, False, reason, test, "carried"))
    if not admitted:
        return decisions
    allowed = sum(_allowed_increase(t, s) for _, t, _ in admitted)
    try:
        records, increase = _enforce(model, [c for c, _, _ in admitted], s)
    except FitError:
        return decisions
    if increase > allowed:
        model.undo()
        return decisions
    for record, (constraint, test, reason) in zip(records, admitted):
        _record_test(record, test, increase / len(records), "carried")
        decisions.append(_decision(constraint, True, reason + " (carried over from the model "
                                   "before the last views)", test, "carried"))
    return decisions


def _allowed_increase(test: "_Test", s: "_Settings") -> float:
    """How much enforcing a relation may raise the fit (RSS / σ²): the test's quantile plus twice
    its statistic without the systematic floor (the linearised prediction, with slack)."""
    return chi2.ppf(s.confidence, test.dof) + 2.0 * test.chi2_no_floor


def _z(confidence: float) -> float:
    """Two-sided normal quantile of ``confidence``."""
    return float(np.sqrt(chi2.ppf(confidence, 1)))


def _enforce(model: Model, constraints: list[Constraint], s: "_Settings") -> tuple[list, float]:
    """Enforce ``constraints`` as discovered relations, in one solve; returns their records and
    how much the fit rose, RSS / (κ²σ²) with κ² the mean of the surfaces they touch (correlated
    residuals rise together: the rise in independent samples' worth), over each surface's
    inliers before (the solve re-trims, and a sum over other points would not compare). Raises
    FitError if they cannot be enforced."""
    touched = {sid for c in constraints for sid in c.surfaces}
    inflation = float(np.mean([s.inflation.get(sid, 1.0) for sid in touched]))
    sigma2 = model.noise_variance()
    points = {sid: model.inliers(sid).copy() for sid in model.surface_ids}
    before = _rss(model, points)
    records = model.add_constraints([Constraint(c.type, c.surfaces, c.value, "discovered")
                                     for c in constraints])
    return records, (_rss(model, points) - before) / max(inflation * sigma2, 1e-300)


def _rss(model: Model, points: dict[str, np.ndarray]) -> float:
    """The fit's residual sum of squares over the given points of each surface."""
    return sum(float(np.sum(model.residuals(sid)[keep] ** 2)) for sid, keep in points.items())


def _test(model: Model, constraint: Constraint, s: "_Settings") -> _Test:
    r, units, cov = model.constraint_test(constraint, s.inflation)
    angle = np.array([u == "angle" for u in units])
    extents = s.extents
    # a direction's systematic floor: the station's angular one, or its length floor over the
    # surface's own extent, whichever is larger (a short bore's axis is only as good as its ends)
    angle_floor2 = sum(max(np.radians(s.angle_floor_deg), s.length_floor_mm / extents.get(sid, np.inf)) ** 2
                       for sid in constraint.surfaces)
    floor = np.where(angle, angle_floor2, s.length_floor_mm ** 2)
    cov = 0.5 * (cov + cov.T)
    stat = float(r @ np.linalg.lstsq(cov + np.diag(floor), r, rcond=None)[0])
    bare = max(float(r @ np.linalg.pinv(cov + 1e-300 * np.eye(len(r)), hermitian=True) @ r), 0.0)
    dev_angle = float(np.degrees(np.arcsin(np.minimum(np.abs(r[angle]).max(initial=0.0), 1.0))))
    dev_mm = float(np.abs(r[~angle]).max(initial=0.0))
    full = cov + np.diag(floor)
    return _Test(stat, bare, len(r), dev_angle, dev_mm, bool(np.abs(r).max(initial=0.0) < IMPLIED),
                 _sigma_along(r[angle], full[np.ix_(angle, angle)], np.degrees(1.0)),
                 _sigma_along(r[~angle], full[np.ix_(~angle, ~angle)], 1.0))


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
