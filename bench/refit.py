"""Refit of an archive: 12 stored sim sessions re-modelled in this process, one after another,
and by a 2-worker Dask ``LocalCluster``, in the same run.

The sessions (library parts in turn, the default 24-view sweep, a new placement each) are scanned once into
``--sessions`` and reused by later runs. Prints the serial and the cluster wall time and their
ratio (target ≥ 1.7× on 2 cores), the cluster's overhead per session (its wall time times the
workers, less the sessions' own seconds, over the sessions; and the round trip of an empty
task), and whether every model is the same in both runs to the printed digits. Beside them, the
machine's own ceiling for this work: as many plain processes as workers (``scan2model refit
--workers 0``, no Dask), the sessions shared out longest first to the process with the least
expected seconds so far (:func:`acquisition.refit.expected_seconds`), started together — what
any fan-out over these cores can reach — and the share of it Dask gets.

``cores`` is the serial refit's CPU seconds over its wall seconds (its nearest-neighbour queries
run on every core): no fan-out over ``workers`` cores can beat ``bound`` = ``workers / cores``,
the work being the same core-seconds however it is shared out. Where the plain processes'
ceiling falls short of that bound, the machine's cores give less each when all are busy (a
shared machine: on 4 of the 12 sessions the serial refit used 1.03 cores, a bound of 1.94,
while two plain processes reached 1.39-1.76).

A shared machine's speed drifts by ±10 % over minutes, more than the margins measured here, so
the three runs are made ``--rounds`` times in turn and each figure's median is printed beside the
rounds (the target is on the median of the rounds' speed-ups: a slow spell slows both runs of a
round alike).

    python bench/refit.py [--sessions /tmp/refit_sessions] [--count 12] [--workers 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from acquisition.config import write_config_variant
from acquisition.refit import LOCAL_WORKER_CONFIG, expected_seconds, refit
from hardware_sim.parts import PART_LIBRARY

REPO = Path(__file__).resolve().parents[1]


def stored_sessions(directory: Path, count: int) -> list[Path]:
    """``count`` finished sim sessions under ``directory``, scanned now where missing."""
    directory.mkdir(parents=True, exist_ok=True)
    parts = list(PART_LIBRARY)
    out = []
    for k in range(count):
        session = directory / f"session{k:02d}-{parts[k % len(parts)]}"
        if not (session / "model.json").is_file():
            shutil.rmtree(session, ignore_errors=True)
            config = write_config_variant(directory / f"config{k:02d}.toml",
                                          {"views": 24, "max_views": 24, "seed": 200 + k})
            subprocess.run([sys.executable, "-m", "acquisition.cli", "scan", "--config",
                            str(config), "--part", parts[k % len(parts)], "--out", str(session)],
                           cwd=REPO, check=True, capture_output=True,
                           env={**os.environ, "DEPTHAI_LEVEL": "error"})
        out.append(session)
    return out


def _printed(model: dict) -> list[str]:
    """A model's surfaces as printed: type and parameters to 4 decimals."""
    return [f"{s['type']} " + " ".join(f"{v:.4f}" for key in ("d", "radius", "half_angle_deg")
                                        if key in s for v in [s[key]])
            for s in model["surfaces"]]


def empty_task_round_trip(workers: int, tasks: int = 200) -> float:
    """Seconds per empty task submitted to a LocalCluster and gathered."""
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.gather(client.map(abs, range(workers)))       # workers up
        start = time.perf_counter()
        client.gather(client.map(abs, range(tasks), pure=False))
        return (time.perf_counter() - start) / tasks


