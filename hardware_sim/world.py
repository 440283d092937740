"""The simulated bench's geometry: platter, part placement, camera mount (with the misalignment the
software is not told), and the scene a camera sees at a given physical table angle.

Frames: the turntable frame has its origin on the rotation axis at the platter's
top surface, z up; the part frame is the turntable frame at table angle 0; the camera frame is
OpenCV's (x right, y down, z forward) at the rectified reference (left) camera. A point fixed to
the platter with part-frame coordinates X is at ``R_z(θ) X`` in the turntable frame at angle θ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .parts import Part
from .settings import WorldSettings

__all__ = ["World", "rz"]


def rz(angle_deg: float) -> np.ndarray:
    """4×4 rotation about +z by ``angle_deg`` degrees (counter-clockwise seen from above)."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


@dataclass
class World:
    """The bench: which part stands where, and where the camera looks from. ``seed`` draws what
    the settings leave open (misalignment, placement)."""

    part: Part
    settings: WorldSettings = field(default_factory=WorldSettings)
    seed: int = 0

    def __post_init__(self):
        s, rng = self.settings, np.random.default_rng(self.seed)
        tilt = rng.uniform(1.0, 3.0) * rng.choice([-1, 1]) if s.tilt_error_deg is None else s.tilt_error_deg
        roll = rng.uniform(0.5, 2.0) * rng.choice([-1, 1]) if s.roll_error_deg is None else s.roll_error_deg
        offset = rng.uniform(-4, 4, 3) if s.offset_error_mm is None else np.asarray(s.offset_error_mm, float)
        xy = rng.uniform(-6, 6, 2) if s.part_offset_mm is None else np.asarray(s.part_offset_mm, float)
        yaw = rng.uniform(0, 360) if s.part_yaw_deg is None else s.part_yaw_deg
        self.camera_to_table = _camera_pose(s, tilt, roll, offset)
        # The part's own z = 0 stands on the platter; centred on its footprint, then moved by xy.
        footprint = 0.5 * (self.part.vertices[:, :2].min(0) + self.part.vertices[:, :2].max(0))
        centre = np.eye(4)
        centre[:2, 3] = -footprint
        place = rz(yaw)
        place[:2, 3] = xy
        self.part_to_platter = place @ centre
        self.misalignment = {"tilt_deg": float(tilt), "roll_deg": float(roll),
                             "offset_mm": [float(v) for v in offset]}
        self._platter = _disc(s.platter_radius_mm, s.platter_thickness_mm)

    def camera_to_part(self, table_angle_deg: float) -> np.ndarray:
        """4×4 camera → part frame at physical table angle θ: ``R_z(−θ) · camera_to_table``."""
        return rz(-table_angle_deg) @ self.camera_to_table

    def scene_in_camera(self, table_angle_deg: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """(vertices in the camera frame, triangles) of the part and the platter at angle θ."""
        to_camera = np.linalg.inv(self.camera_to_table)
        part = to_camera @ rz(table_angle_deg) @ self.part_to_platter
        platter = to_camera @ rz(table_angle_deg)
        return [(_apply(part, self.part.vertices), self.part.triangles),
                (_apply(platter, self._platter[0]), self._platter[1])]


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def _camera_pose(s: WorldSettings, tilt: float, roll: float, offset: np.ndarray) -> np.ndarray:
    """Camera → turntable frame: the camera on the −y side looking at the axis, then misaligned."""
    centre = np.array([0.0, -s.camera_distance_mm, s.camera_height_mm])
    target = np.array([0.0, 0.0, s.look_at_height_mm])
    forward = (target - centre) / np.linalg.norm(target - centre)
    up = np.array([0.0, 0.0, 1.0])
    down = -(up - (up @ forward) * forward)
    down /= np.linalg.norm(down)
    right = np.cross(down, forward)
    rot = np.column_stack([right, down, forward])
    error = Rotation.from_rotvec(np.radians(tilt) * right + np.radians(roll) * forward).as_matrix()
    pose = np.eye(4)
    pose[:3, :3] = error @ rot
    pose[:3, 3] = centre + offset
    return pose


def _disc(radius: float, thickness: float, segments: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A platter: a closed disc with its top at z = 0."""
    import manifold3d as m3

    mesh = m3.Manifold.cylinder(thickness, radius, radius, segments).translate([0, 0, -thickness]).to_mesh()
    return (np.asarray(mesh.vert_properties, float)[:, :3], np.asarray(mesh.tri_verts, np.int32))
