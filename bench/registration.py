"""Registration accuracy on the simulator: per-view rotation and translation error of the
camera → part poses against the sim's ground truth (after the one common rigid alignment the
frame convention leaves free), time per view, and the same for two baselines: ICP and an open3d
pose graph started from the calibrated turntable model, and ICP alone chained from identity;
plus the calibration's axis error and the merged cloud's distance to the true mesh.

    python bench/registration.py [--part l_bracket] [--views 24]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("DEPTHAI_LEVEL", "error")

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from acquisition.calibration import calibrate  # noqa: E402
from acquisition.clouds import back_project, to_o3d  # noqa: E402
from acquisition.config import load_config  # noqa: E402
from acquisition.registration import register_views  # noqa: E402
from acquisition.scan import capture  # noqa: E402
from acquisition.session import ScanSession  # noqa: E402
from hardware_sim.evaluate import calibration_errors, cloud_to_mesh, pose_errors  # noqa: E402
from hardware_sim.parts import load_part  # noqa: E402


def _icp_chain(records) -> dict:
    """Baseline: ICP between consecutive views, chained from identity (no turntable model)."""
    reg = o3d.pipelines.registration
    clouds = [to_o3d(back_project(r.view), voxel_mm=1.0, viewpoint=np.zeros(3)) for r in records]
    pose, views = np.eye(4), []
    for i, record in enumerate(records):
        if i:
            result = reg.registration_icp(clouds[i], clouds[i - 1], 5.0, np.eye(4),
                                          reg.TransformationEstimationPointToPlane())
            pose = pose @ result.transformation
        views.append({"view": record.index, "camera_to_part": pose.tolist()})
    return {"views": views}


def _icp_pose_graph(records, calibration, settings) -> dict:
    """The textbook recipe, as a second baseline: start from the calibrated turntable model,
    point-to-plane ICP (open3d) between each view and its next two, the loop closed at 360°,
    open3d multiway registration (pose graph, Levenberg-Marquardt), mean correction removed."""
    from scipy.spatial.transform import Rotation

    from acquisition.clouds import clean_points, rz, transform

    reg = o3d.pipelines.registration
    initial = [rz(-calibration.angle_scale * r.commanded_deg) @ calibration.matrix() for r in records]
    clouds = []
    for pose, record in zip(initial, records):
        pts = transform(pose, clean_points(record.view))
        pts = pts[(pts[:, 2] > settings.min_height_mm) & (np.linalg.norm(pts[:, :2], axis=1) < 100)]
        clouds.append(to_o3d(pts, voxel_mm=1.0, viewpoint=pose[:3, 3]))
    n = len(records)
    graph = reg.PoseGraph()
    for _ in range(n):
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    for i in range(n):
        for k in (1, 2):
            j = (i + k) % n
            result = reg.registration_icp(clouds[j], clouds[i], settings.icp_distance_mm, np.eye(4),
                                          reg.TransformationEstimationPointToPlane())
            info = reg.get_information_matrix_from_point_clouds(
                clouds[j], clouds[i], settings.icp_distance_mm, result.transformation)
            graph.edges.append(reg.PoseGraphEdge(j, i, result.transformation, info,
                                                 uncertain=not (k == 1 and i + 1 < n)))
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(),
                            reg.GlobalOptimizationOption(
                                max_correspondence_distance=settings.icp_distance_mm,
                                edge_prune_threshold=0.25, reference_node=0))
    corrections = [np.asarray(node.pose) for node in graph.nodes]
    mean = np.eye(4)
    mean[:3, :3] = Rotation.from_matrix(np.stack([c[:3, :3] for c in corrections])).mean().as_matrix()
    mean[:3, 3] = np.mean([c[:3, 3] for c in corrections], axis=0)
    return {"views": [{"view": r.index, "camera_to_part": (np.linalg.inv(mean) @ c @ p).tolist()}
                      for r, c, p in zip(records, corrections, initial)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", default="l_bracket")
    parser.add_argument("--config", default=None)
    args = parser.parse_args()
    config = load_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        session = ScanSession.create(f"{tmp}/s", {"source": config.source}, config.scan.angles(),
                                     {}, None)
        start = time.perf_counter()
        capture(session, config, args.part, progress=True)
        t_capture = time.perf_counter() - start
        records = [session.load_view(i) for i in session.views_done()]
        truth = session.read_json("sim_truth.json")
        start = time.perf_counter()
        cal = calibrate(records)
        t_cal = time.perf_counter() - start
        start = time.perf_counter()
        result = register_views(records, cal, config.registration)
        t_reg = time.perf_counter() - start
        ours = pose_errors(result.to_json(), truth)
        start = time.perf_counter()
        base = pose_errors(_icp_chain(records), truth)
        t_base = time.perf_counter() - start
        start = time.perf_counter()
        graph = pose_errors(_icp_pose_graph(records, cal, config.registration), truth)
        t_graph = time.perf_counter() - start
    axis = calibration_errors(cal.__dict__, truth)
    n = len(records)
    print(f"part {args.part}, {n} views, capture {t_capture / n:.2f} s/view")
    print(f"calibration: axis error {axis['direction_deg']:.3f}° (target 0.1°; "
          f"{axis['direction_sigmas']:.1f} σ), position error {axis['position_mm']:.3f} mm "
          f"(target 0.2 mm; {axis['position_sigmas']:.1f} σ), angle scale {cal.angle_scale:.4f} "
          f"(true 1), {t_cal:.1f} s")
    for name, e, t in (("turntable bundle adjustment", ours, t_reg),
                       ("ICP + open3d pose graph from it", graph, t_graph),
                       ("baseline: ICP alone from identity", base, t_base)):
        print(f"{name:<36} rotation max {e['rotation_deg'].max():.3f}° mean "
              f"{e['rotation_deg'].mean():.3f}° | translation max {e['translation_mm'].max():.3f} mm "
              f"mean {e['translation_mm'].mean():.3f} mm | {t / n:.2f} s/view")
    print("targets: rotation < 0.05° and translation < 0.1 mm per view")
    g = ours["alignment"]
    points = result.points @ g[:3, :3].T + g[:3, 3]
    dist = cloud_to_mesh(points, load_part(truth["part"]), np.asarray(truth["part_to_platter"]))
    print(f"merged cloud to the true mesh: RMS {np.sqrt(np.mean(dist ** 2)):.3f} mm, "
          f"95th percentile {np.percentile(dist, 95):.3f} mm, {len(dist)} points above the platter")


if __name__ == "__main__":
    main()
