"""``scan2model fit`` end to end on the shipped demo cloud, and its errors on bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from acquisition.cli import main
from fitting import PRIMITIVES
from hardware_sim.demo_cloud import DEMO_DIR, write_demo

CLOUD = DEMO_DIR / "bored_block.ply"
TOML = DEMO_DIR / "bored_block.toml"


def test_shipped_demo_is_what_the_generator_writes(tmp_path):
    paths = write_demo(tmp_path)
    assert paths["constraints"].read_text() == TOML.read_text()
    assert json.loads(paths["truth"].read_text()) == json.loads(
        (DEMO_DIR / "bored_block_truth.json").read_text())
    import open3d as o3d
    fresh, shipped = (o3d.t.io.read_point_cloud(str(p)) for p in (paths["cloud"], CLOUD))
    np.testing.assert_array_equal(fresh.point.positions.numpy(), shipped.point.positions.numpy())
    np.testing.assert_array_equal(fresh.point.label.numpy(), shipped.point.label.numpy())


def test_fit_recovers_the_demo_part(tmp_path):
    out = tmp_path / "model.json"
    assert main(["fit", str(CLOUD), "--constraints", str(TOML), "--no-discover", "--out", str(out)]) == 0
    model = json.loads(out.read_text())
    assert model["discovery"] == [] and all(c["source"] == "user" for c in model["constraints"])
    truth = json.loads((DEMO_DIR / "bored_block_truth.json").read_text())
    assert [s["type"] for s in model["surfaces"]] == [truth["surfaces"][s["id"]]["type"]
                                                      for s in model["surfaces"]]
    assert all(c["residual"] < 1e-8 for c in model["constraints"])
    assert model["fit"]["seconds"] > 0
    assert model["fit"]["sigma"] == pytest.approx(truth["sigma"], rel=0.05)
    by_id = {s["id"]: s for s in model["surfaces"]}
    bore, sink = by_id["S2"], by_id["S3"]
    true_bore = PRIMITIVES["cylinder"].from_vector(np.array(truth["surfaces"]["S2"]["theta"]))
    true_sink = PRIMITIVES["cone"].from_vector(np.array(truth["surfaces"]["S3"]["theta"]))
    # within four reported standard deviations of the truth
    assert abs(bore["radius"] - true_bore.radius) < 4 * bore["std"]["radius"]
    assert abs(sink["half_angle_deg"] - np.degrees(true_sink.half_angle)) < \
        4 * sink["std"]["half_angle_deg"]


def test_discovery_adds_the_designed_dimensions_the_file_leaves_out(tmp_path):
    """The demo's file gives the bore's axis relations; discovery finds the rest in the data
    (the bore radius, the countersink angle at round values), each with its test statistic."""
    out = tmp_path / "model.json"
    assert main(["fit", str(CLOUD), "--constraints", str(TOML), "--out", str(out)]) == 0
    model = json.loads(out.read_text())
    truth = json.loads((DEMO_DIR / "bored_block_truth.json").read_text())
    true_bore = PRIMITIVES["cylinder"].from_vector(np.array(truth["surfaces"]["S2"]["theta"]))
    discovered = [c for c in model["constraints"] if c["source"] == "discovered"]
    assert {"type": "radius", "surfaces": ["S2"], "value": true_bore.radius}.items() <= \
        next(c for c in discovered if c["type"] == "radius").items()
    assert all(c["test"]["p_value"] > 0.001 and c["residual"] < 1e-8 for c in discovered)
    user = [c for c in model["constraints"] if c["source"] == "user"]
    assert len(user) == 3             # the file's three, never duplicated by discovery
    decisions = model["discovery"]
    assert all(d["reason"] for d in decisions)
    assert sum(d["accepted"] for d in decisions) == len(discovered)


def test_labels_from_npy_and_penalty_solver(tmp_path):
    import open3d as o3d
    cloud = o3d.t.io.read_point_cloud(str(CLOUD))
    labels = cloud.point.label.numpy().ravel()
    plain = o3d.t.geometry.PointCloud(cloud.point.positions)
    o3d.t.io.write_point_cloud(str(tmp_path / "plain.ply"), plain)
    np.save(tmp_path / "labels.npy", labels)
    out = tmp_path / "m.json"
    assert main(["fit", str(tmp_path / "plain.ply"), "--labels", str(tmp_path / "labels.npy"),
                 "--constraints", str(TOML), "--solver", "penalty", "--out", str(out)]) == 0
    model = json.loads(out.read_text())
    assert model["fit"]["solver"] == "penalty"
    assert all(c["residual"] < 1e-8 for c in model["constraints"])


@pytest.mark.parametrize("option,toml,message", [
    ("--constraints", '[[constraint]]\ntype = "paralel"\nsurfaces = ["S0", "S1"]\n', "unknown type 'paralel'"),
    ("--constraints", '[[constraint]]\ntype = "parallel"\nsurfaces = ["S0", "S9"]\n', "no surface S9"),
    ("--constraints", '[[constraint]]\ntype = "angle"\nsurfaces = ["S0", "S1"]\nvalue = 30\n',
     "takes value_deg"),
    ("--constraints", '[[constraint]]\ntype = "parallel"\nsurfaces = ["S0", "S1"]\n'
     '[[constraint]]\ntype = "orthogonal"\nsurfaces = ["S0", "S1"]\n', "cannot hold together"),
    ("--constraints", '[surfaces]\nS0 = "torus"\n', "unknown type 'torus'"),
    ("--constraints", '[surface]\nS0 = "plane"\n', "unknown section"),
    ("--constraints", 'this is = = not toml', "not valid TOML"),
    ("--sensor", '[systematic]\nsurface_cm = 1\n', "unknown key(s) surface_cm"),
    ("--sensor", '[sensor]\nname = "x"\n', "expected sections [sensor] and [systematic]"),
    ("--sensor", '[systematic]\nsurface_mm = -1\n', "finite standard deviation"),
    ("--sensor", '[systematic\n', "not valid TOML"),
    ("--sensor", '[systematic]\n[calibration]\nlateral_scale = 9\n', "between 0.5 and 2"),
    ("--sensor", '[systematic]\n[calibration]\nfocal = 1\n', "unknown key(s) focal"),
])
def test_bad_constraint_and_sensor_files_give_one_clear_line(tmp_path, capsys, option, toml, message):
    path = tmp_path / "c.toml"
    path.write_text(toml)
    assert main(["fit", str(CLOUD), option, str(path), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert message in err.strip().splitlines()[-1] and "Traceback" not in err


def _cube_corner(tmp_path, stretch: float):
    """Three faces of a 300 mm cube seen corner-on at 1.5 m (camera frame, 0.3 mm depth noise),
    its x and y × ``stretch`` as a cloud deprojected with a focal length ``stretch`` times too
    short has them; written as an .xyz (mm)."""
    rng = np.random.default_rng(3)
    axis = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)        # the corner's diagonal to the camera
    rotation = np.linalg.svd(np.outer(axis, [0, 0, -1.0]))  # a rotation taking +z to -axis...
    rotation = rotation[0] @ rotation[2]                    # ...as U·Vᵀ of their outer product
    grid = np.stack(np.meshgrid(*[np.arange(2, 300, 4.0)] * 2), -1).reshape(-1, 2)
    faces = [np.insert(grid, k, 300.0, axis=1) for k in range(3)]   # the faces x, y, z = 300
    points = np.vstack(faces) - 150.0
    points = points @ rotation.T + [0.0, 0.0, 1500.0]
    points[:, 2] += rng.normal(0.0, 0.3, len(points))
    points[:, :2] *= stretch
    np.savetxt(tmp_path / "corner.xyz", points)
    return tmp_path / "corner.xyz"


def test_a_profiles_lateral_scale_mends_a_cloud_deprojected_with_the_wrong_focal(tmp_path):
    """A cube's corner deprojected with a focal length 10 % short reads 3-6° off square and its
    faces are not made orthogonal; with the profile's lateral_scale (0.9) they are 90° again and
    all three relations are enforced, in the cloud's corrected frame (recorded)."""
    cloud = _cube_corner(tmp_path, 1 / 0.9)
    profile = tmp_path / "sensor.toml"
    profile.write_text('[sensor]\nname = "t"\n[systematic]\nsurface_deg = 0.2\n'
                       '[calibration]\nlateral_scale = 0.9\n')
    plain = tmp_path / "plain.toml"
    plain.write_text('[sensor]\nname = "t"\n[systematic]\nsurface_deg = 0.2\n')
    models = {}
    for name, sensor in (("mended", profile), ("as given", plain)):
        out = tmp_path / f"{name}.json"
        assert main(["fit", str(cloud), "--sensor", str(sensor), "--out", str(out),
                     "--quiet"]) == 0
        models[name] = json.loads(out.read_text())
    for name, model in models.items():
        planes = [s for s in model["surfaces"] if s["type"] == "plane" and s["inliers"] > 1000]
        assert len(planes) == 3, name
        raw = [np.degrees(np.arccos(abs(np.dot(a["normal"], b["normal"]))))
               for i, a in enumerate(planes) for b in planes[i + 1:]]
        orthogonal = [c for c in model["constraints"] if c["type"] == "orthogonal"]
        if name == "mended":
            assert model["cloud"]["lateral_scale"] == 0.9
            assert len(orthogonal) == 3 and np.allclose(raw, 90.0, atol=1e-4)
        else:
            assert model["cloud"]["lateral_scale"] == 1.0
            assert not orthogonal and min(abs(np.array(raw) - 90.0)) > 2.0


