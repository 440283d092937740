"""The simulated GRBL firmware, driven through pyserial over its pty as a real board would be."""

import time

import pytest
import serial

from hardware_sim.firmware import BANNER, GrblSimulator


def _open(sim, timeout=1.0):
    port = serial.Serial(sim.port, 115200, timeout=timeout)
    banner = port.read_until(BANNER.encode() + b"\r\n")
    assert BANNER.encode() in banner, banner
    return port


def _line(port):
    return port.readline().decode("ascii", "replace").strip()


def _command(port, text):
    port.write(text.encode() + b"\n")
    lines = []
    while True:
        line = _line(port)
        assert line, f"no reply to {text!r} (got {lines})"
        lines.append(line)
        if line == "ok" or line.startswith("error:") or line.startswith("ALARM:"):
            return lines


def _status(port):
    port.write(b"?")
    line = _line(port)
    assert line.startswith("<") and line.endswith(">"), line
    fields = line[1:-1].split("|")
    out = {"state": fields[0]}
    for f in fields[1:]:
        key, value = f.split(":")
        out[key] = [float(v) for v in value.split(",")]
    return out


def _wait_idle(port, timeout=10.0):
    """Poll ? at 20 Hz; returns (seconds until Idle, states seen)."""
    start, states = time.monotonic(), []
    while time.monotonic() - start < timeout:
        s = _status(port)
        states.append(s)
        if s["state"] == "Idle":
            return time.monotonic() - start, states
        time.sleep(0.05)
    raise AssertionError(f"not Idle after {timeout} s: {states[-1]}")


def _move_time(distance, max_rate_deg_min, accel):
    """Trapezoidal (or triangular) profile from rest to rest."""
    v = min(max_rate_deg_min / 60.0, (distance * accel) ** 0.5)
    return distance / v + v / accel


@pytest.fixture
def sim():
    with GrblSimulator(boot_delay_s=0.05) as s:
        yield s


def test_banner_on_open_after_the_boot_delay():
    with GrblSimulator(boot_delay_s=0.4) as sim:
        start = time.monotonic()
        port = _open(sim, timeout=2.0)
        assert time.monotonic() - start >= 0.35
        port.close()


def test_settings_report_and_change(sim):
    port = _open(sim)
    lines = _command(port, "$$")
    settings = dict(line.split("=") for line in lines[:-1])
    assert float(settings["$110"]) == 1800.0 and float(settings["$120"]) == 60.0
    assert _command(port, "$110=900") == ["ok"]
    assert "$110=900.000" in _command(port, "$$")
    assert _command(port, "$I")[0].startswith("[VER:1.1h")
    assert _command(port, "$99=1") == ["error:3"]


@pytest.mark.parametrize("rate,accel,distance", [(1800.0, 60.0, 30.0), (600.0, 20.0, 10.0)])
def test_move_timing_follows_max_rate_and_acceleration(sim, rate, accel, distance):
    port = _open(sim)
    _command(port, f"$110={rate}")
    _command(port, f"$120={accel}")
    assert _command(port, f"G90 G1 X{distance} F{rate * 2}") == ["ok"]   # feed capped at $110
    seconds, states = _wait_idle(port)
    expected = _move_time(distance, rate, accel)
    assert abs(seconds - expected) < 0.1, (seconds, expected)   # polled at 20 Hz
    assert states[0]["state"] == "Run"
    positions = [s["MPos"][0] for s in states]
    assert positions == sorted(positions) and positions[-1] == pytest.approx(distance)
    assert max(s["FS"][0] for s in states) <= rate + 1e-6
    assert sim.table_angle_deg == pytest.approx(distance)


def test_dwell_answers_only_after_the_motion(sim):
    port = _open(sim, timeout=5.0)
    _command(port, "G90 G1 X30 F1800")
    start = time.monotonic()
    assert _command(port, "G4 P0.01") == ["ok"]
    assert time.monotonic() - start > 0.9 * _move_time(30, 1800, 60)
    assert _status(port)["state"] == "Idle"


