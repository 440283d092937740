"""``scan2model scan``: the station loop. A first sweep of views captured into a resumable
session, registered and merged (``merged.ply``, ``registration.json``; ``sim_truth.json`` on the
sim); the model built from it (segmentation, fit, relation discovery); re-scans where surfaces
are still uncertain, until the config's targets are met or its view budget is spent; then the
deliverables (``model.json``, ``model.stl``, ``model.step``, ``report.html``). Once the turntable
axis is known (a station calibration, or in the re-scans) the model grows beside the capture,
view by view (:mod:`acquisition.model_worker`)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
from pathlib import Path

from tqdm import tqdm

from .calibration import (CalibrationCache, TurntableCalibration, calibrate, load_calibration,
                          prepare_calibration)
from .config import StationConfig, load_config
from .devices import OpenTable, open_devices
from .live_view import LiveView, open_live_view
from .model_worker import ModelWorker
from .errors import SessionError, StorageError
from .clouds import clean_points, rz, transform
from .registration import Registration, register_views, write_merged_ply
from .figure_process import figure_process
from .session import ScanSession
from .station import (camera_view_shift_mm, config_systematic, deliver, import_delivery,
                      merged_as_stored, model_cloud, next_views, worst_uncertainty)

__all__ = ["run_scan", "run_batch", "register_session", "registered", "loaded_views",
           "self_calibration"]

log = logging.getLogger("scan2model.scan")


@contextlib.contextmanager
def _session_log(session: ScanSession):
    """Append this run's record to ``scan.log`` in the session (views, calibration,
    registration, each model, re-scan plans, the stop, any error with its traceback)."""
    handler = logging.FileHandler(session.path / "scan.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger("scan2model")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()


def _default_dir() -> Path:
    return Path("scans") / time.strftime("scan-%Y%m%d-%H%M%S")


def run_scan(config_path: str | None = None, out: str | None = None, resume: str | None = None,
             part: str | None = None, progress: bool = True, sim_seed: int | None = None,
             view: str | None = None, capture_only: bool = False,
             table: OpenTable | None = None) -> ScanSession:
    """Capture (or continue capturing) a session, model it, re-scan while needed, deliver.

    ``capture_only``: capture the first sweep and stop (status ``captured``); a later
    ``--resume`` models it (and re-scans, if the config allows).

    ``view``: show the growing scan live (:mod:`acquisition.live_view`: "spawn", "serve" or
    a .rrd file).

    ``sim_seed`` overrides the sim's placement seed (a part put down anew, as in a batch).
    ``table``: the station's turntable opened already with the config and part of this scan
    (:func:`acquisition.devices.open_table`: it homes while the caller loads the rest), taken
    over: the scan closes it, used or not.
    The session is held by this call (:meth:`ScanSession.lock`): a second scan on it is refused.
    The report's figures are drawn partly in a process of its own
    (:mod:`acquisition.figure_process`): a script that calls this does so under
    ``if __name__ == "__main__":``."""
    try:
        return _run_scan(config_path, out, resume, part, progress, sim_seed, view, capture_only,
                         table)
    finally:
        if table is not None:
            table.close()


def _run_scan(config_path, out, resume, part, progress, sim_seed, view, capture_only,
              table) -> ScanSession:
    session = ScanSession.open(resume) if resume else None
    if session is None:
        config = _seeded(load_config(config_path), sim_seed)
        calibration = (load_calibration(config.calibration_path).__dict__
                       if config.calibration_path.is_file() else None)
        session = ScanSession.create(out or _default_dir(), {"source": config.source},
                                     config.scan.angles(), {}, calibration)
    session.lock()
    try:
        if resume:
            config = _seeded(load_config(session.manifest["config"]["source"]),
                             session.manifest.get("sim_seed"))
            part = part or session.manifest.get("part")
            if session.manifest["plan"]["angles_deg"][:config.scan.views] != config.scan.angles():
                raise SessionError(f"{resume}: its plan differs from {config.source}'s [scan]; "
                                   "resume with the config the scan was started with")
            session.begin_run()
        else:
            session.manifest["part"] = part or (config.sim.part if config.turntable.port == "sim"
                                                else None)
            session.manifest["sim_seed"] = sim_seed
            session.save_manifest()
        with _session_log(session):
            log.info("run %d of %s: config %s, part %s", len(session.manifest["runs"]),
                     session.path, config.source, part or session.manifest.get("part"))
            if resume:
                session.set_aside_damaged()
            live = open_live_view(view, session.path.name)
            try:
                if capture_only:
                    return _capture_only(session, config, part, progress, table)
                return _scan_loop(session, config, part, progress, live, table)
            finally:
                if live is not None:
                    live.close()
    finally:
        session.unlock()


def _capture_only(session: ScanSession, config: StationConfig, part: str | None,
                  progress: bool, table: OpenTable | None) -> ScanSession:
    connection = Connection(session, config, part, table)
    with _run_record(session, "capture", connection) as outcome:
        capture(session, config, part, progress, connection)
        outcome.update(status="captured",
                       reason=f"{len(session.views_done())} views captured, not modelled; model "
                              f"them with --resume {session.path}")
    return session


@contextlib.contextmanager
def _run_record(session: ScanSession, what: str, connection: "Connection"):
    """The run's stop record in the manifest and the log, however the run ends: yields a dict
    whose ``status`` and ``reason`` the run sets when it succeeds. The devices are closed first;
    a record the disk refuses (the disk that stopped the run) is logged, and a resume then
    records the run as died."""
    outcome = {"status": "failed", "reason": "interrupted"}
    try:
        yield outcome
    except KeyboardInterrupt:
        outcome["reason"] = "stopped by the user (Ctrl-C); resume with --resume"
        raise
    except Exception as exc:
        outcome["reason"] = f"{type(exc).__name__}: {exc}"
        log.exception("the %s failed", what)
        raise
    finally:
        try:
            connection.close()
        finally:
            try:
                session.finish(outcome["status"], outcome["reason"])
            except StorageError as exc:
                log.error("%s: the run's stop record is not in the manifest", exc)
            log.info("run ended: %s (%s)", outcome["status"], outcome["reason"])


def _scan_loop(session: ScanSession, config: StationConfig, part: str | None,
               progress: bool, live: LiveView | None, table: OpenTable | None) -> ScanSession:
    connection = Connection(session, config, part, table)
    summary = {"part": session.manifest.get("part"), "seconds": {}}
    rounds = _Rounds(session, config, summary, live, progress)
    threading.Thread(target=import_delivery, name="delivery-imports").start()
    with figure_process() as figures, _run_record(session, "scan", connection) as outcome:
        while True:
            # once there is a model of a whole sweep it grows beside the capture, view by view;
            # in the first sweep the views are registered as they come (the axis known: a
            # station calibration), or read and prepared for the self-calibration
            worker = ModelWorker(rounds.run if rounds.model is not None
                                 else rounds.register if session.manifest.get("calibration")
                                 else rounds.prepare)
            start = time.perf_counter()
            try:
                timings = capture(session, config, part, progress, connection,
                                  on_view=worker.poke)
            finally:
                _add(summary, "capture", time.perf_counter() - start)
                start = time.perf_counter()
                worker.close()
            for key, value in timings.items():
                _add(summary, key, value)
            if rounds.views != session.views_done():
                rounds.run()                   # what the worker has not covered yet
            _add(summary, "waited", time.perf_counter() - start)
            done = session.views_done()
            more = _rescan(session, config, rounds.model, rounds.merged, rounds.keep,
                           rounds.result, rounds.registration)
            if not more:
                break
        model = rounds.model
        worst_mm, worst_deg, _ = worst_uncertainty(model)
        stop = _stop_reason(config, len(done), worst_mm, worst_deg,
                            worst_uncertainty(model, "std_floor")[:2])
        summary.update(views=len(done), stop_reason=stop, worst_std_mm=worst_mm,
                       worst_std_deg=worst_deg, surfaces=len(model["surfaces"]),
                       relations=len(model["constraints"]), model_rounds=rounds.count)
        deliver(session.path, rounds.merged, rounds.keep, rounds.result, summary,
                rounds.registration.to_json(), figures)
        outcome.update(status="complete", reason=f"{len(done)} views; {stop}")
    return session


class _Rounds:
    """The scan's model as it grows. Each :meth:`run` registers the views on disk that are not
    yet (the others keep their poses once the axis is known), merges them in, and grows the model
    warm from the one before: segmentation grows the earlier surfaces first, discovery re-tests
    the earlier relations, then looks for new ones. One round at a time: the loop's, or the
    :class:`~acquisition.model_worker.ModelWorker`'s beside the capture.

    The first model is made of a whole sweep, not grown from its first views: a model grown
    warm from part of a sweep keeps that part's segmentation (on a station calibration, the
    countersunk block's countersink grown from three views stayed a cylinder fitted across it,
    r 10.4 mm, rms 0.44 mm, to the end of the sweep: 10 relations and a worst std of 0.43 mm,
    where the same 24 views modelled at once give its cone, its bore, 12 relations and 0.066 mm,
    and the scan re-scanned for the bad surface)."""

    def __init__(self, session: ScanSession, config: StationConfig, summary: dict,
                 live: LiveView | None, progress: bool):
        self.session, self.config, self.summary = session, config, summary
        self.live, self.progress = live, progress
        self.loaded = {}                   # views read and cleaned, kept across rounds
        self.calibration_cache = CalibrationCache()    # the self-calibration's work view by view
        self.registration: Registration | None = None
        self.earlier = None                # the part's points and reconstruction of the round before
        self.views: list[int] = []         # the views in the model
        self.shown: set[int] = set()       # the views in the live view
        self.count = 0
        self.merged = self.keep = self.result = self.model = None

    def prepare(self) -> None:
        """Beside the first sweep of a self-calibrating scan: each new view read and cleaned,
        and what the self-calibration will do with it (:func:`prepare_calibration`) done. (No
        provisional model from part of the sweep: a model grown warm from one made of half the
        views kept that one's over-segmentation, a face split in two.)"""
        start = time.perf_counter()
        records, clean = loaded_views(self.session, self.loaded)
        prepare_calibration(records, clean, self.calibration_cache)
        _add(self.summary, "registration", time.perf_counter() - start)

    def register(self) -> Registration:
        """Register the views on disk that are not yet (the axis known: a station calibration,
        or the self-calibration it makes here from the views there are)."""
        if self.registration is not None and self.registration.views == self.session.views_done():
            return self.registration
        start = time.perf_counter()
        registration = register_session(self.session, self.config, self.loaded, self.registration,
                                        self.calibration_cache)
        _add(self.summary, "registration", time.perf_counter() - start)
        warning = registration.overlap_warning()
        if warning:
            if "warnings" not in self.summary:      # said once, kept up to date in the summary
                log.warning(warning)
                if self.progress:
                    tqdm.write("warning: " + warning)
            self.summary["warnings"] = [warning]
        if self.live is not None:
            for index, angle, pose in zip(registration.views, registration.angles_deg,
                                          registration.poses):
                if index not in self.shown:
                    self.live.view(index, angle, transform(pose, self.loaded[index][1]), pose)
                    self.shown.add(index)
        self.registration = registration
        return registration

    def run(self) -> None:
        """Register the new views and grow the model with them."""
        registration = self.register()
        start = time.perf_counter()
        merged = merged_as_stored(registration)
        systematic = config_systematic(self.config, registration.to_json(),
                                       self.session.manifest["calibration"])
        keep, result = model_cloud(merged, self.config, self.earlier, systematic)
        _add(self.summary, "modelling", time.perf_counter() - start)
        model = result.to_dict()
        if self.live is not None:
            self.live.model(len(registration.views), merged.points[keep], result.labels, model)
        self.earlier = (merged.points[keep], result)
        self.merged, self.keep, self.result, self.model = merged, keep, result, model
        self.views = list(registration.views)
        self.count += 1
        worst_mm, worst_deg, where = worst_uncertainty(model)
        line = (f"model: {len(model['surfaces'])} surfaces, {len(model['constraints'])} "
                f"relations, worst std {worst_mm:.4f} mm ({where}) / {worst_deg:.4f}°, "
                f"{len(self.views)} views")
        log.info(line)
        if self.progress:
            tqdm.write(line)


def _seeded(config: StationConfig, sim_seed: int | None) -> StationConfig:
    if sim_seed is None:
        return config
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, seed=sim_seed))


