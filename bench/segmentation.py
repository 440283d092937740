"""Segmentation, type selection and relation discovery on the sim's part library.

Per part, a cloud rendered by the sim's depth camera from 12 table angles (noise, quantisation,
holes, grazing losses; four frames averaged per view as the station does), in the true pose, with
truth labels: surfaces found / missed / spurious / wrong type (surfaces of at least 500 points),
designed relations recalled and discovered ones correct, the worst designed-dimension error of the
discovered model (mm, degrees; zero where the dimension was discovered at its designed value), its
RMS, and beside them two baselines of the same run: open3d's ``segment_plane`` loop (planes
only) and the ceiling, the RMS of the constrained fit given the true labels and true relations.
For parts designed with near-misses (``drafted_block``: a draft, a turned face, a bore 0.2 mm
off a round radius, a counterbore 0.4 mm off coaxial), each near-miss between found surfaces:
its size on the truth, the model's total σ for it, whether that resolves it (≥ 5 σ) and whether
the model enforced it (a resolvable one must never be). Last, the segmentation time per 10⁶
points (the median of three runs; target ≤ 2 s).

The fits carry the simulated camera's sensor profile (its systematic error per surface), as the
station's do; ``--sensor none`` leaves it out (statistical error bars only).

    python bench/segmentation.py [--parts flange l_bracket ...] [--views 12] [--sensor FILE]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d

from acquisition.config import DEFAULT_CONFIG
from acquisition.sensor_profile import read_sensor_profile
from fitting import Model
from fitting.reconstruction import reconstruct
from fitting.segmentation import segment
from hardware_sim.evaluate import (RESOLVED_SIGMAS, match_segments, near_miss_line, near_miss_scores,
                                   relation_scores, worst_dimension_errors)
from hardware_sim.labelled_clouds import labelled_cloud
from hardware_sim.parts import PART_LIBRARY
from hardware_sim.truth import truth_constraints


def open3d_planes(points: np.ndarray, distance: float, min_points: int = 150):
    """The usual open3d recipe: segment_plane (RANSAC) repeatedly, removing each plane's inliers."""
    labels = np.full(len(points), -1)
    rest = np.arange(len(points))
    k = 0
    while len(rest) >= min_points:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[rest]))
        _, inliers = cloud.segment_plane(distance, 3, 1000)
        if len(inliers) < min_points:
            break
        labels[rest[inliers]] = k
        rest = np.delete(rest, inliers)
        k += 1
    return labels, ["plane"] * k


