"""``scan2model scan --view``: the growing scan in a Rerun viewer, live: each view's points and
camera as it is captured (timeline ``view``), and after each round the merged cloud coloured by
surface and the fitted surfaces as meshes over the cells their points support. An optional
extra (``pip install 'scan2model[view]'``, the ``rerun-sdk`` package). Part frame, millimetres.

The target is ``spawn`` (start the Rerun viewer on this machine), ``serve`` (a gRPC server a
viewer elsewhere connects to: ``rerun --connect``) or a ``.rrd`` file (open it later with
``rerun FILE``).
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError

__all__ = ["LiveView", "open_live_view"]

_PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                     [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60],
                     [250, 190, 212], [0, 128, 128], [220, 190, 255], [170, 110, 40],
                     [128, 0, 0], [170, 255, 195], [128, 128, 0]], np.uint8)
_UNASSIGNED = np.array([150, 150, 150], np.uint8)


def surface_colours(labels: np.ndarray) -> np.ndarray:
    """An RGB colour per point: its surface's (cycling a 16-colour palette), grey unassigned."""
    return np.where((labels >= 0)[:, None], _PALETTE[np.maximum(labels, 0) % len(_PALETTE)],
                    _UNASSIGNED)


class LiveView:
    """Logs the scan to a Rerun recording stream (see the module docstring)."""

    def __init__(self, target: str, name: str):
        try:
            import rerun as rr
        except ImportError as exc:
            raise ConfigError("--view needs the Rerun SDK: pip install 'scan2model[view]' "
                              "(or run without --view)") from exc
        self.rr = rr
        self.stream = rr.RecordingStream("scan2model", recording_id=name)
        if target == "spawn":
            self.stream.spawn()
        elif target == "serve":
            self.stream.serve_grpc()
        elif target.endswith(".rrd"):
            self.stream.save(target)
        else:
            raise ConfigError(f"--view {target!r}: give 'spawn', 'serve' or a file ending in .rrd")
        self.stream.log("part", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def view(self, index: int, angle_deg: float, points_part: np.ndarray, camera_to_part: np.ndarray) -> None:
        """One captured view: its points and its camera, in the part frame."""
        rr = self.rr
        self.stream.set_time("view", sequence=index)
        self.stream.log(f"part/views/{index}", rr.Points3D(points_part, radii=0.3))
        self.stream.log("part/camera", rr.Transform3D(translation=camera_to_part[:3, 3],
                                                       mat3x3=camera_to_part[:3, :3]))
        self.stream.log("log", rr.TextLog(f"view {index} at {angle_deg:.3f}°"))

    def model(self, views: int, points: np.ndarray, labels: np.ndarray, model: dict) -> None:
        """The model after a round: the part's merged points coloured by surface and each fitted
        surface as a mesh over its points' cells."""
        rr = self.rr
        self.stream.set_time("view", sequence=views)
        self.stream.log("part/views", rr.Clear(recursive=True))
        self.stream.log("part/cloud", rr.Points3D(points, colors=surface_colours(labels), radii=0.3))
        self.stream.log("part/surfaces", rr.Clear(recursive=True))
        for k, surface in enumerate(model["surfaces"]):
            members = points[labels == k]
            if len(members) < 3:
                continue
            from .exports import chart_for, surface_mesh

            vertices, faces = surface_mesh(chart_for(surface["id"], surface, members), members)
            self.stream.log(f"part/surfaces/{surface['id']}",
                            rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces,
                                      albedo_factor=[*_PALETTE[k % len(_PALETTE)], 160]))
        self.stream.log("log", rr.TextLog(f"model: {len(model['surfaces'])} surfaces, "
                                          f"{len(model['constraints'])} relations, {views} views"))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def open_live_view(target: str | None, name: str) -> LiveView | None:
    """A :class:`LiveView` for ``target``, or None without one."""
    return LiveView(target, name) if target else None
