"""Faults the soak meets, one by one against the real parts: a board that reboots under the driver
(a power dip), a port that comes back under another name, the camera's link dropping in a
capture, a full disk at the write layer, two processes on one session, a damaged view found on
resume, the time-scaled firmware and the fault schedule's config."""

import errno
import threading
import time

import numpy as np
import pytest

from acquisition.camera import CaptureSettings, SimCamera
from acquisition.config import load_config, write_config_variant
from acquisition.durable import atomic_write, write_faults
from acquisition.errors import ConfigError, SessionError, StorageError, TurntableReset
from acquisition.session import ScanSession
from acquisition.turntable import GrblTurntable
from hardware_sim.depth_camera import DepthPhysics, SimDepthCamera
from hardware_sim.firmware import TURNTABLE_SETTINGS, GrblSimulator
from hardware_sim.parts import make_part
from hardware_sim.world import World

HOMING = {**TURNTABLE_SETTINGS, 22: 1.0, 25: 1800.0}


def test_a_board_reset_mid_move_is_noticed_and_the_table_homed_back_to_its_angle():
    with GrblSimulator(settings=HOMING, boot_delay_s=0.5, initial_angle_deg=200.0,
                       time_scale=10.0) as sim:          # homing turns one way: time-scaled
        table = GrblTurntable(sim.port, home_on_open=True).open()
        table.move_to(20.0)
        table.zero()                                      # work zero at physical 20°
        threading.Timer(0.1, sim.power_cycle).start()     # the port stays; GRBL reboots
        status = table.move_to(90.0)
        table.close()
    assert table.reconnects == 1
    assert status.wpos == pytest.approx(90.0)
    assert sim.table_angle_deg % 360 == pytest.approx(110.0, abs=0.03)    # one step: 0.028°


def test_a_board_reset_without_a_home_switch():
    with GrblSimulator(boot_delay_s=0.05) as sim:
        table = GrblTurntable(sim.port).open()
        table.move_to(30.0)
        sim.power_cycle()                 # idle at 30°: the table cannot have turned
        time.sleep(0.2)
        assert table.move_to(60.0).wpos == pytest.approx(60.0)
        assert sim.table_angle_deg == pytest.approx(60.0, abs=0.03)
        threading.Timer(0.4, sim.power_cycle).start()    # mid-move: the angle is unknown
        with pytest.raises(TurntableReset, match="during a move .* no home switch"):
            table.move_to(120.0)
        table.close()


def test_a_port_back_under_another_name_is_found_again():
    # homing after the reboot turns the table one way to its switch: a time-scaled firmware
    with GrblSimulator(settings=HOMING, boot_delay_s=0.5, time_scale=10.0) as sim:
        old = sim.port
        table = GrblTurntable(old, home_on_open=True, locate=lambda: sim.port).open()
        table.move_to(10.0)
        threading.Timer(0.05, sim.disconnect, kwargs={"for_s": 5.0}).start()
        status = table.move_to(100.0)
        table.close()
        assert table.port == sim.port != old
    assert status.wpos == pytest.approx(100.0)
    assert sim.table_angle_deg % 360 == pytest.approx(100.0, abs=0.03)


def test_a_port_lost_while_homing_on_open_is_opened_again(caplog):
    with GrblSimulator(settings=HOMING, boot_delay_s=0.5, initial_angle_deg=200.0,
                       time_scale=10.0) as sim:
        threading.Timer(0.2, sim.disconnect, kwargs={"for_s": 3.0}).start()   # mid-homing
        table = GrblTurntable(sim.port, home_on_open=True, locate=lambda: sim.port).open()
        status = table.move_to(30.0)
        table.close()
    assert "while opening; opening again" in caplog.text
    assert status.wpos == pytest.approx(30.0)
    assert sim.table_angle_deg % 360 == pytest.approx(30.0, abs=0.03)


