"""Choosing a patch's surface type by an information criterion that knows the noise is correlated.

Every candidate type is fitted alone; the one with the lowest Bayesian information criterion
``n_eff·log(RSS/n) + k·log(n_eff)`` wins, where ``n_eff = n / κ²`` is the number of independent
samples the patch's residuals are worth (:mod:`fitting.noise_correlation`, measured on the
residuals of the tightest candidate, which leaves only the noise). Counting every point as
independent lets a flexible type (a near-flat cone, a huge sphere, a cylinder of a kilometre's
radius) win on a plane's correlated ripple: real depth sensors bend a plane by more than their
pixel noise over tens of millimetres. Five guards refuse more, never admit:

* facing: a type whose normals disagree with the points' own normals by more than 45° at the
  median is another surface (a plane laid through the thin ring of a bore's band fits its
  points within the band's height, with its normal across theirs);
* curvature within reach: a curved type whose radius of curvature at its points is more than
  ``MAX_RADIUS_RATIO`` times the patch's footprint is a plane that bent to the noise;
* a cone seen as a band: a machined cone (a countersink, a chamfer, a draft, a taper) is seen
  as a band about its axis (its innermost radius 0.6 of its outermost on the library's
  countersink; a chamfer's nearer 1). A cone whose points reach in toward its apex (innermost
  radius under ``MIN_CONE_BAND`` of the outermost) is folded into the corner or crease where
  faces meet, whose best smooth fit is a cone's tip: of the 14 cones segmented on the
  RealSense box crops over five segmentation seeds, 12, at 0.08-0.22;
* a cone along its length: a cone that wins over the types preferred to it must win again on
  the RMS of their points between its ends (heights along its axis within the middle
  ``1 − 2·END_SHARE`` of its points'), as a taper runs the whole length of the surface. A
  cylinder whose end differs (a lip turned in, a stereo sensor's smear at the depth edge
  there) is bent into a tilted cone by a fit over all its points: the stereo mug scene's side,
  whose last 16 mm below the rim turn in by up to 4 mm, was a cone of 11° tilted 12° off the
  cylinder's axis, 10.5 % tighter than the cylinder over all its points, 4.4 % between its
  ends;
* a real gain: a type is chosen over one preferred to it (:data:`PREFERENCE`: the plane, the
  cylinder, the cone, the sphere, in how often a machined part holds them) only if it lowers
  the RMS distance enough. Against a curved type by ``min_gain`` (10 %): a cone tends to a
  cylinder at half-angle 0, and over a short extent each curved type mimics the others (a
  sphere of a cylinder's radius matches a band of it to within the band's sagitta ``h²/2r``:
  the 3 mm of a bore seen below a countersink; a sphere touching a countersink's cone along its
  middle, the cone's short slant), where the sphere's fewer parameters would otherwise win the
  criterion. On the real scans a bowl's sphere lowers a cylinder's or cone's RMS 1.7-2.8
  times. Against a plane (every curved type's limit) by a factor ``PLANE_GAIN``: on a real
  sensor a flat face keeps smooth bends of a few times its remaining noise (sensor distortion,
  a cardboard face bulging by 2-4 mm), and a curved fit removes them. Its RMS ratio to the
  plane measures the bend it explains, the sagitta ``s ≈ √(rms_plane² − rms²) / 0.3`` over the
  patch (a parabolic bend about its chord has an RMS of 0.3 s); at ``PLANE_GAIN`` = 3.2 the
  bend must be ten times the remaining RMS. Measured on real scans: box and carton faces bend
  by 1-4.5× their remaining RMS, the sides of cans and mugs by 30-40×; a bore on the simulated
  station by hundreds.

Segmentation asks one more question of a curved winner (:func:`is_crease`): whether flat faces
explain its points as well, the split a cylinder bent round a box's edge (two planes) or a
sphere or cone domed over its corner (three) hides. On the real scans two planes leave 1.4-4.3
times the RMS of the cans', mugs' and bowls' curved patches, and 0.8-1.1 times that of the
cylinders and cones laid round the RealSense boxes' edges; three planes leave 0.66 of the
sphere's RMS over a RealSense box's nearest corner, 1.8-3.4 times that of a bowl seen over
±46-69° and 4.8-5.5 times a ball's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import FitError
from .initial import initial_theta
from .model import Model
from .noise_correlation import CELLS_ACROSS, effective_samples, patch_cell_mm
from .primitives import PRIMITIVES

__all__ = ["TypeFit", "select_type", "fit_types", "choose", "simplest_close", "one_explains_both",
           "is_crease", "KINDS", "PREFERENCE"]

KINDS = ("plane", "sphere", "cylinder", "cone")
# A curved type whose radius of curvature is more than this many times the patch's footprint
# bends less than a sensor's own distortion over it: a box face fitted as a cylinder of 0.9 m.
MAX_RADIUS_RATIO = 3.0
PLANE_GAIN = 3.2
# Iterations of each solve of a candidate type. A type that the points are (the library parts'
# and the demo's planes, cylinders, cones and a sphere) converges in 1-8; one that has not by 20
# is crawling toward a limit it shares with a simpler type, and loses to it however far it goes:
# a sphere or cylinder on a plane, its radius growing by thousands of millimetres (refused as
# flatter than the patch's reach), a cone on a cylinder, its apex running off (never 10 % tighter
# than the cylinder). Fitted to 50, such types took 30-40 % of segmentation.
TYPE_ITERATIONS = 20
MIN_FACING = np.cos(np.radians(45.0))
MIN_CONE_BAND = 1.0 / 3.0
END_SHARE = 0.1        # of a cone's points at each end along its axis, left out of its gain
JOINT_INLIERS = 0.98    # one surface for two patches keeps this share of each one's inliers
# The flat faces a curved type is asked to do better than (:func:`is_crease`): a cylinder bends
# round an edge of two; a sphere or a cone domes over a corner of three (a RealSense box's
# nearest corner, 2.3 m away: a sphere of r 208 mm over 446 mm of its three faces, three planes
# leaving 0.66 of its RMS, against 1.9-5.5 times that of a bowl's or a ball's cap chosen a
# sphere; a countersink seen over a quarter turn leaves them 1.18 times its RMS, over a third
# 1.55). Not three for a cylinder: a bore seen over a quarter turn leaves them 1.13 times.
CREASE_FACES = {"cylinder": 2, "cone": 3, "sphere": 3}
# The order types are preferred in where the data cannot tell them apart: the plane (every
# curved type's limit at infinite radius), the cylinder (the commonest curved surface of a
# machined part, and the cone's limit), the cone (countersinks, chamfers, drafts), the sphere.
PREFERENCE = ("plane", "cylinder", "cone", "sphere")


@dataclass
class TypeFit:
    """One type fitted alone to a patch: its residuals over its inliers (mm), the inlier points
    (n, 3, mm), its radius of curvature at the points (mm; inf for a plane), the median
    ``|cos|`` of the angle between its normals and the points' own (1 without normals), which
    of the patch's points are its inliers (bool, one per point given), and for a cone the ratio
    of the inliers' innermost to outermost radius about its axis (2nd and 98th percentiles; 1
    for the other types) and its apex and unit axis direction (None for the other types)."""

    kind: str
    residuals: np.ndarray
    points: np.ndarray
    curvature_radius: float
    facing: float = 1.0
    kept: np.ndarray | None = None
    band: float = 1.0
    axis: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n(self) -> int:
        return len(self.residuals)

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))

    def bic(self, n_eff: float) -> float:
        """``n_eff·log(mean r²) + dof·log(n_eff)``."""
        msq = max(float(np.mean(self.residuals ** 2)), 1e-300)
        return n_eff * np.log(msq) + PRIMITIVES[self.kind].dof * np.log(max(n_eff, 1.0))



def select_type(points: np.ndarray, normals: np.ndarray | None = None,
                candidates: tuple[str, ...] = KINDS, min_gain: float = 0.1) -> str:
    """The surface type among ``candidates`` that explains ``points`` (n, 3, mm) best."""
    return choose(fit_types(points, normals, candidates), min_gain)


def _curvature(model: Model, kind: str, points: np.ndarray) -> tuple[float, float]:
    """Radius of curvature (mm) of the fitted surface at its points (the radius for a sphere or
    cylinder, the mean radial distance over cos(half-angle) for a cone; inf for a plane), and
    the band a cone's points cover (:attr:`TypeFit.band`; 1 for the other types)."""
    surface = model.surface("patch")
    if kind == "plane":
        return np.inf, 1.0
    if kind in ("sphere", "cylinder"):
        return float(surface.radius), 1.0
    axis = np.asarray(surface.axis_direction)
    w = points - np.asarray(surface.apex)
    radial = np.linalg.norm(w - np.outer(w @ axis, axis), axis=1)
    inner, outer = np.percentile(radial, [2.0, 98.0])
    return (float(np.mean(radial) / max(np.cos(surface.half_angle), 1e-12)),
            float(inner / max(outer, 1e-12)))


