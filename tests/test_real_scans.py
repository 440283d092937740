"""Segmentation, type choice and discovery on real sensor scans (tests/data/real: Kinect-class
tabletop frames with per-object labels, RealSense box crops, a milk carton), against what is
known of them: the table plane from its labelled points, objects apart from it, box faces
planes, can sides cylinders standing on the table, a bowl a sphere, a carton's faces square
within the Kinect-class sensor's profile, a RealSense crop's square within the profile measured
on the other crops. The same checks as bench/real_scans.py."""

from pathlib import Path

import numpy as np
import pytest

from bench.real_scans import CROP_MARGIN_PX, check, object_crops, realsense_table

REAL = Path(__file__).parent / "data" / "real"


def test_boxes_on_a_kinect_table_are_planes_apart_from_the_table():
    row = check(REAL / "learn0.pcd", baselines=False)
    texts = [text for text, _ in row["checks"]]
    assert row["passed"], row["checks"]
    assert any(t.startswith("table plane") for t in texts)
    assert sum(t.startswith("object") for t in texts) == 4       # two boxes, two checks each
    assert row["types"]["sphere"] == row["types"]["cone"] == row["types"]["cylinder"] == 0


def test_a_box_lying_on_another_keeps_its_faces():
    """The lower box of a stack: a plane fitted to the table and one of its faces trims the
    face away, and must not take it in (it once left the box no surface at all)."""
    row = check(REAL / "learn17.pcd", baselines=False)
    assert row["passed"], row["checks"]
    lower = next(text for text, _ in row["checks"] if text.startswith("object 2: ")
                 and "off the table" not in text)
    assert int(lower.split()[2]) >= 2, lower                     # faces found, all planes


def test_cans_on_a_kinect_table_are_cylinders_standing_on_it_and_the_bowl_a_sphere():
    row = check(REAL / "learn33.pcd", baselines=False)
    checks = dict(row["checks"])
    assert row["passed"], row["checks"]
    apart = [ok for text, ok in checks.items() if "points off the table" in text]
    assert len(apart) == 5
    # objects 2, 3, 5, 6: a tin, a pot, two cups; object 4 a white hemispherical bowl
    assert sum(text.startswith("object 4 (a bowl") for text in checks) == 1
    assert sum("off the table's normal" in text for text in checks) == 4
    # nothing there is a cone: a cup's side that was one on segmentation's subsample (0.83
    # against 0.94 mm on 405 points) is a cylinder on all its points
    assert row["types"]["cone"] == 0
    assert row["types"]["sphere"] == row["bowl_spheres"] >= 1


@pytest.mark.parametrize("margin_px", [CROP_MARGIN_PX, None], ids=["with_margin", "alone"])
def test_each_object_cut_out_of_its_scene_is_what_it_was_in_the_scene(margin_px):
    """A crop of a frame round one object (its image box ±40 px: a third to a quarter of the
    scene's points, a smaller share of table), or the object's own points alone (no table), is
    fitted as it was in the scene: the tin, the pot and the cups of a can scene cylinders
    standing on the table, no cone or sphere on them; the boxes of a box scene planes."""
    crops = object_crops(REAL / "learn33.pcd", margin_px) + object_crops(REAL / "learn0.pcd",
                                                                          margin_px)
    assert [c["crop"] for c in crops] == [f"learn33 object {k}" for k in (2, 3, 5, 6)] + \
        [f"learn0 object {k}" for k in (2, 3)]                  # the bowl (object 4) left out
    assert all(c["ok"] for c in crops), [c["text"] for c in crops]
    assert sum(c["curved"] for c in crops) == 0
    assert all(c["points"] < 60_000 for c in crops)         # of the scenes' 179 k and 182 k


@pytest.mark.parametrize("name", ["caixa2.ply", "milk.pcd"])
def test_box_and_carton_faces_are_planes(name):
    row = check(REAL / name, baselines=False, profiles=name == "milk.pcd")      # as given
    checks = dict(row["checks"])
    assert checks["three largest faces: plane, plane, plane"]
    assert row["types"]["sphere"] == row["types"]["cone"] == 0


def test_a_cartons_faces_are_square_within_its_sensors_profile_and_not_without():
    """The milk carton's faces, each fitted alone, are 2.0° and 1.9° off square: within the
    Kinect-class profile's 1.4° per face the data do not reject 90°, and it is enforced; with
    statistical error bars only they do, and it is not."""
    with_profile = check(REAL / "milk.pcd", baselines=False)
    assert with_profile["passed"], with_profile["checks"]
    assert sum("orthogonal enforced" in text for text, _ in with_profile["checks"]) == 2
    without = check(REAL / "milk.pcd", baselines=False, profiles=False)
    assert not any("orthogonal enforced" in text for text, _ in without["checks"])


def test_the_realsense_crops_share_one_lateral_scale_and_a_crop_is_square_at_the_others():
    """The RealSense crops were deprojected with one wrong focal length: the lateral scale that
    squares each crop's faces, measured on the other three crops (leave one out), is the same
    within 1 % for all four (0.8845-0.893); at it the best box's corners, 6.4, 2.7 and 3.5° off
    square as given, come within 1°, and with the profile's tilt per face (measured on the
    others too) all three right angles are enforced."""
    rows = {t["cloud"]: t for t in realsense_table(sorted(REAL.glob("caixa*.ply")))}
    scales = [t["profile"].lateral_scale for t in rows.values()]
    assert len(scales) == 4 and max(scales) / min(scales) - 1.0 <= 0.01, scales
    assert max(rows["caixa.ply"]["given"]) > 6.0 and max(rows["caixa.ply"]["profiled"]) < 1.0
    row = check(REAL / "caixa.ply", baselines=False)
    assert row["passed"], row["checks"]
    assert sum("orthogonal enforced" in text for text, _ in row["checks"]) == 3
    assert row["types"]["sphere"] == row["types"]["cone"] == 0


def test_fit_writes_labels_and_a_report_for_a_real_cloud(tmp_path):
    from acquisition.cli import main

    out, labels, report = tmp_path / "m.json", tmp_path / "labels.npy", tmp_path / "fit.html"
    assert main(["fit", str(REAL / "milk.pcd"), "--units", "m", "--out", str(out),
                 "--labels-out", str(labels), "--report", str(report)]) == 0
    written = np.load(labels)
    assert written.shape == (13704,)                    # one per point of the file
    import json
    model = json.loads(out.read_text())
    for k, surface in enumerate(model["surfaces"]):
        assert (written == k).sum() == surface["points"]
    page = report.read_text()
    assert "deviation map" in page and "Coverage" not in page
    assert main(["fit", str(REAL / "milk.pcd"), "--units", "m", "--out", str(out),
                 "--labels-out", str(tmp_path / "labels.txt")]) == 2


def test_the_stereo_mugs_side_is_a_cylinder_standing_on_the_table_not_a_cone():
    """On seed stream 0 the mug's side with its lip was a cone of 11° tilted 12° off the
    table's normal, 10.5 % tighter than the cylinder over all its points and 4.4 % between its
    ends: the lip's last 16 mm turn in by up to 4 mm. A cone must win between its ends too, and
    the side is the cylinder it is (r 41 mm; 40.7 mm in the bench's crop round the mug)."""
    row = check(REAL / "table_scene_mug_stereo_textured.pcd", baselines=False, seed=0)
    assert row["passed"], row["checks"]
    side = next(text for text, _ in row["checks"] if text.startswith("side "))
    assert " a cylinder;" in side, side
