"""Choosing a patch's surface type by an information criterion that knows the noise is correlated.

Every candidate type is fitted alone; the one with the lowest Bayesian information criterion
``n_eff·log(RSS/n) + k·log(n_eff)`` wins, where ``n_eff = n / κ²`` is the number of independent
samples the patch's residuals are worth (:mod:`fitting.noise_correlation`, measured on the
residuals of the tightest candidate, which leaves only the noise). Counting every point as
independent lets a flexible type (a near-flat cone, a huge sphere, a cylinder of a kilometre's
radius) win on a plane's correlated ripple: real depth sensors bend a plane by more than their
pixel noise over tens of millimetres. Three guards refuse more, never admit:

* facing: a type whose normals disagree with the points' own normals by more than 45° at the
  median is another surface (a plane laid through the thin ring of a bore's band fits its
  points within the band's height, with its normal across theirs);
* curvature within reach: a curved type whose radius of curvature at its points is more than
  ``MAX_RADIUS_RATIO`` times the patch's footprint is a plane that bent to the noise;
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import FitError
from .model import Model
from .noise_correlation import CELLS_ACROSS, effective_samples, patch_cell_mm
from .primitives import PRIMITIVES

__all__ = ["TypeFit", "select_type", "fit_types", "choose", "simplest_close", "one_explains_both",
           "KINDS", "PREFERENCE"]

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
JOINT_INLIERS = 0.98    # one surface for two patches keeps this share of each one's inliers
# The order types are preferred in where the data cannot tell them apart: the plane (every
# curved type's limit at infinite radius), the cylinder (the commonest curved surface of a
# machined part, and the cone's limit), the cone (countersinks, chamfers, drafts), the sphere.
PREFERENCE = ("plane", "cylinder", "cone", "sphere")


@dataclass
class TypeFit:
    """One type fitted alone to a patch: its residuals over its inliers (mm), the inlier points
    (n, 3, mm), its radius of curvature at the points (mm; inf for a plane), the median
    ``|cos|`` of the angle between its normals and the points' own (1 without normals), and
    which of the patch's points are its inliers (bool, one per point given)."""

    kind: str
    residuals: np.ndarray
    points: np.ndarray
    curvature_radius: float
    facing: float = 1.0
    kept: np.ndarray | None = None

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


def _curvature_radius(model: Model, kind: str, points: np.ndarray) -> float:
    """Radius of curvature (mm) of the fitted surface at its points: the radius for a sphere or
    cylinder, the mean radial distance over cos(half-angle) for a cone."""
    surface = model.surface("patch")
    if kind == "plane":
        return np.inf
    if kind in ("sphere", "cylinder"):
        return float(surface.radius)
    axis = np.asarray(surface.axis_direction)
    w = points - np.asarray(surface.apex)
    radial = np.linalg.norm(w - np.outer(w @ axis, axis), axis=1)
    return float(np.mean(radial) / max(np.cos(surface.half_angle), 1e-12))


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
        out[kind] = TypeFit(kind, model.residuals("patch")[keep], inliers,
                            _curvature_radius(model, kind, inliers), facing, keep)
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
    whose curvature is within reach and whose normals face the points' own, unless a type
    preferred to it is within ``min_gain`` of its RMS (then the most preferred such type). See
    the module docstring."""
    if not fits:
        raise FitError("no surface type fits these points")
    tightest = min(fits.values(), key=lambda f: f.rms)
    n_eff = effective_samples(tightest.points, tightest.residuals)
    footprint = patch_cell_mm(tightest.points) * CELLS_ACROSS
    within = {k: f for k, f in fits.items() if f.facing >= MIN_FACING
              and (k == "plane" or f.curvature_radius <= MAX_RADIUS_RATIO * footprint)} or fits
    best = min(within, key=lambda k: within[k].bic(n_eff))
    return simplest_close({k: f.rms for k, f in within.items() if k == best or _preferred(k, best)},
                          min_gain)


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
