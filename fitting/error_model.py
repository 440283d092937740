"""The systematic part of the error model: what no number of points averages away.

A measurement's systematic errors are entered as errors of a few *parameters of the
measurement*, each a small rigid motion or scaling of some of the points, with a standard
deviation each:

- per surface (a sensor profile): the sensor's own distortion, which is smooth over a surface
  but differs from one surface to the next, moves a whole surface — its points translated by
  ``surface_mm`` (per axis), rotated by ``surface_deg`` (per axis, about the surface's
  centroid) and, on a curved surface, moved along their normals by ``surface_mm`` and by a
  gradient of ``surface_deg`` (a slope, per axis) across it (its size and its taper: a radius,
  a cone's half-angle), independently per surface — and, where the points' views are known,
  per surface and view (each view's error field is its own: a surface seen by many views
  averages them; a merged point that averages n views carries 1/√n of its first view's);
- per view (a turntable scan): each view's table angle, known to ``view_std_deg[k]`` after
  registration, rotates the view's points about the axis (z of the part frame);
- the turntable calibration, shared by all views: the axis direction (``axis_deg``, a tilt
  about x and y) and its position across the axis (``axis_point_mm``), which move the points of
  the view at table angle a as the wrong axis would, and the angle scale (``angle_scale``,
  relative: view a rotated by ``angle_scale · a`` about z);
- a depth or length scale (``depth_scale``, relative), every point scaled about the origin;
- a lateral scale (``lateral_scale``, relative; a cloud ``fit`` takes in its camera's frame):
  every point's x and y scaled about the optical axis, as a focal length known to that share
  deprojects them (the std of a sensor profile's measured deprojection correction).

:func:`systematic_covariance` carries them through the fit's linearisation: an error ``e`` moves
point ``i`` by ``D_i e``, its residual by ``n_iᵀ D_i e`` (``n_i``, the surface normal), and the
constrained least-squares solution by ``δθ = −P B e`` with ``B = Σ_i J_iᵀ n_iᵀ D_i`` and
``P = Z (Zᵀ JᵀJ Z)⁺ Zᵀ``, the projection of the constrained solve. The parameters' systematic
covariance is ``P B S Bᵀ P`` (S the errors' variances): a surface tied by relations to a
well-seen one moves with it, as the solution does. Part frame (z up the table's axis, origin on
it), millimetres, radians inside; degrees in the fields named ``_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

__all__ = ["Systematic", "SurfaceSample", "systematic_covariance", "view_share", "SAMPLE_POINTS"]

SAMPLE_POINTS = 3000      # points per surface over which the sums B are taken (weighted up)


@dataclass(frozen=True)
class Systematic:
    """Standard deviations (1σ) of the measurement's systematic errors (see the module
    docstring). ``view_angle_deg`` and ``view_std_deg``: per view index, the view's table angle
    and the std of that angle. ``source``: where the figures come from (a station calibration,
    a sensor profile, the command line)."""

    surface_mm: float = 0.0
    surface_deg: float = 0.0
    axis_deg: float = 0.0
    axis_point_mm: float = 0.0
    angle_scale: float = 0.0
    depth_scale: float = 0.0
    lateral_scale: float = 0.0
    view_angle_deg: dict[int, float] = field(default_factory=dict)
    view_std_deg: dict[int, float] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"systematic error {f.name} = {value}: give a finite standard "
                                 "deviation ≥ 0")

    @property
    def empty(self) -> bool:
        """True when every part is zero: the error bars are statistical only."""
        return not (self.surface_mm or self.surface_deg or self.axis_deg or self.axis_point_mm
                    or self.angle_scale or self.depth_scale or self.lateral_scale
                    or any(self.view_std_deg.values()))

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)
               if f.name not in ("view_angle_deg", "view_std_deg", "source")}
        if self.view_std_deg:
            stds = np.array(list(self.view_std_deg.values()))
            out["view_std_deg"] = {"views": len(stds), "median": float(np.median(stds)),
                                   "max": float(stds.max())}
        out["source"] = self.source
        return out


@dataclass
class SurfaceSample:
    """What the propagation needs of one surface, on a sample of its inliers: points (m, 3, part
    frame, mm), surface normals there, tangent Jacobian of the distance (m, dof), view index
    per point (or None) and the share of that view's sensor error each point carries (None:
    all; a merged point averaging n views: 1/√n), the weight of each sampled point (inliers /
    sampled), the slice of the surface's tangent coordinates in the problem, and whether it is
    curved (has a size)."""

    points: np.ndarray
    normals: np.ndarray
    jacobian: np.ndarray
    views: np.ndarray | None
    view_weights: np.ndarray | None
    weight: float
    columns: slice
    curved: bool


def view_share(views_averaged: np.ndarray) -> np.ndarray:
    """The share of one view's sensor error that a merged point averaging that many views'
    points carries (1/√n: independent per view), for ``view_weights``."""
    return 1.0 / np.sqrt(np.maximum(np.asarray(views_averaged, float), 1.0))


def _skew_rows(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """∂(n·δx)/∂ω for δx = ω × x: the rows (x × n) (m, 3)."""
    return np.cross(points, normals)


def systematic_covariance(samples: list[SurfaceSample], projection: np.ndarray,
                          systematic: Systematic) -> tuple[np.ndarray, np.ndarray]:
    """The tangent covariances (dof, dof) of the parameters from ``systematic``, through the
    constrained solution's ``projection`` P (see the module docstring): all of it, and its
    floor, the part that more views would not average away (the calibration's, the depth
    scale, and the sensor's where the points' views are not known)."""
    dof = projection.shape[0]
    columns: list[np.ndarray] = []          # each error parameter's B column times its std
    fixed: list[bool] = []                  # ... and whether more views leave it as it is
    views = sorted({int(v) for s in samples if s.views is not None for v in np.unique(s.views)})

    def column(effect, floor: bool = True) -> None:
        """One error parameter: ``effect(sample)`` is each point's residual change (m,) per unit
        of the error (already times its std), or None where it does not touch the sample."""
        b = np.zeros(dof)
        for s in samples:
            da = effect(s)
            if da is not None:
                b[s.columns] += s.weight * (s.jacobian.T @ da)
        if np.any(b):
            columns.append(b)
            fixed.append(floor)

    slope = np.radians(systematic.surface_deg)
    for s in samples:                        # the sensor's own error, surface by surface
        centred = s.points - s.points.mean(axis=0)
        rot = _skew_rows(centred, s.normals)
        effects = []
        if slope:
            effects += [rot[:, j] * slope for j in range(3)]
            effects += [centred[:, j] * slope for j in range(3)] if s.curved else []
        if systematic.surface_mm:
            effects += [s.normals[:, j] * systematic.surface_mm for j in range(3)]
            effects += [np.full(len(s.points), systematic.surface_mm)] if s.curved else []
        groups = [np.ones(len(s.points), bool)] if s.views is None else \
            [s.views == v for v in np.unique(s.views)]
        if s.view_weights is not None:
            effects = [effect * s.view_weights for effect in effects]
        for group in groups:
            for effect in effects:
                b = np.zeros(dof)
                b[s.columns] = s.weight * (s.jacobian[group].T @ effect[group])
                columns.append(b)
                fixed.append(s.views is None)
    if systematic.depth_scale:
        column(lambda t: np.einsum("ij,ij->i", t.points, t.normals) * systematic.depth_scale)
    if systematic.lateral_scale:
        column(lambda t: np.einsum("ij,ij->i", t.points[:, :2], t.normals[:, :2])
               * systematic.lateral_scale)
    z = np.array([0.0, 0.0, 1.0])
    for v in views:
        std = np.radians(systematic.view_std_deg.get(v, 0.0))
        if std:
            column(lambda t, v=v, std=std: None if t.views is None else
                   np.where(t.views == v, _skew_rows(t.points, t.normals) @ z, 0.0) * std,
                   floor=False)
    angle_of = np.zeros(views[-1] + 1 if views else 0)      # each view's table angle (rad)
    angle_of[views] = np.radians([systematic.view_angle_deg.get(v, 0.0) for v in views])

    def per_view(t, motion) -> np.ndarray | None:
        """Residual change of each point under ``motion(angle, points) -> δx`` of its view."""
        if t.views is None:
            return None
        return np.einsum("ij,ij->i", motion(angle_of[t.views], t.points), t.normals)

    for j in range(2):
        tilt = np.eye(3)[j]
        if systematic.axis_deg:    # rotation about the axis u + δ: ω = sin a δ + (1 − cos a) u × δ
            std = np.radians(systematic.axis_deg)
            column(lambda t, tilt=tilt, std=std: per_view(
                t, lambda a, x: std * np.cross(np.sin(a)[:, None] * tilt +
                                               (1 - np.cos(a))[:, None] * np.cross(z, tilt), x)))
        if systematic.axis_point_mm:   # rotation about a point off by δp: δx = (I − R(a)) δp
            std = systematic.axis_point_mm
            column(lambda t, tilt=tilt, std=std: per_view(
                t, lambda a, x: std * (tilt - _rz(a, tilt))))
    if systematic.angle_scale:
        column(lambda t: per_view(t, lambda a, x: systematic.angle_scale * a[:, None] *
                                  np.cross(z, x)))
    if not columns:
        return np.zeros((dof, dof)), np.zeros((dof, dof))
    moved = projection @ np.column_stack(columns)
    floor = moved[:, np.asarray(fixed)]
    return moved @ moved.T, floor @ floor.T


def _rz(angles: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """``vector`` rotated about z by each of ``angles`` (rad): (m, 3)."""
    c, s = np.cos(angles), np.sin(angles)
    return np.column_stack([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1],
                            np.full(len(angles), vector[2])])