def run_batch(config_path: str | None, out: str | None, repeat: int, parts: list[str] | None,
              progress: bool = True) -> list[dict]:
    """``scan --repeat N``: N scans in a row, each in its own session ``<out>/NN-<part>``; on the
    sim each puts the part (the next of ``parts``, cycling) down anew (placement seed k). A
    failed scan is recorded and the batch goes on. Returns one summary row per scan."""
    base = Path(out) if out else _default_dir()
    rows = []
    for k in range(repeat):
        part = parts[k % len(parts)] if parts else None
        where = base / f"{k:02d}-{part or 'part'}"
        start = time.perf_counter()
        try:
            session = run_scan(config_path, str(where), None, part, progress, sim_seed=k)
            model = session.read_json("model.json") or {}
            scan = model.get("scan", {})
            rows.append({"session": str(where), "part": part, "status": session.manifest["status"],
                         "views": scan.get("views"), "surfaces": scan.get("surfaces"),
                         "relations": scan.get("relations"), "worst_std_mm": scan.get("worst_std_mm"),
                         "stop_reason": scan.get("stop_reason"), "seconds": time.perf_counter() - start})
        except Exception as exc:          # noqa: BLE001 - the batch records it and goes on
            rows.append({"session": str(where), "part": part, "status": "failed",
                         "error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - start})
    base.mkdir(parents=True, exist_ok=True)
    (base / "batch.json").write_text(json.dumps(rows, indent=2))
    return rows


def _add(summary: dict, key: str, seconds: float) -> None:
    summary["seconds"][key] = summary["seconds"].get(key, 0.0) + seconds


def _rescan(session, config, model, merged, keep, result, registration) -> bool:
    """Plan the next views (appended to the session's plan); False when the loop should stop."""
    done = session.views_done()
    budget = config.scan.max_views - len(done)
    if budget <= 0:
        return False
    labels = result.labels
    c2p = registration.poses[0]
    at_zero = (rz(registration.angles_deg[0]) @ c2p)[:3, 3]
    angles = next_views(model, merged.points[keep], merged.normals[keep], labels, at_zero,
                        registration.angles_deg, config)[:budget]
    if not angles:
        return False
    log.info("re-scan after %d views at %s", len(done), ", ".join(f"{a:g}°" for a in angles))
    session.manifest["plan"]["angles_deg"] += angles
    session.manifest.setdefault("rescans", []).append(
        {"after_views": len(done), "angles_deg": angles, "time": time.time()})
    session.save_manifest()
    return True


def _stop_reason(config, views, worst_mm, worst_deg, floor: tuple[float, float]) -> str:
    """Why the scan stopped, in terms of the total std against the targets; ``floor``: the
    worst systematic std (mm, degrees), which no number of views averages away."""
    met = worst_mm <= config.scan.target_std_mm and worst_deg <= config.scan.target_std_deg
    if config.scan.max_views <= config.scan.views:
        return f"fixed sweep of {views} views (no re-scan budget: [scan] max_views)"
    if met:
        return (f"targets met: worst std {worst_mm:.4f} mm ≤ {config.scan.target_std_mm} mm and "
                f"{worst_deg:.4f}° ≤ {config.scan.target_std_deg}°")
    if floor[0] >= config.scan.target_std_mm or floor[1] >= config.scan.target_std_deg:
        return (f"targets not reachable: the station's systematic error alone is {floor[0]:.4f} mm "
                f"/ {floor[1]:.4f}° (worst surface), at or above the targets "
                f"{config.scan.target_std_mm} mm / {config.scan.target_std_deg}°, and no number of "
                f"views averages it away; worst total std {worst_mm:.4f} mm / {worst_deg:.4f}° "
                "(better calibration, or targets in [scan] at the station's floor)")
    if views >= config.scan.max_views:
        return f"view budget of {config.scan.max_views} spent (worst std {worst_mm:.4f} mm, {worst_deg:.4f}°)"
    return "no further view would see the uncertain surfaces better"


class Connection:
    """The station's devices, connected when the first view is to be taken and kept until
    :meth:`close` (a re-scan does not reconnect and home the table again). ``table``: the
    turntable opened already (:func:`acquisition.devices.open_table`), which the first
    connection takes over."""

    def __init__(self, session: ScanSession, config: StationConfig, part: str | None,
                 table: OpenTable | None = None):
        self.session, self.config, self.part = session, config, part
        self._stack = contextlib.ExitStack()
        self._devices = None
        self._table = table

    def devices(self):
        if self._devices is None:
            start = time.perf_counter()
            part = self.part or self.session.manifest.get("part")
            table, self._table = self._table, None
            self._devices = self._stack.enter_context(open_devices(self.config, part, table))
            self.session.manifest["devices"] = self._devices.describe()
            self.session.save_manifest()
            log.info("devices connected in %.1f s: %s", time.perf_counter() - start,
                     self.session.manifest["devices"])
        return self._devices

    @property
    def homing_s(self) -> float:
        """Seconds the table has spent in homing cycles on this connection (0 before it)."""
        return self._devices.turntable.homing_s if self._devices is not None else 0.0

    def close(self) -> None:
        self._devices = None
        self._stack.close()


def capture(session: ScanSession, config: StationConfig, part: str | None, progress: bool,
            connection: Connection | None = None, on_view=None) -> dict:
    """Capture every planned view not yet on disk; returns seconds spent waiting for the devices
    (``connect``: the table's homing, as much of it as the command did not spend loading), in the
    table's homing cycles (``homing``, ``$H`` to its ``ok``, table motion at the seek rate),
    moving and capturing.
    Uses ``connection``'s devices, or connects for this call only; ``on_view()`` is called after
    each view is on disk."""
    todo = session.views_to_do()
    timings = {"motion": 0.0, "camera": 0.0}
    if not todo:
        return timings
    plan = session.manifest["plan"]["angles_deg"]
    own = connection is None
    connection = connection or Connection(session, config, part)
    homed = connection.homing_s
    try:
        start = time.perf_counter()
        devices = connection.devices()
        timings["connect"] = time.perf_counter() - start     # the homing left to wait for
        truth = session.read_json("sim_truth.json") if devices.bench else None
        bar = tqdm(todo, desc="views", unit="view", disable=not progress)
        for index in bar:
            angle = plan[index]
            bar.set_postfix_str(f"{angle:.1f}°")
            start = time.perf_counter()
            status = devices.turntable.move_to(angle, config.turntable.feed_deg_min)
            timings["motion"] += time.perf_counter() - start
            start = time.perf_counter()
            view = devices.camera.capture_view()
            timings["camera"] += time.perf_counter() - start
            if devices.bench is not None:
                # truth first: a kill between the two writes leaves a truth entry for a view
                # that is captured again (and its entry replaced), never a view without truth
                truth = _merge_truth(truth, devices.bench.truth([(index, view.sequences[0])]))
                session.write_json("sim_truth.json", truth)
            session.write_view(index, view, angle, status.wpos)
            log.info("view %d at %.3f° (table reports %.3f°)", index, angle, status.wpos)
            if on_view is not None:
                on_view()
        timings["homing"] = connection.homing_s - homed
    finally:
        if own:
            connection.close()
    return timings


def _merge_truth(old: dict | None, new: dict) -> dict:
    if old is None:
        return new
    views = {v["view"]: v for v in old["views"]}
    views.update({v["view"]: v for v in new["views"]})
    return {**new, "views": [views[k] for k in sorted(views)]}


def loaded_views(session: ScanSession, loaded: dict[int, tuple] | None = None
                 ) -> tuple[list, list]:
    """The session's views on disk and their cleaned points, in view order; ``loaded``: views
    read and cleaned before (index → (record, clean points)), filled in as it goes."""
    loaded = {} if loaded is None else loaded
    for i in session.views_done():
        if i not in loaded:
            record = session.load_view(i)
            loaded[i] = (record, clean_points(record.view))
    done = session.views_done()
    return [loaded[i][0] for i in done], [loaded[i][1] for i in done]


def self_calibration(records: list, clean: list, config: StationConfig,
                     cache: CalibrationCache | None = None) -> TurntableCalibration:
    """The turntable axis from a scan's own views (no station calibration); ``cache``: what
    :func:`~acquisition.calibration.prepare_calibration` did with them already."""
    return calibrate(records, min_correction_deg=config.registration.min_correction_deg,
                     clean=clean, cache=cache, view_shift_mm=camera_view_shift_mm(config))


def registered(records: list, clean: list, calibration: TurntableCalibration,
               config: StationConfig, earlier: Registration | None = None) -> Registration:
    """The views registered and merged with the station's registration settings."""
    return register_views(records, calibration, config.registration,
                          config.sim.world.platter_radius_mm + 10.0, clean, earlier)


def register_session(session: ScanSession, config: StationConfig,
                     loaded: dict[int, tuple] | None = None,
                     earlier: Registration | None = None,
                     cache: CalibrationCache | None = None) -> Registration:
    """Register the session's views; write registration.json and merged.ply. ``loaded``: views
    read and cleaned by earlier rounds (index → (record, clean points)), filled in as it goes;
    ``earlier``: the previous round's registration (its views keep their poses); ``cache``: the
    self-calibration's work on the views done beside the capture."""
    records, clean = loaded_views(session, loaded)
    if session.manifest.get("calibration"):
        calibration = TurntableCalibration(**session.manifest["calibration"])
    else:
        calibration = self_calibration(records, clean, config, cache)
        session.manifest["calibration"] = calibration.__dict__
        session.manifest["calibration_source"] = "self (from this scan's views)"
        session.save_manifest()
        log.info("self-calibration from %d views: axis ±%.4f° (1σ), angle scale %.5f "
                 "(measured %.5f ± %.5f), errors ×%.1f the adjustment's covariance", len(records),
                 calibration.axis_std_deg, calibration.angle_scale,
                 calibration.angle_scale_measured, calibration.scale_std,
                 calibration.error_inflation)
    result = registered(records, clean, calibration, config, earlier)
    session.write_json("registration.json", result.to_json())
    write_merged_ply(session.path / "merged.ply", result.points, result.normals, result.view_index,
                     view_count=result.view_count)
    moved = [(v, c) for v, c in zip(result.views, result.corrections_deg) if c > 1e-9]
    log.info("registered %d views (%d merged points); angle errors ×%.1f the covariance; %s",
             len(records), len(result.points), result.angle_error_inflation,
             "corrected: " + ", ".join(f"view {v} by {c:.3f}°" for v, c in moved) if moved
             else "every view at the table's angle")
    return result
