"""The whole simulated bench: GRBL firmware on a pty driving the table, the depth camera looking at
the part on it, and the ground truth a scan on it is measured against (``sim_truth.json``)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from .depth_camera import SimDepthCamera
from .faults import FaultSchedule
from .firmware import GrblSimulator
from .parts import Part, load_part
from .settings import SimSettings
from .table import simulated_table
from .truth import transform_surface
from .world import World

__all__ = ["SimulatedBench"]


class SimulatedBench:
    """Firmware, world and camera of one simulated station (use as a context manager).

    ``port`` is the pty a turntable driver opens; ``camera`` the :class:`SimDepthCamera`.
    ``link``: optional stable path kept pointing at the current pty. ``firmware``: the table's
    controller made already (:func:`~hardware_sim.table.simulated_table`, perhaps started: a
    station opens the table first), taken over.
    """

    def __init__(self, settings: SimSettings = SimSettings(), part: Part | str | None = None,
                 link: str | Path | None = None, firmware: GrblSimulator | None = None):
        self.settings = settings
        if part is None or isinstance(part, str):
            part = load_part(part or settings.part)
        self.part = part
        self.world = World(part, settings.world, seed=settings.seed)
        self.firmware = firmware or simulated_table(settings, link)
        self.camera = SimDepthCamera(self.world, lambda: self.firmware.table_angle_deg,
                                     settings.camera, settings.camera_faults, seed=settings.seed,
                                     time_scale=settings.time_scale)
        self.faults = FaultSchedule(settings.faults, self.firmware, self.camera,
                                    settings.time_scale)

    @property
    def port(self) -> str:
        return str(self.firmware.link) if self.firmware.link else self.firmware.port

    def start(self) -> "SimulatedBench":
        self.firmware.start()
        self.camera.start()
        self.faults.start()
        return self

    def stop(self) -> None:
        self.faults.stop()
        self.camera.stop()
        self.firmware.stop()

    def __enter__(self) -> "SimulatedBench":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def truth(self, views: list[tuple[int, int]]) -> dict:
        """sim_truth.json for captured views given as (view number, frame sequence number):
        ``part_to_platter`` (mesh → part frame), ``camera_to_part_at_zero``, each view's true
        table angle, the noise settings, the mounting misalignment and the part's truth in the
        part frame."""
        angles = self.camera.true_angles
        return {
            "part": self.part.name,
            "part_to_platter": self.world.part_to_platter.tolist(),
            "camera_to_part_at_zero": self.world.camera_to_part(0.0).tolist(),
            "views": [{"view": view, "table_angle_deg": angles[seq]} for view, seq in views
                      if seq in angles],
            "noise": dataclasses.asdict(self.settings.camera),
            "misalignment": self.world.misalignment,
            "surfaces": [transform_surface(s, self.world.part_to_platter) for s in self.part.surfaces],
            "relations": self.part.relations,
        }

    def write_truth(self, path: str | Path, views: list[tuple[int, int]]) -> None:
        """Write :meth:`truth` atomically (temp file + rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.truth(views), indent=2))
        os.replace(tmp, path)
