"""Soak: randomized fault schedules against time-scaled simulated scans, each checked against the
simulator's truth.

Each schedule draws one to three faults (:data:`KINDS`) at random moments of a scan of a library
part on a bench whose clocks run ``--time-scale`` times faster: the sim's own faults (a port
that vanishes and comes back under another name, a board reset, a hard-limit alarm, a burst of
garbled bytes, the camera's link dropping, a full disk, an I/O error) played from the config's
``[[sim.faults]]``, and faults of the host: SIGKILL at a random moment, a view file or the
manifest truncated before a resume, a second process started on the same session. After a run
that did not finish, the session is resumed (fault-free) until it finishes, at most three times.

Every run must end with exit 0, or exit 2 and one line naming the fault (``scan2model scan:
error: ...``), or by the SIGKILL the schedule sent; anything else (a traceback, another exit
code, a hang) is a crash. At the end every planned view must be on disk exactly once: never
lost (a view once written stays byte for byte, unless the schedule damaged it), never doubled
(never captured again once written), never corrupt (it loads, its commanded angle is the plan's,
and the table's true angle when it was captured, from ``sim_truth.json``, is the commanded one
within the table's repeatability). With ``--model`` the sessions are modelled too and each
model is compared with an unfaulted scan of the same part (largest change of a surface in σ).

Prints a table by fault kind: schedules, completed, stopped with a named error (and not
finished after the resumes), lost / doubled / corrupt views, crashes, and temp files of
unfinished writes left in the finished session (``tmp``: a resume removes those of a killed run).

    python bench/soak.py [--schedules 1000] [--workers 2] [--views 8] [--time-scale 20]
                         [--seed 0] [--model] [--out DIR] [--calibration FILE]
    python bench/soak.py --summarise DIR      # the table of a soak still running
    (the same --out again goes on with the schedules not yet in DIR/schedules.jsonl)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquisition.config import write_config_variant  # noqa: E402
from hardware_sim.faults import FAULT_KINDS  # noqa: E402

HOST_KINDS = ("kill", "corrupt_view", "corrupt_manifest", "second_process")
KINDS = FAULT_KINDS + HOST_KINDS
PART = "l_bracket"
REPEATABILITY_DEG = 0.05     # a 35.556 step/° table: one step is 0.028°; the driver's 0.01°
RUN_TIMEOUT_S = 300.0
MAX_RESUMES = 3


def _config(directory: Path, views: int, time_scale: float, faults: list[dict],
            calibration: Path | None) -> Path:
    """The schedule's station config in ``directory``, with a copy of the station
    ``calibration`` beside it (None: the scans calibrate themselves)."""
    if calibration is not None:
        shutil.copy(calibration, directory / "calibration.json")
    tables = "".join(f"\n[[sim.faults]]\nkind = \"{f['kind']}\"\nat_s = {f['at_s']:.3f}\n"
                     f"for_s = {f['for_s']:.3f}\n" for f in faults)
    return write_config_variant(directory / "station.toml",
                                {"views": views, "max_views": 0, "time_scale": time_scale,
                                 "settle_s": 0.02, "part": f'"{PART}"'}, tables)


def draw_schedule(rng: random.Random, capture_s: float) -> list[dict]:
    """One to three faults; the sim's at bench seconds within the capture (``capture_s``, bench
    seconds), the host's at wall fractions of the first run."""
    events = []
    for kind in rng.sample(KINDS, rng.choice([1, 1, 2, 3])):
        at = rng.uniform(0.0, capture_s)
        if kind in ("port_lost", "camera_lost"):
            length = rng.choice([rng.uniform(0.2, 3.0), rng.uniform(3.0, 8.0)])
        elif kind in ("disk_full", "io_error", "garble"):
            length = rng.uniform(0.5, 20.0)
        else:
            length = 0.0
        events.append({"kind": kind, "at_s": at, "for_s": length, "at_fraction": rng.random()})
    return events


def _scan(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "acquisition.cli", "scan", *args], cwd=REPO,
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _outcome(proc: subprocess.Popen, killed: bool) -> dict:
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        return {"result": "crash", "detail": f"no end within {RUN_TIMEOUT_S:.0f} s (a hang)"}
    lines = [line for line in err.splitlines() if line.strip() and "[depthai]" not in line
             and not line.startswith("views:") and not line.startswith("warning:")]
    if proc.returncode == 0:
        return {"result": "ok"}
    if killed and proc.returncode == -signal.SIGKILL:
        return {"result": "killed"}
    named = (proc.returncode == 2 and "Traceback" not in err and len(lines) == 1
             and lines[0].startswith("scan2model scan: error: "))
    return {"result": "named" if named else "crash", "code": proc.returncode,
            "detail": lines[-1][:300] if named else err[-1500:]}


