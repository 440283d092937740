"""Segmentation, type choice and relation discovery on real sensor scans, against what is known.

Every cloud in DIR (default: the small set the tests ship, ``tests/data/real``) is fitted as
``scan2model fit`` would (segmentation, a type per surface, discovery), and checked against what
is known of it:

* tabletop scenes with per-object labels (mOSD, ``learn*.pcd``: Kinect-class): the table plane
  (fitted to the table's labelled points) found within 1° and 3 mm; each object separated from
  it (share of its points not on the table's surface ≥ 0.95); then by what the object is, read
  from the scene's own colour image (:data:`LYING`, :data:`BOWLS`): a box every surface a
  plane (the box scenes, learn0-32); a tin, cup or pot standing on the table a cylinder with its
  axis orthogonal to the table (within 3°; the can scenes, learn33 and up); one lying on its
  side a cylinder with its axis along the table (within 3°); a bowl a sphere whose radius is
  within 20 % of half the bowl's width;
* the stereo mug scene: the table (its largest RANSAC plane) within 1° and 3 mm, the mug's side
  (the largest surface besides the table's) a cylinder orthogonal to it;
* RealSense box crops (``caixa*.ply``) and the milk carton: their three largest faces planes,
  their raw angles beside the enforced 90° relations.

The RealSense crops lie on the pixel rays of a 525 px pinhole (open3d's PrimeSense default, not
a RealSense's intrinsics) and their box corners read 81-87°: they look deprojected with another
focal length than their camera's. Each crop is fitted as its sensor's user would fit it after
measuring the sensor's profile on the sensor's *other* clouds of boxes (``scan2model
sensor-profile`` on the other crops: leave one out, so that no crop is fitted with a figure
measured on itself): its lateral scale (``[calibration] lateral_scale``) mends the cloud, its
``surface_deg`` is the sensor's systematic tilt per face. A table after the results
(:func:`realsense_table`) shows each crop's profile and its faces' misses from square as
given, at the profile's scale and at the scale that would square its own faces best.

The mOSD scenes and the milk carton are fitted with the Kinect-class profile
(``config/sensors/kinect_class.toml``, whose angle figure this bench measures on the boxes'
faces: printed after the table), so that discovery tests a relation against the sensor's total
error; ``--no-profiles`` fits all with statistical error bars only (and the RealSense crops as
given).

Beside them, in the same run: open3d's ``segment_plane`` loop (planes only: how many planes, the
table), a RANSAC cylinder from ``pyransac3d`` on each can (radius, axis to the table), and the
error structure of the real organized scans and of the simulated OAK-D by one estimator
(:mod:`acquisition.depth_noise`). Seconds per stage and per 10⁵ points; the targets: every known
face and cylinder found with the right type, 10⁵ points in ≤ 10 s and 2·10⁵ in ≤ 20 s. The
summary counts the wrong curved types: spheres and cones anywhere but the spheres of bowls,
cylinders on bowls and on the box crops (the RealSense crops and the milk carton).

Then each object of the tabletop scenes, bowls aside, cut out with what lies round it
(:func:`object_crops`: its image box ±40 px) and alone (its own labelled points, no table: a
frame of one object segmented from its background), and the stereo mug scene cut round its mug
(:func:`mug_crop`: a ball of 120 mm), each fitted as a cloud of its own, as a user fits one part
of a frame: other sizes and other shares of table than the scenes they come from, checked as
their objects are (``--no-crops`` skips them).

Segmentation draws its seed points from a fixed random stream; ``--seeds N`` fits each cloud
with N streams (the checks and wrong types summed over all; the baselines, the angles and the
RealSense table from the first): a type that holds on one stream may not on others.

    python bench/real_scans.py [DIR] [--only NAME ...] [--no-profiles] [--no-crops] [--seeds N]
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from acquisition.config import DEFAULT_CONFIG
from acquisition.depth_noise import measure_depth_noise, organized_from_depth, robust_plane
from acquisition.sensor_profile import (MeasuredProfile, box_faces, face_normals, measure_profile,
                                        pinhole_focal_px, plane_angle_deg, read_sensor_profile,
                                        rescaled_laterally, square_misses, square_pairs)
from fitting import Systematic
from fitting.reconstruction import reconstruct
from fitting.segmentation import SegmentationSettings
from hardware_sim.depth_camera import DepthPhysics, _intrinsics, oak_d_calibration, render_depth
from hardware_sim.parts import load_part
from hardware_sim.settings import WorldSettings
from hardware_sim.world import World

KINECT_FOCAL_PX, KINECT_BASELINE_MM = 575.0, 75.0
# Objects that are not what their scene holds most of, per scene and label (object 2 is labels
# 30-39), as the scans' colour images show them: a tin or crisps tube lying on its side, and
# white hemispherical bowls (upside down in learn37).
LYING = {"learn32": {3}, "learn34": {2}, "learn37": {2}}
BOWLS = {"learn33": {4}, "learn34": {4}, "learn35": {4}, "learn36": {3}, "learn37": {3}}
SHIPPED = Path(__file__).resolve().parents[1] / "tests" / "data" / "real"
KINECT_PROFILE = DEFAULT_CONFIG.parent / "sensors" / "kinect_class.toml"
CROP_MARGIN_PX = 40     # the table and neighbours kept round an object's image box in its crop
MUG_CROP_MM = 120.0     # the stereo mug scene cut round the mug (99 % of it within 87 mm)


def sensor_profile(path: Path) -> Systematic | None:
    """The systematic errors a user of the cloud's sensor gives ``fit``: the Kinect-class profile
    for the mOSD scenes and the milk carton; for a RealSense crop, the profile measured on the
    other RealSense crops beside it (:func:`realsense_profile`); none (statistical only) for the
    stereo mug, whose sensor no independent scan here measures."""
    if path.stem.startswith("learn") or path.stem == "milk":
        return read_sensor_profile(KINECT_PROFILE)
    measured = realsense_profile(path)
    if measured is None:
        return None
    return Systematic(surface_deg=measured.surface_deg,
                      lateral_scale=measured.scale_std / measured.lateral_scale,
                      source=f"profile measured on {', '.join(measured_on(path))}")


def lateral_scale(path: Path) -> float:
    """The deprojection correction of the cloud's profile (a RealSense crop's, measured on the
    others: :func:`realsense_profile`); 1.0 for the rest."""
    measured = realsense_profile(path)
    return 1.0 if measured is None else measured.lateral_scale


def measured_on(path: Path) -> list[str]:
    """The RealSense crops beside ``path`` (``caixa*.ply`` in its folder) but itself."""
    if not path.stem.startswith("caixa"):
        return []
    return [p.name for p in sorted(path.parent.glob("caixa*.ply")) if p != path]


@functools.cache
def realsense_profile(path: Path) -> MeasuredProfile | None:
    """For a RealSense crop, the profile its sensor's user measures on the sensor's other clouds
    of boxes (``scan2model sensor-profile``, :func:`acquisition.sensor_profile.measure_profile`):
    the lateral scale and the per-surface tilt of the other crops beside it (leave one out), so
    that no crop is fitted with a figure measured on itself. None for other clouds, or a crop
    alone in its folder."""
    others = measured_on(path)
    return measure_profile([crop_faces(path.parent / name) for name in others]) if others else None


@functools.cache
def crop_faces(path: Path) -> list[np.ndarray]:
    """A box crop's planar faces as given (:func:`acquisition.sensor_profile.box_faces`)."""
    points = load(path)[0]
    return box_faces(points[np.isfinite(points).all(axis=1)])


