"""From a cloud to a constrained model: segmentation (unless labels are given), a type per
patch, the user's relations, then relation discovery — the whole of ``scan2model fit``.
Millimetres, the frame of the points."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .constraints import Constraint
from .error_model import Systematic
from .errors import FitError
from .model import Model
from .type_selection import select_type

if TYPE_CHECKING:      # a labelled cloud needs neither module; --no-discover, not discovery's
    from .discovery import Decision, DiscoverySettings
    from .segmentation import Segmentation, SegmentationSettings

__all__ = ["Reconstruction", "reconstruct"]


@dataclass
class Reconstruction:
    """The model, the segmentation behind it (None when labels were given), every discovery
    decision, and the seconds each stage took."""

    model: Model
    labels: np.ndarray
    segmentation: Segmentation | None
    decisions: list[Decision] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """model.json's content: the model (:meth:`fitting.Model.to_dict`: surfaces, relations,
        fit) plus ``discovery`` (every candidate and why) and, after segmentation,
        ``adjacency`` and ``segmentation`` details."""
        out = self.model.to_dict(seconds=sum(self.seconds.values()))
        out["fit"]["stage_seconds"] = self.seconds
        out["discovery"] = [d.to_dict() for d in self.decisions]
        if self.segmentation is not None:
            seg = self.segmentation
            out["adjacency"] = [a.to_dict() for a in seg.adjacency]
            out["segmentation"] = {"noise_mm": seg.noise_mm, "seconds": seg.seconds,
                                   "unassigned_points": int((self.labels < 0).sum()),
                                   "notes": seg.notes}
        return out


def _data_type(segmented: str | None, points: np.ndarray, normals: np.ndarray | None,
               views: np.ndarray | None, view_weights: np.ndarray | None,
               systematic: Systematic | None, discovery: DiscoverySettings | None) -> str:
    """The type the data give a surface through ``points`` (mm): segmentation's (``segmented``)
    or, for a labelled surface, :func:`select_type`'s; then a cone is tested against the
    cylinder it tends to at half-angle 0:

    - a segmented cone is decided again on all its points: segmentation decides on a subsample
      of the cloud, and a cup's side that was a cone there (0.83 against a cylinder's 0.94 mm
      RMS on 405 points) is a cylinder of 0.926 against a cone of 0.930 on its 1153;
    - every cone's half-angle is tested against its total standard deviation (statistical and
      ``systematic``, the reconstruction's error model, fitted alone in a model of its own;
      ``views`` and ``view_weights`` as for :meth:`fitting.Model.add_surface`). Within ``z``
      of them (``discovery``'s two-sided normal quantile, None: the default's) of 0 the data do
      not reject the cylinder,
      and a cylinder it is, as a relation is enforced when the data do not reject it (a bolt
      hole of the simulated flange, 129 points: 0.83° ± 1.68°).

    Other types stay as chosen: a sphere has no curved limit (re-deciding a bowl's sphere
    against a cone turned a bowl into one), and the choice between a plane and a curved type
    weighs the points' normals."""
    if segmented is None:
        kind = select_type(points, normals)
    elif segmented == "cone":
        kind = select_type(points, normals, candidates=("cylinder", "cone"))
    else:
        kind = segmented
    if kind != "cone":
        return kind
    probe = Model(systematic=systematic)
    try:
        probe.add_surface("cone", "cone", points, normals, views, view_weights)
    except FitError:
        return "cylinder"
    half_angle = probe.surface("cone").half_angle
    std = probe.quantity_std(lambda surfaces: surfaces["cone"].half_angle)
    from .discovery import DiscoverySettings     # imported here: a fit with no cone skips it

    return "cone" if abs(half_angle) > (discovery or DiscoverySettings()).z * std else "cylinder"


