"""Measuring a scan on the simulator against its ground truth (sim_truth.json): view poses after
the one rigid alignment the frame choice leaves free, and the merged cloud's distance to the true
mesh. Reads only JSON and arrays (never the pipeline's code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from fitting import PRIMITIVES, make_constraint
from fitting.primitives import from_fields

from .labelled_clouds import truth_labels
from .parts import Part, load_part
from .truth import relation_value, transform_surface, truth_primitive
from .world import rz

__all__ = ["pose_errors", "cloud_to_mesh", "match_segments", "relation_residual", "relation_scores",
           "relation_rows", "near_miss_scores", "calibration_errors", "score_session",
           "worst_dimension_errors", "RESOLVED_SIGMAS"]

RESOLVED_SIGMAS = 5.0     # a near-miss this many total σ away is one the station resolves


def _true_pose(truth: dict, angle_deg: float) -> np.ndarray:
    return rz(-angle_deg) @ np.asarray(truth["camera_to_part_at_zero"], float)


def pose_errors(registration: dict, truth: dict) -> dict:
    """Per-view rotation (deg) and translation (mm, at the part's centre) errors of the estimated
    camera → part poses, after the best common rigid transform (the part frame's x axis and the
    zero angle are conventions; only the views' poses relative to each other are measured)."""
    true_angle = {v["view"]: v["table_angle_deg"] for v in truth["views"]}
    est, ref = [], []
    for v in registration["views"]:
        if v["view"] in true_angle:
            est.append(np.asarray(v["camera_to_part"], float))
            ref.append(_true_pose(truth, true_angle[v["view"]]))
    # G maps the estimated part frame onto the true one: G·est_i ≈ ref_i
    rel = [r @ np.linalg.inv(e) for e, r in zip(est, ref)]
    g = np.eye(4)
    g[:3, :3] = Rotation.from_matrix(np.stack([m[:3, :3] for m in rel])).mean().as_matrix()
    g[:3, 3] = np.mean([m[:3, 3] for m in rel], axis=0)
    rot, trans = [], []
    centre = np.zeros(3) + [0, 0, 15.0]            # a point in the middle of the part
    for e, r in zip(est, ref):
        err = np.linalg.inv(r) @ g @ e             # camera frame error
        rot.append(np.degrees(np.linalg.norm(Rotation.from_matrix(err[:3, :3]).as_rotvec())))
        cam_centre = np.linalg.inv(r) @ np.r_[centre, 1.0]
        trans.append(float(np.linalg.norm(err[:3, :3] @ cam_centre[:3] + err[:3, 3] - cam_centre[:3])))
    return {"rotation_deg": np.array(rot), "translation_mm": np.array(trans), "alignment": g}


def calibration_errors(calibration: dict, truth: dict) -> dict:
    """A turntable calibration (``axis_direction_camera``, ``axis_point_camera``, camera frame,
    mm; with ``axis_std_deg`` and ``point_std_mm`` if it reports them) against the sim's true
    axis: the direction's error (deg), the distance of its point off the true axis (mm) and
    that offset in the camera frame, and both errors over the calibration's own std (both are
    2-D errors, of RMS √2 σ when the std is right; NaN without a std)."""
    table_to_camera = np.linalg.inv(np.asarray(truth["camera_to_part_at_zero"], float))
    true_axis, true_point = table_to_camera[:3, 2], table_to_camera[:3, 3]
    axis = np.asarray(calibration["axis_direction_camera"], float)
    d = np.asarray(calibration["axis_point_camera"], float) - true_point
    offset = d - (d @ true_axis) * true_axis
    # signed: a calibration points its axis up the table, as the truth's is
    direction_deg = float(np.degrees(np.arccos(np.clip(float(axis @ true_axis), -1.0, 1.0))))
    position_mm = float(np.linalg.norm(offset))

    def sigmas(error: float, key: str) -> float:
        std = float(calibration.get(key) or 0.0)
        return error / std if std > 0 else float("nan")

    return {"direction_deg": direction_deg, "position_mm": position_mm, "offset_camera_mm": offset,
            "direction_sigmas": sigmas(direction_deg, "axis_std_deg"),
            "position_sigmas": sigmas(position_mm, "point_std_mm")}


def cloud_to_mesh(points_part: np.ndarray, part: Part, part_to_platter: np.ndarray,
                  platter_radius_mm: float = 90.0) -> np.ndarray:
    """Unsigned distance (mm) of part-frame points to the true part mesh, for points above the
    platter (z > 1 mm) — the platter is not part of the mesh."""
    verts = part.vertices @ part_to_platter[:3, :3].T + part_to_platter[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                        o3d.core.Tensor(part.triangles.astype(np.uint32)))
    above = points_part[points_part[:, 2] > 1.0]
    return scene.compute_distance(o3d.core.Tensor(above.astype(np.float32))).numpy()


def match_segments(predicted: np.ndarray, predicted_kinds: list[str], truth: np.ndarray,
                   part: Part, min_points: int = 500) -> dict:
    """Segmentation against truth labels (both one integer per point, −1 unassigned).

    A truth surface with at least ``min_points`` points is *found* by the patch holding most of
    its points when that patch also draws most of its own points from it; *typed right* if the
    patch's type is the designed one. Patches found for no surface are *spurious*. Returns counts,
    the lists behind them, the mapping truth id → patch index, and ``small``: the same for the
    truth surfaces below ``min_points`` (matched alike, not scored)."""
    ids = [s["id"] for s in part.surfaces]
    found, missed, wrong_type, mapping, small = [], [], [], {}, {}
    used = set()
    for k, sid in enumerate(ids):
        members = truth == k
        scored = members.sum() >= min_points
        pred = predicted[members]
        pred = pred[pred >= 0]
        if len(pred) == 0:
            if scored:
                missed.append(sid)
            continue
        values, counts = np.unique(pred, return_counts=True)
        best = int(values[np.argmax(counts)])
        overlap = counts.max()
        purity = overlap / max(int((predicted == best).sum()), 1)
        if overlap < 0.5 * members.sum() or purity < 0.5 or best in used:
            if scored:
                missed.append(sid)
            continue
        used.add(best)
        if not scored:
            small[sid] = best
            continue
        mapping[sid] = best
        found.append(sid)
        if predicted_kinds[best] != part.surfaces[k]["type"]:
            wrong_type.append(f"{sid}: {predicted_kinds[best]} for {part.surfaces[k]['type']}")
    spurious = [int(p) for p in range(len(predicted_kinds)) if p not in used
                and not _belongs_to_small_truth(predicted == p, truth, ids, min_points)]
    return {"found": found, "missed": missed, "wrong_type": wrong_type, "spurious": spurious,
            "mapping": mapping, "small": small}


def _belongs_to_small_truth(patch: np.ndarray, truth: np.ndarray, ids, min_points) -> bool:
    """A patch on a real designed surface below the size bar is not spurious (just unscored)."""
    labels = truth[patch]
    labels = labels[labels >= 0]
    if len(labels) < 0.5 * patch.sum():
        return False
    values, counts = np.unique(labels, return_counts=True)
    top = int(values[np.argmax(counts)])
    return int((truth == top).sum()) < min_points


def relation_rows(rtype: str, surfaces, value, primitives: dict) -> tuple[np.ndarray, list[str]]:
    """A relation's residual rows on the given primitives (id → fitting primitive), in natural
    units (mm, or sines/cosines), and each row's unit (``"angle"`` or a length)."""
    kinds = {sid: p.kind for sid, p in primitives.items()}
    c = make_constraint(rtype, surfaces, kinds, value)
    thetas = [primitives[sid].to_vector() for sid in c.surfaces]
    c.prepare([PRIMITIVES[kinds[sid]] for sid in c.surfaces], thetas)
    rows, _, units = c.evaluate(thetas)
    return np.asarray(rows, float), list(units)


def relation_residual(rtype: str, surfaces, value, primitives: dict) -> float:
    """Largest residual row of a relation on the given primitives (id → fitting primitive)."""
    return float(np.abs(relation_rows(rtype, surfaces, value, primitives)[0]).max())


def relation_scores(model_surfaces: dict, model_relations: list[dict], part: Part,
                    mapping: dict[str, str], tolerance: float = 1e-6,
                    small: dict[str, str] | None = None) -> dict:
    """Recall and precision of a model's relations against a part's designed ones.

    ``mapping``: truth surface id → model surface id (from :func:`match_segments`). A designed
    relation between found surfaces is *recalled* when it holds (to ``tolerance``) in the fitted
    model, whether enforced directly or implied by others; ``dimensions`` gives, for each designed
    relation with a value, the model's largest deviation from it (mm, or degrees). A discovered
    relation is *correct*
    when it holds on the true surfaces (it need not be on the designer's list: parallel faces of a
    box that the list does not name are still parallel); ``small`` (truth id → model id of the
    surfaces too small to score) lets relations on those be judged too."""
    truth = {s["id"]: truth_primitive(s) for s in part.surfaces}
    back = {m: t for t, m in {**(small or {}), **mapping}.items()}
    recalled, missed, dimensions = [], [], []
    for r in part.relations:
        if not all(sid in mapping for sid in r["surfaces"]):
            continue
        value = relation_value(r)
        ids = [mapping[sid] for sid in r["surfaces"]]
        text = f"{r['type']}({', '.join(r['surfaces'])})"
        try:
            error = relation_residual(r["type"], ids, value, model_surfaces)
        except ValueError:
            error = np.inf
        (recalled if error < tolerance else missed).append(text)
        if value is not None:       # a designed dimension: how far the model is from it
            angle = "value_deg" in r
            dimensions.append({"relation": text, "unit": "deg" if angle else "mm",
                               "error": float(np.degrees(np.arcsin(min(error, 1.0))) if angle else error)})
    correct, wrong = [], []
    for r in model_relations:
        if r.get("source") != "discovered":
            continue
        value = relation_value(r)
        text = f"{r['type']}({', '.join(r['surfaces'])})"
        if not all(sid in back for sid in r["surfaces"]):
            wrong.append(text + " [surface not on the part]")
            continue
        try:
            ok = relation_residual(r["type"], [back[sid] for sid in r["surfaces"]], value, truth) < tolerance
        except ValueError:       # the model typed a surface otherwise than the design
            wrong.append(text + " [a surface of another type in the design]")
            continue
        if not ok and r.get("resolved") is False:   # enforced, and recorded as not resolved
            text += " [recorded unresolved]"
        (correct if ok else wrong).append(text)
    return {"recalled": recalled, "missed": missed, "correct": correct, "wrong": wrong,
            "dimensions": dimensions}


def near_miss_scores(model, part: Part, mapping: dict[str, str],
                     tolerance: float = 1e-6) -> list[dict]:
    """Each of the part's near-misses between found surfaces (``mapping``: truth id → model id):
    how far the truth is from it (``miss_deg``, ``miss_mm``), the total σ of the relation's
    residual (largest over its rows, per unit) with the same surfaces fitted with no relation
    (:meth:`fitting.Model.unconstrained`: what the data alone resolve), whether that resolves
    it (a miss of at least RESOLVED_SIGMAS σ in one unit) and whether the fitted ``model``
    (:class:`fitting.Model`) makes it hold — enforced or implied — to ``tolerance``."""
    truth = {s["id"]: truth_primitive(s) for s in part.surfaces}
    free = model.unconstrained()
    fitted = {sid: model.surface(sid) for sid in model.surface_ids}
    out = []
    for r in part.near_misses:
        if not all(sid in mapping for sid in r["surfaces"]):
            continue
        value = relation_value(r)
        ids = [mapping[sid] for sid in r["surfaces"]]
        rows, units = relation_rows(r["type"], r["surfaces"], value, truth)
        angle = np.array([u == "angle" for u in units])
        _, _, stat, sys = free.constraint_test(make_constraint(r["type"], ids, {
            sid: free.kind(sid) for sid in ids}, value))
        cov = stat + sys
        entry = {"relation": f"{r['type']}({', '.join(r['surfaces'])})",
                 "enforced": relation_residual(r["type"], ids, value, fitted) < tolerance}
        resolved = False
        for unit, mask, scale in (("deg", angle, np.degrees(1.0)), ("mm", ~angle, 1.0)):
            if not mask.any():
                continue
            miss = float(np.abs(rows[mask]).max()) * scale
            sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov[np.ix_(mask, mask)]).max(), 0.0))) * scale
            entry[f"miss_{unit}"], entry[f"sigma_{unit}"] = miss, sigma
            resolved |= miss >= RESOLVED_SIGMAS * sigma
        entry["resolvable"] = bool(resolved)
        out.append(entry)
    return out