def fit_types(points: np.ndarray, normals: np.ndarray | None = None,
              candidates: tuple[str, ...] = KINDS) -> dict[str, TypeFit]:
    """Each type in ``candidates`` that can be fitted to ``points`` (n, 3, mm) alone."""
    out = {}
    for kind in candidates:
        model = Model(fit_iterations=TYPE_ITERATIONS)
        try:
            model.add_surface("patch", kind, points, normals)
        except FitError:
            continue
        keep = model.inliers("patch")
        inliers = points[keep]
        facing = 1.0
        if normals is not None:
            theta = model.surface("patch").to_vector()
            cos = np.einsum("ij,ij->i", PRIMITIVES[kind].normals(theta, inliers), normals[keep])
            facing = float(np.median(np.abs(cos)))
        radius, band = _curvature(model, kind, inliers)
        surface = model.surface("patch")
        axis = (np.asarray(surface.apex), np.asarray(surface.axis_direction)) \
            if kind == "cone" else None
        out[kind] = TypeFit(kind, model.residuals("patch")[keep], inliers, radius, facing, keep,
                            band, axis)
    return out


def simplest_close(rms: dict[str, float], min_gain: float = 0.1) -> str:
    """The type of the smallest RMS in ``rms`` (mm per type), unless a type preferred to it
    (:data:`PREFERENCE`) is within ``min_gain`` of it (a plane: within ``PLANE_GAIN`` times):
    then the most preferred such type."""
    best = min(rms, key=rms.get)
    close = [k for k in rms if _preferred(k, best)
             and rms[k] <= (PLANE_GAIN if k == "plane" else 1 + min_gain) * rms[best]]
    return min(close, key=PREFERENCE.index) if close else best


