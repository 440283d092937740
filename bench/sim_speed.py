"""Simulated camera speed: frames per second at 640×400 and 1280×800, against the time the
simulated turntable needs to move 10° (the render must be well under it), and the ideal
(noise-free) render as the baseline of what the physics costs.

    python bench/sim_speed.py [--frames 20]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("DEPTHAI_LEVEL", "error")

from hardware_sim.depth_camera import DepthPhysics, SimDepthCamera  # noqa: E402
from hardware_sim.firmware import TURNTABLE_SETTINGS  # noqa: E402
from hardware_sim.parts import PART_LIBRARY, make_part  # noqa: E402
from hardware_sim.world import World  # noqa: E402


def move_time(distance_deg: float, settings: dict) -> float:
    v = min(settings[110] / 60.0, (distance_deg * settings[120]) ** 0.5)
    return distance_deg / v + v / settings[120]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    t10 = move_time(10.0, TURNTABLE_SETTINGS)
    print(f"simulated table: 10° move takes {t10:.3f} s "
          f"($110={TURNTABLE_SETTINGS[110]:g} deg/min, $120={TURNTABLE_SETTINGS[120]:g} deg/s²)")
    print(f"{'part':<18} {'mode':>5} {'fps':>7} {'ms/frame':>9} {'ideal ms':>9} "
          f"{'physics ×':>9} {'frame/10° move':>14}")
    for name in PART_LIBRARY:
        world = World(make_part(name))
        for resolution in ("400p", "800p"):
            cam = SimDepthCamera(world, lambda: 0.0, physics=DepthPhysics(resolution=resolution))
            cam.render(0.0)
            start = time.perf_counter()
            for i in range(args.frames):
                cam.render(7.0 * i)
            per = (time.perf_counter() - start) / args.frames
            start = time.perf_counter()
            for i in range(args.frames):
                cam.render(7.0 * i, ideal=True)
            ideal = (time.perf_counter() - start) / args.frames
            print(f"{name:<18} {resolution:>5} {1 / per:7.1f} {1e3 * per:9.1f} {1e3 * ideal:9.1f}"
                  f" {per / ideal:9.2f} {per / t10:14.3f}")


if __name__ == "__main__":
    main()
