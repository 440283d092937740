"""The GRBL turntable driver against the simulated firmware, through the real pty."""

import threading
import time

import pytest

from acquisition.errors import (PortBusy, PortNotFound, TurntableAlarm, TurntableError,
                                TurntableTimeout)
from acquisition.turntable import GrblTurntable, parse_status
from hardware_sim.firmware import TURNTABLE_SETTINGS, GrblSimulator


@pytest.fixture
def sim():
    with GrblSimulator(boot_delay_s=0.05) as s:
        yield s


def test_open_reads_banner_and_settings(sim):
    with GrblTurntable(sim.port) as table:
        assert table.banner.startswith("Grbl 1.1h")
        assert table.settings[110] == TURNTABLE_SETTINGS[110]
        assert table.status().state == "Idle"


@pytest.mark.parametrize("rate,accel", [(1800.0, 60.0), (720.0, 30.0)])
def test_move_waits_for_idle_at_target_with_firmware_timing(rate, accel):
    settings = {**TURNTABLE_SETTINGS, 110: rate, 120: accel}
    with GrblSimulator(settings=settings, boot_delay_s=0.05) as sim, GrblTurntable(sim.port) as table:
        start = time.monotonic()
        status = table.move_to(45.0, feed_deg_min=10 * rate)     # asks too much: capped at $110
        took = time.monotonic() - start
        assert status.state == "Idle" and status.wpos == pytest.approx(45.0)
        assert sim.table_angle_deg == pytest.approx(45.0)
        expected = table.move_time_s(45.0)
        assert expected <= took < expected + 0.5            # sync by G4, then ? at 5 Hz
        assert f"F{rate:.1f}" in sim.log[-2]                 # never a feed above $110


def test_zero_and_relative_moves(sim):
    with GrblTurntable(sim.port) as table:
        table.move_to(30.0)
        table.zero()
        assert table.status().wpos == pytest.approx(0.0)
        assert table.status().mpos == pytest.approx(30.0)
        table.move_by(15.0)
        assert table.status().wpos == pytest.approx(15.0)
        assert sim.table_angle_deg == pytest.approx(45.0)


def test_error_replies_are_typed_with_grbl_meaning(sim):
    with GrblTurntable(sim.port) as table:
        with pytest.raises(TurntableError, match="error:20 \\(unsupported or invalid g-code"):
            table.command("G5 X1")


@pytest.mark.parametrize("report_mask", [0, 1])       # WPos reports; MPos reports
def test_a_hard_limit_is_typed_and_unlock_resets_and_keeps_the_work_angles(report_mask):
    settings = {**TURNTABLE_SETTINGS, 10: float(report_mask)}
    with GrblSimulator(settings=settings, boot_delay_s=0.05) as sim, GrblTurntable(sim.port) as table:
        table.set_work_position(100.0)            # work = machine + 100
        threading.Timer(0.4, sim.trigger_alarm, (1,)).start()
        with pytest.raises(TurntableAlarm, match="hard limit.*unlock"):
            table.move_to(190.0)                   # the limit switch trips on the way
        with pytest.raises(TurntableAlarm, match="soft reset"):
            table.status()                         # halted: GRBL answers nothing but a reset
        stopped = sim.table_angle_deg
        table.unlock()                             # soft reset, then $X; G92 set again
        assert table.status().wpos == pytest.approx(stopped + 100.0, abs=1e-3)
        table.move_to(110.0)
        assert sim.table_angle_deg == pytest.approx(10.0, abs=1e-3)


def test_starts_locked_is_unlocked_on_open():
    settings = {**TURNTABLE_SETTINGS, 22: 1.0}
    with GrblSimulator(settings=settings, boot_delay_s=0.05) as sim:
        with GrblTurntable(sim.port) as table:
            assert table.status().state == "Idle"


def test_home_on_open_with_a_home_switch():
    settings = {**TURNTABLE_SETTINGS, 22: 1.0, 25: 1800.0}
    with GrblSimulator(settings=settings, boot_delay_s=0.05, home_switch_deg=20.0) as sim:
        with GrblTurntable(sim.port, home_on_open=True) as table:
            assert table.status().mpos == 0.0
            assert sim.table_angle_deg % 360 == pytest.approx(20.0)


def test_opened_without_waiting_the_table_homes_while_the_caller_goes_on():
    """open(wait=False) returns once $H is sent (the station starts its camera meanwhile);
    ready() waits for the cycle and reads $$; a close before that stops the table."""
    settings = {**TURNTABLE_SETTINGS, 22: 1.0, 25: 1800.0}        # seeks at 30°/s: 3 s to 90°
    with GrblSimulator(settings=settings, boot_delay_s=0.05, home_switch_deg=90.0) as sim:
        table = GrblTurntable(sim.port, home_on_open=True).open(wait=False)
        assert sim.table_angle_deg % 360 < 60.0 and not table.settings   # still on its way
        table.ready()
        assert sim.table_angle_deg % 360 == pytest.approx(90.0)
        assert table.settings[25] == 1800.0 and table.status().mpos == 0.0
        assert table.homing_s >= 3.0                   # the cycle's seek, timed $H to ok
        homed = table.homing_s
        table.move_to(-60.0)                           # 60° short of the switch
        assert table.homing_s == homed                 # a move is not a homing cycle
        table.close()
        time.sleep(0.3)                                # (the board sees the port closed)
        table = GrblTurntable(sim.port, home_on_open=True).open(wait=False)
        assert not table.settings                      # homing, not yet answered
        table.close()                                  # a soft reset stops the cycle
        time.sleep(0.3)
        stopped = sim.table_angle_deg % 360
        time.sleep(0.5)
        assert sim.table_angle_deg % 360 == pytest.approx(stopped) and stopped < 80.0


