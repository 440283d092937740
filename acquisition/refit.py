"""``scan2model refit``: stored scan sessions re-modelled with the current code and settings,
each session a task, fanned out by Dask.

A lab's archive of sessions is re-modelled when the fitter improves, the discovery settings
change or the station's calibration is found to have drifted. Each session is read where it is
and never written: its result goes to ``OUT/<session name>/`` (model.json, merged.ply, STEP,
STL, report.html, registration.json and the session's summary row ``refit_row.json``), built in
a hidden directory beside it and renamed into place when complete, so that an interrupted refit
resumes by skipping the sessions whose directory is there.

:func:`refit_session` does one session in the calling process (what the tests run);
:func:`refit` runs it over many sessions: in this process (``workers=0``), on a Dask
``LocalCluster`` of this machine, or on a cluster at a scheduler address — the same function in
every case, so the results are the same. The workers of a cluster need the package installed
and the sessions' storage: mounted at the same paths, or sessions named by fsspec URLs
(``s3://bucket/scans/*``; the protocol's fsspec package, s3fs for S3, on every worker), each
copied to the worker's temporary directory to be refitted (the files a kept registration reads,
or the whole session to register again).
"""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path, PurePosixPath

import numpy as np

from .calibration import TurntableCalibration, load_calibration
from .config import load_config
from .data_files import read_json
from .durable import atomic_write
from .errors import SessionError, StationError
from .session import ScanSession
from .station import config_systematic, deliver, merged_as_stored, model_cloud, read_merged

__all__ = ["refit", "refit_session", "compare_models", "sessions_from", "expected_seconds",
           "REGISTRATION_MODES", "LOCAL_WORKER_CONFIG"]

REGISTRATION_MODES = ("keep", "redo")
# what a refit that keeps the registration reads of a session (a manifest's copy, if any, too)
KEPT_FILES = ("manifest.json", "manifest.copy.json", "merged.ply", "registration.json",
              "model.json")
