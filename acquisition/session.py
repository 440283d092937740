"""Scan sessions on disk: a manifest and one record per view, every file written atomically
(temp file, fsync, rename), so a crash or a pulled cable at any moment leaves a valid session that
``scan2model scan --resume DIR`` continues. Files are data only (JSON and npz, no pickle); loading
validates them and names a damaged file; a damaged view found on resume is set aside
(``views/0007.npz.damaged``) and captured again. One process at a time works on a session: a
second one is refused (:meth:`ScanSession.lock`).

::

    session/
      manifest.json      format, software version, config, calibration, devices, plan, status
      manifest.copy.json the same, written just before it (one of them is whole, whatever happens)
      views/0007.npz     depth_mm (float32), valid_count, intrinsics, commanded/reported angle,
                         frame sequence numbers and times
      registration.json  written by registration
      sim_truth.json     on the simulator only (never read by the pipeline)
"""

from __future__ import annotations

import fcntl
import io
import json
import logging
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .frames import View
from .data_files import read_json
from .durable import atomic_write, unfinished_writes
from .errors import SessionError

__all__ = ["ScanSession", "ViewRecord", "SOFTWARE_VERSION"]

log = logging.getLogger("scan2model.session")

FORMAT = 1
BACKUP = "manifest.copy.json"
SOFTWARE_VERSION = "0.1.0"
_VIEW_KEYS = {"depth_mm", "valid_count", "intrinsics", "commanded_deg", "reported_deg",
              "sequences", "timestamps_s", "rejected_frames", "captured_at"}


def _read_manifest(path: Path) -> dict:
    if not path.is_file():
        raise SessionError(f"{path} is missing")
    manifest = read_json(path, SessionError)
    missing = {"format", "plan", "config", "status"} - set(manifest)
    if missing or manifest.get("format") != FORMAT:
        raise SessionError(f"{path}: not a format-{FORMAT} manifest "
                           f"(missing {', '.join(sorted(missing)) or 'nothing'})")
    return manifest


@dataclass
class ViewRecord:
    """A view read back from disk: the capture and where the table was."""

    index: int
    view: View
    commanded_deg: float
    reported_deg: float
    captured_at: float


