"""The simulated turntable's controller as a station's ``[sim]`` settings describe it: GRBL on a
pty, the table standing where it was left (drawn from the seed unless the settings say), before
any part or camera exists. It needs nothing heavy, so a station opens it first and the table
homes while the station loads the rest (:class:`~hardware_sim.bench.SimulatedBench` takes it
over)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .firmware import TURNTABLE_SETTINGS, GrblSimulator
from .settings import SimSettings

__all__ = ["simulated_table"]


def simulated_table(settings: SimSettings, link: str | Path | None = None) -> GrblSimulator:
    """The bench's GRBL firmware, not started; ``link``: a stable path kept pointing at its pty."""
    fw = settings.firmware
    initial = fw.initial_angle_deg
    if initial is None:
        initial = float(np.random.default_rng(settings.seed).uniform(0.0, 360.0))
    return GrblSimulator(settings={**TURNTABLE_SETTINGS, **fw.grbl}, initial_angle_deg=initial,
                         faults=dataclasses.replace(settings.firmware_faults),
                         boot_delay_s=fw.boot_delay_s, reset_on_open=fw.reset_on_open,
                         home_switch_deg=fw.home_switch_deg, link=link, seed=settings.seed,
                         time_scale=settings.time_scale)
