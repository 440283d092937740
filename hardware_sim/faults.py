"""Faults on a schedule: the moments a lab station meets them, played against the simulated bench.

A schedule is a list of :class:`FaultEvent` (the ``[[sim.faults]]`` tables of a station config),
each at a bench time in seconds after the bench started (firmware seconds: with ``time_scale``
the wall clock runs that many times faster). Kinds:

``port_lost``
    the USB-serial cable is pulled for ``for_s``; the port comes back under a new name (a new
    pty, as a replugged adapter gets the next ttyACM number) and the board has rebooted.
``board_reset``
    a power dip: GRBL reboots on the same port (banner, G92 offset and position lost, locked
    until homed when ``$22=1``).
``alarm``
    a hard limit (ALARM:1): motion stops, GRBL halts until a soft reset and an unlock.
``garble``
    for ``for_s`` every reply byte is garbled with probability 0.02 and lost with 0.02.
``camera_lost``
    the camera's USB link drops for ``for_s``: its stream ends (the queue is closed, as depthai
    closes a lost device's queues) and the device cannot be opened until it is back.
``disk_full`` / ``io_error``
    for ``for_s`` every write of the station's files fails with ENOSPC / EIO; played by the
    station's write layer, which asks :meth:`FaultSchedule.write_error`.
"""

from __future__ import annotations

import errno
import os
import threading
import time
from dataclasses import dataclass

__all__ = ["FaultEvent", "FaultSchedule", "FAULT_KINDS", "faults_from_tables"]

FAULT_KINDS = ("port_lost", "board_reset", "alarm", "garble", "camera_lost", "disk_full",
               "io_error")
_WRITE_ERRORS = {"disk_full": errno.ENOSPC, "io_error": errno.EIO}
GARBLE_PROBABILITY = 0.02


@dataclass(frozen=True)
class FaultEvent:
    """One fault: its kind (:data:`FAULT_KINDS`), when (bench seconds after start) and for how
    long (seconds; the kinds that last)."""

    kind: str
    at_s: float
    for_s: float = 1.0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if not (self.at_s >= 0 and self.for_s >= 0):
            raise ValueError(f"fault {self.kind}: at_s and for_s must be >= 0")


def faults_from_tables(tables) -> tuple[FaultEvent, ...]:
    """``[[sim.faults]]`` tables (dicts with kind, at_s, for_s) as events, in time order."""
    events = []
    for table in tables:
        if not isinstance(table, dict):
            raise ValueError("[[sim.faults]] entries must be tables with kind, at_s and for_s")
        unknown = set(table) - {"kind", "at_s", "for_s"}
        if unknown:
            raise ValueError(f"[[sim.faults]]: unknown key(s) {', '.join(sorted(unknown))}; "
                             "known: kind, at_s, for_s")
        events.append(FaultEvent(str(table.get("kind")), float(table.get("at_s", 0.0)),
                                 float(table.get("for_s", 1.0))))
    return tuple(sorted(events, key=lambda e: e.at_s))


class FaultSchedule:
    """Plays ``events`` against a started bench (its ``firmware`` and ``camera``) from a thread;
    :meth:`write_error` answers the station's write layer. ``fired`` lists what was played."""

    def __init__(self, events: tuple[FaultEvent, ...], firmware, camera, time_scale: float = 1.0):
        self.events, self.firmware, self.camera = events, firmware, camera
        self.time_scale = time_scale
        self.fired: list[tuple[float, FaultEvent]] = []
        self._epoch = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def now(self) -> float:
        """Bench seconds since :meth:`start`."""
        return (time.monotonic() - self._epoch) * self.time_scale

    def start(self) -> "FaultSchedule":
        self._epoch = time.monotonic()
        if any(e.kind not in _WRITE_ERRORS for e in self.events):
            self._thread = threading.Thread(target=self._run, name="sim-faults", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def write_error(self, path) -> OSError | None:
        """The error a write of ``path`` meets now (a disk-full or I/O-error window), or None."""
        now = self.now()
        for event in self.events:
            code = _WRITE_ERRORS.get(event.kind)
            if code is not None and event.at_s <= now < event.at_s + event.for_s:
                return OSError(code, os.strerror(code), str(path))
        return None

    def _run(self) -> None:
        for event in (e for e in self.events if e.kind not in _WRITE_ERRORS):
            wait = (event.at_s - self.now()) / self.time_scale
            if wait > 0 and self._stop.wait(wait):
                return
            self._play(event)
            self.fired.append((self.now(), event))

    def _play(self, event: FaultEvent) -> None:
        fw, kind = self.firmware, event.kind
        if kind == "port_lost":
            fw.disconnect(event.for_s)
        elif kind == "board_reset":
            fw.power_cycle()
        elif kind == "alarm":
            fw.trigger_alarm(1)
        elif kind == "camera_lost":
            self.camera.disconnect(event.for_s)
        elif kind == "garble":
            before = fw.faults.garble_probability, fw.faults.drop_probability
            fw.faults.garble_probability = fw.faults.drop_probability = GARBLE_PROBABILITY

            def restore():
                fw.faults.garble_probability, fw.faults.drop_probability = before

            timer = threading.Timer(event.for_s / self.time_scale, restore)
            timer.daemon = True
            timer.start()
