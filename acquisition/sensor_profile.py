"""Sensor profiles: the systematic error of a depth sensor, for clouds fitted with ``fit``.

A cloud from elsewhere carries no record of its sensor's calibration, so the systematic part of
its error model comes from the user: a TOML profile (``--sensor FILE``) and/or the command line
(``--systematic-mm``, ``--systematic-deg``, which win over the profile)::

    [sensor]
    name = "RealSense D415, 0.6-1.2 m"      # what the figures are for
    [systematic]                             # 1σ, independently per surface
    surface_mm = 1.5                         # a surface's position (mm, per axis)
    surface_deg = 2.0                        # its direction (degrees, about each axis)
    depth_scale = 0.002                      # relative scale of all lengths
    lateral_scale = 0.03                     # relative scale of x, y (camera frame)
    [calibration]                            # optional: a correction of the cloud itself
    lateral_scale = 0.89                     # x, y (camera frame) × this before fitting

See :class:`fitting.error_model.Systematic` for what each figure moves. Millimetres, degrees.

``lateral_scale`` mends a cloud deprojected with another pinhole than its camera's: a point at
pixel offset u from the principal point and depth z lies at x = u·z/f, so a cloud made with a
focal length f_used instead of the camera's f has every x and y too large by f/f_used against
z (angles between faces come out wrong by degrees: 90° corners read 83-87° at 10 %). The
cloud must be in the camera's frame (the camera at the origin, z along its optical axis), as a
sensor's own cloud is; lateral_scale = f_used / f.

A profile can be measured (:func:`measure_profile`, ``scan2model sensor-profile``) on the
sensor's own clouds of square-cornered boxes (a box on a floor or table: the floor, the box's
faces): the lateral scale that squares their corners best, and ``surface_deg`` from how far
the corners stay off square at that scale (a cardboard box's own lack of square counted as
the sensor's, as any part's would be), and the scale's own std, as ``[systematic]
lateral_scale`` (relative: how well the correction, or the camera's own focal length where no
correction is applied, is known). A profile measured on some clouds is for others: the clouds it
was measured on fit its scale by construction.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitting import FitError, Systematic

__all__ = ["read_sensor_profile", "read_lateral_scale", "rescaled_laterally", "pinhole_focal_px",
           "fit_systematic", "plane_angle_deg", "square_pairs", "square_misses", "face_normals",
           "box_faces", "measure_profile", "MeasuredProfile"]

_KEYS = {"surface_mm", "surface_deg", "depth_scale", "lateral_scale"}
_CALIBRATION_KEYS = {"lateral_scale"}
MAX_PROFILE_BYTES = 64 * 1024
MIN_FOCAL_PX, MAX_FOCAL_PX = 50.0, 20_000.0     # a depth camera's focal length, pixels
SQUARE_WITHIN_DEG = 15.0     # two faces this near 90° or 0° are taken for a corner or parallel
# lateral scales tried: a coarse sweep over focal lengths 30 % either way, then a fine one
# round its best (a focal length to 0.05 %: 0.03° on a 45° ray)
COARSE_SCALES = np.round(np.arange(0.70, 1.30 + 1e-9, 0.01), 4)
FINE_STEP = 0.0005
SCALE_STEP = 0.01       # the step of the finite differences that give the scale's std
SCALE_SIGMAS = 3.0      # a lateral scale is applied only where it is this many σ from 1
MIN_FACE_POINTS, MAX_FACES = 500, 3     # a box shows three faces at most (two and its floor)
FACE_SAMPLE = 4000      # points of a face its plane is fitted to (0.01° on a RealSense face)


def read_sensor_profile(path: str | Path) -> Systematic:
    """The systematic errors of a sensor profile TOML (see the module docstring)."""
    path = Path(path)
    doc = _read_profile(path)
    values = doc["systematic"]
    extra = set(values) - _KEYS
    if extra:
        raise FitError(f"sensor profile {path}: unknown key(s) {', '.join(sorted(extra))} in "
                       f"[systematic]; keys: {', '.join(sorted(_KEYS))}")
    name = str(doc.get("sensor", {}).get("name", path.stem))
    return _systematic(values, f"sensor profile {path.name} ({name})", str(path))


def read_lateral_scale(path: str | Path | None) -> float:
    """A sensor profile's ``[calibration] lateral_scale`` (see the module docstring); 1.0 when
    there is no profile or it has none."""
    if path is None:
        return 1.0
    values = _read_profile(Path(path)).get("calibration", {})
    extra = set(values) - _CALIBRATION_KEYS
    if extra:
        raise FitError(f"sensor profile {path}: unknown key(s) {', '.join(sorted(extra))} in "
                       f"[calibration]; keys: {', '.join(sorted(_CALIBRATION_KEYS))}")
    try:
        scale = float(values.get("lateral_scale", 1.0))
    except (TypeError, ValueError):
        scale = float("nan")
    if not 0.5 <= scale <= 2.0:
        raise FitError(f"sensor profile {path}: [calibration] lateral_scale must be a number "
                       f"between 0.5 and 2 (the ratio of two focal lengths), not "
                       f"{values.get('lateral_scale')!r}")
    return scale


def rescaled_laterally(points: np.ndarray, normals: np.ndarray | None,
                       scale: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (n, 3, camera frame) with x and y multiplied by ``scale``, and their unit normals
    (n, 3) carried through the same map (a linear map A moves normals by A⁻ᵀ)."""
    points = points * np.array([scale, scale, 1.0])
    if normals is None:
        return points, None
    normals = normals * np.array([1.0 / scale, 1.0 / scale, 1.0])
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def pinhole_focal_px(points: np.ndarray, sample: int = 20_000) -> float | None:
    """The focal length (px) of the pinhole at the origin whose pixel rays the points (n, 3,
    camera frame) lie on, as a depth image deprojected with it has them: one over the step
    between the distinct x/z (and y/z) of the points, found the same along both axes, holding
    for nearly every step, and within a depth camera's focal lengths (``MIN_FOCAL_PX`` to
    ``MAX_FOCAL_PX``). None when the points show no such grid (a registered or resampled
    cloud, one in another frame). ``sample``: points looked at (evenly spread)."""
    pick = points[np.linspace(0, len(points) - 1, min(sample, len(points))).astype(int)]
    pick = pick[np.isfinite(pick).all(axis=1) & (np.abs(pick[:, 2]) > 1e-9)]
    steps = []
    for axis in (0, 1):
        rays = np.unique(np.round(pick[:, axis] / pick[:, 2], 7))
        gaps = np.diff(rays)
        if len(gaps) < 20:
            return None
        step = float(np.median(gaps))
        if not 1 / MAX_FOCAL_PX <= step <= 1 / MIN_FOCAL_PX or \
                np.mean(np.abs(gaps / step - np.round(gaps / step)) < 0.05) < 0.95:
            return None
        steps.append(step)
    if abs(steps[0] / steps[1] - 1.0) > 0.01:
        return None
    return float(2.0 / (steps[0] + steps[1]))