def _preferred(kind: str, to: str) -> bool:
    return PREFERENCE.index(kind) < PREFERENCE.index(to)


def choose(fits: dict[str, TypeFit], min_gain: float = 0.1) -> str:
    """The type of the lowest BIC at the patch's effective number of samples, among the types
    whose curvature is within reach, whose normals face the points' own and (a cone) whose
    points are a band about its axis, unless a type preferred to it is within ``min_gain`` of
    its RMS (a cone's: between its ends) (then the most preferred such type). See the module
    docstring."""
    if not fits:
        raise FitError("no surface type fits these points")
    tightest = min(fits.values(), key=lambda f: f.rms)
    n_eff = effective_samples(tightest.points, tightest.residuals)
    footprint = patch_cell_mm(tightest.points) * CELLS_ACROSS
    within = {k: f for k, f in fits.items() if f.facing >= MIN_FACING and f.band >= MIN_CONE_BAND
              and (k == "plane" or f.curvature_radius <= MAX_RADIUS_RATIO * footprint)} or fits
    best = min(within, key=lambda k: within[k].bic(n_eff))
    rivals = {k: f for k, f in within.items() if k == best or _preferred(k, best)}
    chosen = simplest_close({k: f.rms for k, f in rivals.items()}, min_gain)
    if chosen != "cone":
        return chosen
    return simplest_close({k: _rms_between_ends(f, within["cone"]) for k, f in rivals.items()
                           if not _preferred("cone", k)}, min_gain)   # it must win there too


