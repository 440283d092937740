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
    [calibration]                            # optional: a correction of the cloud itself
    lateral_scale = 0.89                     # x, y (camera frame) × this before fitting

See :class:`fitting.error_model.Systematic` for what each figure moves. Millimetres, degrees.

``lateral_scale`` mends a cloud deprojected with another pinhole than its camera's: a point at
pixel offset u from the principal point and depth z lies at x = u·z/f, so a cloud made with a
focal length f_used instead of the camera's f has every x and y too large by f/f_used against
z (angles between faces come out wrong by degrees: 90° corners read 83-87° at 10 %). The
cloud must be in the camera's frame (the camera at the origin, z along its optical axis), as a
sensor's own cloud is; lateral_scale = f_used / f.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from fitting import FitError, Systematic

__all__ = ["read_sensor_profile", "read_lateral_scale", "rescaled_laterally", "pinhole_focal_px",
           "fit_systematic"]

_KEYS = {"surface_mm", "surface_deg", "depth_scale"}
_CALIBRATION_KEYS = {"lateral_scale"}
MAX_PROFILE_BYTES = 64 * 1024
MIN_FOCAL_PX, MAX_FOCAL_PX = 50.0, 20_000.0     # a depth camera's focal length, pixels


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