def test_missing_port_lists_the_ports_that_exist():
    with pytest.raises(PortNotFound, match="/dev/ttyNOPE does not exist; .*(ports that exist|no serial ports)"):
        GrblTurntable("/dev/ttyNOPE").open()


def test_busy_port(sim):
    with GrblTurntable(sim.port):
        with pytest.raises(PortBusy, match="in use by another program"):
            GrblTurntable(sim.port).open()


def test_silent_device_times_out_with_what_was_awaited(sim):
    sim.faults.drop_probability = 1.0
    with pytest.raises(TurntableTimeout, match="no GRBL banner .* within 1 s"):
        GrblTurntable(sim.port, boot_timeout_s=1.0).open()


def test_slow_replies_within_the_timeout(sim):
    sim.faults.reply_delay_s = 0.3
    with GrblTurntable(sim.port) as table:
        assert table.move_to(5.0).wpos == pytest.approx(5.0)


def test_garbled_status_reports_are_asked_again(sim):
    with GrblTurntable(sim.port) as table:
        sim.faults.garble_probability = 0.02
        for target in (10.0, 20.0, 30.0):
            try:
                assert table.move_to(target).wpos == pytest.approx(target)
            except (TurntableTimeout, TurntableError):
                pass                  # a garbled 'ok' may be lost: a clear error, never a hang
        sim.faults.garble_probability = 0.0
        assert table.move_to(40.0).wpos == pytest.approx(40.0)


def test_port_lost_mid_move_is_reopened_and_position_restored(tmp_path):
    link = tmp_path / "ttyTABLE"
    with GrblSimulator(boot_delay_s=0.05, link=link) as sim:
        table = GrblTurntable(str(link)).open()
        table.move_to(30.0)
        sim.disconnect(for_s=0.8)          # cable pulled while idle at 30°
        status = table.move_to(60.0)       # reopened, work offset restored, move done
        assert table.reconnects == 1
        assert status.wpos == pytest.approx(60.0)
        assert sim.table_angle_deg == pytest.approx(60.0)
        table.close()


def test_reset_in_motion_raises_the_alarm(sim):
    with GrblTurntable(sim.port) as table:
        table.command("G1 X90 F1800")
        time.sleep(0.3)
        table._write(b"\x18")
        with pytest.raises(TurntableAlarm, match="ALARM:3|alarm"):
            table.command("G1 X0 F1800")


@pytest.mark.parametrize("report_mask", [0, 1, 3])    # WPos; MPos; MPos with Bf: fields
def test_stock_grbl_defaults_and_report_formats(report_mask):
    from hardware_sim.firmware import STOCK_SETTINGS
    settings = {**STOCK_SETTINGS, 10: float(report_mask)}
    with GrblSimulator(settings=settings, boot_delay_s=0.05) as sim, GrblTurntable(sim.port) as table:
        assert table.settings[110] == 500.0 and table.settings[120] == 10.0
        table.zero()
        status = table.move_to(5.0, feed_deg_min=2000.0)           # capped at the stock 500
        assert status.wpos == pytest.approx(5.0)
        assert sim.table_angle_deg == pytest.approx(5.0)
        assert "F500.0" in " ".join(sim.log)
        if report_mask & 2:
            assert "Bf:" in status.raw


@pytest.mark.parametrize("line,state,mpos,wpos,feed", [
    # GRBL 1.1 as documented ($10=1 default, WCO every 10-30 reports, Ov after a change)
    ("<Idle|MPos:12.500,0.000,0.000|FS:0,0|WCO:2.500,0.000,0.000>", "Idle", 12.5, 10.0, 0.0),
    ("<Run|MPos:12.500,0.000,0.000|FS:500,0|Ov:100,100,100>", "Run", 12.5, 10.0, 500.0),
    ("<Hold:0|MPos:12.500,0.000,0.000|Bf:15,128|FS:0,0|Pn:XZ|WCO:2.500,0.000,0.000>",
     "Hold:0", 12.5, 10.0, 0.0),
    ("<Jog|WPos:10.000,0.000,0.000|Bf:15,128|F:500|Ln:42>", "Jog", 12.5, 10.0, 500.0),
    # fields in another order (grblHAL, FluidNC), WCO before the position, A: accessories
    ("<Idle|FS:0,0|WCO:2.500,0.000,0.000|MPos:12.500,0.000,0.000|A:SF>", "Idle", 12.5, 10.0, 0.0),
    ("<Alarm|Pn:X|WPos:10.000,0.000,0.000|FS:0,0>", "Alarm", 12.5, 10.0, 0.0),
    ("<Door:1|Ov:100,100,100|MPos:12.500,0.000,0.000|FS:0,0>", "Door:1", 12.5, 10.0, 0.0),
])
def test_status_reports_in_any_field_order(line, state, mpos, wpos, feed):
    known = 0.0 if "WCO:" in line else 2.5          # a report with WCO: sets the offset itself
    status, wco = parse_status(line, known)
    assert (status.state, status.mpos, status.wpos, status.feed, wco) == (state, mpos, wpos, feed, 2.5)


@pytest.mark.parametrize("line", ["<Idle|FS:0,0>", "<Idle|MPos:1.2.3|FS:0,0>", "Idle|MPos:0,0,0>",
                                  "<Id\x00le|MPos:0.000,0.000,0.000|FS:0,0"])
def test_garbled_or_position_less_reports_are_refused(line):
    assert parse_status(line, 0.0) is None