ROW_FILE = "refit_row.json"
SUMMARY_EVERY_S = 30.0              # refit.json and refit.csv rewritten at most this often
MATCH_DEG, MATCH_MM = 10.0, 5.0     # surfaces farther apart than this are not the same surface
# How this machine's LocalCluster runs its workers. A worker's event loop shares the GIL with
# its task: no statistical profiler (every thread's stack sampled every 10 ms for a dashboard not
# served here: bench/refit.py put Dask at 0.85 of its ceiling with it, 0.89-0.95 without) and the
# loop's health tick once a second instead of every 20 ms (it only logs a loop blocked for
# seconds; the tasks ran 3-10 % faster). And glibc's own malloc trimming, not the 64 KiB threshold
# the nanny sets by default: a fixed threshold also fixes the mmap threshold at 128 KiB, so every
# larger numpy array is new zeroed pages from the kernel (three sessions: 1.27 million page
# faults and 2.1 s of system time against 18 thousand and 0.2 s; two such processes side by side
# took 47 s against 42 s). A worker keeps the memory of its largest session; a user's own
# MALLOC_TRIM_THRESHOLD_ still wins.
LOCAL_WORKER_CONFIG = {"distributed.worker.profile.enabled": False,
                       "distributed.admin.tick.interval": "1s",
                       "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
CSV_COLUMNS = ("session", "status", "seconds", "surfaces_before", "surfaces_after",
               "relations_before", "relations_after", "added", "dropped", "largest_change_sigma",
               "largest_change", "error")


def sessions_from(patterns: list[str]) -> list[Path | str]:
    """The sessions named by ``patterns`` (paths, shell globs, or fsspec URLs and globs of them),
    in order, each once: a path for a session on a filesystem of this machine, the URL for one
    in fsspec's storage. A pattern naming nothing is an error."""
    out: list[Path | str] = []
    for pattern in patterns:
        if _is_url(pattern):
            import fsspec

            fs, path = fsspec.core.url_to_fs(pattern)
            found = [fs.unstrip_protocol(str(PurePosixPath(m).parent))
                     for m in sorted(fs.glob(f"{path.rstrip('/')}/manifest.json"))]
        else:
            found = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
            found = [Path(p) for p in found if (Path(p) / "manifest.json").is_file()]
        if not found:
            raise StationError(f"{pattern}: no scan session there (a directory with a "
                               "manifest.json); give session directories or a glob of them")
        out += [p for p in found if p not in out]
    return out


def _session_name(session: Path | str) -> str:
    """A session's name (its directory's), from its path or URL."""
    return PurePosixPath(str(session).rstrip("/")).name


def _is_url(location: Path | str) -> bool:
    return "://" in str(location)


@contextmanager
def _readable(session: Path | str, registration: str):
    """The session as a local directory: itself, or, for a URL, a copy in a temporary directory
    (removed after) of what the refit reads: the kept registration's files, or every file."""
    if not _is_url(session):
        yield Path(session)
        return
    import fsspec

    fs, path = fsspec.core.url_to_fs(str(session))
    with tempfile.TemporaryDirectory(prefix="scan2model-refit-") as tmp:
        local = Path(tmp) / _session_name(session)
        if registration == "redo":
            fs.get(path, str(local), recursive=True)
        else:
            local.mkdir()
            present = {PurePosixPath(p).name for p in fs.ls(path, detail=False)}   # one listing
            names = [n for n in KEPT_FILES if n in present]
            fs.get([f"{path}/{n}" for n in names], [str(local / n) for n in names])
        yield local


def refit_session(session_dir: str | Path, out_dir: str | Path, config_path: str | None = None,
                  registration: str = "keep") -> dict:
    """Re-model one session into ``out_dir/<name>/``; returns its summary row (never raises:
    a failure is a row with ``status`` "failed" and the ``error``).

    ``config_path``: the settings to model with (default: the config the session was scanned
    with); a calibration file it names replaces the session's station calibration (a drifted
    calibration corrected). ``registration``: "keep" (the session's merged cloud and
    registration.json) or "redo" (its views registered again; a self-calibrated session is
    calibrated again from its views)."""
    name, where = _session_name(session_dir), str(session_dir)
    start = time.perf_counter()
    row: dict = {"session": name, "path": where, "status": "failed"}
    try:
        if registration not in REGISTRATION_MODES:
            raise StationError(f"--registration {registration!r}: one of "
                               f"{', '.join(REGISTRATION_MODES)}")
        with _readable(session_dir, registration) as directory:
            session = ScanSession.open(directory)
            source = config_path or session.manifest["config"]["source"]
            if not Path(source).is_file():
                raise StationError(f"{where}: its config {source} is not here; give --config")
            config = load_config(source)
            calibration = session.manifest.get("calibration")
            if not calibration:
                raise StationError(f"{where}: no calibration in its manifest (was the scan "
                                   "ever registered?)")
            if config_path and config.calibration_path.is_file():
                calibration = load_calibration(config.calibration_path).__dict__
            if registration == "keep":
                for file in ("merged.ply", "registration.json"):
                    if not (directory / file).is_file():
                        raise StationError(f"{where}: no {file}; refit it with "
                                           "--registration redo")
                merged, _ = read_merged(directory / "merged.ply")
                record = read_json(directory / "registration.json", SessionError)
            else:
                from .scan import loaded_views, registered, self_calibration   # open3d: to register

                records, clean = loaded_views(session)
                if str(session.manifest.get("calibration_source", "")).startswith("self") \
                        and not config_path:
                    turntable = self_calibration(records, clean, config)
                else:
                    turntable = TurntableCalibration(**calibration)
                calibration = turntable.__dict__
                result = registered(records, clean, turntable, config)
                merged = merged_as_stored(result)
                record = result.to_json()
            systematic = config_systematic(config, record, calibration)
            keep, result = model_cloud(merged, config, None, systematic)
            partial = Path(out_dir) / f".{name}.partial"
            shutil.rmtree(partial, ignore_errors=True)
            partial.mkdir(parents=True)
            atomic_write(partial / "registration.json", json.dumps(record, indent=2).encode())
            summary = {"refit_of": where, "registration": registration,
                       "config": config.source, "views": len(record["views"])}
            after = deliver(partial, merged, keep, result, summary, record)
            before_path = directory / "model.json"
            before = read_json(before_path, SessionError) if before_path.is_file() else None
            row.update(compare_models(before, after), status="done")
            row["seconds"] = time.perf_counter() - start
            atomic_write(partial / ROW_FILE, json.dumps(row, indent=2).encode())
            target = Path(out_dir) / name
            if target.exists():
                shutil.rmtree(target)
            os.replace(partial, target)
    except Exception as exc:   # noqa: BLE001 - a failed session is a row, never the end of a run
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["seconds"] = time.perf_counter() - start
    return row


def refit(patterns: list[str], out_dir: str | Path, config_path: str | None = None,
          registration: str = "keep", scheduler: str | None = None, workers: int | None = None,
          progress: bool = True) -> list[dict]:
    """Re-model every session of ``patterns`` (paths, globs, fsspec URLs: :func:`sessions_from`)
    into ``out_dir``; sessions done by an earlier run (their output directory complete) are
    skipped and keep their row. Writes ``refit.json`` and ``refit.csv`` (one row per session)
    and returns the rows.

    ``scheduler``: a Dask scheduler address ("tcp://host:8786"); else a ``LocalCluster`` of
    ``workers`` processes (default: one per core); ``workers=0``: in this process, no Dask."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sessions = sessions_from(patterns)
    names = [_session_name(s) for s in sessions]
    if len(set(names)) != len(names):
        raise StationError("two sessions share a name; their results would share "
                           f"{out}/<name>: refit them into different --out directories")
    rows: dict[str, dict] = {}
    todo = []
    for session, name in zip(sessions, names):
        done = out / name / ROW_FILE
        if done.is_file():
            rows[name] = {**read_json(done, SessionError), "status": "done before"}
        else:
            todo.append(session)
    args = (str(out), config_path, registration)
    written = time.monotonic()
    for row in _run(todo, args, scheduler, workers, progress):
        rows[row["session"]] = row
        if time.monotonic() - written > SUMMARY_EVERY_S:
            # the summary as it stands, for a person watching a long run (each session's own
            # refit_row.json is the record a resumed run reads)
            _write_summary(out, [rows[n] for n in names if n in rows])
            written = time.monotonic()
    ordered = [rows[n] for n in names]
    _write_summary(out, ordered)
    return ordered


def _run(sessions: list[Path | str], args: tuple, scheduler: str | None, workers: int | None,
         progress: bool):
    """Each session's row as it is done: in this process, or by Dask."""
    from tqdm import tqdm

    bar = tqdm(total=len(sessions), desc="refit", unit="session", disable=not progress)
    try:
        if not sessions:
            return
        if workers == 0 and scheduler is None:
            for session in sessions:
                row = refit_session(session, *args)
                bar.update()
                yield row
            return
        import dask.config
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = None
        if scheduler is None:
            with dask.config.set(LOCAL_WORKER_CONFIG):
                cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1,
                                       threads_per_worker=1, processes=True, dashboard_address=None)
        with Client(scheduler or cluster) as client:
            # the longest sessions first, so that the last ones to finish are short
            sizes = {s: expected_seconds(s) for s in sessions}
            futures = {client.submit(refit_session, str(s), *args, pure=False,
                                     key=f"refit-{_session_name(s)}", priority=sizes[s]): s
                       for s in sorted(sessions, key=sizes.get, reverse=True)}
            for future in as_completed(futures):
                session = futures[future]
                try:
                    row = future.result()
                except Exception as exc:   # noqa: BLE001 - a worker lost, not a session's error
                    row = {"session": _session_name(session), "path": str(session),
                           "status": "failed",
                           "error": f"{type(exc).__name__} on the cluster: {exc}"}
                bar.update()
                yield row
        if cluster is not None:
            cluster.close()
    finally:
        bar.close()


