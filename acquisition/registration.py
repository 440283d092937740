"""Registration: every view's camera → part pose, and the merged cloud in the part frame.

1. Start from the turntable model: ``camera_to_part(θ) = R_z(−s·θ) · camera_to_table`` (the
   calibrated axis, angle scale s, the commanded angle).
2. Refine: point-to-plane ICP (open3d) between each view and its next ``neighbours`` views, the loop
   closed across 360°, then a pose graph over all views (open3d global optimisation) whose
   odometry edges are the turntable model; the mean correction is removed (the part frame stays
   the turntable frame at angle 0).
3. Merge: points from all views in the part frame, voxel-merged (each voxel keeps the view that
   saw it first), normals estimated and oriented towards the cameras.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .calibration import TurntableCalibration
from .clouds import back_project, rz, to_o3d, transform
from .config import RegistrationConfig
from .session import ViewRecord, atomic_write

__all__ = ["Registration", "register_views", "write_merged_ply"]


@dataclass
class Registration:
    """Per view: final camera → part pose, correction from the turntable model (deg, mm); the
    merged cloud (points, normals, view index) and the mean ICP residual (mm)."""

    views: list[int]
    angles_deg: list[float]
    poses: list[np.ndarray]
    corrections_deg: list[float]
    corrections_mm: list[float]
    points: np.ndarray
    normals: np.ndarray
    view_index: np.ndarray
    icp_rmse_mm: float

    def to_json(self) -> dict:
        return {"views": [{"view": v, "table_angle_deg": a, "camera_to_part": p.tolist(),
                           "correction_deg": c, "correction_mm": m}
                          for v, a, p, c, m in zip(self.views, self.angles_deg, self.poses,
                                                   self.corrections_deg, self.corrections_mm)],
                "icp_rmse_mm": self.icp_rmse_mm, "points": int(len(self.points))}


def _model_pose(calibration: TurntableCalibration, angle_deg: float) -> np.ndarray:
    return rz(-calibration.angle_scale * angle_deg) @ calibration.matrix()


def register_views(records: list[ViewRecord], calibration: TurntableCalibration,
                   settings: RegistrationConfig = RegistrationConfig(),
                   platter_radius_mm: float = 100.0) -> Registration:
    """Register the views (see the module docstring)."""
    reg = o3d.pipelines.registration
    initial = [_model_pose(calibration, r.commanded_deg) for r in records]
    raw = [transform(p, back_project(r.view)) for p, r in zip(initial, records)]
    eyes = [p[:3, 3] for p in initial]
    part_clouds = []
    for pts, eye in zip(raw, eyes):
        radius = np.linalg.norm(pts[:, :2], axis=1)
        part = pts[(pts[:, 2] > settings.min_height_mm) & (radius < platter_radius_mm)]
        part_clouds.append(to_o3d(part, voxel_mm=1.0, viewpoint=eye))
    n = len(records)
    graph = reg.PoseGraph()
    for _ in range(n):
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    rmses = []
    strong = np.eye(6) * 1e6                       # the turntable model between neighbours
    for i in range(n):
        for k in range(1, min(settings.neighbours, n - 1) + 1):
            j = (i + k) % n
            result = reg.registration_icp(part_clouds[j], part_clouds[i], settings.icp_distance_mm,
                                          np.eye(4), reg.TransformationEstimationPointToPlane(),
                                          reg.ICPConvergenceCriteria(max_iteration=50))
            if result.fitness < 0.2:
                continue
            info = reg.get_information_matrix_from_point_clouds(
                part_clouds[j], part_clouds[i], settings.icp_distance_mm, result.transformation)
            graph.edges.append(reg.PoseGraphEdge(j, i, result.transformation, info, uncertain=k > 1))
            rmses.append(result.inlier_rmse)
        if i + 1 < n:
            graph.edges.append(reg.PoseGraphEdge(i + 1, i, np.eye(4), strong, uncertain=False))
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(),
                            reg.GlobalOptimizationOption(max_correspondence_distance=settings.icp_distance_mm,
                                                         edge_prune_threshold=0.25, reference_node=0))
    corrections = [np.asarray(node.pose) for node in graph.nodes]
    mean = _mean_pose(corrections)
    corrections = [np.linalg.inv(mean) @ c for c in corrections]
    poses = [c @ p for c, p in zip(corrections, initial)]
    points, normals, view_index = _merge(records, poses, settings, platter_radius_mm)
    return Registration(
        views=[r.index for r in records], angles_deg=[r.commanded_deg for r in records],
        poses=poses,
        corrections_deg=[float(np.degrees(np.linalg.norm(Rotation.from_matrix(c[:3, :3]).as_rotvec())))
                         for c in corrections],
        corrections_mm=[float(np.linalg.norm(c[:3, 3])) for c in corrections],
        points=points, normals=normals, view_index=view_index,
        icp_rmse_mm=float(np.mean(rmses)) if rmses else float("nan"))


def _mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    rot = Rotation.from_matrix(np.stack([p[:3, :3] for p in poses])).mean().as_matrix()
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = np.mean([p[:3, 3] for p in poses], axis=0)
    return out


def _merge(records, poses, settings, platter_radius_mm):
    """All views' points in the part frame (part and platter top), voxel-merged."""
    chunks, owners, eyes = [], [], []
    for record, pose in zip(records, poses):
        pts = transform(pose, back_project(record.view))
        radius = np.linalg.norm(pts[:, :2], axis=1)
        keep = (pts[:, 2] > -2.0) & (radius < platter_radius_mm)
        chunks.append(pts[keep])
        owners.append(np.full(keep.sum(), record.index, np.int32))
        eyes.append(np.repeat(pose[:3, 3][None], keep.sum(), axis=0))
    points, owner, eye = np.vstack(chunks), np.concatenate(owners), np.vstack(eyes)
    keys = np.floor(points / settings.voxel_mm).astype(np.int64)
    _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True,
                                          return_counts=True)
    inverse = inverse.ravel()
    merged = np.zeros((len(first), 3))
    np.add.at(merged, inverse, points)
    merged /= counts[:, None]
    cloud = to_o3d(merged, normal_radius_mm=3 * settings.voxel_mm)
    normals = np.asarray(cloud.normals)
    towards = eye[first] - merged
    flip = np.einsum("ij,ij->i", normals, towards) < 0
    normals[flip] *= -1
    return merged, normals, owner[first]


def write_merged_ply(path, points: np.ndarray, normals: np.ndarray, view_index: np.ndarray,
                     labels: np.ndarray | None = None) -> None:
    """Binary PLY with positions, normals, ``label`` (−1 unassigned) and ``view`` per point."""
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    cloud.point.normals = o3d.core.Tensor(normals.astype(np.float32))
    lab = np.full(len(points), -1, np.int32) if labels is None else labels.astype(np.int32)
    cloud.point.label = o3d.core.Tensor(lab[:, None])
    cloud.point.view = o3d.core.Tensor(view_index.astype(np.int32)[:, None])
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp) / "merged.ply"
        o3d.t.io.write_point_cloud(str(tmp_path), cloud)
        atomic_write(Path(path), tmp_path.read_bytes())
