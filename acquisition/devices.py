"""Connecting the station's devices from its config: the simulated bench, or a GRBL board and an
OAK-D. ``open_table`` opens the turntable alone (light: no camera library, no simulated world),
so that a command opens it first and the table homes while the command loads the rest;
``open_devices`` is a context manager that connects the rest and always closes what it opened."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hardware_sim.firmware import GrblSimulator
from hardware_sim.table import simulated_table

from .config import StationConfig
from .durable import write_faults
from .errors import ConfigError
from .turntable import GrblTurntable, find_grbl_port

if TYPE_CHECKING:
    from hardware_sim.bench import SimulatedBench

    from .camera import QueueCamera

__all__ = ["Devices", "OpenTable", "open_table", "open_devices"]


@dataclass
class Devices:
    turntable: GrblTurntable
    camera: QueueCamera
    bench: SimulatedBench | None = None

    def describe(self) -> dict:
        return {"turntable": {"port": self.turntable.port, "banner": self.turntable.banner,
                              "settings": {f"${k}": v for k, v in self.turntable.settings.items()}},
                "camera": self.camera.describe(), "simulated": self.bench is not None}


@dataclass
class OpenTable:
    """The station's turntable, opened (its homing cycle perhaps still running): the driver and,
    on the sim, the firmware it talks to, which the simulated bench takes over."""

    driver: GrblTurntable
    firmware: GrblSimulator | None = None

    def close(self) -> None:
        """Close the port (a homing cycle still running is stopped) and stop the sim's firmware;
        again: nothing."""
        self.driver.close()
        if self.firmware is not None:
            self.firmware.stop()


def open_table(config: StationConfig, part: str | None = None) -> OpenTable:
    """The turntable of ``config`` opened and, where it homes on opening, its homing cycle
    started and not waited for (:meth:`GrblTurntable.ready`, which :func:`open_devices` calls).
    ``part``: the simulated part the devices will be opened with (refused on real hardware)."""
    simulated = config.turntable.port == "sim"
    if simulated != (config.camera.backend == "sim"):
        raise ConfigError("the simulated camera needs the simulated turntable and the other way "
                          "round: set turntable.port = \"sim\" and camera.backend = \"sim\" "
                          "together, or neither")
    if part and not simulated:
        raise ConfigError("--part chooses the simulated part; on real hardware put the part on "
                          "the table instead")
    t = config.turntable
    firmware = simulated_table(config.sim).start() if simulated else None
    port = firmware.port if simulated else (find_grbl_port() if t.port == "auto" else t.port)
    # a board that comes back under another name is found again: the sim's new pty, or by USB id
    locate = ((lambda: firmware.port) if simulated
              else find_grbl_port if t.port == "auto" else None)
    table = OpenTable(GrblTurntable(port, baudrate=t.baudrate, boot_timeout_s=t.boot_timeout_s,
                                    reply_timeout_s=t.reply_timeout_s,
                                    home_on_open=t.home_on_open, reconnect_s=t.reconnect_s,
                                    locate=locate), firmware)
    try:
        table.driver.open(wait=False)        # the table homes while the rest connects
    except BaseException:
        table.close()
        raise
    return table


@contextlib.contextmanager
def open_devices(config: StationConfig, part: str | None = None,
                 table: OpenTable | None = None):
    """Yield connected :class:`Devices`; the simulated bench when the turntable port is "sim".
    ``table``: the turntable opened already (:func:`open_table` with the same config and part),
    taken over."""
    from hardware_sim.bench import SimulatedBench        # the simulated world: only to connect

    from .camera import DepthaiCamera, SimCamera          # depthai: only to connect

    table = table or open_table(config, part)
    bench = camera = None
    try:
        if table.firmware is not None:
            bench = SimulatedBench(config.sim, part=part, firmware=table.firmware).start()
        camera = (SimCamera(bench.camera, config.camera.capture) if bench is not None
                  else DepthaiCamera(config.camera.stereo, config.camera.capture,
                                     config.camera.device_id))
        with write_faults(bench.faults.write_error) if bench else contextlib.nullcontext():
            camera.connect()
            table.driver.ready()
            yield Devices(table.driver, camera, bench)
    finally:
        table.driver.close()
        try:
            if camera is not None:
                camera.stop()
        finally:
            if bench is not None:
                bench.stop()
            table.close()                  # the firmware, where no bench took it
