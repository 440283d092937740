"""A GRBL 1.1h turntable controller served on a pseudo-terminal.

``serial.Serial(sim.port)`` talks to it as to an Arduino running stock GRBL with the table on the
X axis (``$100`` steps per degree, so positions read in degrees): the banner on open (the board
resets when the port opens, as an Uno's DTR line makes it) and on soft reset, ``ok`` /
``error:N`` / ``ALARM:N`` replies, ``[MSG:...]`` lines, ``?`` status reports that go from Run to
Idle with trapezoidal motion timed by ``$110`` (max rate, deg/min) and ``$120`` (acceleration,
deg/s²), ``$$``, ``$X``, ``$H``, ``$G``, ``$I``, ``$#``, ``G90/G91/G92``, ``G0/G1``, ``G4``,
``!``, ``~``, 0x18 and GRBL's 128-byte receive buffer.

Fault knobs (:class:`FirmwareFaults`, settable at any time): reply delay, dropped or garbled reply
bytes, missed steps (the table ends short of the commanded angle while the firmware believes it
arrived), a port that disappears and comes back, an alarm, a spontaneous reset.

The physical table angle (what a camera would see) is :attr:`GrblSimulator.table_angle_deg`; only
the firmware's motion changes it.
"""

from __future__ import annotations

import os
import random
import re
import select
import termios
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["GrblSimulator", "FirmwareFaults", "STOCK_SETTINGS", "TURNTABLE_SETTINGS"]

BANNER = "Grbl 1.1h ['$' for help]"
RX_BUFFER_SIZE = 128     # bytes: GRBL's serial receive ring buffer on an ATmega328p
LINE_BUFFER_SIZE = 80    # characters per line
PLANNER_BLOCKS = 16      # motion blocks queued ahead (GRBL reports 15 available when empty)
TICK_S = 0.002

# Stock GRBL 1.1h defaults ($100 steps/mm, $110 mm/min, $120 mm/s², ...), as flashed.
STOCK_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 0, 21: 0,
    22: 0, 23: 0, 24: 25, 25: 500, 26: 250, 27: 1, 30: 1000, 31: 0, 32: 0,
    100: 250, 101: 250, 102: 250, 110: 500, 111: 500, 112: 500, 120: 10, 121: 10, 122: 10,
    130: 200, 131: 200, 132: 200,
}
# The simulated turntable: 200-step motor, 1/16 microstepping, 4:1 belt -> 35.556 steps/degree;
# 1800 deg/min (30 °/s) top speed, 60 °/s² acceleration: a 10° move takes about 0.8 s.
TURNTABLE_SETTINGS: dict[int, float] = {**STOCK_SETTINGS, 100: 35.556, 110: 1800.0, 120: 60.0}

@dataclass
class FirmwareFaults:
    """Knobs for failures seen in the field.

    reply_delay_s : every reply is sent this late (a slow USB-serial bridge).
    drop_probability : each reply byte is lost with this probability.
    garble_probability : each reply byte is replaced by a random one with this probability.
    missed_steps_fraction : this share of every move is not made by the motor (stall, slipping
        belt); the firmware still reports the commanded position.
    """

    reply_delay_s: float = 0.0
    drop_probability: float = 0.0
    garble_probability: float = 0.0
    missed_steps_fraction: float = 0.0


@dataclass
class _Move:
    target: float         # MPos (deg) to reach
    feed: float           # deg/min
    jog: bool = False


@dataclass
class _State:
    mpos: float = 0.0
    wco: float = 0.0
    absolute: bool = True
    feed: float | None = None
    alarm: int | None = None
    critical: bool = False        # a hard or soft limit: nothing is served until a soft reset
    hold: bool = False
    homing: bool = False
    moves: deque = field(default_factory=deque)
    dwell_until: float | None = None
    reports: int = 0
    speed: float = 0.0            # deg/s, signed
    motion_mode: int = 0          # modal G0 / G1