class ScanSession:
    """One scan's directory. Create with :meth:`create`, reopen with :meth:`open`."""

    def __init__(self, path: Path, manifest: dict):
        self.path, self.manifest = Path(path), manifest
        self._lock_fd: int | None = None
        # view index -> (size, mtime) of its file when it last loaded whole: a file unchanged
        # since is not read again to know it is done (the loop asks after every view)
        self._loaded: dict[int, tuple[int, int]] = {}

    def lock(self) -> None:
        """Hold the session for this process (an advisory lock on ``.lock``, let go when the
        process ends, however it ends); :class:`SessionError` if another process holds it. Temp
        files of writes that a dead process left unfinished are removed."""
        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise SessionError(f"{self.path} is in use by another scan (process {holder}); wait "
                               "for it to end, or stop it, before resuming") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._lock_fd = fd
        # no other process writes here now: an atomic write's temp file was left by one that
        # died before renaming it in (the file it was for is whole or absent)
        for stale in [*unfinished_writes(self.path), *unfinished_writes(self.views_dir)]:
            log.info("%s: removed, left by a write that did not finish", stale.name)
            stale.unlink(missing_ok=True)

    def unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    @property
    def views_dir(self) -> Path:
        return self.path / "views"

    @classmethod
    def create(cls, path: str | Path, config: dict, plan: list[float], devices: dict,
               calibration: dict | None) -> "ScanSession":
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise SessionError(f"{path} already holds files; continue it with --resume {path} "
                               "or choose another --out")
        (path / "views").mkdir(parents=True, exist_ok=True)
        manifest = {"format": FORMAT, "software": {"name": "scan2model", "version": SOFTWARE_VERSION},
                    "created": time.time(), "config": config, "plan": {"angles_deg": plan},
                    "devices": devices, "calibration": calibration, "status": "running",
                    "views_done": [], "runs": [{"started": time.time()}]}
        session = cls(path, manifest)
        session.save_manifest()
        return session

    @classmethod
    def open(cls, path: str | Path) -> "ScanSession":
        path = Path(path)
        manifest_path, backup = path / "manifest.json", path / BACKUP
        if not manifest_path.is_file() and not backup.is_file():
            raise SessionError(f"{path} is not a scan session (no manifest.json)")
        try:
            manifest = _read_manifest(manifest_path)
        except SessionError as exc:
            try:
                manifest = _read_manifest(backup)
            except SessionError:
                raise SessionError(f"{exc}; its copy {BACKUP} is damaged too: the view files "
                                   "are intact but the session cannot be resumed") from None
            log.warning("%s; continuing from its copy %s", exc, BACKUP)
        (path / "views").mkdir(exist_ok=True)
        return cls(path, manifest)

    def save_manifest(self) -> None:
        """Write the manifest, its copy first (a reader finds one of them whole whatever
        happens to the other: a crash between the two writes, a damaged disk block)."""
        data = json.dumps(self.manifest, indent=2).encode()
        atomic_write(self.path / BACKUP, data)
        atomic_write(self.path / "manifest.json", data)

    def write_json(self, name: str, data: dict) -> Path:
        target = self.path / name
        atomic_write(target, json.dumps(data, indent=2).encode())
        return target

    def read_json(self, name: str) -> dict | None:
        target = self.path / name
        if not target.is_file():
            return None
        return read_json(target, SessionError)

    # --- views --------------------------------------------------------------------------------
    def view_path(self, index: int) -> Path:
        return self.views_dir / f"{index:04d}.npz"

    def write_view(self, index: int, view: View, commanded_deg: float, reported_deg: float) -> Path:
        buffer = io.BytesIO()
        np.savez_compressed(buffer, depth_mm=view.depth_mm, valid_count=view.valid_count,
                            intrinsics=view.intrinsics, commanded_deg=commanded_deg,
                            reported_deg=reported_deg, sequences=np.asarray(view.sequences),
                            timestamps_s=np.asarray(view.timestamps_s),
                            rejected_frames=view.rejected_frames, captured_at=time.time())
        target = self.view_path(index)
        atomic_write(target, buffer.getvalue())
        if index not in self.manifest["views_done"]:
            self.manifest["views_done"] = sorted(self.manifest["views_done"] + [index])
        self.save_manifest()
        return target

    def load_view(self, index: int) -> ViewRecord:
        target = self.view_path(index)
        try:
            stat = target.stat()
            with np.load(target, allow_pickle=False) as data:
                missing = _VIEW_KEYS - set(data.files)
                if missing:
                    raise SessionError(f"{target}: missing {', '.join(sorted(missing))}")
                depth = data["depth_mm"]
                if depth.ndim != 2 or data["valid_count"].shape != depth.shape \
                        or data["intrinsics"].shape != (3, 3):
                    raise SessionError(f"{target}: arrays of inconsistent shapes")
                view = View(depth, data["valid_count"], data["intrinsics"],
                            data["sequences"].tolist(), data["timestamps_s"].tolist(),
                            int(data["rejected_frames"]))
                record = ViewRecord(index, view, float(data["commanded_deg"]),
                                    float(data["reported_deg"]), float(data["captured_at"]))
            self._loaded[index] = (stat.st_size, stat.st_mtime_ns)
            return record
        except SessionError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise SessionError(f"{target} is damaged ({exc}); delete it and resume to capture "
                               "that view again") from exc

    def views_done(self) -> list[int]:
        """Indices of the views whose record on disk is complete and readable (a file is read
        again only if its size or modification time changed since it last loaded)."""
        done = []
        for path in sorted(self.views_dir.glob("[0-9][0-9][0-9][0-9].npz")):
            index = int(path.stem)
            try:
                stat = path.stat()
                if self._loaded.get(index) != (stat.st_size, stat.st_mtime_ns):
                    self.load_view(index)
            except (OSError, SessionError):
                continue
            done.append(index)
        return done

    def set_aside_damaged(self) -> list[int]:
        """Rename every view file that does not load to ``NNNN.npz.damaged`` (kept for a
        look, never read) so that it is captured again; returns their indices."""
        damaged = []
        for path in sorted(self.views_dir.glob("[0-9][0-9][0-9][0-9].npz")):
            try:
                self.load_view(int(path.stem))
            except SessionError as exc:
                log.warning("%s; set aside as %s.damaged, to be captured again", exc, path.name)
                os.replace(path, path.with_name(path.name + ".damaged"))
                damaged.append(int(path.stem))
        if damaged:
            self.manifest["views_done"] = [i for i in self.manifest["views_done"] if i not in damaged]
            self.save_manifest()
        return damaged

    def views_to_do(self) -> list[int]:
        done = set(self.views_done())
        return [i for i in range(len(self.manifest["plan"]["angles_deg"])) if i not in done]

    def begin_run(self) -> None:
        """Start a new run record; a previous run without a stop record died (kill, crash, power)."""
        last = self.manifest["runs"][-1]
        if "stopped" not in last:
            last.update(exit_status="died", reason="the process ended without a stop record "
                        "(killed, crashed, or the power went)")
        self.manifest["runs"].append({"started": time.time()})
        self.manifest["status"] = "running"
        self.save_manifest()

    def finish(self, status: str, reason: str) -> None:
        """Record how the run ended (in ``finally``: complete, failed, interrupted)."""
        self.manifest["status"] = status
        self.manifest["runs"][-1].update(stopped=time.time(), exit_status=status, reason=reason)
        self.save_manifest()
