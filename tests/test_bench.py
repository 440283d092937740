"""The simulated bench as a whole: geometry is consistent (what the camera sees at the table's
physical angle, mapped by the true poses, lies on the part), the ground truth written for a scan,
and ``scan2model sim serve``."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import serial

from hardware_sim.bench import SimulatedBench
from hardware_sim.firmware import BANNER
from hardware_sim.settings import FirmwareSettings, SimSettings
from hardware_sim.truth import truth_primitive


def _back_project(depth, k):
    v, u = np.nonzero(depth)
    z = depth[v, u].astype(float)
    return np.column_stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])


def _distance_to_bench(bench, points_part):
    """Distance of part-frame points to the nearest true surface or to the platter top."""
    truth = bench.truth([])
    d = [np.abs(truth_primitive(s).distances(points_part)) for s in truth["surfaces"]]
    r = np.linalg.norm(points_part[:, :2], axis=1)
    w = bench.settings.world
    top = np.where(r <= w.platter_radius_mm, np.abs(points_part[:, 2]), np.inf)
    rim = np.where((points_part[:, 2] <= 0) & (points_part[:, 2] >= -w.platter_thickness_mm),
                   np.abs(r - w.platter_radius_mm), np.inf)
    return np.min(np.vstack(d + [top, rim]), axis=0)


@pytest.mark.parametrize("part", ["countersunk_block", "l_bracket"])
def test_what_the_camera_sees_lies_on_the_part_at_the_true_pose(part):
    bench = SimulatedBench(SimSettings(seed=3), part=part)
    for angle in (0.0, 137.0):
        depth = bench.camera.render(angle, ideal=True)
        pts = _back_project(depth, bench.camera.intrinsics)
        to_part = bench.world.camera_to_part(angle)
        in_part = pts @ to_part[:3, :3].T + to_part[:3, 3]
        dist = _distance_to_bench(bench, in_part)
        # ideal depth is rounded to whole millimetres along the ray: ≤ 0.5 mm (+ grazing slack)
        assert np.percentile(dist, 99) < 0.6
        on_part = (in_part[:, 2] > 1.0).sum()
        assert on_part > 1500            # the part is well in view


def test_mount_misalignment_is_realistic_and_unknown():
    a = SimulatedBench(SimSettings(seed=1)).world
    b = SimulatedBench(SimSettings(seed=2)).world
    assert 1.0 <= abs(a.misalignment["tilt_deg"]) <= 3.0
    assert max(abs(v) for v in a.misalignment["offset_mm"]) <= 4.0
    assert not np.allclose(a.camera_to_table, b.camera_to_table)
    assert not np.allclose(a.part_to_platter, b.part_to_platter)


def test_truth_records_the_true_angle_of_each_captured_frame(tmp_path):
    settings = SimSettings(seed=5, firmware=FirmwareSettings(initial_angle_deg=0.0))
    with SimulatedBench(settings) as bench:
        port = serial.Serial(bench.port, timeout=2)
        port.read_until(BANNER.encode() + b"\r\n")
        bench.firmware.faults.missed_steps_fraction = 0.05
        port.write(b"G1 X40 F1800\nG4 P0.01\n")
        assert port.readline().strip() == b"ok" and port.readline().strip() == b"ok"
        time.sleep(0.2)
        frame = bench.camera.queue.get()
        while bench.camera.queue.tryGet() is not None:
            pass
        frame = bench.camera.queue.get()
        bench.write_truth(tmp_path / "sim_truth.json", [(0, frame.getSequenceNum())])
    truth = json.loads((tmp_path / "sim_truth.json").read_text())
    assert truth["views"] == [{"view": 0, "table_angle_deg": pytest.approx(38.0)}]
    assert np.allclose(np.array(truth["camera_to_part_at_zero"]), bench.world.camera_to_table)
    assert len(truth["surfaces"]) == len(bench.part.surfaces)
    assert truth["noise"]["disparity_noise_px"] == settings.camera.disparity_noise_px


def test_sim_serve_prints_a_port_a_serial_terminal_can_use():
    proc = subprocess.Popen([sys.executable, "-m", "acquisition.cli", "sim", "serve",
                             "--seconds", "20"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("simulated GRBL 1.1h turntable on /dev/")
        path = line.split(" on ")[1].strip()
        port = serial.Serial(path, timeout=3)
        assert BANNER.encode() in port.read_until(BANNER.encode() + b"\r\n")
        port.write(b"$I\n")
        lines = [port.readline() for _ in range(3)]     # the default table starts locked: a MSG first
        assert any(line.startswith(b"[VER:1.1h") for line in lines), lines
        port.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
