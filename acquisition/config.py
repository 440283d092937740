"""Station configuration: a TOML file read into frozen, validated dataclasses (unknown keys are
refused, so a typo never silently falls back to a default). ``config/sim.toml`` is the default:
everything simulated."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from hardware_sim.settings import (SettingsError, SimSettings, dataclass_from_table,
                                   sim_settings_from_dict)

from .frames import CaptureSettings, StereoSettings
from .data_files import DEFAULT_CONFIG, read_toml
from .errors import ConfigError

__all__ = ["StationConfig", "TurntableConfig", "CameraConfig", "ScanConfig",
           "RegistrationConfig", "load_config", "write_config_variant", "DEFAULT_CONFIG"]


@dataclass(frozen=True)
class TurntableConfig:
    """port: "sim" (the simulated firmware), "auto" (find the board by USB id) or a device path;
    feed_deg_min: table speed asked for (capped at the firmware's $110); home_on_open: run $H
    when connected (tables with a home switch); repeatability_deg: the 1σ error of the angle a
    view is taken at when registration finds nothing to correct (a stepper table: about its
    microstep over √12; the default table's 1/35.556° microstep gives 0.008°)."""

    port: str = "sim"
    baudrate: int = 115200
    feed_deg_min: float = 1800.0
    home_on_open: bool = True
    boot_timeout_s: float = 5.0
    reply_timeout_s: float = 2.0
    reconnect_s: float = 10.0
    repeatability_deg: float = 0.01


@dataclass(frozen=True)
class CameraConfig:
    """backend: "sim" or "depthai"; capture: frames per view, settle time, bad-frame rules;
    stereo: the OAK-D StereoDepth settings (depthai backend); sensor_profile: the camera's
    systematic error per surface (a TOML of :mod:`acquisition.sensor_profile`, relative to the
    config file; "" for none), added to what the station's calibration and registration
    measure."""

    backend: str = "sim"
    device_id: str | None = None
    sensor_profile: str = ""
    capture: CaptureSettings = field(default_factory=CaptureSettings)
    stereo: StereoSettings = field(default_factory=StereoSettings)


@dataclass(frozen=True)
class ScanConfig:
    """The first sweep: ``views`` table angles from ``start_deg`` evenly over ``sweep_deg``.
    Then re-scans of ``rescan_batch`` views at a time, chosen where the uncertain surfaces are
    seen best, while any surface's position/size standard deviation exceeds ``target_std_mm`` or
    its direction's exceeds ``target_std_deg``, up to ``max_views`` in all (0: the sweep only)."""

    views: int = 24
    start_deg: float = 0.0
    sweep_deg: float = 360.0
    max_views: int = 0
    rescan_batch: int = 4
    target_std_mm: float = 0.1
    target_std_deg: float = 0.1

    def angles(self) -> list[float]:
        step = self.sweep_deg / self.views
        return [round(self.start_deg + i * step, 6) for i in range(self.views)]


@dataclass(frozen=True)
class RegistrationConfig:
    """voxel_mm: merged-cloud voxel size; icp_distance_mm: correspondence distance of the
    adjustment; min_height_mm: points this far above the platter belong to the part (below:
    platter); min_correction_deg: a view's angle is corrected only when the data put it at least
    this far from the table's (the table is trusted to better than one view can tell)."""

    voxel_mm: float = 0.75
    icp_distance_mm: float = 2.0
    min_height_mm: float = 1.5
    min_correction_deg: float = 0.25


@dataclass(frozen=True)
class ModelConfig:
    """How the merged cloud becomes a model: the smallest surface patch kept (mm² of the
    merged cloud, one point per ``registration.voxel_mm``² of surface), and whether relations
    are discovered."""

    min_patch_mm2: float = 45.0
    discover: bool = True


@dataclass(frozen=True)
class StationConfig:
    """The whole station. ``calibration_file``: the turntable-axis calibration, relative to the
    config file (written by ``scan2model calibrate``)."""

    name: str = "scan2model station"
    calibration_file: str = "calibration.json"
    turntable: TurntableConfig = field(default_factory=TurntableConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    sim: SimSettings = field(default_factory=SimSettings)
    source: str = ""

    @property
    def calibration_path(self) -> Path:
        return self._relative(self.calibration_file)

    @property
    def sensor_profile_path(self) -> Path | None:
        return self._relative(self.camera.sensor_profile) if self.camera.sensor_profile else None

    def _relative(self, name: str) -> Path:
        base = Path(self.source).parent if self.source else DEFAULT_CONFIG.parent
        return base / name


def load_config(path: str | Path | None = None) -> StationConfig:
    """Read a station config (default: config/sim.toml)."""
    path = Path(path) if path else DEFAULT_CONFIG
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist (the default is {DEFAULT_CONFIG})")
    table = read_toml(path, ConfigError)
    sim = table.pop("sim", {})
    try:
        config = dataclass_from_table(StationConfig, table, "config")
        sim_settings = sim_settings_from_dict(sim)
    except (SettingsError, TypeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if config.camera.backend not in ("sim", "depthai"):
        raise ConfigError(f"{path}: camera.backend must be 'sim' or 'depthai', "
                          f"not {config.camera.backend!r}")
    if config.scan.views < 3:
        raise ConfigError(f"{path}: scan.views must be at least 3")
    return StationConfig(**{**config.__dict__, "sim": sim_settings, "source": str(path)})


def write_config_variant(path: str | Path, values: dict[str, object], tables: str = "") -> Path:
    """The default config (config/sim.toml) with the keys in ``values`` set to them (each key
    name once in the file, e.g. ``views``, ``target_std_mm``; values as TOML text), and the TOML
    text ``tables`` appended (e.g. ``[[sim.faults]]`` entries), written to ``path``: a station
    variant for a test or a bench run; the default's sensor profile is named by its absolute
    path. Returns ``path``."""
    lines = []
    for line in DEFAULT_CONFIG.read_text().splitlines():
        key = line.split("=")[0].strip()
        if key == "sensor_profile" and key not in values:
            name = tomllib.loads(line.split("#")[0])[key]
            values = {**values, key: f'"{(DEFAULT_CONFIG.parent / name).as_posix()}"'}
        lines.append(f"{key} = {values[key]}" if key in values else line)
    path = Path(path)
    path.write_text("\n".join(lines) + "\n" + tables)
    return path