def near_miss_line(miss: dict) -> str:
    """One line of a :func:`near_miss_scores` entry: the miss, its σ, the verdict."""
    verdict = ("resolvable" if miss["resolvable"] else "unresolved") + \
        (", ENFORCED" if miss["enforced"] else ", not enforced")
    sizes = ", ".join(f"miss {miss[f'miss_{u}']:.3g} {u} (σ {miss[f'sigma_{u}']:.2g})"
                      for u in ("deg", "mm") if f"miss_{u}" in miss)
    return f"near-miss {miss['relation']}: {sizes}: {verdict}"


def score_session(directory) -> dict:
    """A finished sim scan session against its truth: surfaces found and typed (merged.ply's
    labels against truth labels), relations recalled / correct, and every designed dimension
    between found surfaces with its error and the model's own standard deviation for it; the
    part and the transform of the session's part frame into its mesh frame."""
    directory = Path(directory)
    truth = json.loads((directory / "sim_truth.json").read_text())
    registration = json.loads((directory / "registration.json").read_text())
    model = json.loads((directory / "model.json").read_text())
    cloud = o3d.t.io.read_point_cloud(str(directory / "merged.ply"))
    points = cloud.point.positions.numpy().astype(float)
    labels = cloud.point.label.numpy().ravel().astype(int)
    to_mesh = np.linalg.inv(np.asarray(truth["part_to_platter"])) @ pose_errors(registration, truth)["alignment"]
    mesh_points = points @ to_mesh[:3, :3].T + to_mesh[:3, 3]
    part = load_part(truth["part"])
    true_labels = truth_labels(mesh_points, part)
    kinds = [s["type"] for s in model["surfaces"]]
    match = match_segments(labels, kinds, true_labels, part)
    # relations are scored on every surface matched, however small (not just the 500-point ones)
    small = match_segments(labels, kinds, true_labels, part, min_points=30)
    mapping = {t: f"S{k}" for t, k in small["mapping"].items()}
    # the model in the mesh frame, to compare with the truth
    surfaces = {s["id"]: from_fields(transform_surface(s, to_mesh)) for s in model["surfaces"]}
    scores = relation_scores(surfaces, model["constraints"], part, mapping)
    return {"match": match, "mapping": mapping, "relations": scores, "model": model,
            "true_labels": true_labels, "part": part, "part_to_mesh": to_mesh}


def worst_dimension_errors(dimensions: list[dict]) -> tuple[float, float]:
    """The largest designed-dimension errors of :func:`relation_scores`: (mm, degrees)."""
    return (max((d["error"] for d in dimensions if d["unit"] == "mm"), default=0.0),
            max((d["error"] for d in dimensions if d["unit"] == "deg"), default=0.0))
