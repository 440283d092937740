"""Segmentation, type choice and discovery on real sensor scans (tests/data/real: Kinect-class
tabletop frames with per-object labels, a RealSense box crop, a milk carton), against what is
known of them: the table plane from its labelled points, objects apart from it, box faces
planes, can sides cylinders standing on the table. The same checks as bench/real_scans.py."""

from pathlib import Path

import numpy as np
import pytest

from bench.real_scans import check

REAL = Path(__file__).parent / "data" / "real"


def test_boxes_on_a_kinect_table_are_planes_apart_from_the_table():
    row = check(REAL / "learn0.pcd", baselines=False)
    texts = [text for text, _ in row["checks"]]
    assert row["passed"], row["checks"]
    assert any(t.startswith("table plane") for t in texts)
    assert sum(t.startswith("object") for t in texts) == 4       # two boxes, two checks each
    assert row["types"]["sphere"] == row["types"]["cone"] == row["types"]["cylinder"] == 0


def test_cans_on_a_kinect_table_are_cylinders_standing_on_it():
    row = check(REAL / "learn33.pcd", baselines=False)
    checks = dict(row["checks"])
    table = next(text for text in checks if text.startswith("table plane"))
    assert checks[table], table
    apart = [ok for text, ok in checks.items() if "points off the table" in text]
    assert len(apart) == 5 and all(apart)
    # objects 2, 3, 5, 6 are cans and jars; object 4 is a white hemispherical bowl (spheres)
    for obj in (2, 3, 5, 6):
        text = next(t for t in checks
                    if t.startswith(f"object {obj}:") and "points off the table" not in t)
        assert checks[text], text


@pytest.mark.parametrize("name", ["caixa2.ply", "milk.pcd"])
def test_box_and_carton_faces_are_planes(name):
    row = check(REAL / name, baselines=False)
    checks = dict(row["checks"])
    assert checks["three largest faces: plane, plane, plane"]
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
