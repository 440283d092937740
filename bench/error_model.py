"""Does the error model keep its promise? z-scores of fitted parameters against the sim's truth.

For each library part and seed, a cloud rendered by the sim's depth camera (true poses, truth
labels, each surface given its true type), fitted and its relations discovered as ``fit`` does,
with the sim camera's sensor profile (``--sensor``, default the one shipped for the simulated
OAK-D) or without one. Every surface parameter and every designed dimension gives
``z = (fitted − true) / reported std``:

- planes: the offset at the surface's centroid and the normal's two tangent components;
- cylinders and cones: the axis' two tangent components, its position across at the centroid,
  the radius or half-angle; spheres: the centre and radius;
- dimensions: each designed relation's quantity (a distance, an angle, a radius) in the model.

Then full simulated scans (``--scans N``, library parts in turn, a new bench seed each: a new
mount misalignment and part placement), each scanned by the command line, its model rebuilt from
the session's files (merged cloud with labels, the relations of model.json, the station's
systematic errors from its calibration, registration and the camera's profile) and scored the
same way against the truth moved into the part frame; on parts designed with near-misses, each
near-miss between found surfaces with its miss, σ and whether the model enforced it. A scan
whose command fails (a self-calibration the views cannot support) is a line with its error, and
the count of them is printed; it is not scored.

A quantity a relation holds exactly (std 0) is left out when it is right (its z says nothing
about the error bars) and counts as |z| = ∞ when it was snapped to a wrong value. Printed per part and pooled: the RMS of z, the largest |z|, with
the total std and with the statistical part alone (what the systematic part changes). The
promise: RMS between 0.7 and 1.5, no |z| above 5.

    python bench/error_model.py [--parts flange ...] [--seeds 3] [--views 12] [--sensor FILE]
                                [--scans 20] [--scan-views 12]
"""

from __future__ import annotations

import argparse
from collections import Counter
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
import numpy as np

from acquisition.config import DEFAULT_CONFIG, load_config, write_config_variant
from acquisition.station import config_systematic, read_merged
from acquisition.sensor_profile import read_sensor_profile
from fitting import Constraint, Model, view_share
from fitting.unit_vectors import tangent_basis
from fitting.discovery import discover
from hardware_sim.labelled_clouds import labelled_cloud, labelled_model
from hardware_sim.parts import PART_LIBRARY
from hardware_sim.evaluate import calibration_errors, near_miss_line, near_miss_scores, score_session
from hardware_sim.truth import relation_value, transform_surface, truth_primitive

SIM_PROFILE = DEFAULT_CONFIG.parent / "sensors" / "sim_oak_d.toml"
PARTS_OF_STD = ("total", "statistical")


def surface_quantities(sid: str, truth, centroid: np.ndarray) -> dict:
    """Named scalar functions of the model's surfaces (dict id → Primitive) for surface
    ``sid``, set up at its true form (``truth``) and its inliers' centroid (mm)."""
    kind = truth.kind
    if kind == "sphere":
        return {**{f"center_{a}": (lambda s, j=j: s[sid].center[j]) for j, a in enumerate("xyz")},
                "radius": lambda s: s[sid].radius}
    direction = np.asarray(truth.normal if kind == "plane" else truth.axis_direction, float)
    t1, t2 = tangent_basis(direction / np.linalg.norm(direction)).T

    def aligned(s) -> np.ndarray:
        v = np.asarray(s[sid].normal if kind == "plane" else s[sid].axis_direction, float)
        return v * np.sign(v @ direction)

    out = {"direction_t1": lambda s: aligned(s) @ t1, "direction_t2": lambda s: aligned(s) @ t2}
    if kind == "plane":
        out["offset"] = lambda s: aligned(s) @ centroid - s[sid].d * np.sign(
            np.asarray(s[sid].normal) @ direction)
        return out

    def foot(s) -> np.ndarray:
        point = np.asarray(s[sid].axis_point if kind == "cylinder" else s[sid].apex, float)
        axis = aligned(s)
        return point + ((centroid - point) @ axis) * axis

    out.update(across_t1=lambda s: foot(s) @ t1, across_t2=lambda s: foot(s) @ t2)
    if kind == "cylinder":
        out["radius"] = lambda s: s[sid].radius
    else:
        out["half_angle"] = lambda s: s[sid].half_angle
    return out


