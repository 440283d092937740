"""``scan2model calibrate``: turn whatever rigid object stands on the table through a sweep,
estimate the turntable axis in the camera frame, and save it next to the station config."""

from __future__ import annotations

import time

from tqdm import tqdm

from .calibration import TurntableCalibration, calibrate
from .config import StationConfig, load_config
from .devices import open_devices
from .session import ViewRecord
from .station import camera_view_shift_mm

__all__ = ["run_calibration"]


def capture_sweep(config: StationConfig, part: str | None = None,
                  progress: bool = True) -> list[ViewRecord]:
    """The config's first sweep, captured in memory (no session): a view per table angle."""
    records = []
    with open_devices(config, part) as devices:
        for index, angle in enumerate(tqdm(config.scan.angles(), desc="calibration views",
                                           unit="view", disable=not progress)):
            status = devices.turntable.move_to(angle, config.turntable.feed_deg_min)
            records.append(ViewRecord(index, devices.camera.capture_view(), angle, status.wpos,
                                      time.time()))
    return records


def run_calibration(config_path: str | None = None, part: str | None = None,
                    progress: bool = True) -> TurntableCalibration:
    """Capture the config's sweep, calibrate, write ``calibration_file``; returns the result."""
    config = load_config(config_path)
    records = capture_sweep(config, part, progress)
    result = calibrate(records, icp_distance_mm=config.registration.icp_distance_mm * 1.5,
                       min_correction_deg=config.registration.min_correction_deg,
                       view_shift_mm=camera_view_shift_mm(config))
    result.save(config.calibration_path)
    return result
