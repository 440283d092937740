"""Turntable calibration: where the rotation axis is in the camera frame, from a scan of any rigid
object, and whether the table turns by the commanded angle.

Between two views the object turns about the table axis, so the rigid transform between their
clouds is a rotation about that axis. A start comes from ICP between neighbouring views (the
relative rotations' axes and ``(I − R_i) p = t_i``); the turntable bundle adjustment
(:mod:`acquisition.turntable_adjustment`) then fits the axis and the angle scale to all
overlapping pairs at once (1 when the steps per degree are right: a wrong ``$100`` twists scans),
with the parameters' standard deviations from its Gauss-Newton covariance, scaled by the measured
scatter of the views' angles about the table's (the covariance alone, which takes the residuals
for independent, is 3–6 times too small). The platter plane fixes the origin (the axis at the
platter's top) and orients the axis upwards.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from .clouds import back_project, clean_points, one_thread, plane_fit, to_o3d
from .data_files import read_json
from .errors import StationError
from .durable import atomic_write
from .session import ViewRecord
from .turntable_adjustment import (adjust_turntable, angle_error_inflation, axis_turn,
                                   correction_threshold, shared_stds, view_cloud)

if TYPE_CHECKING:
    import open3d as o3d      # loaded where it is used (acquisition.clouds says why)

__all__ = ["TurntableCalibration", "CalibrationCache", "calibrate", "prepare_calibration",
           "load_calibration", "table_frame"]


@dataclass
class TurntableCalibration:
    """camera_to_table: 4×4 camera → turntable frame (origin on the axis at the platter top, z up
    the axis, the camera on the table's −y side); axis in camera coordinates; angle_scale
    (measured/commanded rotation); standard deviations of the axis direction (deg) and of its
    position across the axis (mm): totals of the adjustment's (its covariance times
    ``error_inflation``) and of the camera's systematic error per view carried through it
    (``axis_std_systematic_deg``, ``point_std_systematic_mm``; zero where no sensor profile was
    given)."""

    camera_to_table: list
    axis_direction_camera: list
    axis_point_camera: list
    angle_scale: float
    axis_std_deg: float
    point_std_mm: float
    views: int
    icp_rmse_mm: float
    scale_std: float = 0.0
    angle_scale_measured: float = 1.0
    error_inflation: float = 1.0
    axis_std_systematic_deg: float = 0.0
    point_std_systematic_mm: float = 0.0

    def matrix(self) -> np.ndarray:
        return np.asarray(self.camera_to_table, dtype=float)

    def save(self, path: str | Path) -> None:
        atomic_write(Path(path), json.dumps(asdict(self), indent=2).encode())


def load_calibration(path: str | Path) -> TurntableCalibration:
    path = Path(path)
    try:
        return TurntableCalibration(**read_json(path, StationError))
    except FileNotFoundError:
        raise StationError(f"no turntable calibration at {path}: run 'scan2model calibrate' first")
    except (json.JSONDecodeError, TypeError) as exc:
        raise StationError(f"{path} is not a turntable calibration ({exc}); run "
                           "'scan2model calibrate' again") from exc


class CalibrationCache:
    """What calibration computes view by view — the platter plane of the first view, each
    view's cloud above it, the ICP between neighbouring views — kept, so that a scan's views can
    be prepared while it is being captured (:func:`prepare_calibration`). :func:`calibrate`
    with a cache gives the result it gives without one (to rounding)."""

    def __init__(self):
        self.first: int | None = None      # the view the platter plane came from
        self.platter = None                # (normal, offset, point on the platter)
        self.clouds: dict[int, object] = {}    # view index → its cloud above the platter
        self.views: dict[int, o3d.geometry.PointCloud] = {}
        self.pairs: dict[tuple[int, int], tuple | None] = {}

    def _prepare(self, records: list[ViewRecord], clean: list[np.ndarray],
                 min_height_mm: float) -> tuple:
        if self.first != records[0].index:
            self.__init__()
            self.first = records[0].index
            first = back_project(records[0].view)
            # the platter: the dominant plane of the first view; its normal approximates the axis
            normal, offset, on_plane = plane_fit(first, distance_mm=1.0)
            if normal[1] > 0:             # point up, towards the camera (camera y points down)
                normal, offset = -normal, -offset
            self.platter = (normal, offset, first[on_plane].mean(axis=0))
        normal, offset, _ = self.platter
        for c, r in zip(clean, records):
            if r.index not in self.clouds:
                cloud = self.clouds[r.index] = view_cloud(c, (normal, offset), min_height_mm,
                                                          seed=r.index)
                self.views[r.index] = to_o3d(cloud.points, voxel_mm=1.0, viewpoint=np.zeros(3))
        return [self.clouds[r.index] for r in records]

    def relative_poses(self, records: list[ViewRecord], pairs: list[tuple[int, int]],
                       icp_distance_mm: float) -> list[tuple]:
        """:func:`_relative_poses` of the pairs (positions in ``records``), each computed once."""
        normal, _, point = self.platter
        angles = [r.commanded_deg for r in records]
        out = []
        for i, j in pairs:
            key = (records[i].index, records[j].index)
            if key not in self.pairs:
                found = _relative_poses([self.views[records[i].index], self.views[records[j].index]],
                                        [angles[i], angles[j]], [(0, 1)], normal, point,
                                        [4 * icp_distance_mm, 2 * icp_distance_mm, icp_distance_mm])
                self.pairs[key] = found[0] if found else None
            if self.pairs[key] is not None:
                out.append(self.pairs[key])
        return out


def _neighbours(records: list[ViewRecord], closed: bool) -> list[tuple[int, int]]:
    """Pairs of records next to each other in commanded angle (positions in ``records``), the
    last with the first too when ``closed``."""
    order = np.argsort([r.commanded_deg for r in records])
    pairs = [(int(i), int(j)) for i, j in zip(order, np.roll(order, -1))]
    return pairs if closed else pairs[:-1]


def prepare_calibration(records: list[ViewRecord], clean: list[np.ndarray],
                        cache: CalibrationCache, icp_distance_mm: float = 3.0,
                        min_height_mm: float = 2.0) -> None:
    """Do for the views captured so far what :func:`calibrate` will do with them: their clouds,
    the ICP between neighbours (a scan's views arrive in order of angle), into ``cache``."""
    if len(records) < 2:
        return
    cache._prepare(records, clean, min_height_mm)
    cache.relative_poses(records, _neighbours(records, closed=False), icp_distance_mm)


def calibrate(records: list[ViewRecord], icp_distance_mm: float = 3.0,
              min_height_mm: float = 2.0, min_correction_deg: float = 0.25,
              clean: list[np.ndarray] | None = None,
              cache: CalibrationCache | None = None,
              view_shift_mm: float = 0.0) -> TurntableCalibration:
    """Estimate the turntable axis from views of a rigid object at their commanded angles.

    ``view_shift_mm``: the camera's systematic error per view along its optical axis (a sensor
    profile's ``surface_mm``), what averaging a view's frames and points leaves — the static,
    long-range part of stereo depth error moves all that one view sees —, carried through the
    adjustment into the axis' standard deviations. (Its tilts are left out: the axis direction
    was within its std already, 0.1-2.2 σ over 18 simulated scans, and a whole view's tilt is
    smaller than one surface's.)

    The angle scale is measured too, but the table's own (1: the firmware's steps per degree) is
    kept unless the measured one differs by more than its error can explain and turns some view
    by more than ``min_correction_deg`` away from the commanded angle (a wrong ``$100``): the
    same evidence :func:`acquisition.registration.register_views` asks of one view's correction.
    ``clean``: each record's :func:`~acquisition.clouds.clean_points`, if already at hand;
    ``cache``: what :func:`prepare_calibration` did with the views already."""
    if len(records) < 3:
        raise StationError("calibration needs at least 3 views at different table angles")
    cache = cache if cache is not None else CalibrationCache()
    clean = clean if clean is not None else [clean_points(r.view) for r in records]
    clouds = cache._prepare(records, clean, min_height_mm)
    normal, offset, _ = cache.platter
    if min(len(c.points) for c in clouds) < 200:
        raise StationError("too few points above the platter: put an object on the table "
                           "(any rigid, not rotationally symmetric object) and calibrate again")
    angles_cmd = [r.commanded_deg for r in records]
    # A start: ICP between neighbouring views (small turns) from the platter-based guess ...
    start = cache.relative_poses(records, _neighbours(records, closed=True), icp_distance_mm)
    if len(start) < 2:
        raise StationError("the views do not overlap enough for calibration: use more views "
                           "(e.g. 24 over a turn) of a larger object")
    axis, point = _axis_from(start, normal)
    # ... then the turntable bundle adjustment over all overlapping pairs.
    fit = adjust_turntable(clouds, angles_cmd, axis, point, scale=1.0, view_shift_mm=view_shift_mm)
    # How far the views' angles scatter about the table's sets the errors' true size.
    per_view = adjust_turntable(clouds, angles_cmd, fit.axis, fit.point, scale=fit.scale,
                                per_view=True, offset_prior_deg=30.0)
    inflation = angle_error_inflation(per_view.offsets_deg, per_view.offsets_std_deg)
    axis_sys_deg, point_sys_mm, scale_sys = (shared_stds(fit.systematic)
                                             if fit.systematic is not None else (0.0, 0.0, 0.0))
    scale_std = float(np.hypot(inflation * fit.scale_std, scale_sys))
    half_turn_error_deg = abs(fit.scale - 1.0) * 180.0
    scale = fit.scale if (abs(fit.scale - 1.0) > correction_threshold(len(records)) * scale_std
                          and half_turn_error_deg > min_correction_deg) else 1.0
    axis, direction = (fit.axis, 1.0) if fit.axis @ normal > 0 else (-fit.axis, -1.0)
    origin = fit.point + (offset - normal @ fit.point) / (normal @ axis) * axis  # on the platter
    return TurntableCalibration(
        camera_to_table=table_frame(axis, origin).tolist(), axis_direction_camera=axis.tolist(),
        axis_point_camera=origin.tolist(), angle_scale=direction * scale,
        axis_std_deg=float(np.hypot(inflation * fit.axis_std_deg, axis_sys_deg)),
        point_std_mm=float(np.hypot(inflation * fit.point_std_mm, point_sys_mm)),
        views=len(records), icp_rmse_mm=fit.rms_mm, scale_std=scale_std,
        angle_scale_measured=direction * fit.scale, error_inflation=inflation,
        axis_std_systematic_deg=axis_sys_deg, point_std_systematic_mm=point_sys_mm)


def _wrap(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


def _relative_poses(views, angles_cmd, pairs, axis, point, distances):
    """(rotation, translation, commanded turn, fitness, rmse) of each overlapping view pair, by
    coarse-to-fine ICP starting from the turn about (axis, point); pairs that overlap too
    little are left out."""
    out = []
    for i, j in pairs:
        # turning by +Δ maps view-j points onto view i by a rotation of −Δ about the up axis
        delta = _wrap(angles_cmd[j] - angles_cmd[i])
        if abs(delta) < 1.0:
            continue
        pose = axis_turn(axis, point, -delta)
        for distance in distances:
            result = _icp(views[j], views[i], pose, distance)
            pose = result.transformation
        if result.fitness >= 0.3:        # else: little overlap (the other side of the object)
            out.append((pose[:3, :3], pose[:3, 3], delta, result.fitness, result.inlier_rmse))
    return out


def _axis_from(poses, up) -> tuple[np.ndarray, np.ndarray]:
    """Axis direction (on ``up``'s side) and a point on it from relative rotations about it."""
    rotvecs = np.array([Rotation.from_matrix(p[0]).as_rotvec() for p in poses])
    deltas = np.array([p[2] for p in poses])
    angles = np.linalg.norm(rotvecs, axis=1)
    axes = -np.sign(deltas)[:, None] * rotvecs / angles[:, None]
    w = np.array([p[3] for p in poses]) * np.sin(np.minimum(angles, np.pi / 2)) ** 2
    axis = (w[:, None] * axes).sum(axis=0)
    axis /= np.linalg.norm(axis)
    if axis @ up < 0:
        axis = -axis
    # a point on the axis: (I − R_i) p = t_i, stacked (rank 2 each: the along-axis part is free)
    a_mat = np.vstack([np.eye(3) - p[0] for p in poses])
    b_vec = np.concatenate([p[1] for p in poses])
    return axis, np.linalg.lstsq(a_mat, b_vec, rcond=None)[0]


def _icp(source, target, init, distance_mm):
    """Point-to-plane ICP of ``source`` onto ``target`` from ``init`` (mm), on one thread
    (:func:`~acquisition.clouds.one_thread`: the same pose every time; 120 against 70 ms)."""
    from open3d.pipelines import registration as reg

    with one_thread():
        return reg.registration_icp(source, target, distance_mm, init,
                                    reg.TransformationEstimationPointToPlane(),
                                    reg.ICPConvergenceCriteria(relative_fitness=1e-9,
                                                               relative_rmse=1e-9,
                                                               max_iteration=100))


def table_frame(axis: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Camera → table: z along the axis, y from the camera towards the axis (across it)."""
    z = axis / np.linalg.norm(axis)
    to_axis = origin - np.zeros(3)
    y = to_axis - (to_axis @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    table_to_camera = np.eye(4)
    table_to_camera[:3, :3] = np.column_stack([x, y, z])
    table_to_camera[:3, 3] = origin
    return np.linalg.inv(table_to_camera)
