"""Depth views as point clouds: back-projection (camera frame, mm) and rigid transforms.

open3d is imported by the functions that use it (its import takes a second or more, a good
part of a command's start-up): what only reads sessions and models (a refit that keeps the
registration, a report) never loads it."""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import binary_erosion, median_filter

from .frames import View

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["back_project", "clean_points", "transform", "rz", "to_o3d", "plane_fit",
           "one_thread"]

_THREAD_LIMIT = threading.Lock()     # open3d's thread limit is the process's: one holder at once


def back_project(view: View, mask: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) camera-frame points (OpenCV: x right, y down, z forward; mm) of the valid pixels
    (those of ``mask`` if given)."""
    depth = view.depth_mm
    k = view.intrinsics
    v, u = np.nonzero(depth > 0 if mask is None else mask)
    z = depth[v, u].astype(float)
    return np.column_stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])


def clean_points(view: View, edge_px: int = 2, jump_mm: float = 2.0) -> np.ndarray:
    """Back-projected points without the unreliable pixels: those within ``edge_px`` of the
    valid region's border (occlusion and grazing edges) and those more than ``jump_mm`` off the
    5×5 median (flying pixels between a foreground and its background)."""
    depth = view.depth_mm.astype(float)
    valid = depth > 0
    median = median_filter(np.where(valid, depth, 0.0), size=5)
    keep = valid & binary_erosion(valid, iterations=edge_px) & (np.abs(depth - median) < jump_mm)
    return back_project(view, keep)


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 rigid transform to (n, 3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def rz(angle_deg: float) -> np.ndarray:
    """4×4 rotation about +z by ``angle_deg`` degrees."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def to_o3d(points: np.ndarray, voxel_mm: float | None = None, normal_radius_mm: float = 3.0,
           viewpoint: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An open3d cloud, optionally voxel-downsampled, with normals oriented to ``viewpoint``."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if voxel_mm:
        cloud = cloud.voxel_down_sample(voxel_mm)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm, max_nn=30))
    if viewpoint is not None:
        cloud.orient_normals_towards_camera_location(viewpoint)
    return cloud


@contextmanager
def one_thread():
    """open3d on one thread inside the block, for the calls whose result depends on how its
    threads are scheduled: RANSAC's early stop (which samples were tried before a good enough
    plane ended the search) and ICP's normal equations (summed in the order the threads finish,
    different in the 13th digit, which the next correspondences magnify). On two threads the same
    views gave three different platter planes and self-calibrations (axis std 0.056, 0.058 or
    0.063°) in one process, and through them different models; on one, the same every time."""
    import open3d as o3d

    with _THREAD_LIMIT:
        limit = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            yield
        finally:
            o3d.utility.set_max_threads(limit)


def plane_fit(points: np.ndarray, distance_mm: float = 1.0, seed: int = 0,
              rounds: int = 10) -> tuple[np.ndarray, float, np.ndarray]:
    """The dominant plane: RANSAC (open3d, seeded, on one thread), then least squares on the
    points within ``distance_mm`` of the plane so far, until those points stay the same (at most
    ``rounds``): the plane RANSAC's best sample happened to give moves its inliers by tenths of a
    millimetre, the refined one is where every sample ends (the first view's platter from six
    seeds: one plane, after 2-3 rounds).

    Returns (unit normal, offset d with n·x = d, inlier mask)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    with one_thread():
        o3d.utility.random.seed(seed)
        (a, b, c, d), _ = cloud.segment_plane(distance_mm, 3, 2000)
    scale = np.linalg.norm([a, b, c])
    normal, offset, mask = np.array([a, b, c]) / scale, -d / scale, None
    for _ in range(rounds):
        near = np.abs(points @ normal - offset) < distance_mm
        if mask is not None and np.array_equal(near, mask):
            break
        mask = near
        centroid = points[mask].mean(axis=0)
        normal = np.linalg.eigh(np.cov((points[mask] - centroid).T))[1][:, 0]
        offset = float(normal @ centroid)
    return normal, offset, mask