def independent_processes(sessions: list[Path], out: Path, workers: int) -> float:
    """Wall seconds of ``workers`` plain ``refit --workers 0`` processes started together, each
    with its share of the sessions (longest first, each to the process with the least expected
    seconds so far: the cluster's order, shared out without a scheduler) and the environment the
    refit's nanny gives its workers (one thread per numerical library): the machine's ceiling."""
    import dask.config

    importlib.import_module("distributed")       # loads its defaults: the nanny's environment
    with dask.config.set(LOCAL_WORKER_CONFIG):     # None: the variable left unset
        worker_env = {k: str(v) for k, v in
                      dask.config.get("distributed.nanny.pre-spawn-environ").items()
                      if v is not None}
    expected = {session: expected_seconds(session) for session in sessions}
    shares: list[list[Path]] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for session in sorted(sessions, key=expected.get, reverse=True):
        k = load.index(min(load))
        shares[k].append(session)
        load[k] += expected[session]
    start = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "acquisition.cli", "refit",
                               *map(str, shares[k]), "--workers", "0",
                               "--out", str(out / f"process{k}")],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={**os.environ, **worker_env, "DEPTHAI_LEVEL": "error"})
             for k in range(workers)]
    if any(p.wait() for p in procs):
        raise SystemExit("a plain refit process failed")
    return time.perf_counter() - start


def one_round(sessions: list[Path], workers: int) -> dict:
    """Serial, Dask and plain-process wall seconds of one refit of ``sessions``, one after
    another, and what they say."""
    patterns = [str(s) for s in sessions]
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu = time.perf_counter(), time.process_time()
        serial = refit(patterns, Path(tmp) / "serial", workers=0, progress=False)
        serial_s = time.perf_counter() - start
        serial_cores = (time.process_time() - cpu) / serial_s
        start = time.perf_counter()
        parallel = refit(patterns, Path(tmp) / "dask", workers=workers, progress=False)
        dask_s = time.perf_counter() - start
        models = {run: [_printed(json.loads((Path(tmp) / run / s.name / "model.json").read_text()))
                        for s in sessions] for run in ("serial", "dask")}
        ceiling_s = independent_processes(sessions, Path(tmp) / "plain", workers)
    task_s = sum(r["seconds"] for r in parallel)
    return {"serial": serial_s, "cores": serial_cores, "bound": workers / serial_cores,
            "dask": dask_s, "plain": ceiling_s,
            "speed_up": serial_s / dask_s, "ceiling": serial_s / ceiling_s,
            "share": ceiling_s / dask_s, "overhead": (dask_s * workers - task_s) / len(sessions),
            "same": models["serial"] == models["dask"],
            "failed": [r["session"] for r in serial + parallel if r["status"] != "done"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", default="/tmp/refit_sessions")
    parser.add_argument("--count", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    sessions = stored_sessions(Path(args.sessions), args.count)
    print(f"{len(sessions)} sessions, {args.workers} workers, {args.rounds} rounds")
    print(f"{'round':>5} {'serial s':>9} {'cores':>5} {'bound':>5} {'dask s':>7} {'speed-up':>8} | "
          f"{'overhead/session s':>18} | {'plain processes s':>17} {'ceiling':>7} "
          f"{'dask/ceiling':>12} | same models")
    rounds = []
    for k in range(args.rounds):
        r = one_round(sessions, args.workers)
        rounds.append(r)
        print(f"{k + 1:>5} {r['serial']:>9.1f} {r['cores']:>5.2f} {r['bound']:>5.2f} "
              f"{r['dask']:>7.1f} {r['speed_up']:>8.2f} | "
              f"{r['overhead']:>18.2f} | {r['plain']:>17.1f} {r['ceiling']:>7.2f} "
              f"{r['share']:>12.2f} | {r['same']}", flush=True)
    median = {key: statistics.median(r[key] for r in rounds)
              for key in ("serial", "cores", "bound", "dask", "speed_up", "overhead", "plain",
                          "ceiling", "share")}
    print(f"{'median':>6}{median['serial']:>8.1f} {median['cores']:>5.2f} {median['bound']:>5.2f} "
          f"{median['dask']:>7.1f} {median['speed_up']:>8.2f} | "
          f"{median['overhead']:>18.2f} | {median['plain']:>17.1f} {median['ceiling']:>7.2f} "
          f"{median['share']:>12.2f} | {all(r['same'] for r in rounds)}")
    print(f"empty task round trip: {1000 * empty_task_round_trip(args.workers):.2f} ms")
    failed = sorted({name for r in rounds for name in r["failed"]})
    print(f"target: median speed-up ≥ 1.7 {'met' if median['speed_up'] >= 1.7 else 'MISSED'}"
          + (f"; FAILED sessions: {', '.join(failed)}" if failed else ""))


if __name__ == "__main__":
    main()