def plane_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees, 0-90) between two planes of unit normals ``a`` and ``b``."""
    return float(np.degrees(np.arccos(np.clip(abs(np.dot(a, b)), 0.0, 1.0))))


def square_misses(normals: list[np.ndarray],
                  pairs: list[tuple[int, int, int]] | None = None) -> list[tuple[float, int]]:
    """How far (degrees) each pair of the unit ``normals`` (of a box's faces and its floor) is
    from square, and in how many directions a tilt of one face moves it: 1 for faces at 90°
    (only the tilt towards the other face), 2 for parallel ones. ``pairs``: which pairs, as
    (a, b, directions) from :func:`square_pairs`; None: those of these normals."""
    out = []
    for a, b, directions in square_pairs(normals) if pairs is None else pairs:
        angle = plane_angle_deg(normals[a], normals[b])
        out.append((abs(90.0 - angle) if directions == 1 else angle, directions))
    return out


def square_pairs(normals: list[np.ndarray]) -> list[tuple[int, int, int]]:
    """The pairs (a, b, directions) of the unit ``normals`` that are a box's corner (within
    ``SQUARE_WITHIN_DEG`` of 90°; directions 1) or two parallel faces (within it of 0°;
    directions 2); the others are not two faces of one box."""
    out = []
    for a in range(len(normals)):
        for b in range(a + 1, len(normals)):
            angle = plane_angle_deg(normals[a], normals[b])
            if min(angle, 90.0 - angle) <= SQUARE_WITHIN_DEG:
                out.append((a, b, 1 if angle > 45.0 else 2))
    return out


def face_normals(faces: list[np.ndarray], scale: float = 1.0) -> list[np.ndarray]:
    """The unit normal of each face (points (n, 3), mm, camera frame), its plane fitted alone
    and robustly to at most ``FACE_SAMPLE`` of its points, x and y rescaled by ``scale``
    (:func:`rescaled_laterally`)."""
    from .depth_noise import robust_plane   # imported here, as segment is: fit needs neither

    return [robust_plane(rescaled_laterally(_sample(f), None, scale)[0])[0] for f in faces]


def _sample(points: np.ndarray) -> np.ndarray:
    """At most ``FACE_SAMPLE`` of ``points``, evenly spread through them."""
    return points[np.linspace(0, len(points) - 1, min(len(points), FACE_SAMPLE)).astype(int)]


def box_faces(points: np.ndarray, seed: int = 0) -> list[np.ndarray]:
    """The points (each (n, 3), mm) of the planar faces of a cloud of a box (and the floor it
    stands on), found by :func:`fitting.segmentation.segment`: its ``MAX_FACES`` largest plane
    surfaces of ``MIN_FACE_POINTS`` points or more. ``seed``: the segmentation's stream."""
    from fitting.segmentation import SegmentationSettings, segment

    seg = segment(points, settings=SegmentationSettings(seed=seed))
    planes = sorted((p for p in seg.patches if p.kind == "plane"), key=lambda p: -len(p.indices))
    return [points[p.indices] for p in planes[:MAX_FACES] if len(p.indices) >= MIN_FACE_POINTS]


