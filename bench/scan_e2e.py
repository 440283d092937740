"""End-to-end scans on the simulated station, per library part: the station loop (default config:
a 24-view sweep, re-scans while a surface is above the uncertainty targets, at most 32 views)
against a fixed 36-view sweep, against the loop with a target it re-scans for (0.04 mm: below
what the first sweep gives the faces, above the station's systematic floor for most), these
three calibrating the table from each scan's own views, and against the loop on a calibrated
station (``scan2model calibrate`` run once, before the parts: the first sweep's views
registered beside the capture), with the time per view split into motion, capture,
registration and modelling, and the model scored against the sim's truth.

Prints per part and run: views, wall time and its ratio to the table's motion and the camera's
capture, the table's homing cycle counted as motion (÷(m+h+c), the target: ≤ 1.25; h: ``$H``
to its ``ok``, the table turning to its switch at the seek rate, up to a turn, while the command
loads its modules and connects the camera) and not counted (÷(m+c): the homing inside the
software's allowance), the wall time outside the capture (start: from the command's start to
its first log line: the table opened first, the scan's modules loaded while it homes; tail:
from the last view on disk to the command's end: the last round, the deliverables, the exit),
seconds per view (motion, camera, registration, modelling; processing = registration +
modelling must stay under motion; wait: what the loop waited for processing after the capture,
per view), worst standard deviation (mm), surfaces found / scorable, designed relations
recalled, worst designed-dimension error.

    python bench/scan_e2e.py [--parts l_bracket flange ...] [--out /tmp/scan_e2e]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from acquisition.config import write_config_variant
from hardware_sim.evaluate import score_session, worst_dimension_errors
from hardware_sim.parts import PART_LIBRARY

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "acquisition.cli", *args], cwd=REPO,
                   env={**os.environ, "DEPTHAI_LEVEL": "error"}, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


_LOGGED = re.compile(r"^(\S+ \S+) INFO (run|view) \d+ (of|at) ")


def _scan(config: Path | None, part: str, out: Path) -> tuple[dict, float, float, float]:
    """The scan's model.json, its wall time, and its start and tail (s; see the module's
    docstring), the two from the time stamps of its scan.log."""
    shutil.rmtree(out, ignore_errors=True)
    start, began = time.perf_counter(), time.time()
    _cli("scan", "--part", part, "--out", str(out), *(["--config", str(config)] if config else []))
    wall, ended = time.perf_counter() - start, time.time()
    stamps = {"run": [], "view": []}
    for line in (out / "scan.log").read_text(encoding="utf-8").splitlines():
        logged = _LOGGED.match(line)
        if logged:
            stamps[logged.group(2)].append(
                datetime.strptime(logged.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp())
    return (json.loads((out / "model.json").read_text()), wall, stamps["run"][0] - began,
            ended - stamps["view"][-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="*", default=list(PART_LIBRARY))
    parser.add_argument("--out", default="/tmp/scan_e2e")
    args = parser.parse_args()
    base = Path(args.out)
    # each config's station calibration is the calibration.json beside it: the calibrated
    # station's in a folder of its own, none beside the self-calibrating variants
    own, calibrated_dir = base / "self-calibrating", base / "calibrated"
    for folder in (own, calibrated_dir):
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
    calibrated = write_config_variant(calibrated_dir / "calibrated.toml", {})
    _cli("calibrate", "--config", str(calibrated))
    runs = (("loop", None),
            ("fixed36", write_config_variant(own / "fixed36.toml", {"views": 36, "max_views": 0})),
            # a target the first sweep does not meet but more views can: the parts are
            # re-scanned while views help, the model grown beside the capture, view by view
            ("rescan", write_config_variant(own / "rescan.toml", {"target_std_mm": 0.04,
                                                                  "target_std_deg": 1.0})),
            ("calibr", calibrated))
    print(f"{'part':<18} {'run':<9} {'views':>5} {'wall s':>7} {'÷(m+h+c)':>8} {'÷(m+c)':>6} "
          f"{'start':>5} {'tail':>5} | "
          f"{'motion':>6} {'camera':>6} {'regist':>6} {'model':>6} {'proc<mot':>8} {'wait':>5} | "
          f"{'worst std':>9} {'found':>6} {'recall':>7} {'dim mm':>7} {'dim °':>6}  stop")
    for part in args.parts:
        for run, config in runs:
            out = base / f"{part}-{run}"
            model, wall, begin, tail = _scan(config, part, out)
            scan = model["scan"]
            n = scan["views"]
            sec = {k: v / n for k, v in scan["seconds"].items()}
            processing = sec.get("registration", 0) + sec.get("modelling", 0)
            score = score_session(out)
            match, rel = score["match"], score["relations"]
            dim_mm, dim_deg = worst_dimension_errors(rel["dimensions"])
            scored = len(match["found"]) + len(match["missed"])
            designed = len(rel["recalled"]) + len(rel["missed"])
            total = scan["seconds"]
            table = total.get("motion", 0) + total.get("camera", 0)
            print(f"{part:<18} {run:<9} {n:>5} {wall:>7.1f} "
                  f"{wall / (table + total.get('homing', 0)):>8.2f} {wall / table:>6.2f} "
                  f"{begin:>5.1f} {tail:>5.1f} | "
                  f"{sec.get('motion', 0):>6.2f} "
                  f"{sec.get('camera', 0):>6.2f} {sec.get('registration', 0):>6.2f} "
                  f"{sec.get('modelling', 0):>6.2f} {str(processing < sec.get('motion', 0)):>8} "
                  f"{sec.get('waited', 0):>5.2f} | "
                  f"{scan['worst_std_mm']:>9.4f} {len(match['found']):>3}/{scored:<2} "
                  f"{len(rel['recalled']):>3}/{designed:<3} {dim_mm:>7.3f} {dim_deg:>6.3f}  "
                  f"{scan['stop_reason']}")
            for text in rel["missed"]:
                print(f"{'':<18} not recalled: {text}")


if __name__ == "__main__":
    main()