def ceiling(cloud):
    """RMS (mm) of the constrained fit given the true labels and the true relations (the best
    case: the right points, the right relations)."""
    model = Model()
    present = {}
    for k, surface in enumerate(cloud.part.surfaces):
        members = cloud.labels == k
        if members.sum() >= 50:
            model.add_surface(surface["id"], surface["type"], cloud.points[members])
            present[surface["id"]] = surface["id"]
    relations = [r for r in cloud.part.relations if all(s in present for s in r["surfaces"])]
    model.add_constraints(truth_constraints(relations))
    return model.rms()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="*", default=list(PART_LIBRARY))
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--sensor", default=str(DEFAULT_CONFIG.parent / "sensors" / "sim_oak_d.toml"),
                        help="sensor profile TOML ('none': statistical error bars only)")
    args = parser.parse_args()
    systematic = None if args.sensor == "none" else read_sensor_profile(args.sensor)
    angles = np.arange(args.views) * 360.0 / args.views
    totals = dict(found=0, scored=0, wrong=0, spurious=0, recalled=0, designed=0, correct=0, discovered=0,
                  o3d_found=0, o3d_spurious=0, near_resolvable=0, near_snapped=0,
                  near_unresolved=0, near_unresolved_enforced=0)
    print(f"{'part':<18} {'points':>7} {'found':>6} {'wrong':>5} {'spur':>4} | {'recall':>7} "
          f"{'precis':>7} | {'dim mm':>7} {'dim °':>6} | {'rms':>6} {'ceil':>6} | "
          f"{'o3d found':>9} {'o3d spur':>8} | {'seg s':>5} {'disc s':>6}")
    timing_cloud = None
    for name in args.parts:
        cloud = labelled_cloud(name, angles_deg=angles)
        timing_cloud = cloud if timing_cloud is None or len(cloud.points) > len(timing_cloud.points) \
            else timing_cloud
        rec = reconstruct(cloud.points, systematic=systematic)
        seg = rec.segmentation
        match = match_segments(seg.labels, [p.kind for p in seg.patches], cloud.labels, cloud.part)
        mapping = {t: f"S{k}" for t, k in match["mapping"].items()}
        surfaces = {sid: rec.model.surface(sid) for sid in rec.model.surface_ids}
        scores = relation_scores(surfaces, rec.model.to_dict()["constraints"], cloud.part, mapping,
                                 small={t: f"S{k}" for t, k in match["small"].items()})
        dim_mm, dim_deg = worst_dimension_errors(scores["dimensions"])
        ceil_rms = ceiling(cloud)
        o3d_labels, o3d_kinds = open3d_planes(cloud.points, 3 * seg.noise_mm)
        o3d_match = match_segments(o3d_labels, o3d_kinds, cloud.labels, cloud.part)
        scored = len(match["found"]) + len(match["missed"])
        designed = len(scores["recalled"]) + len(scores["missed"])
        discovered = len(scores["correct"]) + len(scores["wrong"])
        print(f"{name:<18} {len(cloud.points):>7} {len(match['found']):>3}/{scored:<2} "
              f"{len(match['wrong_type']):>5} {len(match['spurious']):>4} | "
              f"{len(scores['recalled']):>3}/{designed:<3} {len(scores['correct']):>3}/{discovered:<3} | "
              f"{dim_mm:>7.3f} {dim_deg:>6.3f} | {rec.model.rms():>6.3f} {ceil_rms:>6.3f} | "
              f"{len(o3d_match['found']):>6}/{scored:<2} {len(o3d_match['spurious']):>8} | "
              f"{rec.seconds['segmentation']:>5.1f} {rec.seconds.get('discovery', 0):>6.1f}")
        for text in match["missed"] + match["wrong_type"]:
            print(f"{'':<18} surface: {text}")
        for text in scores["missed"]:
            print(f"{'':<18} not recalled: {text}")
        for text in scores["wrong"]:
            print(f"{'':<18} wrong relation: {text}")
        for miss in near_miss_scores(rec.model, cloud.part, mapping):
            print(f"{'':<18} {near_miss_line(miss)}")
            totals["near_resolvable"] += miss["resolvable"]
            totals["near_snapped"] += miss["resolvable"] and miss["enforced"]
            totals["near_unresolved"] += not miss["resolvable"]
            totals["near_unresolved_enforced"] += (not miss["resolvable"]) and miss["enforced"]
        totals["found"] += len(match["found"]) - len(match["wrong_type"])
        totals["scored"] += scored
        totals["wrong"] += len(match["wrong_type"])
        totals["spurious"] += len(match["spurious"])
        totals["recalled"] += len(scores["recalled"])
        totals["designed"] += designed
        totals["correct"] += len(scores["correct"])
        totals["discovered"] += discovered
        totals["o3d_found"] += len(o3d_match["found"])
        totals["o3d_spurious"] += len(o3d_match["spurious"])
    t = totals
    print(f"\nlibrary: surfaces found and typed right {t['found']}/{t['scored']}, spurious "
          f"{t['spurious']}; relation recall {t['recalled'] / max(t['designed'], 1):.3f} "
          f"({t['recalled']}/{t['designed']}), precision {t['correct'] / max(t['discovered'], 1):.3f} "
          f"({t['correct']}/{t['discovered']}); open3d segment_plane found {t['o3d_found']}/"
          f"{t['scored']} (planes only), spurious {t['o3d_spurious']}")
    print(f"near-misses: {t['near_resolvable']} resolvable (miss ≥ {RESOLVED_SIGMAS:g} total σ), "
          f"{t['near_snapped']} of them enforced (must be 0); {t['near_unresolved']} unresolved, "
          f"{t['near_unresolved_enforced']} of them enforced (and recorded as unresolved)")
    # time per 10⁶ points: the largest cloud resampled to a million points, each drawn point
    # moved by 0.1 mm noise (about the scan's own), as a denser scan of the same part would be
    rng = np.random.default_rng(0)
    pick = rng.choice(len(timing_cloud.points), 1_000_000)
    million = timing_cloud.points[pick] + rng.normal(0, 0.1 / np.sqrt(3), (1_000_000, 3))
    runs = []
    for _ in range(3):                   # a loaded machine slows single runs: the median of three
        start = time.perf_counter()
        result = segment(million)
        runs.append(time.perf_counter() - start)
    match = match_segments(result.labels, [p.kind for p in result.patches],
                           timing_cloud.labels[pick], timing_cloud.part)
    elapsed = float(np.median(runs))
    print(f"segmentation of 10⁶ points ({timing_cloud.part.name} resampled): "
          f"{elapsed:.2f} s (runs {', '.join(f'{r:.2f}' for r in runs)}), "
          f"{len(result.patches)} surfaces, "
          f"{len(match['found'])} of {len(match['found']) + len(match['missed'])} found; "
          f"target ≤ 2 s per 10⁶ points {'met' if elapsed <= 2.0 else 'MISSED'}")


if __name__ == "__main__":
    main()
