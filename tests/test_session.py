"""Scan sessions on disk: atomic records, validation naming the damaged file, resume after a
SIGKILL with no view captured twice and none lost."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from acquisition.camera import View
from acquisition.errors import SessionError
from acquisition.session import ScanSession
from conftest import REPO, station_config


def _view(seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(250, 350, (40, 64)).astype(np.float32)
    return View(depth, np.full(depth.shape, 4, np.uint8), np.eye(3), [1, 2, 3, 4], [0.1, 0.2, 0.3, 0.4])


def test_views_round_trip_and_are_listed(tmp_path):
    session = ScanSession.create(tmp_path / "s", {"source": "x"}, [0.0, 90.0, 180.0], {}, None)
    session.write_view(1, _view(1), 90.0, 89.999)
    again = ScanSession.open(tmp_path / "s")
    assert again.views_done() == [1] and again.views_to_do() == [0, 2]
    record = again.load_view(1)
    np.testing.assert_array_equal(record.view.depth_mm, _view(1).depth_mm)
    assert record.commanded_deg == 90.0 and record.reported_deg == pytest.approx(89.999)


def test_a_session_directory_is_never_overwritten(tmp_path):
    ScanSession.create(tmp_path / "s", {}, [0.0], {}, None)
    with pytest.raises(SessionError, match="already holds files; continue it with --resume"):
        ScanSession.create(tmp_path / "s", {}, [0.0], {}, None)


def test_damaged_files_are_named(tmp_path):
    session = ScanSession.create(tmp_path / "s", {}, [0.0, 10.0], {}, None)
    session.write_view(0, _view(), 0.0, 0.0)
    session.view_path(1).write_bytes(b"PK\x03\x04 truncated")
    assert session.views_done() == [0]                 # the damaged view is to be captured again
    with pytest.raises(SessionError, match="0001.npz is damaged"):
        session.load_view(1)
    # a view known whole, then cut short in place (a pulled disk, another program): not done
    whole = session.view_path(0).read_bytes()
    session.view_path(0).write_bytes(whole[: len(whole) // 2])
    assert session.views_done() == []
    session.view_path(0).write_bytes(whole)
    assert session.views_done() == [0]
    # a damaged manifest: the session goes on from its copy; both damaged, it is named
    (tmp_path / "s" / "manifest.json").write_text("{not json")
    assert ScanSession.open(tmp_path / "s").manifest["plan"]["angles_deg"] == [0.0, 10.0]
    (tmp_path / "s" / "manifest.copy.json").write_bytes(b"")
    with pytest.raises(SessionError, match="manifest.json is damaged .*copy manifest.copy.json "
                                           "is damaged too"):
        ScanSession.open(tmp_path / "s")
    with pytest.raises(SessionError, match="not a scan session"):
        ScanSession.open(tmp_path)


def test_no_pickle_in_session_files(tmp_path):
    session = ScanSession.create(tmp_path / "s", {}, [0.0], {}, None)
    path = session.write_view(0, _view(), 0.0, 0.0)
    with np.load(path, allow_pickle=False) as data:      # would raise if anything were pickled
        assert set(data.files) >= {"depth_mm", "intrinsics", "commanded_deg"}


def _scan_cmd(*args):
    return [sys.executable, "-m", "acquisition.cli", "scan", *args]


def test_scan_killed_mid_way_resumes_without_losing_or_repeating_views(tmp_path):
    out = tmp_path / "scan"
    env = {**os.environ, "DEPTHAI_LEVEL": "error"}
    # the fixed 24-view sweep, the sim clocks ×5 (the kill comes after 8 views, whenever)
    config = station_config(tmp_path, max_views=0, time_scale=5.0)
    proc = subprocess.Popen(_scan_cmd("--config", str(config), "--out", str(out), "--part", "l_bracket"),
                            cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        done = len(list((out / "views").glob("*.npz"))) if (out / "views").exists() else 0
        if done >= 8:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = sorted(int(p.stem) for p in (out / "views").glob("[0-9]*.npz"))
    assert 8 <= len(killed_at) < 24
    stamps = {i: os.stat(out / "views" / f"{i:04d}.npz").st_mtime_ns for i in killed_at}
    # the capture finished first (--capture-only), the model made by a second resume
    result = subprocess.run(_scan_cmd("--resume", str(out), "--capture-only"), cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    session = ScanSession.open(out)
    assert session.manifest["status"] == "captured" and not (out / "model.json").exists()
    assert session.views_done() == list(range(24))
    result = subprocess.run(_scan_cmd("--resume", str(out)), cwd=REPO, env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    session = ScanSession.open(out)
    assert session.views_done() == list(range(24))
    # the views captured before the kill were kept as they were, not captured again
    assert all(os.stat(out / "views" / f"{i:04d}.npz").st_mtime_ns == stamps[i] for i in killed_at)
    commanded = [session.load_view(i).commanded_deg for i in range(24)]
    assert commanded == [15.0 * i for i in range(24)]
    assert session.manifest["status"] == "complete" and len(session.manifest["runs"]) == 3
    assert session.manifest["runs"][0]["exit_status"] == "died"
    truth = json.loads((out / "sim_truth.json").read_text())
    assert [v["view"] for v in truth["views"]] == list(range(24))
    assert (out / "merged.ply").is_file() and (out / "registration.json").is_file()
    assert not list(out.rglob("*.tmp"))
    _check_against_truth(out, session, truth)


def _check_against_truth(out, session, truth):
    """The scan's self-calibration and registration against the simulator's ground truth."""
    import open3d as o3d
    from hardware_sim.depth_camera import DepthPhysics
    from hardware_sim.evaluate import calibration_errors, cloud_to_mesh, pose_errors
    from hardware_sim.parts import load_part

    cal = session.manifest["calibration"]
    axis = calibration_errors(cal, truth)
    # within 3.5 of the reported σ (per component; a 2-D error beyond it: 0.2 %), and within
    # what the station needs of 24 views
    assert axis["direction_deg"] < 3.5 * cal["axis_std_deg"] and axis["direction_deg"] < 0.1
    assert axis["position_mm"] < 3.5 * cal["point_std_mm"] and axis["position_mm"] < 0.2
    # the camera's own error per view (the station's sensor profile) is part of that σ
    assert 0.0 < cal["point_std_systematic_mm"] <= cal["point_std_mm"]
    assert cal["angle_scale"] == 1.0            # the sim table turns as commanded: scale held
    registration = json.loads((out / "registration.json").read_text())
    assert all(v["correction_deg"] < 1e-9 for v in registration["views"])   # nor any view moved
    errors = pose_errors(registration, truth)
    assert errors["translation_mm"].max() < 0.1                        # per view, mm
    # a view's rotation error is the axis tilt the calibration leaves (camera side) plus the scale
    # error it could not rule out (at most half a turn's worth)
    bound = 3.5 * (cal["axis_std_deg"] + 180.0 * cal["scale_std"])
    assert errors["rotation_deg"].max() < bound
    cloud = o3d.t.io.read_point_cloud(str(out / "merged.ply"))
    assert {"normals", "label", "view"} <= set(cloud.point)
    g = errors["alignment"]
    points = cloud.point.positions.numpy().astype(float) @ g[:3, :3].T + g[:3, 3]
    dist = cloud_to_mesh(points, load_part(truth["part"]), np.asarray(truth["part_to_platter"]))
    # the merged cloud (several frames and views per point) is closer to the true mesh than one
    # frame's depth noise at 300 mm: RMS within σ_z, 95% within 2σ_z
    sigma_z = DepthPhysics().depth_sigma_mm(300.0)
    assert np.sqrt(np.mean(dist ** 2)) < sigma_z
    assert np.percentile(dist, 95) < 2 * sigma_z


def test_a_write_a_dead_process_left_unfinished_is_cleared_when_the_session_is_taken(tmp_path):
    """A SIGKILL between an atomic write's temp file and its rename leaves ``.NAME.PID.tmp``;
    the next process to hold the session removes it and keeps every whole file."""
    session = ScanSession.create(tmp_path / "s", {}, [0.0, 90.0], {}, None)
    session.write_view(0, _view(), 0.0, 0.0)
    stale = [session.views_dir / ".0001.npz.4242.tmp", session.path / ".manifest.json.4242.tmp"]
    for path in stale:
        path.write_bytes(b"half a write")
    again = ScanSession.open(tmp_path / "s")
    again.lock()
    try:
        assert not any(path.exists() for path in stale)
        assert again.views_done() == [0] and again.views_to_do() == [1]
    finally:
        again.unlock()