def _views(session: Path) -> dict[int, str]:
    return {int(p.stem): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((session / "views").glob("[0-9][0-9][0-9][0-9].npz"))}


def _damage(session: Path, what: str, rng: random.Random) -> str | None:
    """Truncate a view file or the manifest (a disk that lost the end of a file)."""
    if what == "corrupt_view":
        files = sorted((session / "views").glob("[0-9][0-9][0-9][0-9].npz"))
        if not files:
            return None
        target = rng.choice(files)
    else:
        target = session / "manifest.json"
        if not target.is_file():
            return None
    data = target.read_bytes()
    target.write_bytes(data[:len(data) // 2])
    return target.name


def run_schedule(index: int, seed: int, views: int, time_scale: float, capture_s: float,
                 first_run_s: float, model: bool, base: Path, calibration: Path | None) -> dict:
    rng = random.Random(seed * 1_000_003 + index)
    events = draw_schedule(rng, capture_s)
    directory = base / f"schedule{index:05d}"
    shutil.rmtree(directory, ignore_errors=True)     # a schedule cut short by a stopped soak
    directory.mkdir(parents=True)
    session = directory / "scan"
    mode = [] if model else ["--capture-only"]
    host = {e["kind"]: e for e in events if e["kind"] in HOST_KINDS}
    row = {"schedule": index, "kinds": sorted({e["kind"] for e in events}), "events": events,
           "runs": [], "damaged": None, "lost": [], "doubled": []}
    config = _config(directory, views, time_scale,
                     [e for e in events if e["kind"] in FAULT_KINDS], calibration)
    start = time.monotonic()
    proc = _scan(["--config", str(config), "--out", str(session), "--part", PART, *mode])
    second = None
    # the host's faults at their moments of the first run: a second process, a SIGKILL
    for kind in sorted(("second_process", "kill"), key=lambda k: host.get(k, {}).get("at_fraction", 0)):
        if kind not in host:
            continue
        try:
            proc.wait(timeout=max(start + host[kind]["at_fraction"] * first_run_s - time.monotonic(), 0))
            break                                  # it ended before the moment came
        except subprocess.TimeoutExpired:
            if kind == "kill":
                proc.send_signal(signal.SIGKILL)
            elif (session / "manifest.json").is_file():
                second = _scan(["--resume", str(session), *mode])
    row["runs"].append(_outcome(proc, "kill" in host))
    if second is not None:
        refused = _outcome(second, False)
        refused["second_process"] = True
        # a second process on a held session is refused with the lock's message, or it ran
        # after the first had ended (then it is a resume like any other)
        if refused["result"] == "named" and "in use by another scan" not in refused["detail"] \
                and row["runs"][0]["result"] == "ok":
            refused["result"] = "crash"
        row["runs"].append(refused)
    seen = _views(session) if session.is_dir() else {}
    damaged_kind = next((k for k in ("corrupt_view", "corrupt_manifest") if k in host), None)
    _config(directory, views, time_scale, [], calibration)      # the resumes: fault-free
    finished = row["runs"][-1]["result"] == "ok"
    if damaged_kind and session.is_dir():       # found by the next run, finished or not
        row["damaged"] = _damage(session, damaged_kind, rng)
        finished = finished and row["damaged"] is None
    for _ in range(MAX_RESUMES):
        if finished:
            break
        if (session / "manifest.json").is_file() or (session / "manifest.copy.json").is_file():
            args = ["--resume", str(session), *mode]
        else:        # killed before the session was made: nothing to resume, start again
            shutil.rmtree(session, ignore_errors=True)
            args = ["--config", str(config), "--out", str(session), "--part", PART, *mode]
        out = _outcome(_scan(args), False)
        row["runs"].append(out)
        now = _views(session)
        for i, digest in seen.items():
            if _set_aside(session, i):
                continue                           # damaged by the schedule: captured again
            if i not in now:
                row["lost"].append(i)
            elif now[i] != digest:
                row["doubled"].append(i)           # a view on disk captured a second time
        seen.update(now)
        finished = out["result"] == "ok"
    row["finished"] = finished
    row.update(_check(session, views, model, finished))
    return row


def _set_aside(session: Path, index: int) -> bool:
    return (session / "views" / f"{index:04d}.npz.damaged").is_file()


def _check(session: Path, views: int, model: bool, finished: bool) -> dict:
    """Missing and corrupt views against the sim's truth (missing ones count as lost when the
    session finished)."""
    from acquisition.session import ScanSession

    if not (session / "manifest.json").is_file():
        return {"corrupt": []}
    try:
        s = ScanSession.open(session)
    except Exception as exc:                      # noqa: BLE001 - a damaged manifest is named
        return {"corrupt": [], "unopenable": str(exc)[:200]}
    plan = s.manifest["plan"]["angles_deg"]
    on_disk = sorted(int(p.stem) for p in (session / "views").glob("[0-9][0-9][0-9][0-9].npz"))
    truth_path = session / "sim_truth.json"
    truth = ({v["view"]: v["table_angle_deg"] for v in json.loads(truth_path.read_text())["views"]}
             if truth_path.is_file() else {})
    corrupt = []
    for i in on_disk:
        try:
            record = s.load_view(i)
        except Exception:                         # noqa: BLE001 - counted, not raised
            corrupt.append(i)
            continue
        true = truth.get(i)
        off = None if true is None else abs((true - record.commanded_deg + 180) % 360 - 180)
        if record.commanded_deg != plan[i] or off is None or off > REPEATABILITY_DEG:
            corrupt.append(i)
    out = {"corrupt": corrupt, "leftover_tmp": [p.name for p in session.rglob("*.tmp")],
           "status": s.manifest.get("status"), "views_on_disk": len(on_disk),
           "planned": len(plan)}
    if finished:
        out["missing"] = [i for i in range(views) if i not in on_disk]
    if model and (session / "model.json").is_file():
        out["model"] = json.loads((session / "model.json").read_text())
    return out


def unfaulted_scan(base: Path, name: str, views: int, time_scale: float,
                   mode: list[str], calibration: Path | None = None) -> tuple[Path, float]:
    """A scan with no fault (``mode``: ``["--capture-only"]`` or ``[]``): its session and wall
    time (the capture's length draws the faults' moments; the modelled one is the reference)."""
    directory = base / name
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    config = _config(directory, views, time_scale, [], calibration)
    start = time.monotonic()
    subprocess.run([sys.executable, "-m", "acquisition.cli", "scan", "--config", str(config),
                    "--out", str(directory / "scan"), "--part", PART, *mode], cwd=REPO,
                   check=True, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return directory / "scan", time.monotonic() - start


def _env() -> dict:
    return {**os.environ, "DEPTHAI_LEVEL": "error", "PYTHONPATH": str(REPO)}


def summarise(rows: list[dict], reference: dict | None) -> list[dict]:
    """Rows of the table: one per fault kind (a schedule counts under each of its kinds) and
    one for all."""
    from acquisition.refit import compare_models

    for row in rows:
        row["crashes"] = sum(r["result"] == "crash" for r in row["runs"])
        row["model_change_sigma"] = None
        if reference is not None and "model" in row:
            change = compare_models(reference, row.pop("model"))
            row["model_change_sigma"] = change["largest_change_sigma"]
            row["model_surfaces"] = (change["surfaces_before"], change["surfaces_after"])
    table = []
    for kind in (*KINDS, "all"):
        mine = [r for r in rows if kind == "all" or kind in r["kinds"]]
        if not mine:
            continue
        table.append({
            "kind": kind, "schedules": len(mine),
            "completed": sum(r["finished"] for r in mine),
            "first_run_completed": sum(r["runs"][0]["result"] == "ok" for r in mine),
            "named_error_runs": sum(x["result"] == "named" for r in mine for x in r["runs"]),
            "stopped_named": sum(not r["finished"] and r["crashes"] == 0 for r in mine),
            "lost": sum(len(r["lost"]) + len(r.get("missing", [])) for r in mine),
            "doubled": sum(len(r["doubled"]) for r in mine),
            "corrupt": sum(len(r["corrupt"]) for r in mine),
            "crashes": sum(r["crashes"] for r in mine),
            "temp_left": sum(len(r.get("leftover_tmp", [])) for r in mine),
            "worst_model_change_sigma": max((r["model_change_sigma"] for r in mine
                                             if r["model_change_sigma"] is not None), default=None)})
    return table


def print_table(table: list[dict]) -> None:
    print(f"{'fault kind':<17} {'sched':>6} {'done':>6} {'1st ok':>6} {'named':>6} "
          f"{'stopped':>7} {'lost':>5} {'double':>6} {'corrupt':>7} {'crash':>5} {'tmp':>4} "
          f"{'model σ':>8}")
    for t in table:
        sigma = "" if t["worst_model_change_sigma"] is None else f"{t['worst_model_change_sigma']:.2f}"
        print(f"{t['kind']:<17} {t['schedules']:>6} {t['completed']:>6} "
              f"{t['first_run_completed']:>6} {t['named_error_runs']:>6} {t['stopped_named']:>7} "
              f"{t['lost']:>5} {t['doubled']:>6} {t['corrupt']:>7} {t['crashes']:>5} "
              f"{t['temp_left']:>4} {sigma:>8}")


def soak(schedules: int, workers: int = 2, views: int = 8, time_scale: float = 20.0,
         seed: int = 0, model: bool = False, out: Path | None = None,
         calibration: Path | None = None) -> tuple[list[dict], list[dict]]:
    """Run the soak; returns (table rows, schedule rows). In an ``out`` that holds schedules
    of an earlier soak (``schedules.jsonl``), those are kept and the rest run: a long soak
    stopped part way goes on. ``calibration``: a station calibration (``scan2model
    calibrate``'s file) the scans use, the bench-top station's usual mode."""
    base = Path(out) if out else Path(tempfile.mkdtemp(prefix="soak-"))
    base.mkdir(parents=True, exist_ok=True)
    record = base / "schedules.jsonl"
    done = {r["schedule"]: r for r in map(json.loads, record.open())} if record.is_file() else {}
    first_s = unfaulted_scan(base, "timing", views, time_scale, ["--capture-only"],
                             calibration)[1]
    # the capture's bench seconds: the first run's wall time less ~3 s of start-up, scaled
    capture_s = max(first_s - 3.0, 1.0) * time_scale
    reference = None
    if model:
        session = unfaulted_scan(base, "reference", views, time_scale, [], calibration)[0]
        reference = json.loads((session / "model.json").read_text())
    lock = threading.Lock()

    def one(i: int) -> dict:
        row = run_schedule(i, seed, views, time_scale, capture_s, first_s, model, base,
                           calibration)
        with lock:            # each schedule recorded as it ends: a long soak can be read early
            with open(record, "a") as fh:
                fh.write(json.dumps({k: v for k, v in row.items() if k != "model"}) + "\n")
        return row

    with ThreadPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(one, [i for i in range(schedules) if i not in done]))
    rows = sorted([*done.values(), *rows], key=lambda r: r["schedule"])[:schedules]
    table = summarise(rows, reference)
    (base / "soak.json").write_text(json.dumps({"table": table, "schedules": rows}, indent=1))
    return table, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--schedules", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--time-scale", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", action="store_true",
                        help="model each session too and compare with an unfaulted scan")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--calibration", type=Path, metavar="FILE",
                        help="a station calibration the scans use (scan2model calibrate's "
                             "calibration.json); default: each scan calibrates itself")
    parser.add_argument("--summarise", type=Path, metavar="DIR",
                        help="print the table of a soak's schedules so far (DIR/schedules.jsonl)")
    args = parser.parse_args()
    if args.summarise:
        rows = [json.loads(line) for line in (args.summarise / "schedules.jsonl").open()]
        print_table(summarise(rows, None))
        print(f"{len(rows)} schedules so far")
        return
    start = time.monotonic()
    table, rows = soak(args.schedules, args.workers, args.views, args.time_scale, args.seed,
                       args.model, args.out, args.calibration)
    print_table(table)
    print(f"{args.schedules} schedules in {time.monotonic() - start:.0f} s "
          f"({args.workers} at a time, time scale {args.time_scale:g}, {args.views} views)")
    crashes = [r for r in rows if r["crashes"]]
    for r in crashes[:5]:
        print(f"schedule {r['schedule']} {r['kinds']}: "
              + " | ".join(x.get("detail", "")[-300:] for x in r["runs"] if x["result"] == "crash"))


if __name__ == "__main__":
    main()
