"""Measuring a scan on the simulator against its ground truth (sim_truth.json): view poses after
the one rigid alignment the frame choice leaves free, and the merged cloud's distance to the true
mesh. Reads only JSON and arrays (never the pipeline's code)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .parts import Part
from .world import rz

__all__ = ["pose_errors", "cloud_to_mesh"]


def _true_pose(truth: dict, angle_deg: float) -> np.ndarray:
    return rz(-angle_deg) @ np.asarray(truth["camera_to_part_at_zero"], float)


def pose_errors(registration: dict, truth: dict) -> dict:
    """Per-view rotation (deg) and translation (mm, at the part's centre) errors of the estimated
    camera → part poses, after the best common rigid transform (the part frame's x axis and the
    zero angle are conventions; only the views' poses relative to each other are measured)."""
    true_angle = {v["view"]: v["table_angle_deg"] for v in truth["views"]}
    est, ref = [], []
    for v in registration["views"]:
        if v["view"] in true_angle:
            est.append(np.asarray(v["camera_to_part"], float))
            ref.append(_true_pose(truth, true_angle[v["view"]]))
    # G maps the estimated part frame onto the true one: G·est_i ≈ ref_i
    rel = [r @ np.linalg.inv(e) for e, r in zip(est, ref)]
    g = np.eye(4)
    g[:3, :3] = Rotation.from_matrix(np.stack([m[:3, :3] for m in rel])).mean().as_matrix()
    g[:3, 3] = np.mean([m[:3, 3] for m in rel], axis=0)
    rot, trans = [], []
    centre = np.zeros(3) + [0, 0, 15.0]            # a point in the middle of the part
    for e, r in zip(est, ref):
        err = np.linalg.inv(r) @ g @ e             # camera frame error
        rot.append(np.degrees(np.linalg.norm(Rotation.from_matrix(err[:3, :3]).as_rotvec())))
        cam_centre = np.linalg.inv(r) @ np.r_[centre, 1.0]
        trans.append(float(np.linalg.norm(err[:3, :3] @ cam_centre[:3] + err[:3, 3] - cam_centre[:3])))
    return {"rotation_deg": np.array(rot), "translation_mm": np.array(trans), "alignment": g}


def cloud_to_mesh(points_part: np.ndarray, part: Part, part_to_platter: np.ndarray,
                  platter_radius_mm: float = 90.0) -> np.ndarray:
    """Unsigned distance (mm) of part-frame points to the true part mesh, for points above the
    platter (z > 1 mm) — the platter is not part of the mesh."""
    verts = part.vertices @ part_to_platter[:3, :3].T + part_to_platter[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                        o3d.core.Tensor(part.triangles.astype(np.uint32)))
    above = points_part[points_part[:, 2] > 1.0]
    return scene.compute_distance(o3d.core.Tensor(above.astype(np.float32))).numpy()
