"""Bench bring-up: ``scan2model table ...`` and ``scan2model camera ...`` for a person setting up a
station — does the board answer, does the table turn the right way by the right amount, does the
camera see the platter. Every command prints what it found and returns 0, or raises a
:class:`StationError` whose one-line message names the fix."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from hardware_sim.bench import SimulatedBench
from hardware_sim.table import simulated_table

from .camera import DepthaiCamera, SimCamera, intrinsics_for
from .config import StationConfig
from .errors import TurntableAlarm
from .turntable import GrblTurntable, find_grbl_port

__all__ = ["table_command", "camera_command"]

_SETTINGS_THAT_MATTER = {100: "steps per degree", 110: "max rate, deg/min",
                         120: "acceleration, deg/s²", 22: "homing enabled", 3: "direction invert mask"}


@contextmanager
def _table(config: StationConfig, port: str | None):
    port = port or config.turntable.port
    firmware = None
    simulated = port == "sim"      # a fresh simulated board per command: nothing to keep locked
    if simulated:
        firmware = simulated_table(config.sim).start()
        port = firmware.port
    elif port == "auto":
        port = find_grbl_port()
    table = GrblTurntable(port, baudrate=config.turntable.baudrate,
                          boot_timeout_s=config.turntable.boot_timeout_s,
                          reply_timeout_s=config.turntable.reply_timeout_s,
                          unlock_on_alarm=simulated, home_on_open=False)
    try:
        table.open()
        yield table
    finally:
        table.close()
        if firmware is not None:
            firmware.stop()


def _locked(table: GrblTurntable) -> bool:
    return table.status().state.startswith("Alarm")


def table_command(config: StationConfig, action: str, port: str | None = None,
                  angle: float | None = None, relative: bool = False,
                  feed: float | None = None, out=print) -> None:
    """Run one turntable bring-up action (status, move, home, zero, unlock, reset, check-steps)."""
    with _table(config, port) as table:
        if action == "status":
            s = table.status()
            out(f"{table.banner} on {table.port}")
            out(f"state {s.state}, work position {s.wpos:.3f}°, machine position {s.mpos:.3f}°")
            for key, meaning in _SETTINGS_THAT_MATTER.items():
                if key in table.settings:
                    out(f"  ${key} = {table.settings[key]:g}  ({meaning})")
            if s.state.startswith("Alarm"):
                out("the controller is locked (alarm): 'scan2model table unlock' or "
                    "'scan2model table home' clears it")
            return
        if action == "unlock":
            table.unlock()
            out(f"unlocked; state {table.status().state}")
            return
        if action == "reset":
            table.reset()
            out(f"soft reset done; state {table.status().state}")
            return
        if action == "home":
            table.home()
            out(f"homed; machine position {table.status().mpos:.3f}°")
            return
        if _locked(table):
            raise TurntableAlarm(None, f"cannot {action}")
        if action == "zero":
            table.zero()
            out("work position is now 0°")
            return
        limit = table.max_rate_deg_min
        asked = feed or config.turntable.feed_deg_min
        if asked > limit:
            out(f"feed {asked:g} deg/min is above the firmware's $110 = {limit:g}: using {limit:g}")
        if action == "move":
            if angle is None:
                raise ValueError("table move needs an angle in degrees, e.g. 'table move 90'")
            origin = table.status().wpos
            target = origin + angle if relative else angle
            start = time.monotonic()
            s = table.move_to(target, asked)
            out(f"at {s.wpos:.3f}° (Idle) after {time.monotonic() - start:.2f} s (predicted "
                f"{table.move_time_s(target - origin, asked):.2f} s from $110/$120)")
            return
        if action == "check-steps":
            start = table.status().wpos
            t0 = time.monotonic()
            there = table.move_to(start + 360.0, asked)
            t_there = time.monotonic() - t0
            back = table.move_to(start, asked)
            out(f"turned +360° and back: the firmware reports {there.wpos - start:.3f}° there and "
                f"{back.wpos - start:+.3f}° on return; one turn took {t_there:.2f} s "
                f"(predicted {table.move_time_s(360.0, asked):.2f} s)")
            out(f"$100 = {table.settings.get(100, float('nan')):g} steps/degree: a mark on the "
                "platter must come back to the same place; if it does not, $100 is wrong "
                "(twisted scans) or the motor misses steps (lower $110/$120)")
            return
        raise ValueError(f"unknown table action {action!r}")


def camera_command(config: StationConfig, action: str, backend: str | None = None,
                   out_path: str | None = None, out=print) -> None:
    """Camera bring-up: ``info`` (device, calibration, intrinsics, baseline, minimum depth) or
    ``snapshot`` (one depth frame as a colour-mapped PNG, with its valid-pixel share)."""
    backend = backend or config.camera.backend
    bench = SimulatedBench(config.sim) if backend == "sim" else None
    camera = (SimCamera(bench.camera, replace(config.camera.capture, settle_s=0.0)) if bench
              else DepthaiCamera(config.camera.stereo, config.camera.capture, config.camera.device_id))
    with camera:
        frame = camera.next_frame()
        h, w = frame.depth.shape
        k = intrinsics_for(camera.calibration, w, h)
        baseline_mm = 10.0 * camera.calibration.getBaselineDistance()
        d_max = 190.0 if config.camera.stereo.extended_disparity else 95.0
        if action == "info":
            info = camera.describe()
            out(f"camera: {info['product']} ({info['board']}), backend {info['backend']}")
            out(f"depth {w}×{h}, fx {k[0, 0]:.1f} fy {k[1, 1]:.1f} px, principal point "
                f"({k[0, 2]:.1f}, {k[1, 2]:.1f}), baseline {baseline_mm:.1f} mm")
            out(f"minimum depth {k[0, 0] * baseline_mm / d_max:.0f} mm "
                f"({'extended' if d_max > 95 else 'standard'} disparity, {d_max:.0f} px)")
            out(f"this frame: {100 * frame.valid_fraction:.1f}% valid pixels")
            return
        if action == "snapshot":
            _save_depth_png(frame.depth, out_path)
            valid = frame.depth[frame.depth > 0]
            span = f", depth {valid.min()}–{valid.max()} mm" if valid.size else ""
            out(f"{out_path}: {100 * frame.valid_fraction:.1f}% valid pixels{span}")
            if frame.valid_fraction < config.camera.capture.min_valid_fraction:
                out("almost nothing valid: is the platter in view and within the depth range?")
            return
        raise ValueError(f"unknown camera action {action!r}")


def _save_depth_png(depth: np.ndarray, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    shown = np.where(depth > 0, depth.astype(float), np.nan)
    image = ax.imshow(shown, cmap="turbo")
    fig.colorbar(image, ax=ax, label="depth (mm); blank = invalid")
    ax.set_title(f"depth, {100 * np.count_nonzero(depth) / depth.size:.1f}% valid")
    ax.set_axis_off()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
