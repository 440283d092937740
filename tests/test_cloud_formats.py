"""``scan2model fit`` on clouds from elsewhere: the formats a reverse engineer meets (E57, LAS,
XYZN, an organized PCD with NaN points), their units, and output that reads right on a
terminal and off one. Each format is checked by fitting the shipped demo cloud written in it:
the model must be the one the PLY gives."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from acquisition.cli import main
from acquisition.cloud_io import read_cloud
from hardware_sim.demo_cloud import DEMO_DIR

CLOUD = DEMO_DIR / "bored_block.ply"
TOML = DEMO_DIR / "bored_block.toml"


@pytest.fixture(scope="module")
def demo():
    """The demo cloud's points (mm), labels, and the model ``fit`` makes of the PLY."""
    cloud = read_cloud(CLOUD)
    return cloud.points, cloud.labels


def _fit(tmp_path, cloud, *options) -> dict:
    out = tmp_path / "model.json"
    assert main(["fit", str(cloud), "--constraints", str(TOML), "--no-discover", "--quiet",
                 "--out", str(out), *options]) == 0
    return json.loads(out.read_text())


def _same_model(a: dict, b: dict, tol_mm: float = 1e-3) -> None:
    for sa, sb in zip(a["surfaces"], b["surfaces"]):
        assert sa["type"] == sb["type"]
        for key in ("radius", "d"):
            if key in sa:
                assert sa[key] == pytest.approx(sb[key], abs=tol_mm), (sa["id"], key)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, demo):
    return _fit(tmp_path_factory.mktemp("ply"), CLOUD)


def test_e57_with_two_posed_scans_is_read_in_the_file_frame_in_metres(tmp_path, demo, reference):
    """Two scans, the second stored in its own frame with its pose (as a scanner writes a
    registered project): read back in the file's frame, metres to millimetres."""
    import pye57
    from scipy.spatial.transform import Rotation

    points, labels = demo
    half = len(points) // 2
    pose = Rotation.from_euler("xyz", [10, -20, 35], degrees=True)
    shift = np.array([0.1, -0.2, 0.05])                        # metres
    local = pose.inv().apply(points[half:] / 1000.0 - shift)   # the second scan in its frame
    e57 = pye57.E57(str(tmp_path / "scan.e57"), mode="w")
    for xyz, rotation, translation in ((points[:half] / 1000.0, None, None),
                                       (local, pose.as_quat()[[3, 0, 1, 2]], shift)):
        e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1],
                            "cartesianZ": xyz[:, 2]}, rotation=rotation, translation=translation)
    e57.close()
    cloud = read_cloud(tmp_path / "scan.e57")
    assert cloud.units == "m (from the file)"
    np.testing.assert_allclose(cloud.points, points, atol=1e-5)        # 10 nm
    np.save(tmp_path / "labels.npy", labels)
    model = _fit(tmp_path, tmp_path / "scan.e57", "--labels", str(tmp_path / "labels.npy"))
    _same_model(model, reference)
    assert model["cloud"]["units"] == "m (from the file)"


def test_las_in_metres(tmp_path, demo, reference):
    import laspy

    points, labels = demo
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [1e-6] * 3                          # a micrometre: the file's resolution
    header.offsets = (points / 1000.0).min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = (points / 1000.0).T
    las.write(tmp_path / "scan.las")
    np.save(tmp_path / "labels.npy", labels)
    _same_model(_fit(tmp_path, tmp_path / "scan.las", "--labels", str(tmp_path / "labels.npy")),
                reference)