def expected_seconds(session: Path | str) -> float:
    """How long a session's refit will take, roughly: the seconds its stored model took to fit
    (model.json's ``fit.seconds``, on the machine that scanned it), or infinity where it has
    none (an unknown session goes first). Only the order matters: the longest refits first,
    so that the last ones to finish are short. On 12 sim sessions of 24 views each, the stored
    seconds correlated 0.87 with the refit's seconds, the views' bytes −0.36. A session named by
    a URL is not read for it (a request per session before the first is given out): infinity,
    so that such sessions go in the archive's order."""
    if _is_url(session):
        return float("inf")
    try:
        return float(read_json(session / "model.json", SessionError)["fit"]["seconds"])
    except (FileNotFoundError, SessionError, KeyError, TypeError, ValueError):
        return float("inf")


def _write_summary(out: Path, rows: list[dict]) -> None:
    atomic_write(out / "refit.json", json.dumps({"sessions": rows}, indent=2).encode())
    text = io.StringIO()
    writer = csv.DictWriter(text, CSV_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({**row, "added": "; ".join(row.get("added", [])),
                         "dropped": "; ".join(row.get("dropped", []))})
    atomic_write(out / "refit.csv", text.getvalue().encode())


# --- what changed ---------------------------------------------------------------------------------
def _direction(surface: dict) -> np.ndarray | None:
    key = "normal" if surface["type"] == "plane" else "axis_direction"
    return np.asarray(surface[key], float) if key in surface else None


def _point(surface: dict) -> np.ndarray:
    """A point of the surface: a plane's foot from the origin, an axis point, apex or centre."""
    kind = surface["type"]
    if kind == "plane":
        return np.asarray(surface["normal"], float) * surface["d"]
    return np.asarray(surface[{"cylinder": "axis_point", "cone": "apex", "sphere": "center"}[kind]],
                      float)


def _offset(a: dict, b: dict) -> float:
    """How far surface ``b`` lies from ``a`` (mm): along a plane's normal, across an axis, or
    between centres and apexes."""
    delta = _point(b) - _point(a)
    if a["type"] == "plane":
        return abs(float(np.asarray(a["normal"]) @ delta))
    if a["type"] == "cylinder":
        axis = np.asarray(a["axis_direction"], float)
        return float(np.linalg.norm(delta - (delta @ axis) * axis))
    return float(np.linalg.norm(delta))


def _angle_deg(a: dict, b: dict) -> float:
    u, v = _direction(a), _direction(b)
    if u is None or v is None:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(abs(u @ v), 0.0, 1.0))))