@dataclass(frozen=True)
class MeasuredProfile:
    """A sensor profile measured on clouds of square-cornered boxes (:func:`measure_profile`).

    ``lateral_scale``: the x, y scale (camera frame) the profile applies: the one that squares
    the corners best (``best_scale``, ± ``scale_std``, 1σ) where it differs from 1 by more than
    ``SCALE_SIGMAS`` of its std, else 1.0 (and 1.0 where no scale was sought: ``best_scale``
    None); ``surface_deg``: the per-surface, per-axis tilt (1σ, degrees) that the corners'
    misses from square at that scale show; ``given_deg`` and ``misses_deg``: each corner's (or
    parallel pair's) miss from square as the clouds were and at the scale; ``clouds`` and
    ``faces``: how many went into it."""

    lateral_scale: float
    surface_deg: float
    given_deg: tuple[float, ...]
    misses_deg: tuple[float, ...]
    clouds: int
    faces: int
    best_scale: float | None = None
    scale_std: float = 0.0

    @property
    def rms_deg(self) -> float:
        """The RMS of the pairs' misses from square at the scale applied (degrees)."""
        return float(np.sqrt(np.mean(np.square(self.misses_deg))))

    @property
    def given_rms_deg(self) -> float:
        """The RMS of the pairs' misses from square as the clouds were (degrees)."""
        return float(np.sqrt(np.mean(np.square(self.given_deg))))

    def toml(self, name: str) -> str:
        """The profile as a sensor profile TOML (see the module docstring), with how it was
        measured in its comments."""
        lines = [f"# Measured with `scan2model sensor-profile` on {self.clouds} clouds of "
                 f"square-cornered boxes: {self.faces} faces,",
                 f"# {len(self.misses_deg)} pairs off square by RMS {self.rms_deg:.2f}° "
                 f"(max {max(self.misses_deg):.2f}°) at lateral scale {self.lateral_scale:.4f}, "
                 f"{self.given_rms_deg:.2f}° as given.",
                 "# surface_mm is not measured by it (no known length): give it if you know it."]
        if self.best_scale is not None:
            verdict = ("applied" if self.lateral_scale != 1.0
                       else f"within {SCALE_SIGMAS:g}σ of 1: not applied")
            lines.append(f"# The lateral scale that squares them best: {self.best_scale:.4f} ± "
                         f"{self.scale_std:.4f} (1σ), {verdict}.")
        lines += ["[sensor]", f"name = {json.dumps(name)}",     # a JSON string is TOML's too
                  "", "[systematic]", f"surface_deg = {self.surface_deg:.3f}"]
        if self.best_scale is not None:        # the scale's std, relative to the one applied
            lines.append(f"lateral_scale = {self.scale_std / self.lateral_scale:.5f}")
        if self.lateral_scale != 1.0:
            lines += ["", "[calibration]", f"lateral_scale = {self.lateral_scale:.4f}"]
        return "\n".join(lines) + "\n"


