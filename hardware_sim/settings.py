"""The simulated bench's settings, read from a station config's ``[sim]`` table.

Unknown keys are refused with the list of known ones, so a typo cannot silently fall back to a
default. Every value has a default (OAK-D-like, GRBL-stock-like) documented on its dataclass.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from .depth_physics import CameraFaults, DepthPhysics
from .faults import FaultEvent, faults_from_tables
from .firmware import FirmwareFaults

__all__ = ["SimSettings", "WorldSettings", "FirmwareSettings", "sim_settings_from_dict",
           "SettingsError", "dataclass_from_table"]


class SettingsError(ValueError):
    """A [sim] config table has an unknown key or a value of the wrong kind."""


@dataclass(frozen=True)
class WorldSettings:
    """Bench geometry (mm, degrees). Defaults: a small bench with the OAK-D 28 cm from the axis
    and 16 cm above the platter, about 30 cm from the part: beyond the 17 cm minimum depth of
    400P with extended disparity, close enough that a 50 mm part spans ~80 px.

    The ``*_error`` values are the mounting misalignment that calibration must find; the part's
    ``part_offset_mm``/``part_yaw_deg`` are where a person put it on the platter. ``None`` draws
    them from the world's seed (a few degrees, a few millimetres, as a hand-placed bench has).
    """

    camera_distance_mm: float = 280.0
    camera_height_mm: float = 160.0
    look_at_height_mm: float = 20.0
    tilt_error_deg: float | None = None      # rotation of the mount about a horizontal axis
    roll_error_deg: float | None = None      # rotation about the optical axis
    offset_error_mm: tuple | None = None     # lateral/vertical offset of the mount
    part_offset_mm: tuple | None = None      # (x, y) of the part's origin on the platter
    part_yaw_deg: float | None = None
    platter_radius_mm: float = 90.0
    platter_thickness_mm: float = 12.0


@dataclass(frozen=True)
class FirmwareSettings:
    """boot_delay_s: reset to banner; reset_on_open: the board reboots when the port opens (DTR);
    home_switch_deg: physical angle of the home switch; initial_angle_deg: where the table stands
    at power-up (None: drawn from the seed, as a table left anywhere); grbl: ``$n`` overrides,
    e.g. {110 = 900}."""

    boot_delay_s: float = 0.2
    reset_on_open: bool = True
    home_switch_deg: float = 0.0
    initial_angle_deg: float | None = None
    grbl: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SimSettings:
    """Everything the simulated bench takes: part, geometry, camera physics, faults, seed.

    time_scale: the bench's clocks (firmware motion and delays, the camera's frame rate, the
    fault schedule) run this many times faster than the wall clock, for soaks; faults: the
    ``[[sim.faults]]`` schedule (:mod:`hardware_sim.faults`)."""

    part: str = "countersunk_block"
    seed: int = 0
    world: WorldSettings = field(default_factory=WorldSettings)
    camera: DepthPhysics = field(default_factory=DepthPhysics)
    camera_faults: CameraFaults = field(default_factory=CameraFaults)
    firmware: FirmwareSettings = field(default_factory=FirmwareSettings)
    firmware_faults: FirmwareFaults = field(default_factory=FirmwareFaults)
    time_scale: float = 1.0
    faults: tuple[FaultEvent, ...] = ()


def dataclass_from_table(cls, values: dict, where: str):
    """``cls(**values)``, with nested tables built into nested dataclasses, unknown keys refused."""
    types = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = set(values) - set(known)
    if unknown:
        raise SettingsError(f"[{where}]: unknown key(s) {', '.join(sorted(unknown))}; "
                            f"known: {', '.join(known)}")
    kwargs = {}
    for name, value in values.items():
        if dataclasses.is_dataclass(types[name]):
            if not isinstance(value, dict):
                raise SettingsError(f"[{where}.{name}] must be a table")
            kwargs[name] = dataclass_from_table(types[name], value, f"{where}.{name}")
        else:
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def sim_settings_from_dict(values: dict) -> SimSettings:
    """The ``[sim]`` table of a station config as :class:`SimSettings`."""
    settings = dataclass_from_table(SimSettings, values, "sim")
    grbl = {int(k): float(v) for k, v in settings.firmware.grbl.items()}
    if not (isinstance(settings.time_scale, (int, float)) and settings.time_scale > 0):
        raise SettingsError(f"[sim] time_scale must be a positive number, not {settings.time_scale!r}")
    try:
        faults = faults_from_tables(settings.faults)
    except ValueError as exc:
        raise SettingsError(str(exc)) from exc
    return dataclasses.replace(settings, firmware=dataclasses.replace(settings.firmware, grbl=grbl),
                               time_scale=float(settings.time_scale), faults=faults)