def load(path: Path) -> tuple[np.ndarray, np.ndarray | None, tuple | None]:
    """Points (n, 3, mm; NaN kept for organized clouds), labels or None, image shape or None."""
    pcd = o3d.t.io.read_point_cloud(str(path))
    points = pcd.point.positions.numpy().astype(float) * 1000.0
    labels = pcd.point.label.numpy().ravel().astype(int) if "label" in pcd.point else None
    shape = (480, 640) if len(points) == 480 * 640 else None
    return points, labels, shape


def table_of(points: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """Which points (n,; NaN points False) are the table: its labels (mOSD: 1-9), else the
    largest plane open3d's RANSAC finds (6 mm, 2000 iterations)."""
    valid = np.isfinite(points).all(axis=1)
    if labels is not None:
        return valid & (labels >= 1) & (labels <= 9)
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[valid]))
    _, inliers = legacy.segment_plane(6.0, 3, 2000)
    mask = np.zeros(len(points), bool)
    mask[np.flatnonzero(valid)[inliers]] = True
    return mask


def table_surface(rec, normal, centre) -> tuple[str | None, float, float]:
    """The model's plane through the reference table plane's centre (the nearest there, among
    planes within 5° of it): id, angle (deg), offset at the table's centre (mm)."""
    best = (None, 90.0, np.inf)
    for sid in rec.model.surface_ids:
        if rec.model.kind(sid) != "plane":
            continue
        s = rec.model.surface(sid)
        angle = plane_angle_deg(s.normal, normal)
        offset = abs(np.asarray(s.normal) @ centre - s.d)
        if offset < best[2] and angle < 5.0:
            best = (sid, angle, offset)
    return best