def dimension_quantity(relation: dict, truth: dict):
    """The quantity a designed relation with a value fixes, as a function of the surfaces, or
    None (relations without a value: their angle is scored through the directions)."""
    kind, ids = relation["type"], relation["surfaces"]
    if kind == "radius":
        return lambda s: s[ids[0]].radius
    if kind == "half_angle":
        return lambda s: s[ids[0]].half_angle
    if kind == "angle":
        def angle(s):
            u, v = (np.asarray(s[i].normal if s[i].kind == "plane" else s[i].axis_direction)
                    for i in ids)
            return float(np.arccos(np.clip(abs(u @ v), 0.0, 1.0)))
        return angle
    if kind == "distance" and all(truth[i].kind == "plane" for i in ids):
        n = np.asarray(truth[ids[0]].normal)

        def distance(s):
            a, b = s[ids[0]], s[ids[1]]
            sa, sb = np.sign(np.asarray(a.normal) @ n), np.sign(np.asarray(b.normal) @ n)
            return abs(sa * a.d - sb * b.d)
        return distance
    return None


def z_scores(model: Model, truth: dict, relations: list[dict],
             parts_of_std=PARTS_OF_STD) -> dict[str, list[tuple[str, float]]]:
    """(name, z) of every surface parameter and designed dimension, per std part. ``truth``:
    the true primitive of each model surface matched to one (model ids, the model's frame);
    ``relations``: the designed relations, on model ids."""
    quantities = {}
    for sid in truth:
        centroid = model.points(sid)[model.inliers(sid)].mean(axis=0)
        for name, q in surface_quantities(sid, truth[sid], centroid).items():
            quantities[f"{sid}.{name}"] = q
    for r in relations:
        if all(i in truth for i in r["surfaces"]):
            q = dimension_quantity(r, truth)
            if q is not None:
                quantities[f"{r['type']}({', '.join(r['surfaces'])})"] = q
    fitted = {sid: model.surface(sid) for sid in model.surface_ids}
    out = {p: [] for p in parts_of_std}
    for name, q in quantities.items():
        error = float(q(fitted) - q(truth))
        for p in parts_of_std:
            std = model.quantity_std(q, part=p)
            if std > 1e-9:
                out[p].append((name, error / std))
            elif abs(error) >= 1e-6:          # held exactly by a relation, at a wrong value
                out[p].append((name, np.inf))
    return out


def fit_labelled(cloud, systematic) -> Model:
    """The truth-labelled cloud fitted as ``fit --labels`` would, types from the truth, and its
    relations discovered."""
    model = labelled_model(cloud, systematic)
    discover(model)
    return model


def session_model(directory: Path) -> tuple[Model, dict, list[dict], dict]:
    """A finished sim scan's model rebuilt from its files, the truth of each surface matched
    with its own type, in the part frame (model ids), the designed relations on those, and the
    session's :func:`hardware_sim.evaluate.score_session`."""
    model_json = json.loads((directory / "model.json").read_text())
    manifest = json.loads((directory / "manifest.json").read_text())
    registration = json.loads((directory / "registration.json").read_text())
    systematic = config_systematic(load_config(manifest["config"]["source"]), registration,
                                   manifest["calibration"])
    merged, labels = read_merged(directory / "merged.ply")
    seen = merged.view_count
    model = Model(systematic=systematic)
    for k, s in enumerate(model_json["surfaces"]):
        mask = labels == k
        model.add_surface(s["id"], s["type"], merged.points[mask], views=merged.view_index[mask],
                          view_weights=None if seen is None else view_share(seen[mask]))
    model.add_constraints([Constraint(c["type"], tuple(c["surfaces"]), relation_value(c))
                           for c in model_json["constraints"]])
    score = score_session(directory)
    to_part = np.linalg.inv(score["part_to_mesh"])
    part_truth = {s["id"]: s for s in score["part"].surfaces}
    truth = {sid: truth_primitive(transform_surface(part_truth[t], to_part))
             for t, sid in score["mapping"].items() if part_truth[t]["type"] == model.kind(sid)}
    relations = [{**r, "surfaces": [score["mapping"][i] for i in r["surfaces"]]}
                 for r in score["part"].relations
                 if all(score["mapping"].get(i) in truth for i in r["surfaces"])]
    return model, truth, relations, score


def run_scans(count: int, parts: list[str], views: int, workdir: Path):
    """``count`` simulated scans by the command line, parts in turn, bench seed 100 + k; yields
    each session directory as it is done, and the command's error line where it failed (else
    None)."""
    for k in range(count):
        part = parts[k % len(parts)]
        config = write_config_variant(workdir / f"scan{k}.toml",
                                      {"views": views, "max_views": views, "seed": 100 + k})
        directory = workdir / f"scan{k}-{part}"
        done = subprocess.run([sys.executable, "-m", "acquisition.cli", "scan", "--config",
                               str(config), "--part", part, "--out", str(directory)],
                              env={**os.environ, "DEPTHAI_LEVEL": "error"}, capture_output=True,
                              text=True)
        lines = done.stderr.strip().splitlines() or ["(no message)"]
        yield directory, (lines[-1] if done.returncode else None)


