"""The turntable driver: GRBL 1.1 over pyserial, the table on the X axis in degrees.

GRBL's simple send-response protocol: one line out, wait for its ``ok`` / ``error:N``. ``ok`` only
means a line was queued; a move is done when a following ``G4 P0.01`` (GRBL's documented sync)
has answered and ``?`` reports Idle at the target. ``?`` is polled at most at 5 Hz. Every wait has
a timeout; errors and alarms become typed exceptions with GRBL's meaning; a lost port is reopened
(found again under a new name when it comes back as another device) and a board that rebooted
under us (its banner out of turn: a power dip) is noticed; the position is re-established by
homing, or where the table cannot have moved, and otherwise the driver stops rather than guess.
Works with stock GRBL 1.1 (its start-up messages, ``[MSG:...]`` lines, status fields in any
order, ``WCO:``/``Bf:``/``Ov:`` present or not).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import serial
import serial.tools.list_ports

from .errors import (PortBusy, PortLost, PortNotFound, TurntableAlarm, TurntableError,
                     TurntableReset, TurntableTimeout)

__all__ = ["GrblTurntable", "TableStatus", "parse_status", "find_grbl_port", "describe_ports",
           "KNOWN_BOARDS"]

# USB VID:PID of the boards GRBL turntables are built on.
KNOWN_BOARDS = {(0x2341, 0x0043): "Arduino Uno", (0x2341, 0x0001): "Arduino Uno",
                (0x2A03, 0x0043): "Arduino Uno", (0x2341, 0x0042): "Arduino Mega 2560",
                (0x1A86, 0x7523): "CH340 USB-serial (Uno/Nano clone)",
                (0x0403, 0x6001): "FTDI USB-serial", (0x10C4, 0xEA60): "CP210x USB-serial"}
POLL_PERIOD_S = 0.2            # ? at 5 Hz at most
HOMING_TIMEOUT_S = 60.0        # a homing cycle: at most a turn at the seek rate, then the locate
_SILENT = ("; the controller stopped answering (a loose cable, electrical noise on the line, a "
           "board that hung): check it, then resume the scan")
_UNPLUGGED = "; check the board's USB cable and power, then resume the scan"
log = logging.getLogger("scan2model.turntable")
_STATUS = re.compile(r"<([^|>]+)\|([^>]*)>")


@dataclass
class TableStatus:
    """One ``?`` report: state (Idle, Run, Hold:0, Alarm, ...), work and machine position (deg),
    current feed (deg/min)."""

    state: str
    mpos: float
    wpos: float
    feed: float = 0.0
    raw: str = ""


def parse_status(line: str, wco: float) -> tuple[TableStatus, float] | None:
    """A GRBL 1.1 status report ``<State|field:value|...>`` (fields in any order, each optional
    but one of ``MPos``/``WPos``; ``WCO:`` only now and then) and the work offset it implies
    (``wco``: the one known so far). None for a garbled or position-less report."""
    match = _STATUS.fullmatch(line)
    if not match:
        return None
    fields = dict(f.split(":", 1) for f in match.group(2).split("|") if ":" in f)
    try:
        if "WCO" in fields:
            wco = float(fields["WCO"].split(",")[0])
        if "MPos" in fields:
            mpos = float(fields["MPos"].split(",")[0])
            wpos = mpos - wco
        elif "WPos" in fields:
            wpos = float(fields["WPos"].split(",")[0])
            mpos = wpos + wco
        else:
            return None
        feed = float(fields.get("FS", fields.get("F", "0")).split(",")[0])
    except ValueError:
        return None
    return TableStatus(match.group(1), mpos, wpos, feed, line), wco


def describe_ports() -> str:
    ports = serial.tools.list_ports.comports()
    if not ports:
        return "no serial ports exist on this machine"
    return "ports that exist: " + ", ".join(
        f"{p.device} ({p.description})" for p in ports)


def find_grbl_port() -> str:
    """``auto``: the one serial port whose USB VID:PID is a known GRBL board."""
    found = [p for p in serial.tools.list_ports.comports() if (p.vid, p.pid) in KNOWN_BOARDS]
    if len(found) == 1:
        return found[0].device
    if not found:
        raise PortNotFound("no GRBL board found by USB id (Arduino, CH340, FTDI, CP210x); "
                           f"{describe_ports()}; set turntable.port to its path")
    raise PortNotFound("several candidate boards: " + ", ".join(p.device for p in found)
                       + "; set turntable.port to the right one")


@dataclass
class GrblTurntable:
    """A GRBL turntable on serial port ``port`` (degrees on X).

    boot_timeout_s : wait for the banner after opening (the board reboots on open).
    reply_timeout_s : wait for ``ok`` to an ordinary line.
    unlock_on_alarm : send ``$X`` when the controller starts locked (no homing on this table).
    home_on_open : run ``$H`` when opened (tables with a home switch, ``$22=1``).
    reconnect_s : how long to keep trying to reopen a lost port.
    tolerance_deg : how close to the target "arrived" is.
    locate : where to look for the board when its port does not come back under the same name
        (e.g. :func:`find_grbl_port`, by USB id; an empty name or PortNotFound: not there yet),
        asked before the old path is tried again; None: the same path only.
    """

    port: str
    baudrate: int = 115200
    boot_timeout_s: float = 5.0
    reply_timeout_s: float = 2.0
    unlock_on_alarm: bool = True
    home_on_open: bool = False
    reconnect_s: float = 10.0
    tolerance_deg: float = 0.01
    settings: dict[int, float] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)
    locate: Callable[[], str] | None = None

    def __post_init__(self):
        self._serial: serial.Serial | None = None
        self._wco = 0.0
        self._last_wpos: float | None = None
        self._last_target: float | None = None
        self._in_flight = False
        self._rebooted = False             # a banner arrived out of turn: the board reset
        self._alarm: int | None = None     # the last ALARM:N seen
        self._halted = False               # a limit alarm: GRBL serves nothing until a reset
        self._pending_wco: float | None = None   # the offset to set again once unlocked
        # a $H sent and not yet answered (open(wait=False)): when it was sent, its deadline
        # (monotonic) and its timeout
        self._homing: tuple[float, float, float] | None = None
        # seconds of homing cycles, $H to its ok as read: the cycle's own time where the ok is
        # awaited (as a scan does: its modules load in less than a homing's seek)
        self.homing_s = 0.0
        self.reconnects = 0
        self.banner = ""

    # --- connection ---------------------------------------------------------------------------
    def open(self, wait: bool = True) -> "GrblTurntable":
        """Open the port, wait for the banner, clear a start-up lock (home or unlock), read
        ``$$``; a port lost or a board reset on the way is met as in a move (:meth:`_reopen`).

        ``wait`` False: where the table homes on opening, return as soon as ``$H`` is sent, so
        that other devices connect while it turns (an OAK-D boots for seconds, homing takes up
        to a turn at the seek rate); :meth:`ready`, or any exchange with the board, waits for
        the homing cycle to end and reads ``$$``."""
        try:
            self._open(wait)
        except (PortLost, TurntableReset) as exc:
            log.warning("turntable: %s while opening; opening again", exc)
            self._reopen()
        return self

    def ready(self) -> "GrblTurntable":
        """Wait for the homing cycle :meth:`open` left running (``wait=False``) to end, then
        read ``$$`` and the work offset; at once if none is. A port lost or a board reset on
        the way: opened again, as in :meth:`open`."""
        if self._homing is None:
            return self
        try:
            self._finish_homing()
            self._read_state()
        except (PortLost, TurntableReset) as exc:
            log.warning("turntable: %s while homing; opening again", exc)
            self._reopen()
        return self

    def _open(self, wait: bool = True) -> "GrblTurntable":
        try:
            self._serial = serial.Serial(self.port, self.baudrate, timeout=0.05, exclusive=True)
        except serial.SerialException as exc:
            self._serial = None
            text = str(exc)
            if "No such file" in text or "could not open port" in text and "Errno 2" in text:
                raise PortNotFound(f"serial port {self.port} does not exist; {describe_ports()}; "
                                   "if the board is not listed check its USB cable, if it is "
                                   "listed but cannot be opened add your user to the dialout "
                                   "group (sudo usermod -aG dialout $USER)")
            if "busy" in text.lower() or "Errno 16" in text or "lock" in text.lower():
                raise PortBusy(f"serial port {self.port} is in use by another program "
                               "(close any serial terminal or sender using it)")
            if "Permission denied" in text or "Errno 13" in text:
                raise PortNotFound(f"no permission to open {self.port}; add your user to the "
                                   "dialout group (sudo usermod -aG dialout $USER) and log in again")
            raise PortNotFound(f"cannot open {self.port}: {text}; {describe_ports()}")
        self._halted, self._pending_wco, self._homing = False, None, None
        locked = self._await_banner()
        if locked and self.home_on_open:
            self._start_homing()
            if not wait:
                return self
            self._finish_homing()
        elif locked and self.unlock_on_alarm:
            self.unlock()
        self._read_state()
        return self

    def _read_state(self) -> None:
        self.settings = self.read_settings()
        self._read_offset()           # none after a reboot; a board that did not reset keeps G92

    def close(self) -> None:
        """Close the port; a homing cycle still running (``open(wait=False)``) is stopped
        first by a soft reset, as GRBL allows."""
        if self._homing is not None:
            self._homing = None
            try:
                self._write(b"\x18")
            except PortLost:
                pass
        if self._serial is not None:
            try:
                self._serial.close()
            except serial.SerialException:
                pass
            self._serial = None

    def __enter__(self) -> "GrblTurntable":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _await_banner(self) -> bool:
        """Read until the start-up banner; True if the controller starts locked (alarm)."""
        deadline = time.monotonic() + self.boot_timeout_s
        locked = False
        while time.monotonic() < deadline:
            line = self._readline()
            if line is None:
                continue
            if line.startswith("Grbl "):
                self.banner, self._rebooted = line, False
                locked = False
                # stock GRBL follows with [MSG:'$H'|'$X' to unlock] when it starts in alarm
                end = time.monotonic() + 0.3
                while time.monotonic() < end:
                    extra = self._readline()
                    if extra and "to unlock" in extra:
                        locked = True
                        break
                return locked
        # no banner: the board may not reset on open (DTR disabled); ask it to.
        self._write(b"\x18")
        deadline = time.monotonic() + self.boot_timeout_s
        while time.monotonic() < deadline:
            line = self._readline()
            if line and line.startswith("Grbl "):
                self.banner, self._rebooted = line, False
                return self._status_now().state.startswith("Alarm")
        raise TurntableTimeout(f"no GRBL banner from {self.port} within {self.boot_timeout_s:.0f} s "
                               "after opening and after a soft reset: is it a GRBL board, at "
                               f"{self.baudrate} baud, powered?")

    # --- low level ----------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        try:
            self._serial.write(data)
            self._serial.flush()
        except (serial.SerialException, OSError, AttributeError) as exc:
            raise PortLost(f"lost the turntable port {self.port} while writing ({exc})"
                           f"{_UNPLUGGED}") from exc

    def _readline(self) -> str | None:
        """One line (stripped), or None if nothing arrived within the serial timeout."""
        try:
            raw = self._serial.readline()
        except (serial.SerialException, OSError, AttributeError) as exc:
            raise PortLost(f"lost the turntable port {self.port} while reading ({exc})"
                           f"{_UNPLUGGED}") from exc
        if not raw:
            return None
        line = raw.decode("ascii", "replace").strip()
        if line:
            self.log.append(line)
        if line.startswith("ALARM:"):
            self._alarm = _code(line)
        elif line == "[MSG:Reset to continue]":
            self._halted = True
        elif line.startswith("Grbl "):
            self._rebooted = True
        return line or None

    def _reset_if_halted(self) -> None:
        """Read what the controller has already said (a ``[MSG:Reset to continue]`` after an
        alarm, late status reports) until it is silent for the serial timeout; soft-reset it if
        a limit alarm halted it."""
        while self._readline() is not None:
            pass
        if self._halted:
            self.reset()

    def _check_halted(self, doing: str) -> None:
        if self._rebooted:
            raise TurntableReset(f"the turntable controller rebooted while {doing} (a power dip "
                                 "or a reset): its position is lost")
        if self._halted:
            raise TurntableAlarm(self._alarm, f"{doing}: the controller ignores everything until "
                                 "a soft reset ('scan2model table unlock' resets it first)")

    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one line, return the lines before its ``ok``; ``error:N`` and ``ALARM:N`` raise."""
        self.ready()
        self._write(line.encode("ascii") + b"\n")
        limit = self.reply_timeout_s if timeout_s is None else timeout_s
        return self._replies(line, time.monotonic() + limit, limit)

    def _replies(self, line: str, deadline: float, limit: float) -> list[str]:
        """The lines the board sends before its ``ok`` to ``line``, until ``deadline``
        (``time.monotonic()``; ``limit`` s after sending)."""
        lines = []
        while time.monotonic() < deadline:
            reply = self._readline()
            self._check_halted(f"sending {line!r}")
            if reply is None:
                continue
            if reply == "ok":
                return lines
            if reply.startswith("error:"):
                raise TurntableError(_code(reply), line)
            if reply.startswith("ALARM:"):
                raise TurntableAlarm(_code(reply), f"raised after {line!r}")
            if reply.startswith("<"):
                self._parse_status(reply)     # a late answer to an earlier '?'
                continue
            lines.append(reply)
        raise TurntableTimeout(f"no 'ok' to {line!r} within {limit:.1f} s{_SILENT}")

    def _status_now(self) -> TableStatus:
        """Send ``?`` and parse its report (skipping unrelated lines)."""
        self.ready()
        for _ in range(2):
            self._write(b"?")
            deadline = time.monotonic() + self.reply_timeout_s / 2
            while time.monotonic() < deadline:
                line = self._readline()
                self._check_halted("asking for the status")
                if line and line.startswith("<") and line.endswith(">"):
                    status = self._parse_status(line)
                    if status is not None:
                        return status
                elif line and line.startswith("ALARM:"):
                    raise TurntableAlarm(_code(line))
        raise TurntableTimeout(f"no status report from {self.port} within "
                               f"{self.reply_timeout_s:.1f} s{_SILENT}")

    def _parse_status(self, line: str) -> TableStatus | None:
        parsed = parse_status(line, self._wco)
        if parsed is None:
            return None               # garbled: ask again
        status, self._wco = parsed
        self._last_wpos = status.wpos
        return status

    # --- operations ---------------------------------------------------------------------------
    def status(self) -> TableStatus:
        """The controller's state and position now."""
        return self._retrying(self._status_now)

    def read_settings(self) -> dict[int, float]:
        """``$$`` as {number: value}."""
        out = {}
        for line in self._retrying(lambda: self.command("$$")):
            match = re.fullmatch(r"\$(\d+)=([-\d.]+)", line)
            if match:
                out[int(match.group(1))] = float(match.group(2))
        return out

    @property
    def max_rate_deg_min(self) -> float:
        return self.settings.get(110, 500.0)

    @property
    def acceleration_deg_s2(self) -> float:
        return self.settings.get(120, 10.0)

    def move_time_s(self, distance_deg: float, feed: float | None = None) -> float:
        """Predicted time of a move (trapezoidal profile from $110/$120)."""
        v = min(feed or self.max_rate_deg_min, self.max_rate_deg_min) / 60.0
        a = max(self.acceleration_deg_s2, 1e-6)
        v = min(v, (abs(distance_deg) * a) ** 0.5)
        return abs(distance_deg) / v + v / a if v > 0 else 0.0

    def move_to(self, angle_deg: float, feed_deg_min: float | None = None) -> TableStatus:
        """Move to the absolute work angle and wait until Idle there; returns the final status.

        The feed is capped at the firmware's own ``$110``."""
        feed = min(feed_deg_min or self.max_rate_deg_min, self.max_rate_deg_min)
        return self._retrying(lambda: self._move(angle_deg, feed))

    def move_by(self, delta_deg: float, feed_deg_min: float | None = None) -> TableStatus:
        return self.move_to(self.status().wpos + delta_deg, feed_deg_min)

    def _move(self, angle: float, feed: float) -> TableStatus:
        start = self._status_now()
        if start.state.startswith("Alarm"):
            raise TurntableAlarm(None, f"cannot move to {angle:.3f}°")
        self._last_target, self._in_flight = angle, True
        expected = self.move_time_s(angle - start.wpos, feed)
        self.command(f"G90 G1 X{angle:.4f} F{feed:.1f}")
        self.command("G4 P0.01", timeout_s=2.0 * expected + 5.0)
        status = self._wait_idle(angle, timeout_s=expected + 5.0)
        self._in_flight = False
        return status

    def _wait_idle(self, target: float | None, timeout_s: float) -> TableStatus:
        deadline = time.monotonic() + timeout_s
        while True:
            status = self._status_now()
            if status.state.startswith("Alarm"):
                raise TurntableAlarm(None, "while waiting for the move to finish")
            at_target = target is None or abs(status.wpos - target) <= self.tolerance_deg
            if status.state == "Idle" and at_target:
                return status
            if status.state == "Idle" and not at_target:
                raise TurntableError(26, f"move to {target:.3f}° (stopped at {status.wpos:.3f}°)")
            if time.monotonic() > deadline:
                raise TurntableTimeout(f"table not Idle at {target}° after {timeout_s:.1f} s "
                                       f"(state {status.state}, at {status.wpos:.3f}°)")
            time.sleep(POLL_PERIOD_S)

    def zero(self) -> None:
        """Make the current position 0° (``G92 X0``: a work offset; MPos is unchanged)."""
        self._retrying(lambda: self.set_work_position(0.0))

    def set_work_position(self, angle_deg: float) -> None:
        """Declare the table to be at ``angle_deg`` now (``G92``), tracking the work offset."""
        self.command(f"G92 X{angle_deg:.4f}")
        self._read_offset()
        self._last_wpos = angle_deg

    def _read_offset(self) -> None:
        """The work offset on X from ``$#`` (G54 + G92): right whatever ``$10`` reports and
        whether or not this status report carries ``WCO:``."""
        offsets = {}
        for line in self.command("$#"):
            match = re.fullmatch(r"\[(G54|G92):(-?[\d.]+),.*\]", line)
            if match:
                offsets[match.group(1)] = float(match.group(2))
        self._wco = offsets.get("G54", 0.0) + offsets.get("G92", 0.0)

    def _restore_offset(self, wco: float) -> None:
        """Make the work offset ``wco`` again (the table keeps its work angles)."""
        if abs(self._wco - wco) > 1e-9:
            self.set_work_position(self._status_now().mpos - wco)

    def unlock(self) -> None:
        """Clear an alarm lock (``$X``); after a limit alarm, which halts GRBL until a soft
        reset, reset first."""
        self._reset_if_halted()
        self.command("$X")
        if self._pending_wco is not None:
            wco, self._pending_wco = self._pending_wco, None
            self._restore_offset(wco)

    def home(self, timeout_s: float = HOMING_TIMEOUT_S) -> None:
        """Run the homing cycle (``$H``; needs ``$22=1`` and a home switch); after a limit
        alarm, soft reset first. Machine zero is the switch; the work offset is cleared."""
        self.ready()
        self._start_homing(timeout_s)
        self._finish_homing()

    def _start_homing(self, timeout_s: float = HOMING_TIMEOUT_S) -> None:
        self._reset_if_halted()
        self._write(b"$H\n")
        now = time.monotonic()
        self._homing = (now, now + timeout_s, timeout_s)

    def _finish_homing(self) -> None:
        """Wait for the ``ok`` that ends the homing cycle :meth:`_start_homing` began."""
        (sent, deadline, limit), self._homing = self._homing, None
        self._replies("$H", deadline, limit)
        self.homing_s += time.monotonic() - sent
        self._wco, self._pending_wco = 0.0, None

    def reset(self) -> None:
        """Soft reset (0x18): stops motion at once; a reset in motion raises ALARM:3. GRBL 1.1
        clears its G92 offset on a reset and keeps the machine position: the work offset is
        set again (at once, or by :meth:`unlock` if the controller comes back locked)."""
        wco = self._wco
        self._write(b"\x18")
        self._halted, self._homing = False, None
        locked = self._await_banner()
        self._read_offset()
        if locked:
            self._pending_wco = wco
        else:
            self._restore_offset(wco)

    # --- recovery -----------------------------------------------------------------------------
    def _retrying(self, operation):
        """Run ``operation``; if the port is lost or the board rebooted, restore the position
        (:meth:`reconnect`) and retry once; if a reply did not come (a garbled or lost ``ok``),
        ask again once (every operation here is idempotent: absolute moves, reads, ``G92``)."""
        try:
            return operation()
        except (PortLost, TurntableReset) as exc:
            log.warning("turntable: %s; recovering", exc)
            self.reconnect(reopen=isinstance(exc, PortLost))
            return operation()
        except TurntableTimeout as exc:
            log.warning("turntable: %s; asking again", exc)
            while self._readline() is not None:    # what is left of a garbled reply
                pass
            return operation()

    def reconnect(self, reopen: bool = True) -> None:
        """After a lost port (``reopen``: reopen it, for up to ``reconnect_s``, at its path or
        where :attr:`locate` finds the board) or a board reset, restore the work position.

        The board rebooted. With a home switch (``$22=1``) the table is homed and the old work
        offset applies again exactly. Without one, the work position is set back to the last
        target if the table had arrived there (it has not turned since); if it was moving its
        angle is unknown, and this raises :class:`TurntableReset` rather than guess."""
        in_flight, old_wco, target = self._in_flight, self._wco, self._last_target
        if reopen:
            self._reopen()
        else:
            while self._readline() is not None:     # the rest of the start-up messages
                pass
            self._rebooted, self._halted = False, False
        self.reconnects += 1
        if self.settings.get(22):
            if not (reopen and self.home_on_open):
                self.home()
            self._restore_offset(old_wco)
        elif in_flight or target is None:
            raise TurntableReset(f"the turntable controller on {self.port} rebooted "
                                 + ("during a move" if in_flight else "before any move")
                                 + " and the table has no home switch ($22=0): its angle is "
                                 "unknown; set it by hand ('scan2model table zero' at a known "
                                 "angle) and resume the scan")
        else:
            if self._status_now().state.startswith("Alarm"):
                self.unlock()
            self.set_work_position(target)
        self._in_flight = False
        log.info("turntable: recovered on %s (%s)", self.port,
                 "homed" if self.settings.get(22) else f"at its last target {target:.3f}°")

    def _reopen(self) -> None:
        """Open the port again: where :attr:`locate` finds the board (asked first: the old
        name may be another device's by now), else at the same path."""
        self.close()
        deadline = time.monotonic() + self.reconnect_s
        while True:
            try:
                if self.locate is not None:
                    found = self.locate()
                    if not found:
                        raise PortNotFound(f"the board that was on {self.port} is not back yet")
                    self.port = found
                self._open()
                return
            except (PortNotFound, PortBusy, PortLost, TurntableTimeout, TurntableReset) as exc:
                self.close()
                if time.monotonic() > deadline:
                    raise PortLost(f"turntable port {self.port} went away and did not come back "
                                   f"within {self.reconnect_s:.0f} s; check the USB cable and "
                                   f"power ({describe_ports()})") from exc
                time.sleep(0.25)


def _code(line: str) -> int | None:
    try:
        return int(line.split(":", 1)[1])
    except (IndexError, ValueError):
        return None
