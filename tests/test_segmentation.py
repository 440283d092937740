"""Segmentation and type selection: surfaces found and typed against the truth, stable ids,
clutter left unassigned, and clear outcomes for empty, invalid, flat and noise-only clouds."""

import numpy as np
import pytest

from fitting import FitError, Model
from fitting.initial import estimate_normals, quick_fit
from fitting.segmentation import SegmentationSettings, _Graph, _Segmenter, segment
from fitting.noise_correlation import CELLS_ACROSS, patch_cell_mm
from fitting.type_selection import (MAX_RADIUS_RATIO, MIN_CONE_BAND, choose, fit_types, is_crease,
                                    one_explains_both, select_type)
from hardware_sim.evaluate import match_segments
from hardware_sim.labelled_clouds import labelled_cloud
from hardware_sim.surface_samples import sample_cone, sample_cylinder, sample_plane, sample_sphere

SIGMA = 0.1


def _scene(rng):
    """A floor plane, a quarter of a bore (r 5) well away from it, a sphere cap, 3 % outliers."""
    parts = [sample_plane(rng, [0, 0, 1], 0.0, 6000, centre=[0, 0, 0], size=(60, 60), sigma=SIGMA),
             sample_cylinder(rng, [40, 0, 5], [0, 0, 1], 5.0, 2500, length=25,
                             arc=(0.0, np.pi / 2), sigma=SIGMA, inward=True),
             sample_sphere(rng, [-10, 40, 10], 8.0, 2500, max_polar=1.2, sigma=SIGMA)]
    points = np.vstack([p[0] for p in parts])
    labels = np.concatenate([np.full(len(p[0]), k) for k, p in enumerate(parts)])
    outliers = rng.uniform([-30, -30, 1], [50, 50, 30], (int(0.03 * len(points)), 3))
    return np.vstack([points, outliers]), np.r_[labels, np.full(len(outliers), -1)]


class _Truth:
    surfaces = [{"id": "floor", "type": "plane"}, {"id": "bore", "type": "cylinder"},
                {"id": "cap", "type": "sphere"}]


def test_mixed_scene_is_found_typed_and_outliers_left_out():
    points, truth = _scene(np.random.default_rng(3))
    seg = segment(points)
    kinds = [p.kind for p in seg.patches]
    match = match_segments(seg.labels, kinds, truth, _Truth, min_points=500)
    assert match["found"] == ["floor", "bore", "cap"] and not match["wrong_type"]
    assert not match["spurious"]
    outliers = truth == -1
    # outliers that happen to lie within 3σ of a surface may join it; the rest stay unassigned
    assert (seg.labels[outliers] == -1).mean() > 0.9
    for sid, k in match["mapping"].items():
        members = seg.labels == k
        index = [s["id"] for s in _Truth.surfaces].index(sid)
        assert (truth[members] == index).mean() > 0.97          # purity
        assert (seg.labels[truth == index] == k).mean() > 0.95  # completeness (3σ band: 99.7 %)


def test_same_cloud_same_ids_and_types():
    points, _ = _scene(np.random.default_rng(4))
    a, b = segment(points), segment(points)
    assert [(p.id, p.kind, len(p.indices)) for p in a.patches] == \
        [(p.id, p.kind, len(p.indices)) for p in b.patches]
    np.testing.assert_array_equal(a.labels, b.labels)
    sizes = [len(p.indices) for p in a.patches]
    assert sizes == sorted(sizes, reverse=True)      # S0 is the largest


def test_plane_stays_a_plane_and_a_quarter_bore_stays_one_cylinder():
    rng = np.random.default_rng(5)
    plane = sample_plane(rng, [0.2, 0.1, 1.0], 3.0, 4000, size=(80, 50), sigma=SIGMA)[0]
    assert select_type(plane) == "plane"
    bore = sample_cylinder(rng, [0, 0, 0], [1, 0, 0], 4.0, 3000, length=30, arc=(0, np.pi / 2),
                           sigma=SIGMA, inward=True)[0]
    seg = segment(bore)
    assert [p.kind for p in seg.patches] == ["cylinder"]
    assert seg.patches[0].primitive.radius == pytest.approx(4.0, abs=0.05)