def _object_surfaces(rec, members: np.ndarray) -> list[str]:
    """Surfaces that draw most of their points from ``members``."""
    out = []
    for sid in rec.model.surface_ids:
        mine = rec.labels == int(sid[1:])
        if mine.sum() and members[mine].mean() > 0.5:
            out.append(sid)
    return out


def ransac_cylinder(points: np.ndarray, threshold_mm: float):
    """pyransac3d's cylinder (the baseline): axis, radius, or None where it is not installed."""
    try:
        import pyransac3d
    except ImportError:
        return None
    pick = points[np.random.default_rng(0).choice(len(points), min(len(points), 3000), replace=False)]
    result = pyransac3d.Cylinder().fit(pick, thresh=threshold_mm, maxIteration=1000)
    return np.asarray(result.axis, float), float(result.radius)


def open3d_planes(points: np.ndarray, distance: float, min_points: int = 500) -> list:
    """open3d's segment_plane (RANSAC) repeatedly on what is left: (normal, d, inliers)."""
    rest = np.arange(len(points))
    out = []
    while len(rest) >= min_points and len(out) < 20:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[rest]))
        model, inliers = cloud.segment_plane(distance, 3, 1000)
        if len(inliers) < min_points:
            break
        n = np.asarray(model[:3])
        out.append((n / np.linalg.norm(n), -model[3] / np.linalg.norm(n), rest[inliers]))
        rest = np.delete(rest, inliers)
    return out


