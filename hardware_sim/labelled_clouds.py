"""Ground-truth surface labels for clouds of a library part, and labelled test clouds.

:func:`truth_labels` labels any cloud in the part's mesh frame (a merged scan moved by
``part_to_platter⁻¹``, or a simulated one) with the index of the designed surface each point was
measured on: the point's closest mesh triangle decides, each triangle being mapped once to the
truth surface it lies on. Points far from the mesh (outliers, the platter) get −1.

:func:`labelled_cloud` renders a few depth views of a part with the camera's physics (noise,
quantisation, holes, grazing losses, flying pixels) at true poses, so that segmentation can be
measured without registration in the way. Millimetres, mesh frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .depth_camera import DepthPhysics, _intrinsics, oak_d_calibration, render_depth
from .parts import Part, load_part
from .settings import WorldSettings
from .truth import truth_primitive
from .world import World

__all__ = ["LabelledCloud", "truth_labels", "labelled_cloud", "labelled_model"]


@dataclass
class LabelledCloud:
    """Points (n, 3, mesh frame, mm), their truth surface index (−1: not on the part), the
    part, the index of the view each point came from (−1: an added outlier), and the indices'
    surface ids (``part.surfaces[k]["id"]``)."""

    points: np.ndarray
    labels: np.ndarray
    part: Part
    views: np.ndarray

    @property
    def surface_ids(self) -> list[str]:
        return [s["id"] for s in self.part.surfaces]


def _triangle_surfaces(part: Part, tolerance_mm: float = 0.05, max_angle_deg: float = 5.0):
    """Index of the truth surface each triangle lies on (−1: none)."""
    tri = part.vertices[part.triangles]
    centroid = tri.mean(axis=1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    best = np.full(len(tri), -1)
    best_d = np.full(len(tri), np.inf)
    cos_max = np.cos(np.radians(max_angle_deg))
    for k, surface in enumerate(part.surfaces):
        prim = truth_primitive(surface)
        theta = prim.to_vector()
        dist = np.abs(prim.distance(theta, centroid))
        # the surface normal at the centroid, by central differences of the distance
        h = 1e-4
        grad = np.column_stack([(prim.distance(theta, centroid + h * e)
                                 - prim.distance(theta, centroid - h * e)) / (2 * h) for e in np.eye(3)])
        grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        agree = np.abs(np.einsum("ij,ij->i", grad, normal)) >= cos_max
        take = (dist < tolerance_mm) & agree & (dist < best_d)
        best[take], best_d[take] = k, dist[take]
    return best


def truth_labels(points: np.ndarray, part: Part, max_distance_mm: float = 1.5) -> np.ndarray:
    """Truth surface index of each point (mesh frame), −1 where it is not on a designed surface
    or farther than ``max_distance_mm`` from the mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(part.vertices.astype(np.float32)),
                        o3d.core.Tensor(part.triangles.astype(np.uint32)))
    query = o3d.core.Tensor(np.asarray(points, np.float32))
    closest = scene.compute_closest_points(query)
    tri = closest["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(closest["points"].numpy() - points, axis=1)
    labels = _triangle_surfaces(part)[tri]
    labels[dist > max_distance_mm] = -1
    return labels


def labelled_cloud(part: str | Part, angles_deg=(0, 60, 120, 180, 240, 300), seed: int = 0,
                   physics: DepthPhysics | None = None, outlier_fraction: float = 0.0,
                   platter_clearance_mm: float = 0.5, frames: int = 4) -> LabelledCloud:
    """A cloud of ``part`` from depth views at the given table angles (true poses), in the mesh
    frame, with truth labels; each view averages ``frames`` depth frames where all are valid, as
    the station's capture does. Platter points (within ``platter_clearance_mm`` of it) are left
    out, as the station crops them; ``outlier_fraction`` adds uniform outliers in the part's box
    (label −1)."""
    part = load_part(part) if isinstance(part, str) else part
    physics = physics or DepthPhysics()
    world = World(part, WorldSettings(), seed=seed)
    k = _intrinsics(physics, oak_d_calibration(physics))
    rng = np.random.default_rng(seed)
    to_mesh = np.linalg.inv(world.part_to_platter)
    chunks, views = [], []
    for view, angle in enumerate(angles_deg):
        stack = np.stack([render_depth(world, angle, physics, k, rng) for _ in range(frames)])
        depth = np.where((stack > 0).all(axis=0), stack.mean(axis=0), 0.0)
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        cam = np.column_stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])
        pose = to_mesh @ world.camera_to_part(angle)
        pts = cam @ pose[:3, :3].T + pose[:3, 3]
        chunks.append(pts[pts[:, 2] > platter_clearance_mm])
        views.append(np.full(len(chunks[-1]), view))
    points, views = np.vstack(chunks), np.concatenate(views)
    lo, hi = part.vertices.min(axis=0), part.vertices.max(axis=0)
    inside = np.all((points > lo - 5) & (points < hi + 5), axis=1)
    points, views = points[inside], views[inside]
    labels = truth_labels(points, part)
    if outlier_fraction > 0:
        n_out = int(outlier_fraction * len(points))
        points = np.vstack([points, rng.uniform(lo, hi, (n_out, 3))])
        labels, views = np.r_[labels, np.full(n_out, -1)], np.r_[views, np.full(n_out, -1)]
    return LabelledCloud(points, labels, part, views)


def labelled_model(cloud: LabelledCloud, systematic=None, min_points: int = 300):
    """The cloud fitted as ``fit --labels`` would fit it, each surface of ``min_points`` or
    more with its true type and its points' views, solved (no relation yet): a
    :class:`fitting.Model` with ``systematic`` errors (None: statistical only)."""
    from fitting import Model

    model = Model(systematic=systematic)
    for k, s in enumerate(cloud.part.surfaces):
        mask = cloud.labels == k
        if mask.sum() >= min_points:
            model.add_surface(s["id"], s["type"], cloud.points[mask], views=cloud.views[mask])
    model.solve()
    return model