def reconstruct(points: np.ndarray, normals: np.ndarray | None = None,
                labels: np.ndarray | None = None, surface_types: dict[str, str] | None = None,
                constraints: list[dict] | None = None, discover_relations: bool = True,
                segmentation: SegmentationSettings | None = None,
                discovery: DiscoverySettings | None = None, solver: str = "slsqp",
                progress=None,
                earlier: tuple[np.ndarray, "Reconstruction"] | None = None,
                systematic: Systematic | None = None,
                views: np.ndarray | None = None,
                view_weights: np.ndarray | None = None) -> Reconstruction:
    """Fit ``points`` (n, 3, mm). ``labels`` (one int per point, −1 unassigned) name surface
    ``S<k>``; without them the cloud is segmented. ``constraints``: dicts with ``type``,
    ``surfaces``, ``value`` (mm or radians), always enforced; discovery adds to them.
    ``progress``: optional callable taking a stage description. ``earlier``: (points,
    reconstruction) of an earlier state of the same cloud (a scan before its last views): a warm
    start, where its surfaces are grown first and keep their ids, and its discovered relations
    are re-tested and enforced together before discovery looks for new ones. ``systematic``:
    the measurement's systematic errors, in every covariance and test (None: statistical only);
    ``views``: the view index of each point (a scan), for the errors per view;
    ``view_weights``: how much of its view's error each point carries (1/√n for a point that
    averages n views; None: all of it)."""
    seconds = {}
    start = time.perf_counter()
    seg = None
    warm = earlier is not None and earlier[1].segmentation is not None and labels is None
    if labels is None:
        from .segmentation import SegmentationSettings, segment   # a labelled cloud needs neither

        if progress:
            progress("segmenting")
        seg = segment(points, normals, segmentation,
                      earlier=(earlier[0], earlier[1].segmentation) if warm else None)
        labels = seg.labels
        if not seg.patches:
            raise FitError("no surface found in the cloud: " + ("; ".join(seg.notes) or
                           "it holds no plane, sphere, cylinder or cone patch of "
                           f"{(segmentation or SegmentationSettings()).min_points} points or more "
                           "(noise only?)"))
    seconds["segmentation"] = time.perf_counter() - start
    surface_types = dict(surface_types or {})
    known = {p.id: p.kind for p in seg.patches} if seg else {}
    ids = [int(k) for k in np.unique(labels) if k >= 0]
    if not ids:
        raise FitError("no point has a label ≥ 0: nothing to fit (label −1 means unassigned)")
    named = {f"S{k}" for k in ids}
    for sid in surface_types:
        if sid not in named:
            raise FitError(f"the constraint file types surface {sid}, but there is no surface "
                           f"{sid}; surfaces: {', '.join(sorted(named, key=lambda x: int(x[1:])))}")
    start = time.perf_counter()
    model = Model(solver=solver, systematic=systematic)
    for k in ids:
        sid = f"S{k}"
        mask = labels == k
        pts = points[mask]
        nrm = None if normals is None else normals[mask]
        if progress:
            progress(f"fitting {sid}")
        seen = None if views is None else views[mask]
        weights = None if view_weights is None else view_weights[mask]
        kind = surface_types.get(sid) or _data_type(known.get(sid), pts, nrm, seen, weights,
                                                    systematic, discovery)
        model.add_surface(sid, kind, pts, nrm, seen, weights)
    if constraints:
        _enforce_given(model, constraints, progress)
    else:
        model.solve()
    seconds["fit"] = time.perf_counter() - start
    decisions = []
    if discover_relations:
        from .discovery import discover

        start = time.perf_counter()
        carried = []
        if warm:
            rename = seg.carried
            carried = [Constraint(r.constraint.type, tuple(rename[sid] for sid in r.constraint.surfaces),
                                  r.constraint.value, "discovered")
                       for r in earlier[1].model.records if r.constraint.source == "discovered"
                       and all(sid in rename for sid in r.constraint.surfaces)]
        decisions = discover(model, discovery,
                             progress=(lambda stage: progress(f"discovery: {stage}")) if progress else None,
                             carried=carried)
        seconds["discovery"] = time.perf_counter() - start
    return Reconstruction(model, labels, seg, decisions, seconds)


def _enforce_given(model: Model, constraints: list[dict], progress=None) -> None:
    """The relations of a constraint file, in its order: all in one solve (the optimum is the
    one the relations reach together, whatever the order); if that solve fails, one at a time,
    so that the error names the relation that could not be added."""
    given = [Constraint(c["type"], tuple(c["surfaces"]), c.get("value")) for c in constraints]
    if progress:
        progress(f"enforcing {len(given)} relations")
    try:
        model.add_constraints(given)
        return
    except FitError:
        pass
    for c in given:
        if progress:
            progress(f"enforcing {c.type}({', '.join(c.surfaces)})")
        model.add_constraint(c)