def test_a_sensor_profile_measured_on_a_cube_corner_finds_its_focal_lengths_error(tmp_path, capsys):
    """``sensor-profile`` on a cube's corner deprojected with a focal length 10 % short (faces
    3.0-5.0° off square) finds the lateral scale 0.9 to its grid step and no tilt left over; the
    profile it writes makes ``fit`` enforce the three right angles. Without the lateral scale,
    the same misses are taken for the sensor's tilt per face instead; a corner deprojected
    right gets no scale."""
    from acquisition.sensor_profile import (FINE_STEP, box_faces, measure_profile,
                                            read_lateral_scale, read_sensor_profile)

    cloud, profile = _cube_corner(tmp_path, 1 / 0.9), tmp_path / "sensor.toml"
    assert main(["sensor-profile", str(cloud), "--out", str(profile), "--name", "bench camera",
                 "--quiet"]) == 0
    assert "at lateral scale 0.9000" in capsys.readouterr().out
    assert abs(read_lateral_scale(profile) - 0.9) <= FINE_STEP      # 0.9 ± 0.0000x: applied
    systematic = read_sensor_profile(profile)
    assert systematic.surface_deg < 0.05 and "bench camera" in systematic.source
    out = tmp_path / "m.json"
    assert main(["fit", str(cloud), "--sensor", str(profile), "--out", str(out), "--quiet"]) == 0
    assert sum(c["type"] == "orthogonal" for c in json.loads(out.read_text())["constraints"]) == 3
    assert main(["sensor-profile", str(cloud), "--out", str(profile), "--no-lateral-scale",
                 "--quiet"]) == 0
    assert read_lateral_scale(profile) == 1.0
    assert 2.0 < read_sensor_profile(profile).surface_deg < 4.0     # misses of 3.0-5.0° as tilt
    right = measure_profile([box_faces(np.loadtxt(_cube_corner(tmp_path, 1.0)))])
    assert right.lateral_scale == 1.0 and abs(right.best_scale - 1.0) <= FINE_STEP


