"""Connecting the station's devices from its config: the simulated bench, or a GRBL board and an
OAK-D. ``open_devices`` is a context manager that always closes what it opened."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

from hardware_sim.bench import SimulatedBench

from .camera import DepthaiCamera, QueueCamera, SimCamera
from .config import StationConfig
from .durable import write_faults
from .errors import ConfigError
from .turntable import GrblTurntable, find_grbl_port

__all__ = ["Devices", "open_devices"]


@dataclass
class Devices:
    turntable: GrblTurntable
    camera: QueueCamera
    bench: SimulatedBench | None = None

    def describe(self) -> dict:
        return {"turntable": {"port": self.turntable.port, "banner": self.turntable.banner,
                              "settings": {f"${k}": v for k, v in self.turntable.settings.items()}},
                "camera": self.camera.describe(), "simulated": self.bench is not None}


@contextlib.contextmanager
def open_devices(config: StationConfig, part: str | None = None):
    """Yield connected :class:`Devices`; the simulated bench when the turntable port is "sim"."""
    simulated = config.turntable.port == "sim"
    if simulated != (config.camera.backend == "sim"):
        raise ConfigError("the simulated camera needs the simulated turntable and the other way "
                          "round: set turntable.port = \"sim\" and camera.backend = \"sim\" "
                          "together, or neither")
    bench = SimulatedBench(config.sim, part=part).start() if simulated else None
    if part and not simulated:
        raise ConfigError("--part chooses the simulated part; on real hardware put the part on "
                          "the table instead")
    t = config.turntable
    port = bench.port if simulated else (find_grbl_port() if t.port == "auto" else t.port)
    # a board that comes back under another name is found again: the sim's new pty, or by USB id
    locate = ((lambda: bench.firmware.port) if simulated
              else find_grbl_port if t.port == "auto" else None)
    table = GrblTurntable(port, baudrate=t.baudrate, boot_timeout_s=t.boot_timeout_s,
                          reply_timeout_s=t.reply_timeout_s, home_on_open=t.home_on_open,
                          reconnect_s=t.reconnect_s, locate=locate)
    camera = (SimCamera(bench.camera, config.camera.capture) if simulated
              else DepthaiCamera(config.camera.stereo, config.camera.capture, config.camera.device_id))
    try:
        with write_faults(bench.faults.write_error) if simulated else contextlib.nullcontext():
            table.open(wait=False)        # the table homes while the camera starts (boots)
            camera.connect()
            table.ready()
            yield Devices(table, camera, bench)
    finally:
        table.close()
        try:
            camera.stop()
        finally:
            if bench is not None:
                bench.stop()