def _rms_between_ends(fit: TypeFit, cone: TypeFit) -> float:
    """The RMS (mm) of ``fit``'s residuals at its points between ``cone``'s ends: heights along
    the cone's axis within the middle ``1 − 2·END_SHARE`` of the cone's inliers'."""
    apex, direction = cone.axis
    lo, hi = np.quantile((cone.points - apex) @ direction, [END_SHARE, 1.0 - END_SHARE])
    height = (fit.points - apex) @ direction
    between = fit.residuals[(height >= lo) & (height <= hi)]
    return float(np.sqrt(np.mean(between ** 2))) if len(between) else fit.rms


def one_explains_both(joint: TypeFit, a: TypeFit, b: TypeFit) -> bool:
    """Whether one surface (``joint``, fitted to the points of patch ``a`` then those of ``b``)
    explains them as well as two (``a``, ``b``, the same type): it keeps nearly all of each
    one's inliers (a robust fit that trims a small patch away explains only the large one: a
    table's plane would swallow the boxes' faces on it) and its BIC is no higher, both counted
    at the effective samples of the two separate fits (the tighter model leaves only the
    noise)."""
    na = len(a.kept)
    if joint.kept[:na].sum() < JOINT_INLIERS * a.n or joint.kept[na:].sum() < JOINT_INLIERS * b.n:
        return False
    residuals = np.concatenate([a.residuals, b.residuals])
    n_eff = (effective_samples(a.points, a.residuals) + effective_samples(b.points, b.residuals))
    split = TypeFit(a.kind, residuals, np.vstack([a.points, b.points]), np.inf)
    dof = PRIMITIVES[a.kind].dof
    return joint.bic(n_eff) <= split.bic(n_eff) + dof * np.log(max(n_eff, 1.0))


def _crease_residuals(points, normals, faces: int, iterations: int = 10) -> np.ndarray | None:
    """Distance (mm) of each of ``points`` (n, 3, mm) to the nearest of ``faces`` planes fitted to
    them as a crease or corner (faces meeting along edges): the points split by their normals
    (k-means of ``n nᵀ``, which is blind to a normal's sign, started from the normal farthest
    from their mean, then each time the one farthest from those taken), then each point given
    to the nearest plane and the planes refitted, until no point moves. None when a side keeps
    fewer than three."""
    features = np.einsum("ni,nj->nij", normals, normals).reshape(len(normals), 9)
    centres = [features[np.argmax(np.sum((features - features.mean(axis=0)) ** 2, axis=1))]]
    while len(centres) < faces:
        gap = np.min([np.sum((features - c) ** 2, axis=1) for c in centres], axis=0)
        centres.append(features[np.argmax(gap)])
    centres = np.stack(centres)
    for _ in range(iterations):
        side = np.argmin(np.sum((features[:, None] - centres) ** 2, axis=-1), axis=1)
        if np.bincount(side, minlength=faces).min() == 0:
            return None
        centres = np.stack([features[side == k].mean(axis=0) for k in range(faces)])
    stack = np.stack([points] * faces)
    for _ in range(iterations):
        masks = np.stack([side == k for k in range(faces)]).astype(float)
        if masks.sum(axis=1).min() < 3:
            return None
        distance = np.abs(PRIMITIVES["plane"].distance(initial_theta("plane", stack, w=masks), stack))
        nearer = np.argmin(distance, axis=0)
        if np.array_equal(nearer, side):
            break
        side = nearer
    return distance.min(axis=0)


def is_crease(fit: TypeFit, points: np.ndarray, normals: np.ndarray, min_gain: float = 0.1) -> bool:
    """Whether flat faces (:func:`_crease_residuals`) explain ``points`` (n, 3, mm) nearly as well
    as the curved ``fit`` of them (an RMS within ``min_gain`` of its, over as many of the points
    as it keeps): two planes for a cylinder laid round a box's edge, three for a sphere or cone
    domed over its corner (:data:`CREASE_FACES`); not a surface."""
    residuals = _crease_residuals(points, normals, CREASE_FACES[fit.kind])
    if residuals is None:
        return False
    kept = np.sort(residuals)[:fit.n]
    return float(np.sqrt(np.mean(kept ** 2))) <= (1 + min_gain) * fit.rms