def test_a_sensor_profile_needs_two_faces_near_square(tmp_path, capsys):
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-200, 200, (5000, 2)), 1000 + rng.normal(0, 0.3, 5000)])
    np.savetxt(tmp_path / "floor.xyz", plane)
    assert main(["sensor-profile", str(tmp_path / "floor.xyz"), "--out",
                 str(tmp_path / "s.toml"), "--quiet"]) == 2
    assert "a profile needs at least two" in capsys.readouterr().err
    assert not (tmp_path / "s.toml").exists()


def test_fit_notes_the_pinhole_a_depth_image_was_deprojected_with(tmp_path, capsys):
    """A depth image (a floor and a box's slanted face, 0.5 mm noise) deprojected with a
    600 px pinhole: ``fit`` finds that focal length from the points' rays, says how to mend a
    wrong one and records it; points off a grid (the cube corner's samples) show none."""
    from acquisition.sensor_profile import pinhole_focal_px

    rng = np.random.default_rng(5)
    v, u = np.mgrid[0:120, 0:160] - np.array([59.5, 79.5])[:, None, None]
    depth = 900.0 + 0.8 * u + 0.3 * v + rng.normal(0.0, 0.5, u.shape)     # mm, a tilted plane
    depth[:, 100:] = 900.0 + 0.8 * 20.5 + 0.3 * v[:, 100:] - 1.5 * (u[:, 100:] - 20.5)
    points = np.column_stack([(u * depth).ravel() / 600.0, (v * depth).ravel() / 600.0,
                              depth.ravel()])
    np.savetxt(tmp_path / "frame.xyz", points)
    out = tmp_path / "m.json"
    assert main(["fit", str(tmp_path / "frame.xyz"), "--out", str(out)]) == 0
    assert "pixel rays of a 600.0 px pinhole" in capsys.readouterr().err
    assert json.loads(out.read_text())["cloud"]["pinhole_focal_px"] == pytest.approx(600.0, abs=0.1)
    assert pinhole_focal_px(np.loadtxt(_cube_corner(tmp_path, 1.0))) is None