def match_surfaces(before: list[dict], after: list[dict]) -> dict[str, str]:
    """Before id → after id for the surfaces that are the same one: the same type, directions
    within MATCH_DEG and positions within MATCH_MM, nearest pairs first."""
    pairs = []
    for a in before:
        for b in after:
            if a["type"] != b["type"]:
                continue
            angle, offset = _angle_deg(a, b), _offset(a, b)
            if angle <= MATCH_DEG and offset <= MATCH_MM:
                pairs.append((angle / MATCH_DEG + offset / MATCH_MM, a["id"], b["id"]))
    out: dict[str, str] = {}
    for _, a, b in sorted(pairs):
        if a not in out and b not in out.values():
            out[a] = b
    return out


def _relation_text(c: dict, kinds: dict[str, str], rename: dict[str, str] | None = None
                   ) -> str | None:
    """A relation as text on the refit's surface ids (``rename``: earlier id → refit id, None:
    as it is), or None when a surface of it was not found again. A relation between two
    surfaces of one type names them in order (their roles are the same)."""
    ids = [rename.get(s) if rename is not None else s for s in c["surfaces"]]
    if any(i is None for i in ids):
        return None
    if len(ids) == 2 and len({kinds[s] for s in c["surfaces"]}) == 1:
        ids = sorted(ids, key=lambda i: (len(i), i))
    value = c.get("value_deg", c.get("value"))
    return f"{c['type']}({', '.join(ids)})" + ("" if value is None else f" = {value:.6g}")


def _changes(a: dict, b: dict) -> dict[str, float]:
    """Change of each of a matched pair's quantities, in units of the refit's std (b's)."""
    std = b["std"]
    out = {}
    if _direction(a) is not None:
        key = "normal" if a["type"] == "plane" else "axis_direction"
        sigma = float(np.degrees(max(std[key])))
        out["direction"] = _angle_deg(a, b) / sigma if sigma > 0 else 0.0
    sigma = std["location_mm"]
    out["position"] = _offset(a, b) / sigma if sigma > 0 else 0.0
    for key in ("radius", "half_angle_deg"):
        if key in a and std.get(key, 0) > 0:
            out[key] = abs(a[key] - b[key]) / std[key]
    return out


def compare_models(before: dict | None, after: dict) -> dict:
    """What a refit changed: surfaces and relations before and after, relations added and
    dropped (on the refit's surface ids, matched by :func:`match_surfaces`), and the largest change
    of a matched surface's direction, position or size in units of the refit's std."""
    out = {"surfaces_before": None, "relations_before": None,
           "surfaces_after": len(after["surfaces"]), "relations_after": len(after["constraints"])}
    kinds_after = {c["id"]: c["type"] for c in after["surfaces"]}
    now = {_relation_text(c, kinds_after) for c in after["constraints"]}
    if before is None:
        return {**out, "added": sorted(now), "dropped": [], "largest_change_sigma": None,
                "largest_change": None}
    rename = match_surfaces(before["surfaces"], after["surfaces"])
    then = {c["id"]: c for c in before["surfaces"]}
    surfaces = {c["id"]: c for c in after["surfaces"]}
    # each earlier relation on the refit's ids, or on its own where a surface was not found again
    kinds_before = {c["id"]: c["type"] for c in before["surfaces"]}
    old = [(_relation_text(c, kinds_before, rename), _relation_text(c, kinds_before))
           for c in before["constraints"]]
    kept = {new for new, _ in old if new is not None}
    largest, where = 0.0, None
    for a, b in rename.items():
        for name, z in _changes(then[a], surfaces[b]).items():
            if z > largest:
                largest, where = z, f"{b}.{name}"
    return {**out, "surfaces_before": len(before["surfaces"]),
            "relations_before": len(before["constraints"]),
            "added": sorted(now - kept),
            "dropped": sorted([new if new is not None else f"{text} [a surface not found again]"
                               for new, text in old if new is None or new not in now]),
            "largest_change_sigma": largest, "largest_change": where}
