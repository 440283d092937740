"""Registration: every view's camera → part pose, and the merged cloud in the part frame.

1. Start from the turntable model: ``camera_to_part(θ) = R_z(−s·θ) · camera_to_table`` (the
   calibrated axis, angle scale s, the commanded angle).
2. Check every view's angle with the turntable bundle adjustment
   (:mod:`acquisition.turntable_adjustment`): each view's angle offset is fitted to the
   point-to-plane distances of all overlapping view pairs, the loop closed across 360°. A view is
   corrected only where the data show the table was off by more than ``min_correction_deg``
   (missed steps, backlash) and by more than the estimate's error can explain: its standard
   deviation scaled by the measured spread of all views' estimates
   (:func:`~acquisition.turntable_adjustment.angle_error_inflation`, and at least the spread
   the turntable calibration measured over its sweep; one view's data pin its
   angle to 0.04–0.1° on a prismatic part, 0.2–0.4° on a round one, where only small features
   fix the angle), at a z that keeps false corrections below 1 % of scans. A stepper table
   repeats to a microstep, so elsewhere the table's own angle is kept.
3. Merge: points from all views in the part frame, voxel-merged (each voxel keeps the view that
   saw it first), normals estimated and oriented towards the cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .calibration import TurntableCalibration
from .clouds import clean_points, rz, to_o3d, transform
from .config import RegistrationConfig
from .cloud_io import write_cloud_ply
from .session import ViewRecord
from .turntable_adjustment import (ViewCloud, adjust_turntable, angle_error_inflation,
                                   correction_threshold, view_cloud)

__all__ = ["Registration", "register_views", "write_merged_ply"]


# The median per-view angle std (deg) above which the views do not pin their angles: 0.04-0.39°
# on the library's parts with 24-36 views, 0.05-0.61° with 8 views (the round ball-end shaft the
# most), but 1.07° with 8 views of the stepped block, where a re-scan view was then put 7.4° off.
LOOSE_ANGLE_STD_DEG = 0.75


@dataclass
class Registration:
    """Per view: final camera → part pose, correction from the turntable model (deg, mm), the
    standard deviation of the view's angle as its own data measure it (deg); the merged cloud
    (points, normals, view index, how many views each point averages), the mean adjustment
    residual (mm) and the factor by which
    the views' angle errors exceed the adjustment's covariance
    (:func:`acquisition.turntable_adjustment.angle_error_inflation`); and what a registration
    that adds views to this one keeps of it (the voxel accumulators, the views' adjustment
    clouds)."""

    views: list[int]
    angles_deg: list[float]
    poses: list[np.ndarray]
    corrections_deg: list[float]
    corrections_mm: list[float]
    points: np.ndarray
    normals: np.ndarray
    view_index: np.ndarray
    view_count: np.ndarray
    icp_rmse_mm: float
    angle_std_deg: list[float]
    angle_error_inflation: float
    offsets_deg: list[float]
    voxels: "_Voxels"
    view_clouds: dict[int, ViewCloud]       # each view's adjustment cloud, by view number, and
    view_cloud_key: tuple                   # the platter and height they were cut at

    def overlap_warning(self) -> str | None:
        """A warning when the views pin their table angles too loosely to check them (median
        angle std above LOOSE_ANGLE_STD_DEG: views too far apart for the part's shape), else
        None."""
        median = float(np.median(self.angle_std_deg)) if self.angle_std_deg else 0.0
        if median <= LOOSE_ANGLE_STD_DEG:
            return None
        return (f"the views pin their table angles only to ±{median:.2f}° (1σ, median; "
                f"{LOOSE_ANGLE_STD_DEG:g}° at most is usual): they overlap too little to check "
                "the table, and a view may be put at a wrong angle and its surfaces doubled; "
                "take more views in the first sweep ([scan] views: 24 or more)")

    def to_json(self) -> dict:
        return {"views": [{"view": v, "table_angle_deg": a, "camera_to_part": p.tolist(),
                           "correction_deg": c, "correction_mm": m, "angle_std_deg": s,
                           "offset_deg": o}
                          for v, a, p, c, m, s, o in zip(self.views, self.angles_deg, self.poses,
                                                         self.corrections_deg, self.corrections_mm,
                                                         self.angle_std_deg, self.offsets_deg)],
                "icp_rmse_mm": self.icp_rmse_mm, "angle_error_inflation": self.angle_error_inflation,
                "points": int(len(self.points))}


def register_views(records: list[ViewRecord], calibration: TurntableCalibration,
                   settings: RegistrationConfig = RegistrationConfig(),
                   platter_radius_mm: float = 100.0,
                   clean: list[np.ndarray] | None = None,
                   earlier: Registration | None = None) -> Registration:
    """Register the views (see the module docstring). ``clean``: each record's
    :func:`~acquisition.clouds.clean_points`, if already at hand (camera frame, mm).
    ``earlier``: the registration of some of these views (a scan before its re-scan): those keep
    their poses and merged points; only the new views' angles are checked, against their
    neighbours, with the earlier measured error inflation, and their points merged in."""
    c2t = calibration.matrix()
    axis = np.asarray(calibration.axis_direction_camera)
    origin = np.asarray(calibration.axis_point_camera)
    platter = (axis, float(axis @ origin))                 # the platter top in the camera frame
    clean = clean if clean is not None else [clean_points(r.view) for r in records]
    # the earlier views' adjustment clouds (their normals, their KD-trees) are theirs still: only
    # the new views' are made (24 made anew for each view of a sweep took 0.15 s of its 0.4 s)
    key = (tuple(axis), platter[1], settings.min_height_mm)
    made = earlier.view_clouds if earlier and earlier.view_cloud_key == key else {}
    clouds = [made[r.index] if r.index in made else
              view_cloud(c, platter, settings.min_height_mm, seed=r.index)
              for c, r in zip(clean, records)]
    angles = [r.commanded_deg for r in records]
    scale = calibration.angle_scale
    before = dict(zip(earlier.views, earlier.offsets_deg)) if earlier else {}
    held = np.array([before.get(r.index, np.nan) for r in records]) if before else None
    if len(records) > 1:
        fit = adjust_turntable(clouds, angles, axis, origin, scale=abs(scale), per_view=True,
                               distance_mm=settings.icp_distance_mm / 2, offset_prior_deg=30.0,
                               held=held)
        offsets, offsets_std, rms = fit.offsets_deg, fit.offsets_std_deg, fit.rms_mm
    else:            # one view: no pair to check its angle against; the table's angle is kept
        offsets, offsets_std, rms = np.zeros(1), np.zeros(1), 0.0
    # the spread of the views' angle estimates, measured over a whole sweep at the station's
    # calibration, is a floor: one from the first few views of a scan is no measure (two views
    # of a station calibrated at ×7.7 gave ×1.3; kept for the views after, it let one-sided
    # estimates 0.3-0.6° off, at 10-20 of their σ, turn four of 24 views off their true angles)
    measured = (earlier.angle_error_inflation if earlier
                else angle_error_inflation(offsets, offsets_std))
    inflation = max(measured, calibration.error_inflation)
    angle_std = inflation * offsets_std
    if earlier:      # a new view's angle is known no better than the earlier views' were
        kept = dict(zip(earlier.views, earlier.angle_std_deg))
        typical = float(np.median(earlier.angle_std_deg))
        angle_std = np.array([kept.get(r.index, max(s, typical)) for r, s in zip(records, angle_std)])
    significant = np.abs(offsets) > np.maximum(correction_threshold(len(records)) * angle_std,
                                               settings.min_correction_deg)
    offsets = np.where(significant, offsets, 0.0)
    if held is not None:
        offsets = np.where(np.isnan(held), offsets, held)
    sign = 1.0 if scale > 0 else -1.0
    poses = [rz(-(scale * a + sign * o)) @ c2t for a, o in zip(angles, offsets)]
    corrections = [p @ np.linalg.inv(rz(-scale * a) @ c2t) for p, a in zip(poses, angles)]
    new = [k for k, r in enumerate(records) if r.index not in before]
    voxels = _Voxels.empty() if earlier is None else earlier.voxels
    voxels = voxels.add([records[k] for k in new], [clean[k] for k in new], [poses[k] for k in new],
                        settings.voxel_mm, platter_radius_mm)
    points, normals, view_index, view_count = voxels.cloud(settings.voxel_mm)
    return Registration(
        views=[r.index for r in records], angles_deg=angles, poses=poses,
        corrections_deg=[float(np.degrees(np.linalg.norm(Rotation.from_matrix(c[:3, :3]).as_rotvec())))
                         for c in corrections],
        corrections_mm=[float(np.linalg.norm(c[:3, 3])) for c in corrections],
        points=points, normals=normals, view_index=view_index, view_count=view_count,
        icp_rmse_mm=rms,
        angle_std_deg=angle_std.tolist(), angle_error_inflation=inflation,
        offsets_deg=offsets.tolist(), voxels=voxels,
        view_clouds={r.index: c for r, c in zip(records, clouds)}, view_cloud_key=key)


@dataclass
class _Voxels:
    """The merged cloud as voxel accumulators (part frame, mm): integer keys, point sums and
    counts, per voxel the view that saw it first and that view's camera centre, and how many
    views put points in it."""

    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray
    owner: np.ndarray
    eye: np.ndarray
    seen: np.ndarray

    @classmethod
    def empty(cls) -> "_Voxels":
        return cls(np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64),
                   np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(0, np.int64))

    def add(self, records, clean, poses, voxel_mm: float, platter_radius_mm: float) -> "_Voxels":
        """These views' points (part and platter top) added; a new accumulator."""
        chunks, owners, eyes = [self.sums], [self.owner], [self.eye]
        counts, seen, keys = [self.counts], [self.seen], [self.keys]
        for record, camera_points, pose in zip(records, clean, poses):
            pts = transform(pose, camera_points)
            radius = np.linalg.norm(pts[:, :2], axis=1)
            keep = (pts[:, 2] > -2.0) & (radius < platter_radius_mm)
            chunks.append(pts[keep])
            keys.append(np.floor(chunks[-1] / voxel_mm).astype(np.int64))
            counts.append(np.ones(keep.sum(), np.int64))
            first = np.zeros(keep.sum(), np.int64)        # one per voxel this view reaches
            first[np.unique(_voxel_ids(keys[-1]), return_index=True)[1]] = 1
            seen.append(first)
            owners.append(np.full(keep.sum(), record.index, np.int32))
            eyes.append(np.repeat(pose[:3, 3][None], keep.sum(), axis=0))
        keys = np.vstack(keys)
        sums, count, owner, eye = (np.vstack(chunks), np.concatenate(counts),
                                   np.concatenate(owners), np.vstack(eyes))
        _, first, inverse = np.unique(_voxel_ids(keys), return_index=True, return_inverse=True)
        unique = keys[first]
        total = np.column_stack([np.bincount(inverse, weights=sums[:, c], minlength=len(unique))
                                 for c in range(3)])        # (np.add.at: 10 × the time)
        return _Voxels(unique, total, np.bincount(inverse, weights=count, minlength=len(unique)).astype(np.int64),
                       owner[first], eye[first],
                       np.bincount(inverse, weights=np.concatenate(seen),
                                   minlength=len(unique)).astype(np.int64))

    def cloud(self, voxel_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points (voxel means), normals oriented towards the cameras, view index, and how many
        views each point averages. A voxel that
        only one point fell into is dropped: surfaces collect several points from several views,
        stray points (a flying pixel that survived cleaning) stay alone."""
        supported = self.counts >= 2
        merged = self.sums[supported] / self.counts[supported, None]
        normals = np.asarray(to_o3d(merged, normal_radius_mm=3 * voxel_mm).normals)
        flip = np.einsum("ij,ij->i", normals, self.eye[supported] - merged) < 0
        normals[flip] *= -1
        return merged, normals, self.owner[supported], self.seen[supported]


def _voxel_ids(keys: np.ndarray) -> np.ndarray:
    """One integer per row of integer voxel keys (n, 3), in the rows' lexicographic order (their
    index in the keys' bounding box): what ``np.unique(keys, axis=0)`` sorts, without sorting the
    rows as byte strings (0.8 of the 1.6 s a 24-view merge took)."""
    if len(keys) == 0:
        return np.zeros(0, np.int64)
    low = keys.min(axis=0)
    return np.ravel_multi_index((keys - low).T, keys.max(axis=0) - low + 1)


def write_merged_ply(path, points: np.ndarray, normals: np.ndarray, view_index: np.ndarray,
                     labels: np.ndarray | None = None, view_count: np.ndarray | None = None) -> None:
    """Binary PLY with positions, normals, ``label`` (−1 unassigned), ``view`` and
    ``views_seen`` per point."""
    write_cloud_ply(path, points, normals,
                    np.full(len(points), -1) if labels is None else labels, view_index, view_count)
