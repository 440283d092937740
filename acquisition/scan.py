"""``scan2model scan``, first form: a fixed sweep of views captured into a resumable session,
registered and merged (``merged.ply``, ``registration.json``; ``sim_truth.json`` on the sim)."""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from .calibration import TurntableCalibration, calibrate, load_calibration
from .config import StationConfig, load_config
from .devices import open_devices
from .errors import SessionError
from .registration import register_views, write_merged_ply
from .session import ScanSession

__all__ = ["run_scan", "register_session"]


def _default_dir() -> Path:
    return Path("scans") / time.strftime("scan-%Y%m%d-%H%M%S")


def run_scan(config_path: str | None = None, out: str | None = None, resume: str | None = None,
             part: str | None = None, progress: bool = True) -> ScanSession:
    """Capture (or continue capturing) a session, then register it."""
    if resume:
        session = ScanSession.open(resume)
        config = load_config(session.manifest["config"]["source"])
        part = part or session.manifest.get("part")
        if session.manifest["plan"]["angles_deg"] != config.scan.angles():
            raise SessionError(f"{resume}: its plan differs from {config.source}'s [scan]; "
                               "resume with the config the scan was started with")
        session.begin_run()
    else:
        config = load_config(config_path)
        calibration = (load_calibration(config.calibration_path).__dict__
                       if config.calibration_path.is_file() else None)
        session = ScanSession.create(out or _default_dir(), {"source": config.source},
                                     config.scan.angles(), {}, calibration)
        session.manifest["part"] = part or (config.sim.part if config.turntable.port == "sim" else None)
        session.save_manifest()
    status, reason = "failed", "interrupted"
    try:
        capture(session, config, part, progress)
        register_session(session, config)
        status, reason = "complete", f"all {len(session.views_done())} views captured and registered"
    except KeyboardInterrupt:
        reason = "stopped by the user (Ctrl-C); resume with --resume"
        raise
    except Exception as exc:
        reason = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        session.finish(status, reason)
    return session


def capture(session: ScanSession, config: StationConfig, part: str | None, progress: bool) -> None:
    """Capture every planned view not yet on disk."""
    todo = session.views_to_do()
    if not todo:
        return
    plan = session.manifest["plan"]["angles_deg"]
    with open_devices(config, part or session.manifest.get("part")) as devices:
        session.manifest["devices"] = devices.describe()
        session.save_manifest()
        truth = session.read_json("sim_truth.json") if devices.bench else None
        bar = tqdm(todo, desc="views", unit="view", disable=not progress)
        for index in bar:
            angle = plan[index]
            bar.set_postfix_str(f"{angle:.1f}°")
            status = devices.turntable.move_to(angle, config.turntable.feed_deg_min)
            view = devices.camera.capture_view()
            if devices.bench is not None:
                # truth first: a kill between the two writes leaves a truth entry for a view
                # that is captured again (and its entry replaced), never a view without truth
                truth = _merge_truth(truth, devices.bench.truth([(index, view.sequences[0])]))
                session.write_json("sim_truth.json", truth)
            session.write_view(index, view, angle, status.wpos)


def _merge_truth(old: dict | None, new: dict) -> dict:
    if old is None:
        return new
    views = {v["view"]: v for v in old["views"]}
    views.update({v["view"]: v for v in new["views"]})
    return {**new, "views": [views[k] for k in sorted(views)]}


def register_session(session: ScanSession, config: StationConfig) -> None:
    """Register the session's views; write registration.json and merged.ply."""
    records = [session.load_view(i) for i in session.views_done()]
    if session.manifest.get("calibration"):
        calibration = TurntableCalibration(**session.manifest["calibration"])
    else:
        calibration = calibrate(records)       # self-calibration from this very scan
        session.manifest["calibration"] = calibration.__dict__
        session.manifest["calibration_source"] = "self (from this scan's views)"
        session.save_manifest()
    result = register_views(records, calibration, config.registration,
                            config.sim.world.platter_radius_mm + 10.0)
    session.write_json("registration.json", result.to_json())
    write_merged_ply(session.path / "merged.ply", result.points, result.normals, result.view_index)