def test_the_camera_link_dropping_mid_view_gives_a_whole_view_of_later_frames():
    sim = SimDepthCamera(World(make_part("stepped_block")), lambda: 20.0,
                         physics=DepthPhysics(fps=30.0))
    camera = SimCamera(sim, CaptureSettings(frames=6, settle_s=0.0)).start()
    try:
        dropped = []
        timer = threading.Timer(0.08, lambda: (dropped.append(time.monotonic()),
                                               sim.disconnect(0.5)))
        timer.start()
        view = camera.capture_view()
        timer.join()
    finally:
        camera.stop()
    assert camera.reconnects == 1 and len(view.sequences) == 6
    # every frame of the view was exposed after the link came back
    assert min(view.timestamps_s) > dropped[0] + 0.5


def test_a_full_disk_is_one_line_naming_the_file_and_nothing_written_is_lost(tmp_path):
    target = tmp_path / "manifest.json"
    atomic_write(target, b"before")
    with write_faults(lambda path: OSError(errno.ENOSPC, "No space left on device", str(path))):
        with pytest.raises(StorageError, match=r"cannot write .*manifest.json: No space left on "
                                               r"device \[ENOSPC\]; the disk is full"):
            atomic_write(target, b"after")
    assert target.read_bytes() == b"before" and sorted(tmp_path.iterdir()) == [target]
    atomic_write(target, b"after")                       # the fault's window is over
    assert target.read_bytes() == b"after"


def test_a_second_process_on_a_session_is_refused(tmp_path):
    first = ScanSession.create(tmp_path / "s", {}, [0.0, 90.0], {}, None)
    first.lock()
    second = ScanSession.open(tmp_path / "s")
    with pytest.raises(SessionError, match="in use by another scan"):
        second.lock()
    first.unlock()
    second.lock()                                       # free once the first has let go
    second.unlock()


def test_a_damaged_view_found_on_resume_is_set_aside_and_captured_again(tmp_path):
    from acquisition.camera import View
    session = ScanSession.create(tmp_path / "s", {}, [0.0, 90.0, 180.0], {}, None)
    view = View(np.full((4, 5), 300.0, np.float32), np.full((4, 5), 2, np.uint8), np.eye(3),
                [1, 2], [0.0, 0.1])
    for i in range(3):
        session.write_view(i, view, 90.0 * i, 90.0 * i)
    data = session.view_path(1).read_bytes()
    session.view_path(1).write_bytes(data[:len(data) // 2])     # a disk that lost its end
    again = ScanSession.open(tmp_path / "s")
    assert again.set_aside_damaged() == [1]
    assert again.views_to_do() == [1] and again.manifest["views_done"] == [0, 2]
    assert (again.views_dir / "0001.npz.damaged").is_file()


def test_time_scale_runs_the_firmware_faster_with_the_same_protocol():
    with GrblSimulator(boot_delay_s=0.05, time_scale=10.0) as sim:
        table = GrblTurntable(sim.port).open()
        start = time.monotonic()
        status = table.move_to(180.0)
        wall = time.monotonic() - start
        predicted = table.move_time_s(180.0)            # 6.5 s at 30 °/s and 60 °/s²
        table.close()
    assert status.wpos == pytest.approx(180.0) and sim.table_angle_deg == pytest.approx(180.0)
    assert wall < predicted / 3                          # ~0.65 s + the 5 Hz polling


def test_a_fault_schedule_is_checked_when_the_config_is_read(tmp_path):
    good = write_config_variant(tmp_path / "good.toml", {"time_scale": 20.0},
                                '\n[[sim.faults]]\nkind = "board_reset"\nat_s = 3.0\n')
    config = load_config(good)
    assert config.sim.time_scale == 20.0
    assert [(e.kind, e.at_s) for e in config.sim.faults] == [("board_reset", 3.0)]
    bad = write_config_variant(tmp_path / "bad.toml", {},
                               '\n[[sim.faults]]\nkind = "meteor"\nat_s = 1.0\n')
    with pytest.raises(ConfigError, match="unknown fault kind 'meteor'; known: port_lost"):
        load_config(bad)