class GrblSimulator:
    """GRBL on a pty. Use as a context manager, or ``start()`` / ``stop()``.

    Parameters
    ----------
    settings : initial ``$`` settings (default: :data:`TURNTABLE_SETTINGS`).
    faults : :class:`FirmwareFaults`.
    boot_delay_s : time from a reset to the banner (an Uno's bootloader waits about 1 s).
    reset_on_open : the board reboots when the port is opened (DTR auto-reset), losing MPos.
    home_switch_deg : physical table angle of the home switch (used by ``$H`` when ``$22=1``).
    link : optional path of a symlink kept pointing at the current pty (a stable port name).
    seed : random seed of the byte faults.
    initial_angle_deg : where the table physically stands at power-up.
    time_scale : the firmware's clock runs this many times faster than the wall clock (motion,
        dwells, boot and reply delays; the protocol, buffers and states are unchanged): a soak
        runs many scans quickly. Times given to the fault knobs are firmware seconds.
    """

    def __init__(self, settings: dict[int, float] | None = None,
                 faults: FirmwareFaults | None = None, boot_delay_s: float = 0.2,
                 reset_on_open: bool = True, home_switch_deg: float = 0.0,
                 link: str | Path | None = None, seed: int = 0, initial_angle_deg: float = 0.0,
                 time_scale: float = 1.0):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be positive, not {time_scale}")
        self.time_scale = float(time_scale)
        self._epoch = time.monotonic()
        self.settings = dict(TURNTABLE_SETTINGS if settings is None else settings)
        self.faults = faults or FirmwareFaults()
        self.boot_delay_s, self.reset_on_open = boot_delay_s, reset_on_open
        self.home_switch_deg = home_switch_deg
        self.link = Path(link) if link else None
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._state = _State()
        self._physical = float(initial_angle_deg)  # table angle (deg) the motor has really reached
        self._rx = bytearray()
        self._out: deque[tuple[float, bytes]] = deque()
        self._boot_at: float | None = None
        self._client = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self.port = self._last_port = ""
        self._offline_until: float | None = None
        self.log: list[str] = []      # lines received, for tests and `sim serve`
        self._last_advance = self._clock()

    def _clock(self) -> float:
        """Firmware time (s): the wall clock since construction, times ``time_scale``."""
        return (time.monotonic() - self._epoch) * self.time_scale

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> "GrblSimulator":
        """Open the pty and run the firmware (nothing more if it runs already)."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="grbl-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        self._close_pty()

    def __enter__(self) -> "GrblSimulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _open_pty(self, avoid: str = "") -> None:
        """A new pty; not named ``avoid`` (the name the port had before it went away: a
        replugged adapter comes back as the next ttyACMn while the old name is still held)."""
        self._master, self._slave = os.openpty()
        if os.ttyname(self._slave) == avoid:
            held = self._master, self._slave
            self._master, self._slave = os.openpty()
            for fd in held:
                os.close(fd)
        tty.setraw(self._slave)       # no echo, no line editing: bytes as on a USB-serial bridge
        attrs = termios.tcgetattr(self._slave)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        os.close(self._slave)         # keep no slave fd: master reads fail with EIO until opened
        self._slave = -1
        self._client = False
        if self.link:
            tmp = self.link.with_name(self.link.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.port)
            tmp.replace(self.link)

    def _close_pty(self) -> None:
        """The port goes away: no path while it is gone (a pty number is soon another
        process's), and the stable link removed, as udev removes a by-id link on unplug."""
        if self._master >= 0:
            os.close(self._master)
            self._master = -1
        self.port, self._last_port = "", self.port or self._last_port
        if self.link and self.link.is_symlink():
            self.link.unlink()

    # --- fault knobs --------------------------------------------------------------------------
    def disconnect(self, for_s: float) -> None:
        """The USB cable is pulled: the port vanishes (:attr:`port` is empty, ``link`` removed);
        after ``for_s`` a new one appears (a new pty path, like a replugged board that comes back
        under another name; ``link`` follows)
        and the board has rebooted (MPos lost, the table where it physically stopped)."""
        with self._lock:
            self._abort_motion()
            self._close_pty()
            self._offline_until = self._clock() + for_s

    def trigger_alarm(self, code: int = 1) -> None:
        """A hard limit (ALARM:1) or another alarm: motion stops at once, the state locks. As in
        GRBL 1.1, a hard or soft limit (1, 2) is a critical event: ``[MSG:Reset to continue]``,
        then every byte but a soft reset is ignored (not even ``?`` is answered); after the
        reset the controller is still locked until ``$X`` or ``$H``."""
        with self._lock:
            self._abort_motion()
            self._state.alarm = code
            self._send(f"ALARM:{code}")
            if code in (1, 2):
                self._state.critical = True
                self._send("[MSG:Reset to continue]")

    def power_cycle(self) -> None:
        """A spontaneous board reset (brown-out when the motor supply comes up): MPos is lost."""
        with self._lock:
            self._reboot()

    @property
    def table_angle_deg(self) -> float:
        """The physical table angle (degrees): what the platter really shows the camera."""
        with self._lock:
            self._advance(self._clock())
            return self._physical

    # --- the loop -----------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            now = self._clock()
            with self._lock:
                if self._master < 0:
                    if self._offline_until is not None and now >= self._offline_until:
                        self._offline_until = None
                        self._open_pty(avoid=self._last_port)
                    else:
                        time.sleep(TICK_S * 5)
                        continue
                self._poll_input(now)
                self._advance(now)
                self._process_lines(now)
                self._flush_output(now)
            time.sleep(TICK_S)

    def _poll_input(self, now: float) -> None:
        try:
            ready = select.select([self._master], [], [], 0)[0]
            data = os.read(self._master, 4096) if ready else b""
        except OSError:               # EIO: nobody has the port open
            if self._client:
                self._client = False
            return
        if not self._client:
            self._client = True
            self._on_open()
        for byte in data:
            self._receive(byte, now)

    def _on_open(self) -> None:
        if self.reset_on_open:
            self._reboot()
        else:
            self._send_banner()

    def _reboot(self) -> None:
        """Hardware reset: RAM state gone, settings kept (EEPROM), banner after the boot delay."""
        self._abort_motion()
        self._state = _State(alarm=0 if self.settings[22] else None)
        self._rx.clear()
        self._out.clear()
        self._boot_at = self._clock() + self.boot_delay_s

    def _send_banner(self) -> None:
        self._send("")
        self._send(BANNER)
        if self._state.alarm is not None:
            self._send("[MSG:'$H'|'$X' to unlock]")

    def _receive(self, byte: int, now: float) -> None:
        if self._boot_at is not None:
            return                    # still in the bootloader: bytes are lost
        if self._state.critical and byte != 0x18:
            return                    # halted by a limit: only a soft reset is served
        if byte == ord("?"):
            self._send(self._status_report(), now)
        elif byte == ord("!"):
            self._feed_hold()
        elif byte == ord("~"):
            self._cycle_start()
        elif byte == 0x18:
            self._soft_reset()
        elif byte == 0x85:            # jog cancel
            if self._state.moves and self._state.moves[0].jog:
                self._abort_motion()
        elif byte >= 0x80:
            pass                      # other real-time overrides: accepted, no effect here
        elif len(self._rx) < RX_BUFFER_SIZE - 1:
            self._rx.append(byte)
        # else: receive buffer overflow, the byte is lost (as on the real board)

    # --- motion -------------------------------------------------------------------------------
    def _advance(self, now: float) -> None:
        """Integrate the motion up to ``now`` (1 ms steps): accelerate at $120 up to the feed
        (capped by $110), brake along the curve that stops exactly at the target; in a feed hold,
        brake to a standstill."""
        s = self._state
        if self._boot_at is not None and now >= self._boot_at:
            self._boot_at = None
            self._send_banner()
        last = self._last_advance
        self._last_advance = now
        remaining_time = max(now - last, 0.0)
        accel = max(self.settings[120], 1e-6)
        while remaining_time > 0 and s.moves:
            h = min(remaining_time, 1e-3)
            remaining_time -= h
            move = s.moves[0]
            gap = move.target - s.mpos
            direction = 1.0 if gap > 0 else -1.0
            v = abs(s.speed)
            if s.hold:
                v = max(v - accel * h, 0.0)
            else:
                v_max = min(move.feed, self.settings[110]) / 60.0
                v_goal = min(v_max, (2 * accel * abs(gap)) ** 0.5)
                v = min(v + accel * h, v_goal) if v < v_goal else v_goal
            step = min(v * h, abs(gap))
            self._move_by(direction * step)
            s.speed = direction * v
            if abs(move.target - s.mpos) <= 1e-9 and not s.hold:
                self._move_by(move.target - s.mpos)
                s.moves.popleft()
                s.speed = 0.0
                if s.homing and not s.moves:
                    s.homing = False
                    s.mpos, s.wco, s.alarm = 0.0, 0.0, None
                    self._send("ok")

    def _move_by(self, delta: float) -> None:
        self._state.mpos += delta
        self._physical += delta * (1 - self.faults.missed_steps_fraction)

    def _current_speed(self) -> float:
        return abs(self._state.speed) * 60.0

    def _abort_motion(self) -> None:
        self._advance(self._clock())
        s = self._state
        s.moves.clear()
        s.hold = s.homing = False
        s.dwell_until = None
        s.speed = 0.0

    def _feed_hold(self) -> None:
        if self._state.moves:
            self._state.hold = True

    def _cycle_start(self) -> None:
        self._state.hold = False

    def _soft_reset(self) -> None:
        s = self._state
        moving = bool(s.moves) and abs(s.speed) > 0
        self._abort_motion()
        self._rx.clear()
        # GRBL 1.1's gc_init clears the G92 offset; MPos (the step count) survives
        self._state = _State(mpos=s.mpos, alarm=3 if moving else s.alarm)
        if moving:
            self._send("ALARM:3")
        self._send_banner()

    # --- lines --------------------------------------------------------------------------------
    def _process_lines(self, now: float) -> None:
        s = self._state
        if s.dwell_until is not None:
            if s.moves or now < s.dwell_until:
                return
            s.dwell_until = None
            self._send("ok")
        while b"\n" in self._rx or b"\r" in self._rx:
            if len(s.moves) >= PLANNER_BLOCKS - 1 or s.dwell_until is not None or s.homing:
                return                # planner full or sync pending: the line waits in the buffer
            cut = min(i for i in (self._rx.find(b"\n"), self._rx.find(b"\r")) if i >= 0)
            raw = bytes(self._rx[:cut])
            del self._rx[:cut + 1]
            line = raw.decode("ascii", "replace")
            if not line.strip():
                continue
            self.log.append(line)
            if len(raw) > LINE_BUFFER_SIZE:
                self._send("error:11")
                continue
            reply = self._execute(line.strip(), now)
            if reply:
                self._send(reply)

    def _execute(self, line: str, now: float) -> str | None:
        upper = line.upper()
        if upper.startswith("$"):
            return self._system(upper)
        return self._gcode(upper, now)

    def _system(self, line: str) -> str:
        s = self._state
        idle = not s.moves and not s.hold
        if line == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return "ok"
        if line == "$$":
            if not idle:
                return "error:8"
            for key in sorted(self.settings):
                self._send(f"${key}={_fmt_setting(key, self.settings[key])}")
            return "ok"
        if line == "$G":
            mode = "G90" if s.absolute else "G91"
            motion = "G1" if s.feed else "G0"
            self._send(f"[GC:{motion} G54 G17 G21 {mode} G94 M5 M9 T0 F{s.feed or 0:g} S0]")
            return "ok"
        if line == "$I":
            self._send("[VER:1.1h.20190825:]")
            self._send("[OPT:V,15,128]")
            return "ok"
        if line == "$#":
            for name in ("G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30"):
                self._send(f"[{name}:0.000,0.000,0.000]")
            self._send(f"[G92:{s.wco:.3f},0.000,0.000]")
            self._send("[TLO:0.000]")
            self._send("[PRB:0.000,0.000,0.000:0]")
            return "ok"
        if line == "$X":
            if s.alarm is not None:
                s.alarm = None
                self._send("[MSG:Caution: Unlocked]")
            return "ok"
        if not (idle or s.alarm is not None):
            return "error:8"
        if line == "$H":
            if not self.settings[22]:
                return "error:5"
            self._home()
            return ""                 # "ok" comes when the homing cycle ends
        if line.startswith("$J="):
            if s.alarm is not None:
                return "error:9"
            return self._jog(line[3:])
        match = re.fullmatch(r"\$(\d+)=(-?\d*\.?\d+)", line)
        if match:
            key = int(match.group(1))
            if key not in self.settings:
                return "error:3"
            self.settings[key] = float(match.group(2))
            return "ok"
        if line in ("$C", "$N", "$SLP") or line.startswith("$RST="):
            return "ok"
        return "error:3"

    def _home(self) -> None:
        s = self._state
        direction = -1.0 if int(self.settings[23]) & 1 else 1.0
        travel = (self.home_switch_deg - self._physical) * direction % 360.0
        s.moves.append(_Move(s.mpos + direction * travel, self.settings[25]))
        s.homing = True

    def _jog(self, body: str) -> str:
        words = _words(body)
        if words is None or "F" not in words or "X" not in words:
            return "error:16"
        relative = "G91" in body
        target = (self._state.mpos + words["X"]) if relative else words["X"] + self._state.wco
        self._state.moves.append(_Move(target, words["F"], jog=True))
        return "ok"

    def _queued_end(self) -> float:
        s = self._state
        return s.moves[-1].target if s.moves else s.mpos

    def _gcode(self, line: str, now: float) -> str:
        s = self._state
        line = re.sub(r"\([^)]*\)|;.*$", "", line).replace(" ", "")
        if not line:
            return "ok"
        words = _words(line)
        if words is None:
            return "error:1" if re.match(r"^[^A-Z]", line) else "error:2"
        gs = words.pop("G_list", [])
        unsupported = [g for g in gs if g not in (0, 1, 4, 17, 20, 21, 54, 90, 91, 92, 94)]
        if unsupported or set(words) - {"X", "Y", "Z", "F", "P", "N"}:
            return "error:20"
        if s.alarm is not None:
            return "error:9"
        if "F" in words:
            s.feed = words["F"]
        if 90 in gs:
            s.absolute = True
        if 91 in gs:
            s.absolute = False
        if 92 in gs:
            if "X" in words:
                s.wco = self._queued_end() - words["X"]
                s.reports = 0         # GRBL shows WCO in the next report after it changes
            return "ok"
        if 4 in gs:
            if "P" not in words:
                return "error:28"
            s.dwell_until = now + words["P"]
            return ""                 # "ok" after the motion before it is done and the dwell
        if 0 in gs or 1 in gs:
            s.motion_mode = 0 if 0 in gs else 1
        motion = s.motion_mode
        if "X" not in words:
            return "ok"
        start = self._queued_end()
        target = start + words["X"] if not s.absolute else words["X"] + s.wco
        if motion == 1 and not s.feed:
            return "error:22"
        feed = self.settings[110] if motion == 0 else s.feed
        if target != start:
            s.moves.append(_Move(target, feed))
        return "ok"

    # --- replies ------------------------------------------------------------------------------
    def _status_state(self) -> str:
        s = self._state
        if s.alarm is not None:
            return "Alarm"
        if s.homing:
            return "Home"
        if s.hold:
            return "Hold:0" if abs(s.speed) > 0 else "Hold:1"
        if s.moves:
            return "Jog" if s.moves[0].jog else "Run"
        return "Idle"

    def _status_report(self) -> str:
        s = self._state
        now = self._clock()
        self._advance(now)
        s.reports += 1
        pos = s.mpos if int(self.settings[10]) & 1 else s.mpos - s.wco
        label = "MPos" if int(self.settings[10]) & 1 else "WPos"
        fields = [self._status_state(), f"{label}:{pos:.3f},0.000,0.000",
                  f"FS:{self._current_speed():.0f},0"]
        if int(self.settings[10]) & 2:
            fields.insert(2, f"Bf:{PLANNER_BLOCKS - 1 - len(s.moves)},{RX_BUFFER_SIZE - 1 - len(self._rx)}")
        if s.reports % 10 == 1:
            fields.append(f"WCO:{s.wco:.3f},0.000,0.000")
        elif s.reports % 10 == 5:
            fields.append("Ov:100,100,100")
        return "<" + "|".join(fields) + ">"

    def _send(self, text: str, now: float | None = None) -> None:
        when = (self._clock() if now is None else now) + self.faults.reply_delay_s
        self._out.append((when, (text + "\r\n").encode("ascii")))

    def _flush_output(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            _, data = self._out.popleft()
            out = bytearray()
            for byte in data:
                if self._rng.random() < self.faults.drop_probability:
                    continue
                if self._rng.random() < self.faults.garble_probability:
                    byte = self._rng.randrange(256)
                out.append(byte)
            if not self._client:
                continue              # nobody listening: the bytes go nowhere
            try:
                os.write(self._master, bytes(out))
            except OSError:
                self._client = False


def _fmt_setting(key: int, value: float) -> str:
    return f"{int(value)}" if key < 100 and float(value).is_integer() else f"{value:.3f}"


def _words(line: str) -> dict | None:
    """G-code words of a line: {letter: value}, G numbers in 'G_list'; None if malformed."""
    words: dict = {"G_list": []}
    pos = 0
    for match in re.finditer(r"([A-Z])(-?\d*\.?\d*)", line):
        if match.start() != pos or match.group(2) in ("", "-", ".", "-."):
            return None
        pos = match.end()
        letter, value = match.group(1), float(match.group(2))
        if letter == "G":
            words["G_list"].append(int(value))
        else:
            words[letter] = value
    return words if pos == len(line) else None
