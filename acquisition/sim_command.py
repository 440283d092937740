"""``scan2model sim serve``: the simulated turntable firmware in the foreground, for a person with
a serial terminal (``picocom``, ``screen``, CNC senders) or for a driver under test."""

from __future__ import annotations

import time

from hardware_sim.bench import SimulatedBench
from hardware_sim.settings import SimSettings

__all__ = ["serve"]


def serve(settings: SimSettings, part: str | None = None, link: str | None = None,
          duration_s: float | None = None) -> None:
    """Run the simulated bench's firmware until Ctrl-C (or ``duration_s``), echoing what it hears
    and where the table physically is."""
    bench = SimulatedBench(settings, part=part, link=link)
    bench.firmware.start()
    try:
        print(f"simulated GRBL 1.1h turntable on {bench.port}", flush=True)
        print(f"part on the platter: {bench.part.name}; Ctrl-C stops", flush=True)
        start, seen, angle = time.monotonic(), 0, None
        while duration_s is None or time.monotonic() - start < duration_s:
            time.sleep(0.1)
            for line in bench.firmware.log[seen:]:
                print(f"< {line}", flush=True)
            seen = len(bench.firmware.log)
            now = round(bench.firmware.table_angle_deg, 2)
            if now != angle:
                print(f"  table at {now:.2f}°", flush=True)
                angle = now
    except KeyboardInterrupt:
        pass
    finally:
        bench.firmware.stop()
