"""Turntable self-calibration on the simulator: the axis against the sim's true mount, and the
angle scale: held at the firmware's 1 when the table turns as commanded (the sessions' tests),
measured and used when it does not (a table that falls 1 % short of every move: a wrong $100)."""

import numpy as np

from acquisition.calibrate_command import run_calibration
from acquisition.config import load_config
from conftest import station_config
from hardware_sim.parts import load_part
from hardware_sim.world import World


def test_a_table_turning_short_is_measured_and_its_scale_used(tmp_path):
    config = station_config(tmp_path)
    config.write_text(config.read_text() + "\n[sim.firmware_faults]\nmissed_steps_fraction = 0.01\n")
    cal = run_calibration(config, "l_bracket")
    # every error bar is the adjustment's covariance times the measured angle scatter (≥ 1)
    assert cal.error_inflation >= 1.0
    assert abs(cal.angle_scale - 0.99) < 3.5 * cal.scale_std and cal.scale_std < 5e-4
    assert cal.angle_scale == cal.angle_scale_measured
    sim = load_config(config).sim
    true_axis = np.linalg.inv(World(load_part("l_bracket"), sim.world, seed=sim.seed).camera_to_table)[:3, 2]
    error_deg = np.degrees(np.arccos(min(1.0, np.asarray(cal.axis_direction_camera) @ true_axis)))
    assert error_deg < 3.5 * cal.axis_std_deg and cal.axis_std_deg < 0.05