def test_xyzn_keeps_normals_and_an_organized_pcd_drops_its_nan_points(tmp_path, demo, reference):
    points, labels = demo
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    np.savetxt(tmp_path / "scan.xyzn", np.hstack([points, normals]))
    cloud = read_cloud(tmp_path / "scan.xyzn")
    assert cloud.normals is not None and cloud.normals.shape == points.shape
    # an organized PCD (width × height, invalid pixels NaN), labels per pixel of the file
    width = 100
    height = -(-len(points) // width) + 2
    grid = np.full((width * height, 3), np.nan)
    where = np.sort(np.random.default_rng(0).choice(len(grid), len(points), replace=False))
    grid[where] = points
    pixel_labels = np.full(len(grid), -1)
    pixel_labels[where] = labels
    rows = "\n".join(" ".join("nan" if np.isnan(v) else f"{v:.6f}" for v in p) for p in grid)
    (tmp_path / "scan.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(grid)}\n"
        f"DATA ascii\n{rows}\n")
    np.save(tmp_path / "labels.npy", pixel_labels)
    _same_model(_fit(tmp_path, tmp_path / "scan.pcd", "--labels", str(tmp_path / "labels.npy")),
                reference)


def test_a_cloud_in_metres_stops_with_a_message_naming_units_m(tmp_path, capsys, demo):
    from acquisition.cloud_io import write_cloud_ply

    points, labels = demo
    write_cloud_ply(tmp_path / "written.ply", points / 1000.0, labels=labels)
    written = (tmp_path / "written.ply").read_bytes()
    assert b"comment units mm\n" in written.split(b"end_header")[0]     # its header: mm
    (tmp_path / "metres.ply").write_bytes(written.replace(b"comment units mm\n", b"", 1))  # none
    assert main(["fit", str(tmp_path / "metres.ply"), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--units m" in err[-1] and "mm across" in err[-1] and "Traceback" not in "\n".join(err)
    # metres said in the file's header, or on the command line: read as metres
    text = (tmp_path / "metres.ply").read_bytes()
    (tmp_path / "declared.ply").write_bytes(text.replace(b"end_header", b"comment units m\nend_header", 1))
    assert read_cloud(tmp_path / "declared.ply").units == "m (from the file)"
    assert read_cloud(tmp_path / "metres.ply", "m").units == "m (given)"
    np.testing.assert_allclose(read_cloud(tmp_path / "declared.ply").points, points, atol=1e-3)
    # --units mm forces millimetres, tiny as the cloud is
    assert read_cloud(tmp_path / "metres.ply", "mm").points.max() < 1.0


def test_points_micrometres_apart_are_not_millimetres(tmp_path, capsys):
    grid = np.stack(np.meshgrid(np.arange(100), np.arange(100)), -1).reshape(-1, 2) * 0.002
    points = np.vstack([np.column_stack([grid, np.zeros(len(grid))]),
                        [[10.0, 10.0, 0.0]]])                 # 14 mm across, 2 µm spacing
    np.savetxt(tmp_path / "fine.xyz", points)
    assert main(["fit", str(tmp_path / "fine.xyz")]) == 2
    assert "µm apart" in capsys.readouterr().err


def test_unreadable_cloud_is_one_line(tmp_path, capsys):
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n")
    assert main(["fit", str(tmp_path / "broken.ply")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "broken.ply" in err[-1] and "Traceback" not in "\n".join(err)


def test_progress_off_a_terminal_is_one_line_per_stage_and_quiet_is_silent(tmp_path, capsys):
    assert main(["fit", str(CLOUD), "--constraints", str(TOML), "--out",
                 str(tmp_path / "m.json")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [line for line in err.splitlines() if line.startswith("fit: ")]
    stages = [line for line in lines if not line.startswith("fit: using")]
    assert len(stages) >= 5, err
    assert all(re.fullmatch(r"fit: .+ \(\d+\.\d\d s\)", line) for line in stages), err
    assert stages[0].startswith("fit: reading bored_block.ply")
    assert any(line.startswith("fit: enforcing") for line in stages)
    assert any(line.startswith("fit: using the file's own 'label' field: 4 surfaces") for line in lines)
    assert main(["fit", str(CLOUD), "--quiet", "--out", str(tmp_path / "m.json")]) == 0
    assert "fit:" not in capsys.readouterr().err


def test_fit_imports_no_camera_library_and_no_plotting(tmp_path):
    """``fit`` of a PLY without --report needs neither depthai (whose USB warning it used to
    print), nor matplotlib, nor open3d (whose import pulls in its plotting)."""
    out = str(tmp_path / "m.json")
    code = ("import sys; from acquisition.cli import main; "
            f"main(['fit', {str(CLOUD)!r}, '--no-discover', '--quiet', '--out', {out!r}]); "
            "print(sorted(m for m in ('depthai', 'matplotlib', 'open3d') if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]"
    assert "depthai" not in run.stderr and "USB" not in run.stderr


def test_a_fit_of_typed_surfaces_starts_without_scipy(tmp_path):
    """``fit`` of a cloud scan2model wrote (its labels are surfaces), every surface typed by the
    constraint file, --no-discover, imports no scipy: any scipy submodule costs 0.2-0.3 s, half
    the 0.5 s start-up. (The cloud has normals: without them a curved surface's initial fit
    needs scipy's KD-tree; a cone's type test, discovery's quantile.)"""
    from acquisition.cloud_io import write_cloud_ply

    cloud = read_cloud(CLOUD)
    write_cloud_ply(tmp_path / "own.ply", cloud.points, cloud.normals, cloud.labels)
    assert main(["fit", str(CLOUD), "--no-discover", "--quiet", "--out",
                 str(tmp_path / "typed.json")]) == 0
    types = json.loads((tmp_path / "typed.json").read_text())["surfaces"]
    (tmp_path / "types.toml").write_text(
        "[surfaces]\n" + "".join(f'{s["id"]} = "{s["type"]}"\n' for s in types))
    out = str(tmp_path / "m.json")
    code = ("import sys; from acquisition.cli import main; "
            f"main(['fit', {str(tmp_path / 'own.ply')!r}, '--constraints', "
            f"{str(tmp_path / 'types.toml')!r}, '--no-discover', '--quiet', '--out', {out!r}]); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'open3d'}))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "cone" in {s["type"] for s in types}
    assert run.stdout.strip().splitlines()[-1] == "[]"
    assert [s["type"] for s in json.loads((tmp_path / "m.json").read_text())["surfaces"]] == [
        s["type"] for s in types]


def test_a_data_sets_labels_per_object_are_not_taken_for_surfaces(tmp_path, capsys):
    """A tabletop data set's PCD carries a 'label' per object (the table 1, a box's faces all
    20): ``fit`` tells them from surface labels by the points (a box's 90 % band is 12-16 mm
    wide against a noise of 1 mm), says so and segments; --labels file takes them as given."""
    from pathlib import Path

    from fitting.segmentation import stray_labels

    scene = Path(__file__).parent / "data" / "real" / "learn0.pcd"
    cloud = read_cloud(scene, "m")
    sigma, stray = stray_labels(cloud.points, cloud.labels)
    assert sorted(label for label, _, _ in stray) == [20, 30]          # the two boxes, not the table
    assert all(spread > 9 * sigma for _, _, spread in stray)
    demo = read_cloud(CLOUD)
    assert stray_labels(demo.points, demo.labels)[1] == []             # the demo's surface labels
    models = {}
    for given in ([], ["--labels", "file"]):
        out = tmp_path / f"model{len(given)}.json"
        assert main(["fit", str(scene), "--units", "m", "--no-discover", "--out", str(out),
                     *given]) == 0
        models[len(given)] = json.loads(out.read_text())
        err = capsys.readouterr().err
        assert ("is not one surface per label" in err) == (not given)
    assert len(models[0]["surfaces"]) > len(np.unique(cloud.labels))   # segmented: faces
    assert {s["id"] for s in models[2]["surfaces"]} == {f"S{k}" for k in np.unique(cloud.labels)}


def test_labels_scan2model_wrote_are_surfaces_without_a_check(tmp_path):
    """A PLY written with labels (a scan's merged.ply, ``--labels-out``) says they are surfaces
    in its header; a PLY from elsewhere does not, and its labels are checked."""
    from acquisition.cloud_io import write_cloud_ply

    demo = read_cloud(CLOUD)
    assert not demo.surface_labels
    write_cloud_ply(tmp_path / "ours.ply", demo.points, demo.normals, demo.labels)
    ours = read_cloud(tmp_path / "ours.ply")
    assert ours.surface_labels and np.array_equal(ours.labels, demo.labels)
    write_cloud_ply(tmp_path / "bare.ply", demo.points, demo.normals)
    assert not read_cloud(tmp_path / "bare.ply").surface_labels