def measure_profile(faces: list[list[np.ndarray]], lateral: bool = True) -> MeasuredProfile:
    """A sensor profile from clouds of square-cornered boxes: ``faces`` holds, per cloud, the
    points (n, 3, mm, camera frame) of each of its planar faces (a box's faces and the floor it
    stands on). With ``lateral``, the lateral scale (:func:`rescaled_laterally`) that minimises
    the summed misses from square of all clouds' corners and parallel pairs
    (:func:`square_misses`; each face's plane fitted alone, robustly); ``surface_deg`` is then
    the tilt per face and axis that explains the misses left (a corner's miss varies by
    2·surface_deg² per direction that moves it; one degree of freedom taken by the scale), and
    the scale is applied only where the data tell it from 1 (``SCALE_SIGMAS``: a sensor whose
    clouds are deprojected right is not "corrected" by its noise). Raises :class:`FitError`
    when the clouds show fewer than two corners."""
    faces = [[_sample(f) for f in cloud] for cloud in faces]
    corners = [square_pairs(face_normals(cloud)) for cloud in faces]   # the same at any scale

    def misses(scale: float) -> list[list[tuple[float, int]]]:
        return [square_misses(face_normals(cloud, scale), pairs)
                for cloud, pairs in zip(faces, corners)]

    def cost(scale: float) -> float:
        return sum(m for cloud in misses(scale) for m, _ in cloud)

    given = [pair for cloud in misses(1.0) for pair in cloud]
    if len(given) < 2:
        raise FitError(f"{len(given)} pair(s) of faces near square (within "
                       f"{SQUARE_WITHIN_DEG:g}° of 90° or 0°) in {len(faces)} cloud(s): a profile "
                       "needs at least two; give clouds of boxes that show two or three faces "
                       "(or one face and the floor) as planes of 500 points or more")
    def squares(at: list[list[tuple[float, int]]]) -> float:
        return sum(m * m for cloud in at for m, _ in cloud)

    def profile(at, scale, best=None, std=0.0) -> MeasuredProfile:
        return MeasuredProfile(scale, _surface_deg(at, best is not None and scale == best),
                               tuple(m for m, _ in given), tuple(m for c in at for m, _ in c),
                               len(faces), sum(len(cloud) for cloud in faces), best, std)

    if not lateral:
        return profile(misses(1.0), 1.0)
    best = float(min(COARSE_SCALES, key=cost))
    best = float(min(np.round(best + FINE_STEP * np.arange(-20, 21), 4), key=cost))
    at_best = misses(best)
    # the scale's std from the curvature of χ²(s) = Σ miss²/(2·surface_deg²) about it
    curvature = (squares(misses(best - SCALE_STEP)) + squares(misses(best + SCALE_STEP))
                 - 2.0 * squares(at_best)) / SCALE_STEP ** 2
    spread = _surface_deg(at_best, fitted=True)
    std = float(np.sqrt(4.0 * spread ** 2 / curvature)) if curvature > 0 else float("inf")
    if abs(best - 1.0) > SCALE_SIGMAS * std:
        return profile(at_best, best, best, std)
    return profile(misses(1.0), 1.0, best, std)


def _surface_deg(misses: list[list[tuple[float, int]]], fitted: bool) -> float:
    """The per-face, per-axis tilt (1σ, degrees) that ``misses`` (per cloud, (miss, directions)
    per pair) show: a pair's miss varies by 2·surface_deg² per direction that moves it; a
    ``fitted`` scale takes one degree of freedom."""
    miss, directions = np.array([pair for cloud in misses for pair in cloud]).T
    dof = max(np.sum(directions) - (1 if fitted else 0), 1.0)
    return float(np.sqrt(np.sum(miss ** 2) / (2 * dof)))


def _read_profile(path: Path) -> dict:
    """A sensor profile's TOML document, its size and sections checked."""
    try:
        if path.stat().st_size > MAX_PROFILE_BYTES:
            raise FitError(f"sensor profile {path} is larger than {MAX_PROFILE_BYTES} bytes: "
                           "not a profile; give the TOML with [sensor] and [systematic]")
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FitError(f"sensor profile {path} does not exist; give an existing TOML file to "
                       "--sensor, or the figures with --systematic-mm / --systematic-deg")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FitError(f"sensor profile {path}: not valid TOML ({exc})")
    unknown = set(doc) - {"sensor", "systematic", "calibration"}
    if unknown or "systematic" not in doc:
        raise FitError(f"sensor profile {path}: expected sections [sensor] and [systematic] "
                       "(and optionally [calibration])"
                       + (f", not {', '.join(sorted(unknown))}" if unknown else ""))
    return doc


def fit_systematic(sensor: str | None, systematic_mm: float | None,
                   systematic_deg: float | None) -> Systematic | None:
    """The systematic errors ``fit`` uses: the profile's, with the command line's figures over
    them; None when neither is given (the error bars are then statistical only)."""
    if sensor is None and systematic_mm is None and systematic_deg is None:
        return None
    base = read_sensor_profile(sensor) if sensor else None
    values = {key: getattr(base, key) if base else 0.0 for key in _KEYS}
    given = []
    if systematic_mm is not None:
        values["surface_mm"] = systematic_mm
        given.append(f"--systematic-mm {systematic_mm:g}")
    if systematic_deg is not None:
        values["surface_deg"] = systematic_deg
        given.append(f"--systematic-deg {systematic_deg:g}")
    source = " and ".join(filter(None, [base.source if base else "", " ".join(given)]))
    return _systematic(values, source, "the command line")


def _systematic(values: dict, source: str, where: str) -> Systematic:
    try:
        return Systematic(**{k: float(v) for k, v in values.items()}, source=source)
    except (TypeError, ValueError) as exc:
        raise FitError(f"{where}: {exc}")
