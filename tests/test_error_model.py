"""The error model: the systematic part carried through the constrained solution matches what the
errors it stands for do to the fit (Monte Carlo), discovery decides on the total error model
(a near-miss the data resolve is refused; one they cannot is enforced and said to be
unresolved), and ``fit`` takes a sensor profile or says its error bars are statistical only."""

import json

import numpy as np
import pytest

from acquisition.cli import main
from fitting import Model, Systematic
from fitting.discovery import discover
from hardware_sim.surface_samples import sample_cylinder, sample_plane

DRAWS = 120
# the relative standard error of a standard deviation estimated from DRAWS draws is 1/√(2·DRAWS);
# four of them is the bar for "the predicted std is the empirical one"
STD_BAR = 4.0 / np.sqrt(2 * DRAWS)


def _rotation(omega: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix()


def _block(rng):
    """Top and bottom of a 20 mm plate (parallel) and a bore of radius 6 through it; exact
    points (the statistical part is nil), part frame."""
    top = sample_plane(rng, [0, 0, 1], 20.0, 1500, size=(60, 40), sigma=0.0)[0]
    bottom = sample_plane(rng, [0, 0, -1], 0.0, 1500, size=(60, 40), sigma=0.0)[0]
    bore = sample_cylinder(rng, [10, 0, 0], [0, 0, 1], 6.0, 1500, length=20, sigma=0.0,
                           inward=True)[0]
    return {"top": ("plane", top), "bottom": ("plane", bottom), "bore": ("cylinder", bore)}


def _fit(surfaces, systematic=None, views=None):
    model = Model(systematic=systematic)
    for sid, (kind, points) in surfaces.items():
        model.add_surface(sid, kind, points, views=None if views is None else views[sid])
    model.add_constraint("parallel", ["top", "bottom"])
    return model


QUANTITIES = {
    "thickness": lambda s: s["top"].d + s["bottom"].d,
    "top tilt": lambda s: s["top"].normal[0],
    "bore radius": lambda s: s["bore"].radius,
    "bore x": lambda s: s["bore"].axis_point[0] - s["bore"].axis_direction[0] * s["bore"].axis_point[2],
    "bore tilt": lambda s: s["bore"].axis_direction[1],
}


def _empirical(perturb, rng, quantities=None) -> dict[str, float]:
    quantities = quantities or QUANTITIES
    values = {name: [] for name in quantities}
    for _ in range(DRAWS):
        model = _fit(perturb(rng))
        surfaces = {sid: model.surface(sid) for sid in model.surface_ids}
        for name, q in quantities.items():
            values[name].append(q(surfaces))
    return {name: float(np.std(v, ddof=1)) for name, v in values.items()}


def test_per_surface_systematic_is_what_moving_each_surface_does():
    """Each surface moved by its own rigid motion (and a curved one along its normals by an
    offset and a slope), drawn at the profile's stds, DRAWS times: the spread of the refitted
    thickness, tilts, bore radius and position is the model's systematic std."""
    rng = np.random.default_rng(3)
    surfaces = _block(rng)
    profile = Systematic(surface_mm=0.05, surface_deg=0.2)
    nominal = _fit(surfaces, profile)
    slope = np.radians(profile.surface_deg)

    def perturb(rng):
        out = {}
        for sid, (kind, points) in surfaces.items():
            centre = points.mean(axis=0)
            moved = (points - centre) @ _rotation(rng.normal(0, slope, 3)).T + centre \
                + rng.normal(0, profile.surface_mm, 3)
            if kind == "cylinder":
                bore = nominal.surface(sid)
                normals = bore.__class__.normals(bore.to_vector(), moved)
                shift = rng.normal(0, profile.surface_mm) + (moved - centre) @ rng.normal(0, slope, 3)
                moved = moved + shift[:, None] * normals
            out[sid] = (kind, moved)
        return out

    empirical = _empirical(perturb, rng)
    for name, q in QUANTITIES.items():
        predicted = nominal.quantity_std(q, part="systematic")
        assert nominal.quantity_std(q, part="statistical") < 1e-3 * predicted
        assert abs(empirical[name] / predicted - 1.0) < STD_BAR, (name, empirical[name], predicted)


def test_per_view_angle_errors_are_what_turning_each_view_does():
    """The plate's points split between four views by azimuth, each view turned about the
    table's axis (z) by its own angle error: the spread of the refitted bore position and of
    the thickness (a rotation about z does not change it: zero) is the model's systematic std."""
    rng = np.random.default_rng(4)
    surfaces = _block(rng)
    views = {sid: (np.floor((np.arctan2(p[:, 1], p[:, 0] - 5.0) + np.pi) / (np.pi / 2)) % 4).astype(int)
             for sid, (_, p) in surfaces.items()}
    stds = {0: 0.3, 1: 0.1, 2: 0.5, 3: 0.2}
    nominal = _fit(surfaces, Systematic(view_std_deg=stds, view_angle_deg={v: 90.0 * v for v in stds}),
                   views)

    def perturb(rng):
        turns = {v: _rotation([0, 0, np.radians(rng.normal(0, s))]) for v, s in stds.items()}
        out = {}
        for sid, (kind, points) in surfaces.items():
            moved = points.copy()
            for v, turn in turns.items():
                mask = views[sid] == v
                moved[mask] = points[mask] @ turn.T
            out[sid] = (kind, moved)
        return out

    empirical = _empirical(perturb, rng)
    assert nominal.quantity_std(QUANTITIES["thickness"], part="systematic") < 1e-6
    predicted = nominal.quantity_std(QUANTITIES["bore x"], part="systematic")
    assert predicted > 1e-3
    assert abs(empirical["bore x"] / predicted - 1.0) < STD_BAR, (empirical["bore x"], predicted)


def test_a_lateral_scale_error_is_what_rescaling_x_and_y_does():
    """The plate and bore seen by a camera 600 mm away, off its axis and turned (camera frame),
    its x and y rescaled about the optical axis by 1 + e, e drawn at the profile's lateral_scale
    std, DRAWS times: the spread of the refitted thickness, tilts, bore radius and position is the
    model's systematic std (a focal length known to 2 % deprojects the cloud so)."""
    rng = np.random.default_rng(5)
    turn, shift = _rotation([0.5, -0.3, 0.2]), np.array([120.0, -80.0, 600.0])
    surfaces = {sid: (kind, points @ turn.T + shift)
                for sid, (kind, points) in _block(rng).items()}

    def bore_line(s):          # the bore's axis point and direction in the block's frame
        return turn.T @ (s["bore"].axis_point - shift), turn.T @ s["bore"].axis_direction

    quantities = {   # the block's dimensions, in its own frame
        "thickness": QUANTITIES["thickness"],
        "top tilt": lambda s: (turn.T @ s["top"].normal)[0],
        "bore radius": QUANTITIES["bore radius"],
        "bore x": lambda s: (lambda p, d: p[0] - d[0] * p[2] / d[2])(*bore_line(s)),
        "bore tilt": lambda s: bore_line(s)[1][1],
    }
    profile = Systematic(lateral_scale=0.02)
    nominal = _fit(surfaces, profile)

    def perturb(rng):
        scale = np.array([1.0, 1.0, 0.0]) * rng.normal(0.0, profile.lateral_scale) + 1.0
        return {sid: (kind, points * scale) for sid, (kind, points) in surfaces.items()}

    empirical = _empirical(perturb, rng, quantities)
    for name, q in quantities.items():
        predicted = nominal.quantity_std(q, part="systematic")
        assert predicted > 1e-4, name
        assert abs(empirical[name] / predicted - 1.0) < STD_BAR, (name, empirical[name], predicted)


def _plate(rng, tilt_deg: float):
    """A plate (top S0, bottom S1) and a side face ``tilt_deg`` off square to it (S2)."""
    t = np.radians(tilt_deg)
    points = {"S0": sample_plane(rng, [0, 0, 1], 20.0, 3000, size=(60, 60), sigma=0.05)[0],
              "S1": sample_plane(rng, [0, 0, -1], 0.0, 3000, size=(60, 60), sigma=0.05)[0],
              "S2": sample_plane(rng, [np.cos(t), 0, np.sin(t)], 30.0, 2000, centre=[30, 0, 10],
                                 size=(20, 60), sigma=0.05)[0]}
    return points


def _orthogonal(model):
    return [r for r in model.records if r.constraint.type == "orthogonal"
            and "S2" in r.constraint.surfaces]


@pytest.mark.parametrize("surface_deg, enforced", [(0.05, False), (1.0, True)])
def test_a_near_miss_is_refused_where_resolved_and_said_unresolved_where_not(surface_deg, enforced):
    """A face 1° off square: with a sensor good to 0.05° per surface the miss is many σ and it
    stays a 1° draft; with one good to 1° only, the data cannot tell square from the draft, so
    the square the designer most probably meant is enforced, and the record says unresolved."""
    model = Model(systematic=Systematic(surface_mm=0.02, surface_deg=surface_deg))
    for sid, points in _plate(np.random.default_rng(5), 1.0).items():
        model.add_surface(sid, "plane", points)
    model.solve()
    decisions = discover(model)
    square = [d for d in decisions if d.type == "orthogonal" and "S2" in d.surfaces]
    assert square
    records = _orthogonal(model)
    if not enforced:
        assert not records and all(not d.accepted for d in square)
        assert any("χ²" in d.reason for d in square)
        return
    assert records and all(not r.test["resolved"] for r in records)
    entry = next(c for c in model.to_dict()["constraints"] if c["type"] == "orthogonal"
                 and "S2" in c["surfaces"])
    assert entry["resolved"] is False and "consistent with both" in entry["test"]["unresolved"]
    assert entry["test"]["std_angle_deg"]["systematic"] > entry["test"]["std_angle_deg"]["statistical"]


def test_total_std_is_statistical_and_systematic_together():
    rng = np.random.default_rng(6)
    model = _fit(_block(rng), Systematic(surface_mm=0.05, surface_deg=0.2))
    out = model.to_dict()
    for s in out["surfaces"]:
        total, stat, sys = (np.asarray(s[k]["location_mm"]) for k in ("std", "std_statistical",
                                                                       "std_systematic"))
        # (to rounding: the parts are summed as covariances, each std taken apart)
        assert total >= max(stat, sys) * (1 - 1e-12)
        assert total ** 2 <= stat ** 2 + sys ** 2 + 1e-12
    assert out["error_model"]["statistical_only"] is False
    assert out["error_model"]["systematic"]["surface_mm"] == 0.05


def test_fit_takes_a_sensor_profile_or_says_statistical_only(tmp_path, capsys):
    from hardware_sim.demo_cloud import DEMO_DIR

    cloud = DEMO_DIR / "bored_block.ply"
    bare, with_sensor = tmp_path / "bare.json", tmp_path / "sensor.json"
    assert main(["fit", str(cloud), "--no-discover", "--out", str(bare)]) == 0
    assert "statistical only" in capsys.readouterr().out
    profile = tmp_path / "sensor.toml"
    profile.write_text('[sensor]\nname = "bench"\n[systematic]\nsurface_mm = 0.05\nsurface_deg = 0.3\n')
    assert main(["fit", str(cloud), "--no-discover", "--sensor", str(profile),
                 "--systematic-deg", "0.1", "--out", str(with_sensor)]) == 0
    assert "statistical only" not in capsys.readouterr().out
    a, b = (json.loads(p.read_text()) for p in (bare, with_sensor))
    assert a["error_model"]["statistical_only"] and not b["error_model"]["statistical_only"]
    assert b["error_model"]["systematic"]["surface_deg"] == 0.1      # the command line wins
    assert b["error_model"]["systematic"]["surface_mm"] == 0.05
    for s, t in zip(a["surfaces"], b["surfaces"]):
        assert t["std"]["location_mm"] > s["std"]["location_mm"]
        assert t["std_statistical"]["location_mm"] == pytest.approx(s["std"]["location_mm"])


@pytest.mark.parametrize("section", ["calibration", "systematic"])
def test_a_station_refuses_a_profile_that_would_rescale_its_clouds(tmp_path, section):
    """A scan deprojects with the camera's own calibration and models in the part's frame: a
    profile's lateral_scale (a correction, or its std, meant for ``fit`` of a cloud in its
    camera's frame) would be wrong there, so the station says so."""
    from acquisition.config import load_config, write_config_variant
    from acquisition.errors import ConfigError
    from acquisition.station import camera_view_shift_mm

    profile = tmp_path / "sensor.toml"
    profile.write_text('[sensor]\nname = "x"\n[systematic]\nsurface_mm = 0.05\n'
                       + ('lateral_scale = 0.01\n' if section == "systematic" else
                          '[calibration]\nlateral_scale = 0.9\n'))
    config = load_config(write_config_variant(tmp_path / "station.toml",
                                              {"sensor_profile": f'"{profile.as_posix()}"'}))
    with pytest.raises(ConfigError, match="lateral_scale are for clouds fitted with"):
        camera_view_shift_mm(config)


def test_a_merged_point_carries_its_share_of_the_views_sensor_error():
    """Points that each average four views carry half of one view's sensor error (1/√4): the
    sensor's systematic std of a surface made of them is half that of single-view points."""
    rng = np.random.default_rng(7)
    _, points = _block(rng)["top"]
    views = np.arange(len(points)) % 3
    stds = []
    for weights in (None, np.full(len(points), 0.5)):
        model = Model(systematic=Systematic(surface_mm=0.05, surface_deg=0.2))
        model.add_surface("top", "plane", points, views=views, view_weights=weights)
        stds.append(model.quantity_std(lambda s: s["top"].d, part="systematic"))
    assert stds[1] == pytest.approx(0.5 * stds[0], rel=1e-9)


def test_a_near_cylindrical_cones_half_angle_std_is_its_spread():
    """A cone of half-angle 0.3° has its apex 2 m from its points: its information spans
    sixteen decades, and the half-angle's predicted standard deviation must still be the spread
    of fitted half-angles over noise draws (it came out 300 times too small). The fits are
    the default ones: Levenberg-Marquardt crawls along such a cone's valley of half-angle
    against apex distance, and a fit that runs out of iterations goes on from the valley's
    floor (without, the spread was 1.6 times the std)."""
    from hardware_sim.surface_samples import sample_cone

    rng = np.random.default_rng(7)
    alpha = np.radians(0.3)

    def fit():
        points = sample_cone(rng, [0, 0, -1900], [0, 0, 1], alpha, 1000, heights=(1900, 1920),
                             arc=(0, 1.5 * np.pi), sigma=0.05)[0]
        model = Model()
        model.add_surface("cone", "cone", points)
        return model

    predicted = fit().quantity_std(lambda s: s["cone"].half_angle, part="statistical")
    drawn = [fit().surface("cone").half_angle for _ in range(DRAWS)]
    assert abs(np.std(drawn, ddof=1) / predicted - 1) < STD_BAR
    assert abs(np.mean(drawn) - alpha) < 4 * predicted / np.sqrt(DRAWS)


@pytest.mark.parametrize("half_angle_deg,surface_deg,kind", [
    (0.6, 0.0, "cone"),           # a taper the points resolve, with no sensor error
    (0.6, 1.0, "cylinder"),       # the same within what the sensor's distortion can taper
    (45.0, 1.0, "cone")])         # a countersink stands whatever the sensor
def test_a_cone_is_a_cylinder_where_its_half_angle_is_within_its_total_std_of_zero(
        half_angle_deg, surface_deg, kind):
    """The type is decided as a relation is: the cylinder (the cone at half-angle 0) unless the
    data, with the error model's statistical and systematic parts, reject it."""
    from fitting.reconstruction import reconstruct
    from hardware_sim.surface_samples import sample_cone

    alpha = np.radians(half_angle_deg)
    apex = 10.0 / np.tan(alpha)     # 10 mm radius at the top, 20 mm deep or down to 4 mm radius
    points, _, normals = sample_cone(np.random.default_rng(3), [0, 0, -apex], [0, 0, 1], alpha,
                                     3000, heights=(max(apex - 20, 0.4 * apex), apex),
                                     arc=(0, 1.5 * np.pi), sigma=0.02)
    systematic = Systematic(surface_mm=0.05, surface_deg=surface_deg) if surface_deg else None
    result = reconstruct(points, normals, labels=np.zeros(len(points), int),
                         discover_relations=False, systematic=systematic)
    assert result.model.kind("S0") == kind