def test_type_selection_fits_the_type_the_points_are_to_convergence_within_its_iterations():
    """Type selection stops each candidate's solves at TYPE_ITERATIONS: the type the points
    are (a plane, a bore, a countersink's cone, a sphere cap) comes out as a fit run to 50
    iterations does; curved types fitted to a plane, stopped there, are already flatter than
    the criterion admits."""
    rng = np.random.default_rng(11)
    samples = {
        "plane": sample_plane(rng, [0.1, 0.2, 1.0], 2.0, 4000, size=(60, 40), sigma=SIGMA),
        "cylinder": sample_cylinder(rng, [0, 0, 0], [0, 1, 0], 6.0, 3000, length=20,
                                    arc=(0.3, 2.8), sigma=SIGMA, inward=True),
        "cone": sample_cone(rng, [0, 0, 0], [0, 0, 1], np.radians(45), 3000, heights=(4.0, 8.0),
                            sigma=SIGMA),
        "sphere": sample_sphere(rng, [0, 0, 0], 12.0, 3000, max_polar=1.0, sigma=SIGMA)}
    for kind, (points, _, normals) in samples.items():
        full = Model()
        full.add_surface("s", kind, points, normals)
        keep = full.inliers("s")
        capped = fit_types(points, normals, (kind,))[kind]
        np.testing.assert_array_equal(capped.kept, keep)
        np.testing.assert_allclose(capped.residuals, full.residuals("s")[keep], atol=1e-6)
        assert select_type(points, normals) == kind
    plane_points, _, plane_normals = samples["plane"]
    reach = MAX_RADIUS_RATIO * patch_cell_mm(plane_points) * CELLS_ACROSS
    fits = fit_types(plane_points, plane_normals)
    assert all(fits[k].curvature_radius > reach for k in ("sphere", "cylinder", "cone"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_bores_short_band_is_a_cylinder_and_a_bowl_a_sphere(seed):
    """The 2.5 mm of a bore (r 6) seen below a countersink: a sphere of its radius matches the
    band to its sagitta and a flat ring to its height; neither may take a cylinder's place. A
    bowl (r 75, a Kinect-class 2 mm of noise) is a sphere: it beats a cylinder by far."""
    rng = np.random.default_rng(seed)
    band, _, inward = sample_cylinder(rng, [0, 0, 0], [0, 0, 1], 6.0, 200, length=2.5,
                                      sigma=0.25, inward=True)
    assert select_type(band, inward) == "cylinder"
    assert select_type(band, inward, candidates=("sphere", "cylinder", "cone")) == "cylinder"
    bowl, _, outward = sample_sphere(rng, [0, 0, 80], 75.0, 3000, axis=(0, 0, -1),
                                     max_polar=1.2, sigma=2.0)
    assert select_type(bowl, -outward) == "sphere"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_cylinder_round_a_box_edge_is_a_crease_and_a_bore_or_a_can_is_not(seed):
    """Two faces of a box at 90° with a RealSense's 2 mm of noise: a cylinder fitted round their
    edge halves the plane's RMS, and two planes explain the points as well (a crease, refused
    in segmentation). A quarter bore and a can's side seen over 120° are curved: two planes
    leave their sagitta."""
    rng = np.random.default_rng(seed)
    top = sample_plane(rng, [0, 0, 1], 0.0, 800, centre=[-30, 0, 0], size=(60, 80), sigma=2.0)
    side = sample_plane(rng, [1, 0, 0], 0.0, 800, centre=[0, 0, -30], size=(60, 80), sigma=2.0)
    edge, normals = np.vstack([top[0], side[0]]), np.vstack([top[2], side[2]])
    fits = fit_types(edge, normals)
    assert choose(fits) == "cylinder" and fits["cylinder"].rms < 0.5 * fits["plane"].rms
    assert is_crease(fits["cylinder"], edge, normals)
    bore, _, inward = sample_cylinder(rng, [0, 0, 0], [0, 0, 1], 6.0, 1500, length=20,
                                      arc=(0, np.pi / 2), sigma=SIGMA, inward=True)
    can, _, outward = sample_cylinder(rng, [0, 0, 0], [0, 0, 1], 50.0, 1500, length=100,
                                      arc=(0, 2 * np.pi / 3), sigma=1.0)
    for points, normals in ((bore, inward), (can, outward)):
        fits = fit_types(points, normals)
        assert choose(fits) == "cylinder" and not is_crease(fits["cylinder"], points, normals)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_sphere_domed_over_a_box_corner_is_refused_and_a_bowl_a_ball_or_a_countersink_kept(seed):
    """Three faces of a box meeting at a corner, with a RealSense's 2 mm of noise: a sphere
    domed over them is the tightest type, and two planes do not explain them (the crease test
    of an edge passes it), three do (a corner, refused in segmentation). A bowl (r 75, 2 mm of
    noise) and a ball (r 8) seen over most of a hemisphere are spheres that no three faces
    explain, and a countersink seen over a quarter turn a cone."""
    rng = np.random.default_rng(seed)
    faces = [sample_plane(rng, normal, 0.0, 800, centre=centre, size=(60, 60), sigma=2.0)
             for normal, centre in (([0, 0, 1], [30, 30, 0]), ([1, 0, 0], [0, 30, -30]),
                                    ([0, 1, 0], [30, 0, -30]))]
    corner, normals = np.vstack([f[0] for f in faces]), np.vstack([f[2] for f in faces])
    fits = fit_types(corner, normals)
    assert choose(fits) == "sphere" and fits["sphere"].rms < 0.5 * fits["plane"].rms
    assert is_crease(fits["sphere"], corner, normals)
    assert not is_crease(fits["cylinder"], corner, normals)      # no edge: a corner
    bowl, _, outward = sample_sphere(rng, [0, 0, 80], 75.0, 3000, axis=(0, 0, -1),
                                     max_polar=0.8, sigma=2.0)
    ball, _, ball_out = sample_sphere(rng, [0, 0, 0], 8.0, 2000, max_polar=1.5, sigma=SIGMA)
    sink, _, sink_normals = sample_cone(rng, [0, 0, 0], [0, 0, 1], np.radians(45), 1500,
                                        heights=(6.0, 12.0), arc=(0, np.pi / 2), sigma=SIGMA)
    for points, normals, kind in ((bowl, -outward, "sphere"), (ball, ball_out, "sphere"),
                                  (sink, sink_normals, "cone")):
        fits = fit_types(points, normals)
        assert choose(fits) == kind and not is_crease(fits[kind], points, normals)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_cone_folded_into_a_box_corner_is_refused_and_a_countersink_kept(seed):
    """Three faces meeting at a box's corner: a cone with its tip in the corner fits them best
    of all types, its points reaching in to its apex; a countersink is a band about its axis
    (inner radius half the outer) and stays a cone."""
    rng = np.random.default_rng(seed)
    faces = [sample_plane(rng, n, 0.0, 600, centre=c, size=(60, 60), sigma=1.0)
             for n, c in (([1, 0, 0], [0, -30, -30]), ([0, 1, 0], [-30, 0, -30]),
                          ([0, 0, 1], [-30, -30, 0]))]
    corner, normals = np.vstack([f[0] for f in faces]), np.vstack([f[2] for f in faces])
    fits = fit_types(corner, normals)
    assert fits["cone"].rms == min(f.rms for f in fits.values())
    assert fits["cone"].band < MIN_CONE_BAND and choose(fits) != "cone"
    sink, _, sink_normals = sample_cone(rng, [0, 0, 0], [0, 0, 1], np.radians(45), 1500,
                                        heights=(4.0, 8.0), sigma=SIGMA)
    fits = fit_types(sink, sink_normals)
    assert fits["cone"].band == pytest.approx(0.5, abs=0.05) and choose(fits) == "cone"


def test_a_plane_sure_to_win_the_type_choice_is_one_the_full_choice_keeps():
    """Segmentation skips the four fits of a type choice for a plane within PLANE_GAIN /
    SURE_MARGIN of its noise: a face bent by a growing sagitta (a cylinder's strip) is skipped
    only while the full choice still says plane, and the full choice comes to a cylinder."""
    rng = np.random.default_rng(7)
    verdicts = []
    for sagitta in (0.0, 0.5, 1.0, 2.0, 4.0, 8.0):
        radius = 1e9 if sagitta == 0 else 40.0 ** 2 / (2 * sagitta)      # over ±40 mm
        half = np.arcsin(min(40.0 / radius, 1.0))
        points, _, normals = sample_cylinder(rng, [0, 0, -radius], [0, 1, 0], radius, 3000,
                                             length=60, arc=(np.pi / 2 - half, np.pi / 2 + half),
                                             sigma=0.5)
        seg = _Segmenter(_Graph(points, normals, 10), SegmentationSettings(), 0.5)
        plane = quick_fit("plane", points, normals)
        verdicts.append((seg.surely_flat(plane, np.arange(len(points))),
                         select_type(points, normals)))
    assert all(kind == "plane" for sure, kind in verdicts if sure)
    assert verdicts[0] == (True, "plane") and verdicts[-1] == (False, "cylinder")


def test_a_large_plane_does_not_swallow_a_small_face_its_fit_trims_away():
    """A table's 50 000 points and a box face of 300 standing on it: a plane fitted to both
    trims the face away and keeps 99.4 % of all the points, but few of the face's: two
    surfaces. Two halves of one plane are one."""
    rng = np.random.default_rng(3)
    table = sample_plane(rng, [0, 0, 1], 0.0, 50_000, centre=[0, 0, 0], size=(400, 400), sigma=1.0)[0]
    face = sample_plane(rng, [1, 0, 0], 100.0, 300, centre=[100, 0, 40], size=(80, 80), sigma=1.0)[0]

    def fit(points):
        return fit_types(points, None, ("plane",))["plane"]

    assert not one_explains_both(fit(np.vstack([table, face])), fit(table), fit(face))
    left, right = table[table[:, 0] < 0], table[table[:, 0] >= 0]
    assert one_explains_both(fit(np.vstack([left, right])), fit(left), fit(right))


def test_adjacency_of_two_faces_of_a_box_is_their_edge():
    rng = np.random.default_rng(6)
    top = np.column_stack([rng.uniform(-20, 20, (4000, 2)), rng.normal(20.0, SIGMA, 4000)])
    side = np.column_stack([rng.normal(20.0, SIGMA, 2000), rng.uniform(-20, 20, 2000),
                            rng.uniform(0, 20, 2000)])
    seg = segment(np.vstack([top, side]))
    assert len(seg.patches) == 2 and len(seg.adjacency) == 1
    edge = seg.adjacency[0].curve
    assert edge["type"] == "line"
    start, end = np.array(edge["start"]), np.array(edge["end"])
    np.testing.assert_allclose([start[0], start[2], end[0], end[2]], 20.0, atol=0.1)
    assert abs(start[1] - end[1]) > 30                   # along most of the 40 mm edge


def test_empty_nan_and_noise_only_clouds():
    with pytest.raises(FitError, match="the cloud is empty"):
        segment(np.zeros((0, 3)))
    with pytest.raises(FitError, match="NaN or infinite"):
        segment(np.full((100, 3), np.nan))
    noise = np.random.default_rng(7).uniform(-20, 20, (5000, 3))
    seg = segment(noise)
    assert seg.patches == [] and (seg.labels == -1).all()
    few = segment(np.random.default_rng(8).normal(size=(20, 3)))
    assert few.patches == [] and "fewer than min_points" in few.notes[0]
    points, _ = _scene(np.random.default_rng(9))
    points[::50] = np.nan
    seg = segment(points)
    assert len(seg.patches) == 3 and (seg.labels[::50] == -1).all() and "ignored" in seg.notes[0]


def test_sim_part_every_surface_of_500_points_found_and_typed():
    """The chamfered block through the sim's depth camera (noise, quantisation, holes, grazing
    losses) from eight table angles, with 2 % outliers."""
    cloud = labelled_cloud("chamfered_block", angles_deg=np.arange(8) * 45.0, outlier_fraction=0.02)
    seg = segment(cloud.points)
    match = match_segments(seg.labels, [p.kind for p in seg.patches], cloud.labels, cloud.part)
    assert len(match["found"]) == 6 and not match["missed"] and not match["wrong_type"]
    assert not match["spurious"]


def test_a_grown_cloud_warm_starts_from_the_earlier_surfaces_and_relations():
    """A scan that saw the floor and part of the bore, then more: the earlier surfaces keep their
    ids, the sphere seen since enters as a new one, and the relations found before are re-tested
    and carried (together) rather than rediscovered one solve at a time."""
    from fitting.reconstruction import reconstruct

    points, truth = _scene(np.random.default_rng(5))
    rng = np.random.default_rng(6)
    seen_before = (truth == 0) | ((truth == 1) & (rng.random(len(truth)) < 0.5))
    before = reconstruct(points[seen_before])
    assert sorted(p.kind for p in before.segmentation.patches) == ["cylinder", "plane"]
    warm = reconstruct(points, earlier=(points[seen_before], before))
    cold = reconstruct(points)
    carried = warm.segmentation.carried
    assert set(carried) == {p.id for p in before.segmentation.patches}
    for old, new in carried.items():     # the same surface: same type, its points a superset
        kind_before = before.segmentation.patch(old).kind
        assert warm.segmentation.patch(new).kind == kind_before
    match = match_segments(warm.labels, [p.kind for p in warm.segmentation.patches], truth, _Truth,
                           min_points=500)
    assert match["found"] == ["floor", "bore", "cap"] and not match["spurious"]
    earlier_relations = [r for r in before.model.records if r.constraint.source == "discovered"]
    assert earlier_relations and any(d.stage == "carried" and d.accepted for d in warm.decisions)
    # the warm model holds the relations a cold start on the whole cloud finds
    assert _true_relations(warm, truth) == _true_relations(cold, truth)
    assert all(r.residual < 1e-8 for r in warm.model.records)


def _true_relations(rec, truth) -> set:
    """The reconstruction's relations, on the true surfaces' names."""
    mapping = match_segments(rec.labels, [p.kind for p in rec.segmentation.patches], truth, _Truth,
                             min_points=500)["mapping"]
    name = {f"S{k}": t for t, k in mapping.items()}
    return {(r.constraint.type, frozenset(name[s] for s in r.constraint.surfaces), r.constraint.value)
            for r in rec.model.records}


@pytest.mark.parametrize("disc_mm", [None, 5.0])
def test_a_surface_grown_from_its_seeds_is_the_component_of_the_points_it_admits(disc_mm):
    """Growing spreads from the seeds and tests only the points next to the region (a region
    past ``BULK_FLOOD`` points is found from every point tested at once instead); either way it must reach exactly the
    points connected to the seeds through admitted points (two separate faces, 60 % of the
    points admitted, or only those within ``disc_mm`` of two seeds, a region small enough to
    spread to; seeds on both faces and one not admitted)."""
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(2)
    points = np.vstack([sample_plane(rng, [0, 0, 1], 0.0, 3000, centre=[0, 0, 0], size=(40, 40))[0],
                        sample_plane(rng, [0, 0, 1], 0.0, 3000, centre=[80, 0, 0], size=(40, 40))[0]])
    graph = _Graph(points, estimate_normals(points), 10)
    admitted = rng.random(len(points)) < 0.6
    seeds = np.r_[np.flatnonzero(admitted[:3000])[:2], 3000 + np.flatnonzero(admitted[3000:])[:1],
                  np.flatnonzero(~admitted)[:1]]
    if disc_mm is not None:
        near = [np.linalg.norm(points - points[s], axis=1) <= disc_mm for s in seeds[1:3]]
        admitted &= near[0] | near[1]
    grown = graph.flood(lambda idx: admitted[idx], seeds)
    # the truth: scipy's components of the graph on the admitted points, those holding a seed
    idx = np.flatnonzero(admitted)
    sub = graph.adj[idx][:, idx].tocoo()
    rows, cols = graph.local_edges(idx)                 # the same edges, without scipy's slicing
    assert sorted(zip(rows, cols)) == sorted(zip(sub.row, sub.col))
    _, comp = connected_components(sub, directed=False)
    held = np.unique(comp[np.isin(idx, seeds)])
    np.testing.assert_array_equal(grown, idx[np.isin(comp, held)])
    assert (grown < 3000).any() and (grown >= 3000).any() and admitted[grown].all()
    assert (len(grown) > _Graph.BULK_FLOOD) == (disc_mm is None)    # both ways of growing tested


def test_segmentation_stops_where_no_free_points_can_hold_a_surface(monkeypatch):
    """Once the surfaces are found, the 3 % outliers left are isolated points, no connected set
    of ``min_points``: the first round of seeds that finds nothing ends each detection pass (the
    fifth such round did before), and every surface is still found."""
    rounds = []
    next_patch = _Segmenter.next_patch

    def counted(self):
        result = next_patch(self)
        rounds.append(result if isinstance(result, str) or result is None else result[0])
        return result
    monkeypatch.setattr(_Segmenter, "next_patch", counted)
    points, _ = _scene(np.random.default_rng(3))
    seg = segment(points)
    assert sorted(p.kind for p in seg.patches) == ["cylinder", "plane", "sphere"]
    assert rounds.count("retry") == 2 and None not in rounds       # one per pass: detect, reclaim, detect


def test_the_graph_is_the_same_whether_its_query_also_serves_the_normals():
    """Without normals the graph's neighbour query is one of the normals' 16: its 10 nearest
    must be the graph a query of 10 gives, on a sensor-like grid of quantised depths too, where
    many neighbours tie in distance (and a twin of a point sits at distance 0)."""
    rng = np.random.default_rng(8)
    grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(50.0)), axis=-1).reshape(-1, 2)
    points = np.column_stack([grid, np.round(0.05 * grid[:, 0] + rng.normal(0, 0.3, len(grid)))])
    points = np.vstack([points, points[:5]])                     # twins
    own = _Graph(points, None, 10)
    given = _Graph(points, own.normals, 10)                      # the graph's query of 10 alone
    assert (own.adj != given.adj).nnz == 0
    np.testing.assert_array_equal(own.normals, estimate_normals(points, k=16))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_small_turned_part_is_segmented_at_its_noise_not_its_curvature(seed):
    """A 30 mm turned part seen from one side (a Ø30 rim, a 15° taper, a ball of radius 8 and a
    3 mm shoulder; σ 0.15 mm): no 400 of its points lie flat, so planes through them spread
    0.34 mm, its curvature. The surfaces found spread by the noise, and the cloud is segmented
    again at it: σ is the sensor's, and every surface is found with its type."""
    rng = np.random.default_rng(seed)
    sigma, half = 0.15, np.radians(15.0)
    reach = 12 / np.tan(half)                         # apex to the taper's foot (mm)
    rim = sample_cylinder(rng, [0, 0, 0], [0, 0, 1], 15.0, 2000, length=10, arc=(0, np.pi),
                          sigma=sigma)[0]
    taper = sample_cone(rng, [0, 0, 10 + reach], [0, 0, -1], half, 3000,
                        heights=(reach - 20, reach), arc=(0, np.pi), sigma=sigma)[0]
    ball = sample_sphere(rng, [0, 0, 34], 8.0, 1500, max_polar=2.0, sigma=sigma)[0]
    radius, phi = np.sqrt(rng.uniform(12 ** 2, 15 ** 2, 400)), rng.uniform(0, np.pi, 400)
    shoulder = np.column_stack([radius * np.cos(phi), radius * np.sin(phi),
                                10 + rng.normal(0, sigma, 400)])
    seg = segment(np.vstack([rim, taper, ball, shoulder]))
    assert seg.noise_mm == pytest.approx(sigma, rel=0.1)
    assert "segmented again" in seg.notes[0]
    assert sorted(p.kind for p in seg.patches) == ["cone", "cylinder", "plane", "sphere"]