def test_relative_moves_and_work_offset(sim):
    port = _open(sim, timeout=3.0)             # the dwell answers after the 1 s move
    _command(port, "G92 X0")
    _command(port, "G91 G0 X15")
    _command(port, "G4 P0")
    _command(port, "G90")
    assert _status(port)["MPos"][0] == pytest.approx(15.0)
    _command(port, "G92 X0")          # work zero here: absolute X5 is machine 20
    _command(port, "G1 X5 F1800")
    _command(port, "G4 P0")
    s = _status(port)
    assert s["MPos"][0] == pytest.approx(20.0)


@pytest.mark.parametrize("line,error", [("G1 X10", "error:22"), ("G5 X1", "error:20"),
                                        ("X1.2.3", "error:2"), ("M3", "error:20"),
                                        ("G4", "error:28"), ("$Q", "error:3")])
def test_errors(sim, line, error):
    port = _open(sim)
    assert _command(port, line) == [error]


def test_long_line_is_refused(sim):
    port = _open(sim)
    assert _command(port, "G1 X1 F100 " + "(" + "x" * 90 + ")") == ["error:11"]


def test_receive_buffer_overflow_loses_bytes(sim):
    port = _open(sim)
    lines = [f"G92 X{i}" for i in range(40)]        # 320 bytes in one burst
    port.write("".join(l + "\n" for l in lines).encode())
    time.sleep(0.5)
    replies = port.read(10000).decode().split()
    assert 0 < replies.count("ok") < len(lines)


def test_feed_hold_and_resume(sim):
    port = _open(sim)
    _command(port, "G1 X60 F1800")
    time.sleep(0.5)
    port.write(b"!")
    time.sleep(0.02)
    assert _status(port)["state"] in ("Hold:0", "Hold:1")
    time.sleep(0.7)                    # 30 °/s brakes in 0.5 s at 60 °/s²
    held = _status(port)
    assert held["state"] == "Hold:1" and 0 < held["MPos"][0] < 60
    time.sleep(0.3)
    assert _status(port)["MPos"][0] == held["MPos"][0]
    port.write(b"~")
    _wait_idle(port)
    assert _status(port)["MPos"][0] == pytest.approx(60.0)


def test_soft_reset_during_motion_raises_alarm_3_and_keeps_mpos(sim):
    port = _open(sim)
    _command(port, "G1 X90 F1800")
    time.sleep(0.6)
    port.write(b"\x18")
    text = port.read_until(b"unlock]\r\n").decode()
    assert "ALARM:3" in text and BANNER in text and "[MSG:'$H'|'$X' to unlock]" in text
    s = _status(port)
    assert s["state"] == "Alarm" and 0 < s["MPos"][0] < 90
    assert _command(port, "G1 X0") == ["error:9"]
    assert _command(port, "$X") == ["[MSG:Caution: Unlocked]", "ok"]
    assert _status(port)["state"] == "Idle"


def test_soft_reset_when_idle_gives_the_banner_only(sim):
    port = _open(sim)
    port.write(b"\x18")
    text = port.read_until(BANNER.encode() + b"\r\n").decode()
    assert BANNER in text and "ALARM" not in text
    assert _status(port)["state"] == "Idle"


def test_a_hard_limit_halts_until_a_reset_then_locks_until_unlocked(sim):
    port = _open(sim, timeout=0.3)
    _command(port, "G92 X0")
    _command(port, "G1 X90 F1800")
    time.sleep(0.3)
    sim.trigger_alarm(1)
    assert [_line(port), _line(port)] == ["ALARM:1", "[MSG:Reset to continue]"]
    angle = sim.table_angle_deg
    time.sleep(0.2)
    assert sim.table_angle_deg == angle            # motion stopped at once
    port.write(b"?$X\nG1 X0\n")                   # GRBL 1.1 serves nothing but a reset now
    assert _line(port) == ""
    port.write(b"\x18")
    text = port.read_until(b"unlock]\r\n").decode()
    assert BANNER in text and "[MSG:'$H'|'$X' to unlock]" in text
    s = _status(port)
    assert s["state"] == "Alarm" and s["MPos"][0] == pytest.approx(angle, abs=1e-3)
    assert "[G92:0.000,0.000,0.000]" in _command(port, "$#")     # a reset clears G92
    assert _command(port, "G1 X0") == ["error:9"]
    _command(port, "$X")
    assert _command(port, "G1 X0") == ["error:22"]               # the feed went with the reset
    assert _command(port, "G1 X0 F1800") == ["ok"]