def test_lateral_rescaling_carries_normals_with_the_points():
    from acquisition.sensor_profile import rescaled_laterally

    rng = np.random.default_rng(0)
    normal = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    basis = np.linalg.svd(normal[None])[2][1:]            # two directions in the plane
    points = rng.normal(size=(50, 2)) @ basis * 100 + [0, 0, 1000.0]
    moved, normals = rescaled_laterally(points, np.tile(normal, (50, 1)), 0.85)
    np.testing.assert_allclose(moved[:, 2], points[:, 2])
    np.testing.assert_allclose(moved[:, :2], points[:, :2] * 0.85)
    centred = moved - moved.mean(axis=0)
    np.testing.assert_allclose(centred @ normals[0], 0.0, atol=1e-9)   # still the plane's normal
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_missing_cloud_noise_only_cloud_and_short_labels(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nothing.ply")]) == 2
    assert "does not exist" in capsys.readouterr().err
    np.savetxt(tmp_path / "pts.xyz", np.random.default_rng(0).normal(size=(50, 3)))
    assert main(["fit", str(tmp_path / "pts.xyz")]) == 2       # unlabelled: segmented, nothing in it
    assert "no surface found in the cloud" in capsys.readouterr().err
    np.save(tmp_path / "short.npy", np.zeros(10, int))
    assert main(["fit", str(tmp_path / "pts.xyz"), "--labels", str(tmp_path / "short.npy")]) == 2
    assert "10 labels for 50 points" in capsys.readouterr().err


def test_console_script_runs(tmp_path):
    out = tmp_path / "model.json"
    result = subprocess.run([sys.executable, "-m", "acquisition.cli", "fit", str(CLOUD),
                             "--constraints", str(TOML), "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "4 surfaces, " in result.stdout
    # a line per surface and per relation: what was found, without opening model.json
    model = json.loads(out.read_text())
    lines = [line.split() for line in result.stdout.splitlines() if line.startswith("  ")]
    assert [line[:2] for line in lines[:4]] == [[s["id"], s["type"]] for s in model["surfaces"]]
    assert len(lines) == len(model["surfaces"]) + len(model["constraints"])
    bore = next(s for s in model["surfaces"] if s["type"] == "cylinder")
    assert f"radius {bore['radius']:.4g} mm" in result.stdout