def check(path: Path, baselines: bool = True, profiles: bool = True, seed: int = 0) -> dict:
    """Fit one real cloud and check it against what is known (see the module docstring); with
    ``baselines``, run open3d's plane loop and pyransac3d's cylinder beside it; with
    ``profiles``, fit with the cloud's sensor profile (:func:`sensor_profile`); ``seed``: the
    segmentation's random stream of seeds."""
    points, labels, shape = load(path)
    valid = np.isfinite(points).all(axis=1)
    given = points[valid]
    scale = lateral_scale(path) if profiles else 1.0
    xyz = rescaled_laterally(given, None, scale)[0]          # the cloud as its profile mends it
    lab = labels[valid] if labels is not None else None
    start = time.perf_counter()
    rec = reconstruct(xyz, systematic=sensor_profile(path) if profiles else None,
                      segmentation=SegmentationSettings(seed=seed))
    total = time.perf_counter() - start
    kinds = [rec.model.kind(sid) for sid in rec.model.surface_ids]
    row = {"cloud": path.name, "seed": seed, "points": len(xyz), "seconds": total,
           "stages": rec.seconds,
           "types": {k: kinds.count(k) for k in ("plane", "cylinder", "sphere", "cone")},
           "checks": [], "baseline": [], "bowl_spheres": 0,
           "bowl_cylinders": 0, "box_cylinders": 0, "box_angles": []}
    checks, sigma = row["checks"], rec.segmentation.noise_mm
    if baselines:
        start = time.perf_counter()
        o3d_planes = open3d_planes(xyz, 3 * sigma)
        row["baseline"].append(f"open3d segment_plane: {len(o3d_planes)} planes "
                               f"({time.perf_counter() - start:.1f} s)")
    # a table where the scan has one: labelled (mOSD), or an organized scene's largest plane
    table = table_of(points, labels)[valid] if lab is not None or shape is not None else None
    if table is not None:
        normal = robust_plane(xyz[table])[0]
        centre = xyz[table].mean(axis=0)
        sid, angle, offset = table_surface(rec, normal, centre)
        checks.append((f"table plane: {sid} {angle:.2f}° {offset:.2f} mm",
                       sid is not None and angle <= 1.0 and offset <= 3.0))
        if baselines:
            base = min(o3d_planes, key=lambda p: abs(p[0] @ centre - p[1])
                       if plane_angle_deg(p[0], normal) < 5.0 else np.inf)
            row["baseline"].append(f"open3d table: {plane_angle_deg(base[0], normal):.2f}° "
                                   f"{abs(base[0] @ centre - base[1]):.2f} mm")
        if lab is None:            # the stereo mug scene: its side stands on the table
            checks.append(_mug_side(rec, normal, sid))
        on_table = rec.labels == (int(sid[1:]) if sid else -2)
        objects = sorted({int(v) // 10 for v in np.unique(lab)} - {0}) if lab is not None else []
        cans = _can_scene(path)
        for obj in objects:
            members = lab // 10 == obj
            apart = 1.0 - on_table[members].mean()
            checks.append((f"object {obj}: {apart:.3f} of {members.sum()} points off the table",
                           apart >= 0.95))
            surfaces = _object_surfaces(rec, members)
            types = [rec.model.kind(s) for s in surfaces]
            listed = ", ".join(types) or "no surface"
            if obj in BOWLS.get(path.stem, ()):
                half_width = np.ptp(xyz[members][:, 0]) / 2       # across the camera's view
                radii = [rec.model.surface(s).radius for s in surfaces
                         if rec.model.kind(s) == "sphere"]
                row["bowl_spheres"] += len(radii)
                row["bowl_cylinders"] += types.count("cylinder")
                checks.append((f"object {obj} (a bowl, half width {half_width:.0f} mm): {listed}; "
                               + ", ".join(f"sphere r {r:.1f} mm" for r in radii),
                               any(abs(r / half_width - 1) <= 0.2 for r in radii)))
                continue
            lying = obj in LYING.get(path.stem, ())
            checks.append(_object_check(rec, obj, surfaces, normal, not (cans or lying), lying))
            if not (cans or lying):
                planes = [s for s in surfaces if rec.model.kind(s) == "plane"]
                row["box_angles"] += square_misses([normal] + _raw_normals(xyz, rec, planes))
                continue
            baseline = ransac_cylinder(xyz[members], 2 * sigma) if baselines else None
            if baseline is not None:
                axis, radius = baseline
                row["baseline"].append(f"pyransac3d object {obj}: r {radius:.1f} mm, axis "
                                       f"{plane_angle_deg(axis, normal):.1f}° off the normal")
    else:
        largest = sorted(rec.model.surface_ids, key=lambda s: -int(rec.model.inliers(s).sum()))[:3]
        types = [rec.model.kind(s) for s in largest]
        row["box_cylinders"] = row["types"]["cylinder"]      # a box crop holds no cylinder
        checks.append((f"three largest faces: {', '.join(types)}", types == ["plane"] * 3))
        enforced = {frozenset(c.constraint.surfaces) for c in rec.model.records
                    if c.constraint.type == "orthogonal"}
        raw = _raw_normals(xyz, rec, largest)
        as_given = raw if scale == 1.0 else _raw_normals(given, rec, largest)
        for a, b in [(0, 1), (0, 2), (1, 2)]:
            if types[a] != "plane" or types[b] != "plane":
                continue
            pair = frozenset((largest[a], largest[b]))
            angle = 90.0 - plane_angle_deg(raw[a], raw[b])
            now = 90.0 - plane_angle_deg(rec.model.surface(largest[a]).normal,
                                         rec.model.surface(largest[b]).normal)
            held = pair in enforced or abs(now) < 1e-4        # enforced, or implied by others
            mended = (f" at lateral scale {scale:.4f} (as given "
                      f"{plane_angle_deg(as_given[a], as_given[b]):.2f}°)" if scale != 1.0 else "")
            checks.append((f"{largest[a]}-{largest[b]}: raw {90 - angle:.2f}°{mended}, model "
                           f"{90 - now:.2f}°{' (orthogonal enforced)' if pair in enforced else ''}",
                           abs(angle) > 10 or held))
    row["passed"] = all(ok for _, ok in checks)
    return row


def _can_scene(path: Path) -> bool:
    """Whether the cloud is one of the mOSD scenes of tins, cups and bowls (learn33 and up; the
    ones before hold boxes)."""
    return path.stem.startswith("learn") and int(path.stem[5:]) >= 33


def _mug_side(rec, normal: np.ndarray, table: str | None) -> tuple[str, bool]:
    """The stereo mug scene's check: its side (the surface of the most points besides the
    ``table``'s) and its cylinders, and whether the side is a cylinder standing on the table
    (its axis within 3° of the table's ``normal``). The inside wall seen through the opening
    stands there too, and does not pass for the side."""
    tilt = {c: plane_angle_deg(rec.model.surface(c).axis_direction, normal)
            for c in rec.model.surface_ids if rec.model.kind(c) == "cylinder"}
    side = max((s for s in rec.model.surface_ids if s != table),
               key=lambda s: int(rec.model.inliers(s).sum()), default=None)
    kind = rec.model.kind(side) if side else "none"
    return (f"side {side} a {kind}; cylinders: " + (", ".join(
        f"{c} r {rec.model.surface(c).radius:.1f} mm, axis {t:.1f}° off the table's normal"
        for c, t in tilt.items()) or "none"), tilt.get(side, 90.0) <= 3.0)


def mug_crop(path: Path, radius_mm: float = MUG_CROP_MM, profiles: bool = True) -> dict:
    """The stereo mug scene cut round its mug: the points within ``radius_mm`` of the median of
    those 10-150 mm above the table (its largest RANSAC plane, drawn with a fixed seed), fitted
    as a cloud of its own and checked as the scene is (:func:`_mug_side`). As
    :func:`object_crops` gives a crop, with ``curved`` the cones and spheres among all its
    surfaces (the mug holds neither) and ``surfaces`` their number."""
    points, labels, _ = load(path)
    xyz = points[np.isfinite(points).all(axis=1)]
    o3d.utility.random.seed(0)
    normal, centre, _ = robust_plane(xyz[table_of(xyz, None)])
    height = (xyz - centre) @ normal * (1.0 if normal @ centre < 0 else -1.0)  # + to the camera
    middle = np.median(xyz[(height > 10.0) & (height < 150.0)], axis=0)
    crop = xyz[np.linalg.norm(xyz - middle, axis=1) <= radius_mm]
    start = time.perf_counter()
    rec = reconstruct(crop, systematic=sensor_profile(path) if profiles else None)
    seconds = time.perf_counter() - start
    text, ok = _mug_side(rec, normal, table_surface(rec, normal, centre)[0])
    kinds = [rec.model.kind(s) for s in rec.model.surface_ids]
    return {"crop": f"{path.stem} within {radius_mm:.0f} mm of the mug", "points": len(crop),
            "seconds": seconds, "text": f"{len(kinds)} surfaces; {text}", "ok": ok,
            "curved": kinds.count("cone") + kinds.count("sphere"), "surfaces": len(kinds)}


def _object_check(rec, obj: int, surfaces: list[str], normal: np.ndarray, box: bool,
                  lying: bool) -> tuple[str, bool]:
    """The check of a tabletop object that is not a bowl, from the surfaces drawn from it: a
    box every one a plane; a tin or cup a cylinder with its axis orthogonal to the table's
    ``normal`` (within 3°), or along the table when it is ``lying``."""
    types = [rec.model.kind(s) for s in surfaces]
    listed = ", ".join(types) or "no surface"
    if box:
        return (f"object {obj}: {len(surfaces)} surfaces, {listed}",
                bool(types) and set(types) == {"plane"})
    cylinders = [s for s in surfaces if rec.model.kind(s) == "cylinder"]
    tilt = [plane_angle_deg(rec.model.surface(s).axis_direction, normal) for s in cylinders]
    text = ", ".join(f"{s} r {rec.model.surface(s).radius:.1f} mm, axis {t:.1f}° off "
                     "the table's normal" for s, t in zip(cylinders, tilt))
    return (f"object {obj}{' (lying)' if lying else ''}: {listed}; {text}",
            any(abs(t - (90.0 if lying else 0.0)) <= 3.0 for t in tilt))


def object_crops(path: Path, margin_px: int | None = CROP_MARGIN_PX,
                 profiles: bool = True) -> list[dict]:
    """Each object of a labelled tabletop scene (mOSD) but its bowls, cut out as a cloud of its
    own: the pixels of its image box grown by ``margin_px`` on every side, with the table and
    whatever else lies there (a crop such as a user fits of one part of a frame: another
    size, another share of table than any scene here); with ``margin_px`` None, the object's
    own labelled points alone (a frame of one object, segmented from its background: no
    table at all). Fitted as :func:`check` fits a scene, and checked as the scene's object is
    (:func:`_object_check`, against the normal of the scene's labelled table). Per crop: the
    check, its seconds, and the cones and spheres among the object's surfaces (wrong types:
    none of these objects holds one)."""
    points, labels, shape = load(path)
    valid = np.isfinite(points).all(axis=1)
    normal = robust_plane(points[valid & (labels >= 1) & (labels <= 9)])[0]
    out = []
    for obj in sorted({int(v) // 10 for v in np.unique(labels)} - {0}):
        if obj in BOWLS.get(path.stem, ()):
            continue
        members = labels // 10 == obj
        window = members.copy()
        if margin_px is not None:
            rows, cols = np.nonzero(members.reshape(shape))
            window = np.zeros(shape, bool)
            window[max(rows.min() - margin_px, 0):rows.max() + margin_px + 1,
                   max(cols.min() - margin_px, 0):cols.max() + margin_px + 1] = True
        keep = window.ravel() & valid
        start = time.perf_counter()
        rec = reconstruct(points[keep], systematic=sensor_profile(path) if profiles else None)
        seconds = time.perf_counter() - start
        surfaces = _object_surfaces(rec, members[keep])
        lying = obj in LYING.get(path.stem, ())
        text, ok = _object_check(rec, obj, surfaces, normal, not (_can_scene(path) or lying),
                                 lying)
        out.append({"crop": f"{path.stem} object {obj}", "points": int(keep.sum()),
                    "seconds": seconds, "text": text, "ok": ok,
                    "curved": sum(rec.model.kind(s) in ("cone", "sphere") for s in surfaces)})
    return out


def _name(row: dict) -> str:
    """The cloud's name in the tables, with its seed stream after the first."""
    return row["cloud"] if row["seed"] == 0 else f"{row['cloud']} seed {row['seed']}"


def realsense_table(paths: list[Path]) -> list[dict]:
    """Per RealSense crop of ``paths``: the focal length (px) of the pinhole its points' rays lie
    on (:func:`acquisition.sensor_profile.pinhole_focal_px`), the profile it is fitted with
    (measured on the other crops: :func:`realsense_profile`), the lateral scale that would
    square its own faces best (a profile measured on itself), and its faces' misses from square
    (:func:`acquisition.sensor_profile.square_misses`, each face's plane fitted alone) as given,
    at the profile's scale and at its own."""
    out = []
    for path in (p for p in paths if p.stem.startswith("caixa")):
        faces, profile = crop_faces(path), realsense_profile(path)
        points = load(path)[0]
        own = measure_profile([faces]).best_scale     # the scale that squares its own faces
        pairs = square_pairs(face_normals(faces))     # as given, at any scale

        def misses(scale: float) -> list[float]:
            return [m for m, _ in square_misses(face_normals(faces, scale), pairs)]

        out.append({"cloud": path.name,
                    "focal_px": pinhole_focal_px(points[np.isfinite(points).all(axis=1)]),
                    "profile": profile, "own_scale": own, "given": misses(1.0),
                    "profiled": misses(profile.lateral_scale) if profile else [],
                    "own": misses(own)})
    return out


def _raw_normals(xyz, rec, sids) -> list[np.ndarray]:
    """Each surface's normal fitted alone to its points (before any relation)."""
    return [robust_plane(xyz[rec.labels == int(s[1:])])[0] for s in sids]


def noise_table(directory: Path) -> list[tuple[str, dict]]:
    """The error structure of every organized real scan (on its table) and of the simulated
    OAK-D (on the platter at the station's distance, and on a wall at the real scans' depth)."""
    rows = []
    for path in sorted(directory.rglob("*.pcd")):
        points, labels, shape = load(path)
        if shape is None:
            continue
        rows.append((path.stem, measure_depth_noise(points.reshape(*shape, 3),
                                                    table_of(points, labels).reshape(shape),
                                                    KINECT_FOCAL_PX, KINECT_BASELINE_MM).to_dict()))
    physics = DepthPhysics()
    k = _intrinsics(physics, oak_d_calibration(physics))
    world = World(load_part("countersunk_block"), WorldSettings(), seed=1)
    rng = np.random.default_rng(0)
    depth = render_depth(world, 0.0, physics, k, rng)
    ideal = organized_from_depth(render_depth(world, 0.0, physics, k, rng, ideal=True), k)
    pose = world.camera_to_part(0.0)
    height = (ideal.reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3])[:, 2].reshape(depth.shape)
    rows.append(("sim platter 29 cm", measure_depth_noise(organized_from_depth(depth, k),
                                                          np.abs(height) < 1.0, physics.focal_px(),
                                                          physics.baseline_mm).to_dict()))
    wall = _wall_depth(830.0, k, physics, rng)
    rows.append(("sim wall 83 cm", measure_depth_noise(organized_from_depth(wall, k), wall > 0,
                                                       physics.focal_px(),
                                                       physics.baseline_mm).to_dict()))
    return rows


def _wall_depth(z_mm: float, k: np.ndarray, physics: DepthPhysics, rng) -> np.ndarray:
    class Wall:
        seed = 0

        def scene_in_camera(self, angle):
            v = np.array([[-4e3, -4e3, z_mm], [4e3, -4e3, z_mm], [4e3, 4e3, z_mm], [-4e3, 4e3, z_mm]])
            return [(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32))]

    return render_depth(Wall(), 0.0, physics, k, rng)


def _print_crops(crops: list[dict], title: str, scenes: int) -> None:
    """The summary of :func:`object_crops`' crops, and each crop that failed or holds a cone
    or a sphere."""
    seconds = np.array([c["seconds"] for c in crops])
    slowest = max(crops, key=lambda c: c["seconds"])
    print(f"\n{title}: {len(crops)} crops of {scenes} scenes, checks passed "
          f"{sum(c['ok'] for c in crops)}/{len(crops)}, cones and spheres on the objects "
          f"{sum(c['curved'] for c in crops)}; {np.median(seconds):.1f} s per crop (median), "
          f"the slowest {slowest['seconds']:.1f} s ({slowest['points']} points)")
    for c in crops:
        if not c["ok"] or c["curved"]:
            print(f"{'':<8}{'ok  ' if c['ok'] else 'FAIL'} {c['crop']} ({c['points']} points): "
                  f"{c['text']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory", nargs="?", default=str(SHIPPED),
                        help="folder of real scans (PLY/PCD, metres); searched recursively")
    parser.add_argument("--only", nargs="*", help="cloud file names to run")
    parser.add_argument("--no-profiles", action="store_true",
                        help="fit every cloud with statistical error bars only")
    parser.add_argument("--no-crops", action="store_true",
                        help="skip the crops of the tabletop scenes' objects and of the mug")
    parser.add_argument("--seeds", type=int, default=1,
                        help="fit each cloud with this many segmentation seeds (0, 1, ...): a "
                             "type choice that holds for one stream of seeds may not for others")
    args = parser.parse_args()
    directory = Path(args.directory)
    paths = sorted(p for p in directory.rglob("*") if p.suffix in (".pcd", ".ply")
                   and (not args.only or p.name in args.only))
    print(f"{'cloud':<40} {'points':>7} {'P':>3} {'C':>3} {'S':>3} {'K':>3} | {'seg s':>6} "
          f"{'fit s':>6} {'disc s':>6} {'total':>6} {'s/1e5':>6} | checks")
    rows = []
    for path, seed in itertools.product(paths, range(args.seeds)):
        row = check(path, baselines=seed == 0, profiles=not args.no_profiles, seed=seed)
        rows.append(row)
        t, st = row["types"], row["stages"]
        print(f"{_name(row):<40} {row['points']:>7} {t['plane']:>3} {t['cylinder']:>3} "
              f"{t['sphere']:>3} {t['cone']:>3} | {st.get('segmentation', 0):>6.1f} "
              f"{st.get('fit', 0):>6.1f} {st.get('discovery', 0):>6.1f} {row['seconds']:>6.1f} "
              f"{row['seconds'] / row['points'] * 1e5:>6.1f} | "
              f"{sum(ok for _, ok in row['checks'])}/{len(row['checks'])}", flush=True)
        for text, ok in row["checks"]:
            print(f"{'':<8}{'ok  ' if ok else 'FAIL'} {text}")
        for text in row["baseline"]:
            print(f"{'':<8}base {text}")
    checks = [ok for r in rows for _, ok in r["checks"]]
    curved = sum(r["types"]["sphere"] + r["types"]["cone"] - r["bowl_spheres"] for r in rows)
    bowls = sum(r["bowl_spheres"] for r in rows)
    bowl_cylinders = sum(r["bowl_cylinders"] for r in rows)
    box_cylinders = sum(r["box_cylinders"] for r in rows)
    misses = np.array([m for r in rows if r["seed"] == 0 for m in r["box_angles"]])
    slow = [_name(r) for r in rows if r["seconds"] > 10.0 * max(r["points"], 1e5) / 1e5]
    fits = f"{len(rows)} fits of {len(paths)} clouds" if args.seeds > 1 else f"{len(rows)} clouds"
    print(f"\n{fits}: checks passed {sum(checks)}/{len(checks)}; spheres and cones "
          f"{curved} (besides {bowls} spheres on bowls), cylinders on bowls {bowl_cylinders}, "
          f"on box crops {box_cylinders} (wrong types all); over 10 s per 10⁵ points: "
          f"{', '.join(slow) or 'none'}")
    if len(misses):
        # each face tilts by surface_deg about each axis: a pair's miss has a variance of
        # 2·surface_deg² per direction that moves it
        miss, directions = misses.T
        per_surface = float(np.sqrt(np.sum(miss ** 2) / (2 * np.sum(directions))))
        print(f"boxes' faces and their table, each fitted alone: {len(miss)} pairs off square "
              f"by RMS {np.sqrt(np.mean(miss ** 2)):.2f}° (median {np.median(miss):.2f}°, max "
              f"{miss.max():.2f}°): per surface and axis {per_surface:.2f}° (surface_deg)")
    scenes = [p for p in paths if p.stem.startswith("learn")] if not args.no_crops else []
    for margin, what in ((CROP_MARGIN_PX, f"each object's image box ±{CROP_MARGIN_PX} px"),
                         (None, "each object's own points, no table")):
        crops = [c for p in scenes for c in object_crops(p, margin, not args.no_profiles)]
        if crops:
            _print_crops(crops, f"object crops ({what}, fitted alone)", len(scenes))
    mugs = [p for p in paths if p.stem == "table_scene_mug_stereo_textured"] \
        if not args.no_crops else []
    for c in (mug_crop(p, MUG_CROP_MM, not args.no_profiles) for p in mugs):
        print(f"{c['crop']} ({c['points']} points, {c['seconds']:.1f} s): "
              f"{'ok' if c['ok'] else 'FAIL'} {c['text']}; cones and spheres {c['curved']}")
    table = realsense_table(paths)
    if table:
        print(f"\n{'RealSense crop':<16} {'pinhole px':>10} | profile from the other crops: "
              "lateral scale ± 1σ, surface_deg | faces' misses from square, degrees: as given; at the "
              "profile's scale; at the crop's own best")
        for t in table:
            profile = t["profile"]
            fitted = (f"× {profile.lateral_scale:.4f} ± {profile.scale_std:.4f}, "
                      f"{profile.surface_deg:.2f}°" if profile else "none (no other crop)")
            print(f"{t['cloud']:<16} {t['focal_px'] or float('nan'):>10.1f} | {fitted:<25} | "
                  + "; ".join(f"{label} {' '.join(f'{m:.1f}' for m in t[key])}"
                              for label, key in (("as given", "given"), ("profile's", "profiled"),
                                                 (f"× {t['own_scale']:.4f}", "own"))))
    print(f"\n{'error structure':<34} {'depth':>6} {'σ_z mm':>7} {'σ_d px':>7} {'corr 1':>6} "
          f"{'5':>5} {'20':>5} {'40':>5} {'len px':>6} {'fine':>5} {'step px':>7} {'flying':>6} "
          f"{'holes':>6}")
    for name, s in noise_table(directory):
        c = s["correlation"]
        print(f"{name:<34} {s['depth_mm']:>6.0f} {s['sigma_z_mm']:>7.2f} {s['sigma_d_px']:>7.3f} "
              f"{c[1]:>6.2f} {c[5]:>5.2f} {c[20]:>5.2f} {c[40]:>5.2f} "
              f"{s['correlation_length_px']:>6.1f} {s['fine_share']:>5.2f} "
              f"{s['disparity_step_px']:>7.3f} {s['flying_share']:>6.3f} {s['hole_share']:>6.3f}")


if __name__ == "__main__":
    main()
