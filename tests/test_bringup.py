"""``scan2model table`` and ``scan2model camera`` against the simulated bench over the pty."""

import threading

import pytest

from acquisition.cli import main
from hardware_sim.firmware import TURNTABLE_SETTINGS, GrblSimulator


def _run(capsys, *args):
    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def sim():
    with GrblSimulator(settings={**TURNTABLE_SETTINGS, 22: 1.0, 25: 1800.0}, boot_delay_s=0.05,
                       home_switch_deg=10.0, initial_angle_deg=100.0) as s:
        yield s


def test_status_names_banner_state_and_settings(sim, capsys):
    code, out, _ = _run(capsys, "table", "--port", sim.port, "status")
    assert code == 0
    assert "Grbl 1.1h" in out and "$110 = 1800" in out and "$100 = 35.556" in out
    assert "state Alarm" in out and "'scan2model table unlock'" in out


def test_alarm_blocks_move_with_the_fix_named(sim, capsys):
    code, _, err = _run(capsys, "table", "--port", sim.port, "move", "30")
    assert code != 0 and "alarm" in err and "unlock" in err and len(err.strip().splitlines()) == 1


def test_unlock_home_zero_reset(sim, capsys):
    assert _run(capsys, "table", "--port", sim.port, "home")[0] == 0
    assert sim.table_angle_deg % 360 == pytest.approx(10.0)
    # each command opens the port, and the board reboots on open (DTR): locked again
    assert _run(capsys, "table", "--port", sim.port, "unlock")[0] == 0
    code, out, _ = _run(capsys, "table", "--port", sim.port, "reset")
    assert code == 0 and "soft reset done" in out


@pytest.mark.parametrize("rate,accel", [(900.0, 30.0), (3600.0, 120.0)])
def test_move_timing_follows_the_firmware_settings(capsys, rate, accel):
    settings = {**TURNTABLE_SETTINGS, 110: rate, 120: accel}
    with GrblSimulator(settings=settings, boot_delay_s=0.05) as sim:
        code, out, _ = _run(capsys, "table", "--port", sim.port, "status")
        assert code == 0 and f"$110 = {rate:g} " in out and f"$120 = {accel:g} " in out
        code, out, _ = _run(capsys, "table", "--port", sim.port, "move", "90", "--feed", "100000")
        assert code == 0
        assert f"above the firmware's $110 = {rate:g}" in out
        v = min(rate / 60, (90 * accel) ** 0.5)
        expected = 90 / v + v / accel
        took = float(out.split(" after ")[1].split(" s")[0])
        assert expected <= took < expected + 0.5
        assert f"F{rate:.1f}" in " ".join(sim.log)             # never above $110
        assert sim.table_angle_deg == pytest.approx(90.0)
        before = sim.table_angle_deg
        code, out, _ = _run(capsys, "table", "--port", sim.port, "move", "-30", "--relative")
        assert code == 0 and sim.table_angle_deg == pytest.approx(before - 30.0)


def test_check_steps_reports_what_the_firmware_believes(capsys):
    with GrblSimulator(settings={**TURNTABLE_SETTINGS, 110: 7200.0, 120: 360.0},
                       boot_delay_s=0.05) as sim:
        sim.faults.missed_steps_fraction = 0.02
        code, out, _ = _run(capsys, "table", "--port", sim.port, "check-steps")
        assert code == 0 and "360.000° there" in out and "+0.000° on return" in out
        assert "$100 = 35.556" in out


def test_missing_port_lists_ports_and_the_dialout_hint(capsys):
    code, _, err = _run(capsys, "table", "--port", "/dev/ttyACM9", "status")
    assert code != 0
    assert "/dev/ttyACM9 does not exist" in err and "dialout" in err
    assert "ports that exist" in err or "no serial ports" in err


def test_silent_board_times_out_saying_what_was_awaited(capsys):
    with GrblSimulator(boot_delay_s=0.05) as sim:
        sim.faults.drop_probability = 1.0
        code, _, err = _run(capsys, "table", "--port", sim.port, "status")
    assert code != 0 and "no GRBL banner" in err


def test_port_vanishing_mid_move_without_a_home_switch_stops_rather_than_guess(tmp_path, capsys):
    link = tmp_path / "ttyTABLE"
    with GrblSimulator(boot_delay_s=0.05, link=link) as sim:
        threading.Timer(1.5, sim.disconnect, kwargs={"for_s": 0.5}).start()   # mid-move
        code, out, err = _run(capsys, "table", "--port", str(link), "move", "90")
        physical = sim.table_angle_deg
    # the board rebooted mid-move and nothing tells where the table stopped: one line, the fix
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "during a move" in err and "no home switch" in err and "table zero" in err
    assert 0.0 < physical < 90.0


