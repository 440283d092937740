"""The station loop on the simulated bench: a short first sweep, re-scans chosen where surfaces
are uncertain until the view budget is spent, and the deliverables a CAD user opens: model.json,
merged.ply with labels, model.stl, model.step, and report.html looked at in headless Chromium."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, station_config

from acquisition.config import load_config
from hardware_sim.table import simulated_table


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("station")
    out = tmp / "scan"
    env = {**os.environ, "DEPTHAI_LEVEL": "error"}
    # a first sweep of 8 views, 2 per re-scan, at most 12, and a target that more views bring
    # some surfaces closer to (their std is mostly the camera's error per view, which views
    # average) but that the self-calibration's floor keeps out of reach for others
    config = station_config(tmp, views=8, max_views=12, rescan_batch=2, target_std_mm=0.02,
                            target_std_deg=1.0)
    result = subprocess.run([sys.executable, "-m", "acquisition.cli", "scan", "--config", str(config),
                             "--part", "chamfered_block", "--out", str(out),
                             "--view", str(tmp / "live.rrd")], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result.stdout


def test_rescans_until_the_budget_and_says_why(session):
    """Re-scans while some surface is above the target and more views can bring it down; at
    the end the stop reason says that the rest is below the station's systematic floor."""
    out, stdout = session
    manifest = json.loads((out / "manifest.json").read_text())
    plan = manifest["plan"]["angles_deg"]
    assert plan[:8] == [45.0 * i for i in range(8)] and len(plan) == 12
    extra = plan[8:]
    # new angles, each away from every view already taken when it was chosen
    for k, angle in enumerate(extra):
        before = plan[:8 + 2 * (k // 2)]
        assert min(abs((angle - a + 180) % 360 - 180) for a in before) > 3.0
    assert [r["after_views"] for r in manifest["rescans"]] == [8, 10]
    model = json.loads((out / "model.json").read_text())
    assert model["scan"]["views"] == 12
    assert model["scan"]["stop_reason"].startswith("targets not reachable: the station's "
                                                   "systematic error alone")
    floor = max(s["std_floor"]["location_mm"] for s in model["surfaces"])
    assert floor >= 0.02 > min(s["std_floor"]["location_mm"] for s in model["surfaces"])
    assert stdout.count("relations, worst std") == model["scan"]["model_rounds"] >= 3  # a line per round
    seconds = model["scan"]["seconds"]
    assert {"capture", "connect", "homing", "motion", "camera", "registration", "modelling",
            "waited", "exports"} <= set(seconds)
    # the homing cycle at connection timed whole: the seek to the switch from where the table
    # stood, at the seek rate ($25, degrees per minute)
    firmware = simulated_table(load_config(out.parent / "station.toml").sim)
    travel = (firmware.home_switch_deg - firmware.table_angle_deg) % 360.0
    assert seconds["homing"] >= travel / (firmware.settings[25] / 60.0) > 1.0
    # the session's log keeps the record: every view, the calibration, each model, each re-scan
    log = (out / "scan.log").read_text()
    assert all(f"view {i} at {a:.3f}°" in log for i, a in enumerate(plan))
    assert "self-calibration from 8 views" in log
    assert log.count("relations, worst std") == stdout.count("relations, worst std") >= 3
    assert log.count("re-scan after") == 2 and "run ended: complete (12 views; targets not reachable" in log


def test_model_finds_the_block_and_its_designed_relations(session):
    from hardware_sim.evaluate import score_session

    out, _ = session
    score = score_session(out)
    match, relations = score["match"], score["relations"]
    assert len(match["found"]) == 6 and not match["wrong_type"] and not match["spurious"]
    assert len(relations["recalled"]) >= 7 and not relations["wrong"]
    # a designed relation left out is one the error model cannot tell from the next round
    # value (a self-calibration from 8 views knows the axis position to ~0.2 mm, which moves
    # opposite faces by twice that), never one the data rejected
    model = json.loads((out / "model.json").read_text())
    back = {f"S{k}": t for t, k in score["match"]["mapping"].items()}
    for text in relations["missed"]:
        name, ids = text.rstrip(")").split("(")
        truth_ids = {i.strip() for i in ids.split(",")}
        decisions = [d for d in model["discovery"] if d["type"] == name
                     and {back.get(sid) for sid in d["surfaces"]} == truth_ids]
        assert decisions and all("cannot tell it from the next round value" in d["reason"]
                                 for d in decisions), (text, decisions)
    # every designed dimension (mm or degrees) the model holds exactly, or one it left free
    # within 3 σ of its recorded total σ (a dimension of a relation left out is measured)
    for dim in relations["dimensions"]:
        if dim["relation"] in relations["recalled"]:
            continue
        name, ids = dim["relation"].rstrip(")").split("(")
        truth_ids = {i.strip() for i in ids.split(",")}
        std = [d[f"std_{dim['unit']}"] for d in model["discovery"] if d["type"] == name
               and {back.get(sid) for sid in d["surfaces"]} == truth_ids]
        assert std and dim["error"] < 3 * min(std), (dim, std)


def test_exports_open_as_cad_files(session):
    import trimesh
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer

    out, _ = session
    model = json.loads((out / "model.json").read_text())
    mesh = trimesh.load_mesh(out / "model.stl")
    assert len(mesh.faces) > 100
    # the mesh lies on the fitted surfaces: distances of its vertices to the nearest surface
    from fitting.primitives import from_fields
    surfaces = [from_fields(s) for s in model["surfaces"]]
    gap = np.min([np.abs(s.distances(mesh.vertices)) for s in surfaces], axis=0)
    assert np.max(gap) < 1e-4                  # STL stores float32 coordinates
    reader = STEPControl_Reader()
    assert int(reader.ReadFile(str(out / "model.step"))) == 1       # IFSelect_RetDone
    reader.TransferRoots()
    explorer, faces = TopExp_Explorer(reader.OneShape(), TopAbs_FACE), 0
    while explorer.More():
        faces += 1
        explorer.Next()
    assert faces == len(model["surfaces"]) == model["exports"]["step_faces"]
    import open3d as o3d
    cloud = o3d.t.io.read_point_cloud(str(out / "merged.ply"))
    labels = cloud.point.label.numpy().ravel()
    assert set(np.unique(labels[labels >= 0])) == set(range(len(model["surfaces"])))


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian chromium is installed by .ci/install")
def test_report_renders_in_headless_chromium(session, tmp_path):
    from PIL import Image

    out, _ = session
    scanned = (out / "report.html").read_text()   # half its figures drawn in a process beside
    subprocess.run([sys.executable, "-m", "acquisition.cli", "report", str(out)], check=True,
                   capture_output=True, timeout=300)
    page = (out / "report.html").read_text()
    assert page == scanned                        # all drawn in one: the same pictures
    assert page.count("data:image/png;base64,") == 4 and "src=\"http" not in page   # self-contained
    shot = tmp_path / "report.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    "--window-size=1280,2400", f"--screenshot={shot}", (out / "report.html").as_uri()],
                   check=True, capture_output=True, timeout=120)
    image = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert image.shape[:2] == (2400, 1280)
    # the pictures rendered: plenty of saturated colour (the surface colours, the deviation map)
    saturation = image.max(axis=2) - image.min(axis=2)
    assert (saturation > 80).mean() > 0.02
    # and text rendered: dark pixels of the headings and tables
    assert (image.max(axis=2) < 60).mean() > 0.002


def test_a_report_is_written_whole_when_its_figure_process_has_died(tmp_path):
    """A report whose figure process died (killed, out of memory) is drawn here instead: the
    same page as one drawn without it."""
    from acquisition.figure_process import figure_process
    from acquisition.report import write_report
    from fitting.reconstruction import reconstruct
    from hardware_sim.surface_samples import sample_cylinder, sample_plane

    rng = np.random.default_rng(0)
    floor = sample_plane(rng, [0, 0, 1], 0.0, 1500, centre=[0, 0, 0], size=(60, 60), sigma=0.1)
    boss = sample_cylinder(rng, [0, 0, 0], [0, 0, 1], 10.0, 1500, length=20, sigma=0.1)
    points = np.vstack([floor[0], boss[0] + [0, 0, 11]])
    result = reconstruct(points)
    model, summary = result.to_dict(), {"points": len(points)}
    write_report(tmp_path / "alone.html", model, points, result.labels, None, {}, summary)
    with figure_process() as helper:
        with pytest.raises(Exception):
            helper.submit(os._exit, 1).result()          # its process gone: the pool broken
        write_report(tmp_path / "helped.html", model, points, result.labels, None, {}, summary,
                     helper)
    assert (tmp_path / "helped.html").read_text() == (tmp_path / "alone.html").read_text()


def test_the_figure_process_ends_with_the_command_that_started_it(tmp_path):
    """A scan killed by SIGKILL (or a pulled plug) cannot shut its figure process down: the
    process leaves by itself, at once, instead of waiting for ever on its task queue with the
    command's output pipes (a soak's run hung on them, and each killed scan left a process)."""
    import signal
    import time

    script = tmp_path / "start.py"
    script.write_text("import os, time\n"
                      "from acquisition.figure_process import figure_process\n"
                      "if __name__ == '__main__':\n"
                      "    pool = figure_process()\n"
                      "    print(pool.submit(os.getpid).result(), flush=True)\n"
                      "    time.sleep(600)\n")
    command = subprocess.Popen([sys.executable, str(script)], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL, text=True)
    worker = int(command.stdout.readline())
    command.send_signal(signal.SIGKILL)
    command.wait()
    deadline = time.monotonic() + 60.0          # a loaded machine: seconds at most, not never

    def running() -> bool:
        try:
            return Path(f"/proc/{worker}/stat").read_text().split()[2] != "Z"
        except FileNotFoundError:
            return False
    while running() and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = running()
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive, "the figure process outlived the command that started it"


def test_live_view_recorded_every_view_and_each_rounds_surfaces(session):
    """--view FILE.rrd: the Rerun recording holds each registered view's points and camera, and
    after each round the merged cloud and one mesh per fitted surface."""
    from rerun.chunk import RrdReader

    out, _ = session
    rows, columns = {}, {}                  # per entity, over its chunks (one summary line each)
    for line in RrdReader(out.parent / "live.rrd").store().summary().splitlines():
        entity, count = line.split()[:2]
        rows[entity] = rows.get(entity, 0) + int(count.removeprefix("rows="))
        columns[entity] = columns.get(entity, "") + line
    assert all(rows.get(f"/part/views/{i}") == 1 for i in range(12))
    assert rows["/part/camera"] == 12 and "Transform3D:translation" in columns["/part/camera"]
    model = json.loads((out / "model.json").read_text())
    rounds = model["scan"]["model_rounds"]              # the first sweep's, then beside the capture
    assert rows["/part/cloud"] == rounds >= 3 and "Points3D:colors" in columns["/part/cloud"]
    assert all(1 <= rows.get(f"/part/surfaces/{s['id']}", 0) <= rounds and
               "Mesh3D:vertex_positions" in columns[f"/part/surfaces/{s['id']}"] for s in model["surfaces"])


def test_a_calibrated_station_models_its_first_sweep_when_it_is_whole(tmp_path):
    """A station calibrated once (``scan2model calibrate``: calibration.json beside its config)
    registers each view of the first sweep as it comes and models the sweep once it is whole:
    the scan's model is the model of its views made at once (a refit of the session, to the last
    digit), not one grown from the sweep's first views (on the countersunk block at 24 views,
    that kept the countersink a cylinder fitted across it, and the scan re-scanned for it). The
    round after view 0, with no pair of views to check an angle against, keeps the table's
    angle instead of failing."""
    env = {**os.environ, "DEPTHAI_LEVEL": "error"}
    config = station_config(tmp_path, views=12, max_views=0, time_scale=10.0)

    def command(*args):
        result = subprocess.run([sys.executable, "-m", "acquisition.cli", *args], cwd=REPO,
                                env=env, capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]

    command("calibrate", "--config", str(config), "--part", "countersunk_block")
    assert (tmp_path / "calibration.json").exists()
    command("scan", "--config", str(config), "--part", "countersunk_block", "--out",
            str(tmp_path / "scan"))
    log = (tmp_path / "scan" / "scan.log").read_text()
    assert "self-calibration" not in log and "WARNING" not in log, log
    scanned = json.loads((tmp_path / "scan" / "model.json").read_text())
    assert scanned["scan"]["model_rounds"] == 1
    # the table turned to each commanded angle, and no view was turned off it: a view checked
    # against earlier ones alone is known to the spread the calibration measured (×6 its
    # covariance), not to the spread of the first two views' estimates (×1.3; it corrected
    # three of the twelve views by 0.26-0.38°)
    truth = json.loads((tmp_path / "scan" / "sim_truth.json").read_text())
    views = json.loads((tmp_path / "scan" / "registration.json").read_text())["views"]
    turned = [(t["table_angle_deg"] - v["table_angle_deg"] + 180) % 360 - 180
              for t, v in zip(truth["views"], views)]
    assert np.abs(turned).max() < 1e-6, turned
    assert all(v["offset_deg"] == 0.0 for v in views), views
    command("refit", str(tmp_path / "scan"), "--out", str(tmp_path / "refit"), "--workers", "1")
    refitted = json.loads((tmp_path / "refit" / "scan" / "model.json").read_text())
    assert refitted["surfaces"] == scanned["surfaces"]
    assert refitted["constraints"] == scanned["constraints"]