def test_other_alarms_lock_without_halting(sim):
    port = _open(sim)
    sim.trigger_alarm(9)                           # homing fail: locked, still answering
    assert _line(port) == "ALARM:9"
    assert _status(port)["state"] == "Alarm"
    assert _command(port, "G1 X10 F1800") == ["error:9"]
    _command(port, "$X")
    assert _command(port, "G1 X10 F1800") == ["ok"]


def test_homing(tmp_path):
    settings = {**GrblSimulator().settings, 22: 1.0, 25: 1800.0}
    with GrblSimulator(settings=settings, boot_delay_s=0.05, home_switch_deg=40.0) as sim:
        port = serial.Serial(sim.port, timeout=5.0)
        text = port.read_until(b"unlock]\r\n").decode()
        assert "[MSG:'$H'|'$X' to unlock]" in text
        assert _status(port)["state"] == "Alarm"
        assert _command(port, "$H") == ["ok"]
        s = _status(port)
        assert s["state"] == "Idle" and s["MPos"][0] == 0.0
        assert sim.table_angle_deg % 360 == pytest.approx(40.0)


def test_homing_disabled_is_an_error(sim):
    port = _open(sim)
    assert _command(port, "$H") == ["error:5"]


def test_reply_delay_knob(sim):
    port = _open(sim)
    sim.faults.reply_delay_s = 0.25
    start = time.monotonic()
    assert _command(port, "G90") == ["ok"]
    assert time.monotonic() - start >= 0.25


def test_dropped_and_garbled_bytes_knobs(sim):
    port = _open(sim, timeout=0.3)
    sim.faults.drop_probability = 1.0
    port.write(b"G90\n")
    assert port.read(100) == b""
    sim.faults.drop_probability = 0.0
    sim.faults.garble_probability = 0.5
    port.write(b"$$\n")
    time.sleep(0.3)
    text = port.read(5000)
    assert text and b"$110=1800.000" not in text


def test_missed_steps_knob(sim):
    port = _open(sim)
    sim.faults.missed_steps_fraction = 0.1
    _command(port, "G1 X30 F1800")
    _wait_idle(port)
    assert _status(port)["MPos"][0] == pytest.approx(30.0)     # the firmware believes it arrived
    assert sim.table_angle_deg == pytest.approx(27.0)          # the table did not


def test_port_vanishes_mid_move_and_comes_back(tmp_path):
    link = tmp_path / "ttyGRBL"
    with GrblSimulator(boot_delay_s=0.05, link=link) as sim:
        port = serial.Serial(str(link), timeout=1.0)
        port.read_until(BANNER.encode() + b"\r\n")
        _command(port, "G1 X90 F1800")
        time.sleep(0.5)
        sim.disconnect(for_s=0.5)
        with pytest.raises(serial.SerialException):
            port.write(b"?")
            port.read(10)
            port.write(b"?")
            port.read(10)
        port.close()
        stopped_at = sim.table_angle_deg
        assert 0 < stopped_at < 90
        time.sleep(0.8)
        port = _open_link(link)
        s = _status(port)
        assert s["state"] == "Idle" and s["MPos"][0] == 0.0     # the board rebooted
        assert sim.table_angle_deg == pytest.approx(stopped_at)  # the table stayed


def _open_link(link):
    port = serial.Serial(str(link), timeout=1.0)
    assert BANNER.encode() in port.read_until(BANNER.encode() + b"\r\n")
    return port


def test_power_cycle_knob(sim):
    port = _open(sim)
    _command(port, "G1 X10 F1800")
    _wait_idle(port)
    sim.power_cycle()
    assert BANNER.encode() in port.read_until(BANNER.encode() + b"\r\n")
    assert _status(port)["MPos"][0] == 0.0
    assert sim.table_angle_deg == pytest.approx(10.0)