def _summary(zs: list[float]) -> str:
    z = np.asarray(zs, float)
    finite = z[np.isfinite(z)]
    rms = float(np.sqrt(np.mean(finite ** 2))) if len(finite) else float("nan")
    return f"{rms:>6.2f} {np.max(np.abs(z), initial=0.0):>7.2f} {int(np.sum(np.abs(z) > 5)):>4}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="*", default=list(PART_LIBRARY))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--sensor", default=str(SIM_PROFILE),
                        help="sensor profile TOML ('none': statistical only)")
    parser.add_argument("--worst", type=int, default=3, help="worst z per cloud to list")
    parser.add_argument("--scans", type=int, default=0, help="full simulated scans to score too")
    parser.add_argument("--scan-views", type=int, default=12)
    args = parser.parse_args()
    systematic = None if args.sensor == "none" else read_sensor_profile(args.sensor)
    angles = np.arange(args.views) * 360.0 / args.views
    print(f"sensor profile: {systematic.source if systematic else 'none (statistical only)'}")
    print(f"{'cloud':<22} {'n':>4} | {'total: rms  max|z| >5':>22} | {'statistical: rms max|z| >5':>27}")
    near = Counter()
    axes: list[dict] = []          # each scan's turntable calibration against the true axis
    failed: list[str] = []         # scans whose command failed (their error printed)
    pooled = {"labelled clouds": {p: [] for p in PARTS_OF_STD}, "scans": {p: [] for p in PARTS_OF_STD}}

    def show(label: str, zs: dict, kind: str) -> None:
        for p in PARTS_OF_STD:
            pooled[kind][p] += [z for _, z in zs[p]]
        print(f"{label:<22} {len(zs['total']):>4} | {_summary([z for _, z in zs['total']]):>22} | "
              f"{_summary([z for _, z in zs['statistical']]):>27}")
        worst = sorted(zs["total"], key=lambda nz: -abs(nz[1]))[:args.worst]
        print(f"{'':<22} worst: " + ", ".join(f"{n} {z:+.1f}" for n, z in worst))

    for name in args.parts:
        for seed in range(args.seeds):
            cloud = labelled_cloud(name, angles_deg=angles + 7.0 * seed, seed=seed)
            truth = {s["id"]: truth_primitive(s) for s in cloud.part.surfaces}
            model = fit_labelled(cloud, systematic)
            show(f"{name} seed {seed}", z_scores(model, {sid: truth[sid] for sid in model.surface_ids},
                                                 cloud.part.relations), "labelled clouds")
    if args.scans:
        with tempfile.TemporaryDirectory() as tmp:
            for directory, error in run_scans(args.scans, args.parts, args.scan_views, Path(tmp)):
                if error:
                    failed.append(directory.name)
                    print(f"{directory.name:<22} failed: {error}")
                    continue
                model, truth, relations, score = session_model(directory)
                show(directory.name, z_scores(model, truth, relations), "scans")
                manifest = json.loads((directory / "manifest.json").read_text())
                axis = calibration_errors(manifest["calibration"],
                                          json.loads((directory / "sim_truth.json").read_text()))
                axes.append(axis)
                print(f"{'':<22} turntable axis ({manifest.get('calibration_source', '?')}): "
                      f"{axis['direction_deg']:.3f}° off ({axis['direction_sigmas']:.1f} σ), its "
                      f"point {axis['position_mm']:.3f} mm off ({axis['position_sigmas']:.1f} σ)")
                for miss in near_miss_scores(model, score["part"], score["mapping"]):
                    print(f"{'':<22} {near_miss_line(miss)}")
                    near[("resolvable" if miss["resolvable"] else "unresolved")
                         + (", enforced" if miss["enforced"] else "")] += 1
    if failed:
        print(f"scans that failed (not scored): {len(failed)} of {args.scans}: {', '.join(failed)}")
    if axes:
        for what, key in (("direction", "direction_sigmas"), ("point", "position_sigmas")):
            ratio = np.array([a[key] for a in axes])
            print(f"turntable axis {what} over {len(axes)} scans: error / its std RMS "
                  f"{np.sqrt(np.nanmean(ratio ** 2)):.2f} (√2 = 1.41 if the std is right: a 2-D "
                  f"error), max {np.nanmax(ratio):.1f}")
    if near:
        print("near-misses in the scans: " + ", ".join(f"{n} {k}" for k, n in sorted(near.items())))
    everything = {p: pooled["labelled clouds"][p] + pooled["scans"][p] for p in PARTS_OF_STD}
    for label, zs in (*pooled.items(), ("all", everything)):
        if zs["total"]:
            print(f"{label:<22} {len(zs['total']):>4} | {_summary(zs['total']):>22} | "
                  f"{_summary(zs['statistical']):>27}")

if __name__ == "__main__":
    main()
