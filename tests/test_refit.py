"""``scan2model refit``: stored sessions re-modelled, in this process and through Dask, never
written to; what changed measured against the session's own model; an interrupted or failing
archive handled session by session."""

import hashlib
import json
import os
import shutil
import subprocess
import sys

import pytest
from conftest import REPO, station_config

from acquisition.cli import main
from acquisition.refit import compare_models, expected_seconds, refit, refit_session
from acquisition.station import read_merged


def _digest(directory):
    return {p.relative_to(directory).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Two sessions of a short sim scan (the second a copy under another name) and a third
    whose manifest (and its copy) is damaged."""
    tmp = tmp_path_factory.mktemp("archive")
    config = station_config(tmp, views=8, max_views=8, time_scale=10.0)   # the sim clocks ×10
    run = subprocess.run([sys.executable, "-m", "acquisition.cli", "scan", "--config", str(config),
                          "--part", "stepped_block", "--out", str(tmp / "scan-a")], cwd=REPO,
                         env={**os.environ, "DEPTHAI_LEVEL": "error"}, capture_output=True,
                         text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    shutil.copytree(tmp / "scan-a", tmp / "scan-b")
    shutil.copytree(tmp / "scan-a", tmp / "scan-c")
    for name in ("manifest.json", "manifest.copy.json"):     # both copies: not resumable
        (tmp / "scan-c" / name).write_text("{ not json")
    return tmp


def test_one_session_in_process_gives_the_sessions_own_model_and_leaves_it_untouched(archive, tmp_path):
    """The same code and settings on the same merged cloud: the same surfaces and relations,
    no parameter moved by a measurable fraction of its std; the session's files unchanged."""
    before = _digest(archive / "scan-a")
    row = refit_session(archive / "scan-a", tmp_path)
    assert row["status"] == "done", row
    assert _digest(archive / "scan-a") == before
    out = tmp_path / "scan-a"
    assert {"model.json", "merged.ply", "model.step", "model.stl", "report.html",
            "registration.json", "refit_row.json"} <= {p.name for p in out.iterdir()}
    assert not list(tmp_path.glob(".*partial"))
    session_model = json.loads((archive / "scan-a" / "model.json").read_text())
    assert row["surfaces_after"] == row["surfaces_before"] == len(session_model["surfaces"])
    assert row["relations_after"] == row["relations_before"]
    assert row["added"] == row["dropped"] == []
    assert row["largest_change_sigma"] < 1e-3
    # registered again from the views (self-calibrated again): the views at the same angles.
    # (The model is not compared: open3d's threaded ICP sums in no fixed order, and a cloud
    # differing in the last bits can be segmented otherwise.)
    redo = refit_session(archive / "scan-a", tmp_path / "redo", registration="redo")
    assert redo["status"] == "done", redo
    stored, again = (json.loads((d / "registration.json").read_text())["views"]
                     for d in (archive / "scan-a", tmp_path / "redo" / "scan-a"))
    assert [v["view"] for v in again] == [v["view"] for v in stored]
    for a, b in zip(stored, again):
        assert b["table_angle_deg"] == pytest.approx(a["table_angle_deg"], abs=1e-6)
        assert b["angle_std_deg"] == pytest.approx(a["angle_std_deg"], rel=1e-3)


def test_sessions_in_object_storage_are_refitted_from_their_fsspec_urls(archive, tmp_path):
    """Sessions named by fsspec URLs (fsspec's in-memory filesystem standing in for s3://): a
    glob of them finds the sessions, each is refitted from a copy of what it reads and gives the
    model its local twin gives, its row names its URL, and the stored files are unchanged."""
    import fsspec

    fs = fsspec.filesystem("memory")
    fs.put(str(archive / "scan-a"), "/bucket/scans/scan-a", recursive=True)
    stored = {p: fs.cat(p) for p in fs.find("/bucket/scans")}
    rows = refit(["memory://bucket/scans/scan-*"], tmp_path / "url", workers=0, progress=False)
    local = refit_session(archive / "scan-a", tmp_path / "local")
    assert [(r["session"], r["status"]) for r in rows] == [("scan-a", "done")], rows
    assert rows[0]["path"] == "memory:///bucket/scans/scan-a"
    url_model, local_model = (json.loads((tmp_path / d / "scan-a" / "model.json").read_text())
                              for d in ("url", "local"))
    assert url_model["surfaces"] == local_model["surfaces"]
    assert url_model["constraints"] == local_model["constraints"]
    assert rows[0]["largest_change_sigma"] == local["largest_change_sigma"]
    redo = refit_session("memory://bucket/scans/scan-a", tmp_path / "redo", registration="redo")
    assert redo["status"] == "done", redo
    assert {p: fs.cat(p) for p in fs.find("/bucket/scans")} == stored
    fs.rm("/bucket", recursive=True)


def test_compare_models_names_what_moved_and_what_was_added_or_dropped(archive):
    model = json.loads((archive / "scan-a" / "model.json").read_text())
    changed = json.loads(json.dumps(model))
    plane = next(s for s in changed["surfaces"] if s["type"] == "plane")
    plane["d"] += 3 * plane["std"]["location_mm"]         # moved by 3 σ along its normal
    dropped = changed["constraints"].pop()
    row = compare_models(model, changed)
    assert row["largest_change"] == f"{plane['id']}.position"
    assert row["largest_change_sigma"] == pytest.approx(3.0, rel=1e-6)
    assert len(row["dropped"]) == 1 and row["dropped"][0].startswith(dropped["type"])
    assert compare_models(changed, model)["added"] == row["dropped"]
    # the same relation with its two surfaces named the other way round is neither
    kinds = {c["id"]: c["type"] for c in model["surfaces"]}
    swapped = json.loads(json.dumps(model))
    pair = next(c for c in swapped["constraints"]
                if len(c["surfaces"]) == 2 and len({kinds[i] for i in c["surfaces"]}) == 1)
    pair["surfaces"].reverse()
    same = compare_models(model, swapped)
    assert same["added"] == same["dropped"] == []


def test_the_longest_refits_go_first_by_the_seconds_their_stored_models_took(archive, tmp_path):
    """The cluster's order: a session's stored fit seconds, and a session never modelled (no
    model.json, or one without its seconds) before every modelled one."""
    stored = json.loads((archive / "scan-a" / "model.json").read_text())["fit"]["seconds"]
    assert expected_seconds(archive / "scan-a") == stored > 0
    unmodelled = tmp_path / "unmodelled"
    shutil.copytree(archive / "scan-a", unmodelled, ignore=shutil.ignore_patterns("model.json"))
    assert expected_seconds(unmodelled) == float("inf")
    (unmodelled / "model.json").write_text(json.dumps({"surfaces": []}))
    assert expected_seconds(unmodelled) == float("inf")


def test_a_refit_that_keeps_the_registration_loads_neither_open3d_nor_depthai(archive, tmp_path):
    """What each worker of a cluster imports before its first session: a kept registration
    needs neither the registration's library (open3d) nor the camera's (depthai), a second or
    more of every worker's start. In a fresh interpreter: the refit's modules and what they read
    and write in a kept refit (the session, its config, its merged cloud, a merged cloud)."""
    script = f"""
import sys
from acquisition import exports, refit, report
from acquisition.config import load_config
from acquisition.registration import write_merged_ply
from acquisition.session import ScanSession
from acquisition.station import read_merged
session = ScanSession.open({str(archive / "scan-a")!r})
load_config(session.manifest["config"]["source"])
merged, labels = read_merged(session.path / "merged.ply")
write_merged_ply({str(tmp_path / "merged.ply")!r}, merged.points, merged.normals,
                 merged.view_index, labels, merged.view_count)
print(len(merged.points), *sorted({{"open3d", "depthai"}} & set(sys.modules)))
"""
    run = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    points = len(read_merged(archive / "scan-a" / "merged.ply")[0].points)
    assert run.stdout.split() == [str(points)], run.stdout + run.stderr[-2000:]


def test_an_archive_through_dask_matches_the_serial_run_and_resumes(archive, tmp_path):
    """Two workers of a LocalCluster: each good session done, the damaged one a row with its
    error (not the end of the run); the models equal the in-process ones to the printed digits;
    run again, the finished sessions are skipped and the failed one tried again."""
    serial = refit([str(archive / "scan-a")], tmp_path / "serial", workers=0, progress=False)
    rows = refit([str(archive / "scan-*")], tmp_path / "dask", workers=2, progress=False)
    status = {r["session"]: r["status"] for r in rows}
    assert status == {"scan-a": "done", "scan-b": "done", "scan-c": "failed"}
    failed = next(r for r in rows if r["session"] == "scan-c")
    assert "manifest.json is damaged" in failed["error"]
    ours = json.loads((tmp_path / "dask" / "scan-a" / "model.json").read_text())
    theirs = json.loads((tmp_path / "serial" / "scan-a" / "model.json").read_text())
    for a, b in zip(ours["surfaces"], theirs["surfaces"]):
        assert a["type"] == b["type"]
        for key in ("d", "radius"):
            if key in a:
                assert f"{a[key]:.4f}" == f"{b[key]:.4f}"
    assert serial[0]["largest_change_sigma"] == pytest.approx(
        next(r for r in rows if r["session"] == "scan-a")["largest_change_sigma"], abs=1e-3)
    csv_rows = (tmp_path / "dask" / "refit.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 4 and csv_rows[0].startswith("session,status")
    again = refit([str(archive / "scan-*")], tmp_path / "dask", workers=0, progress=False)
    assert [r["status"] for r in again] == ["done before", "done before", "failed"]


def test_the_command_line(archive, tmp_path, capsys):
    assert main(["refit", str(archive / "scan-b"), "--out", str(tmp_path), "--workers", "0"]) == 0
    out = capsys.readouterr().out
    assert "scan-b" in out and "done" in out and "refit.csv" in out
    assert main(["refit", str(archive / "nothing-*"), "--out", str(tmp_path)]) == 2
    assert "no scan session there" in capsys.readouterr().err