def test_with_a_home_switch_a_lost_port_is_recovered_exactly(tmp_path):
    from acquisition.turntable import GrblTurntable
    link = tmp_path / "ttyTABLE"
    settings = {**TURNTABLE_SETTINGS, 22: 1.0, 25: 1800.0}
    with GrblSimulator(settings=settings, boot_delay_s=0.05, link=link, home_switch_deg=0.0,
                       initial_angle_deg=200.0) as sim:
        table = GrblTurntable(str(link), home_on_open=True).open()
        table.move_to(20.0)
        table.zero()                                      # work zero at physical 20°
        threading.Timer(0.5, sim.disconnect, kwargs={"for_s": 0.5}).start()
        status = table.move_to(90.0)
        table.close()
        assert table.reconnects == 1
        assert status.wpos == pytest.approx(90.0)
        assert sim.table_angle_deg % 360 == pytest.approx(110.0, abs=0.01)   # physically right


def test_camera_info_and_snapshot(tmp_path, capsys):
    code, out, _ = _run(capsys, "camera", "--backend", "sim", "info")
    assert code == 0 and "baseline 75.0 mm" in out and "minimum depth 174 mm" in out
    target = tmp_path / "depth.png"
    code, out, _ = _run(capsys, "camera", "--backend", "sim", "snapshot", str(target))
    assert code == 0 and "% valid pixels" in out
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_depthai_warns_of_usb_only_for_a_command_that_may_open_an_oak_d(tmp_path):
    """depthai warns as it loads that USB is unavailable (here, in a container, always). A
    command that opens no OAK-D (the sim's camera makes genuine depthai frames) loads it with
    its log at errors: the README's sim scan, a refit, the camera on the sim backend. One that
    may open an OAK-D (the depthai backend named on the command line or in the config, a
    resumed scan of such a config, or a config it cannot read) keeps depthai's warnings."""
    import argparse
    import json
    import os
    import subprocess
    import sys

    from acquisition.cli import _opens_an_oak_d
    from acquisition.config import write_config_variant

    env = {k: v for k, v in os.environ.items() if k != "DEPTHAI_LEVEL"}
    run = subprocess.run([sys.executable, "-m", "acquisition.cli", "camera", "--backend", "sim",
                          "info"], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "baseline 75.0 mm" in run.stdout
    assert "USB" not in run.stderr and "depthai" not in run.stderr, run.stderr

    oak = write_config_variant(tmp_path / "oak.toml", {"backend": '"depthai"'})
    session = tmp_path / "session"
    session.mkdir()
    (session / "manifest.json").write_text(json.dumps({"config": {"source": str(oak)}}))

    def opens(command, **given):
        fields = {"config": None, "resume": None, "backend": None, **given}
        return _opens_an_oak_d(argparse.Namespace(command=command, **fields))

    assert not opens("scan") and not opens("calibrate") and not opens("refit")
    assert not opens("camera", backend="sim") and not opens("fit", config=str(oak))
    assert opens("scan", config=str(oak)) and opens("calibrate", config=str(oak))
    assert opens("camera", backend="depthai") and opens("scan", resume=str(session))
    assert opens("scan", config=str(tmp_path / "missing.toml"))


def test_a_new_scan_homes_its_table_before_it_loads_the_rest_and_only_once(tmp_path):
    """``scan`` opens the turntable first, before the camera library, the simulated world and
    the modelling code load (about 1.5 s of imports, while the table homes: seconds at its seek
    rate), and the scan takes that table over: one homing cycle, the views captured at their
    angles. (``open_table`` is wrapped to see what was loaded when it was called; it runs.)"""
    import json
    import os
    import subprocess
    import sys

    from conftest import station_config

    config = station_config(tmp_path, views=3, max_views=0, time_scale=5.0)
    out = tmp_path / "scan"
    code = f"""
import sys
import acquisition.devices as devices
opened, open_table = [], devices.open_table
def watched(config, part=None):
    heavy = [m for m in ("depthai", "open3d", "scipy.spatial", "hardware_sim.world",
                         "fitting.segmentation", "acquisition.scan") if m in sys.modules]
    opened.append((heavy, open_table(config, part)))
    return opened[-1][1]
devices.open_table = watched
from acquisition.cli import main
code = main(["scan", "--config", {str(config)!r}, "--out", {str(out)!r}, "--capture-only"])
print(code, [heavy for heavy, _ in opened], [t.firmware.log.count("$H") for _, t in opened])
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "DEPTHAI_LEVEL": "error"})
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().splitlines()[-1] == "0 [[]] [1]"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "captured" and manifest["views_done"] == [0, 1, 2]
    log = (out / "scan.log").read_text()
    assert all(f"view {i} at {a:.3f}° (table reports {a:.3f}°)" in log
               for i, a in enumerate([0.0, 120.0, 240.0]))
