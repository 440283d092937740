"""Analytic Jacobians of the primitives and of their charts, against numeric ones."""

import warnings

import numpy as np
import pytest

from fitting import PRIMITIVES, Cone, Cylinder, Plane, Sphere
from fitting.primitives import from_fields, to_fields
from fitting.unit_vectors import retract, retract_jacobian, tangent_basis

RNG = np.random.default_rng(0)


def _random_theta(kind):
    u = RNG.normal(size=3)
    u /= np.linalg.norm(u)
    if kind is Plane:
        return np.r_[u, 3.0]
    if kind is Sphere:
        return np.r_[RNG.normal(size=3), 7.0]
    if kind is Cylinder:
        return Cylinder.canonical(np.r_[u, RNG.normal(size=3), 5.0])
    return np.r_[RNG.normal(size=3), u, 0.6]


def _numeric(f, x, h=1e-6):
    cols = []
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("kind", list(PRIMITIVES.values()), ids=list(PRIMITIVES))
def test_distance_jacobian_matches_numeric(kind):
    theta = _random_theta(kind)
    points = RNG.normal(scale=10, size=(50, 3))
    # The ambient derivative is only meaningful along the manifold: compare through the chart.
    basis = kind.chart_basis(theta)
    chart = kind.retract_jacobian(theta, basis, np.zeros(kind.dof))
    analytic = kind.jacobian(theta, points) @ chart
    numeric = _numeric(lambda d: kind.distance(kind.retract(theta, basis, d), points),
                       np.zeros(kind.dof))
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)


@pytest.mark.parametrize("kind", list(PRIMITIVES.values()), ids=list(PRIMITIVES))
def test_retract_jacobian_matches_numeric_away_from_origin(kind):
    theta = _random_theta(kind)
    basis = kind.chart_basis(theta)
    delta = RNG.normal(scale=0.1, size=kind.dof)
    numeric = _numeric(lambda d: kind.retract(theta, basis, d), delta)
    np.testing.assert_allclose(kind.retract_jacobian(theta, basis, delta), numeric, atol=1e-7)


def test_unit_vector_chart_round_trip():
    u = np.array([0.3, -0.5, 0.8])
    u /= np.linalg.norm(u)
    basis = tangent_basis(u)
    np.testing.assert_allclose(basis.T @ basis, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(basis.T @ u, 0, atol=1e-15)
    delta = np.array([0.02, -0.01])
    v = retract(u, basis, delta)
    # local coordinates of v (inverse retraction) recover delta
    local = basis.T @ (v / (u @ v) - u)
    np.testing.assert_allclose(local, delta, atol=1e-15)
    assert retract_jacobian(u, basis, delta).shape == (3, 2)


def test_distances_are_orthogonal_distances():
    # A point at known offsets from each surface.
    plane = Plane((0, 0, 1), 2.0)
    assert plane.distances([[5, 5, 3.5]])[0] == pytest.approx(1.5)
    sphere = Sphere((1, 1, 1), 2.0)
    assert sphere.distances([[1, 1, 4.5]])[0] == pytest.approx(1.5)
    cyl = Cylinder((0, 0, 0), (0, 0, 1), 3.0)
    assert cyl.distances([[0, 4, 17]])[0] == pytest.approx(1.0)
    cone = Cone((0, 0, 0), (0, 0, 1), np.radians(45))
    # (1, 0, 1) lies on the 45° cone; moving along the outward normal by t gives distance t.
    normal = np.array([np.cos(np.pi / 4), 0, -np.sin(np.pi / 4)])
    assert cone.distances([np.array([1, 0, 1]) + 0.3 * normal])[0] == pytest.approx(0.3)


def test_shifted_describes_the_same_surface():
    origin = np.array([10.0, -4.0, 7.0])
    points = RNG.normal(scale=10, size=(20, 3))
    for kind in PRIMITIVES.values():
        theta = _random_theta(kind)
        moved = kind.shifted(theta, origin)
        np.testing.assert_allclose(kind.distance(moved, points - origin),
                                   kind.distance(theta, points), atol=1e-12)


def test_a_cone_of_negative_half_angle_is_written_about_the_reversed_axis():
    """A fit may end at a negative half-angle: model.json gives the same cone (points,
    normals, signed distances) with the axis reversed and the half-angle positive."""
    theta = np.r_[1.0, 2.0, 3.0, 0.0, 0.6, 0.8, -0.3]
    fields = to_fields("cone", theta)
    assert fields["half_angle_deg"] == pytest.approx(np.degrees(0.3))
    assert fields["axis_direction"] == pytest.approx([0.0, -0.6, -0.8])
    cone = from_fields({"type": "cone", **fields})
    points = RNG.normal(scale=10, size=(50, 3))
    np.testing.assert_allclose(cone.distances(points), Cone.distance(theta, points), atol=1e-12)
    np.testing.assert_allclose(Cone.normals(cone.to_vector(), points), Cone.normals(theta, points),
                               atol=1e-12)
    assert to_fields("cone", np.abs(theta))["half_angle_deg"] > 0     # a std vector as it is


@pytest.mark.parametrize("kind", ["plane", "sphere", "cylinder", "cone"])
def test_normals_are_the_gradient_of_the_distance(kind):
    theta = {"plane": np.r_[np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93]), 4.0],
             "sphere": np.array([1.0, 2.0, -1.0, 7.0]),
             "cylinder": PRIMITIVES["cylinder"].canonical(np.r_[np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97]), 1.0, -2.0, 0.0, 5.0]),
             "cone": np.r_[0.0, 1.0, -3.0, np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97]), 0.5]}[kind]
    points = np.random.default_rng(3).normal(size=(50, 3)) * 4 + [0, 0, 6]
    h = 1e-6
    numeric = np.column_stack([(PRIMITIVES[kind].distance(theta, points + h * e)
                                - PRIMITIVES[kind].distance(theta, points - h * e)) / (2 * h)
                               for e in np.eye(3)])
    np.testing.assert_allclose(PRIMITIVES[kind].normals(theta, points), numeric, atol=1e-6)


@pytest.mark.parametrize("kind", ["plane", "sphere", "cylinder", "cone"])
def test_fits_on_a_stack_are_the_fits_one_at_a_time_and_padding_counts_for_nothing(kind):
    """Segmentation fits a round's seeds together: each entry of the stack must come out as its
    fit alone would, and rows marked as padding must not move a fit."""
    from fitting.initial import quick_fit
    from hardware_sim.surface_samples import sample_cone, sample_cylinder, sample_plane, sample_sphere

    rng = np.random.default_rng(5)
    draw = {"plane": lambda: sample_plane(rng, [0.2, 0.1, 1], 2.0, 96, centre=[0, 0, 2],
                                          size=(8, 8), sigma=0.1),
            "sphere": lambda: sample_sphere(rng, [1, 2, 3], 8.0, 96, max_polar=0.8, sigma=0.1),
            "cylinder": lambda: sample_cylinder(rng, [0, 0, 0], [0, 0.3, 1], 6.0, 96, length=8,
                                                arc=(0.0, 1.5), sigma=0.1),
            "cone": lambda: sample_cone(rng, [0, 0, 0], [0, 0, 1], np.radians(30), 96,
                                        heights=(4, 10), sigma=0.1)}[kind]
    sets = [draw() for _ in range(5)]
    points, normals = np.stack([s[0] for s in sets]), np.stack([s[2] for s in sets])
    together = quick_fit(kind, points, normals)
    alone = np.array([quick_fit(kind, p, n) for p, n in zip(points, normals)])
    np.testing.assert_array_equal(together, alone)
    # the last 40 rows of the second set replaced by copies of other points, marked as padding
    padded, padded_normals = points.copy(), normals.copy()
    padded[1, 56:], padded_normals[1, 56:] = points[3, :40] + 50.0, normals[3, :40]
    valid = np.ones(points.shape[:2], bool)
    valid[1, 56:] = False
    short = quick_fit(kind, points[1, :56], normals[1, :56])
    np.testing.assert_allclose(quick_fit(kind, padded, padded_normals, valid=valid)[1], short,
                               rtol=1e-9, atol=1e-9)


def test_vector_helpers_and_the_weighted_median_give_numpys_values_to_the_last_bit():
    """The cross products, lengths and weighted medians the fits use are written for speed on
    small stacks; they must be ``np.cross``, ``np.linalg.norm`` and ``np.nanmedian`` exactly."""
    from fitting.initial import _median
    from fitting.unit_vectors import cross, length

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(4, 7, 3)), rng.normal(size=(7, 3))
    np.testing.assert_array_equal(cross(a, b), np.cross(a, b))
    np.testing.assert_array_equal(cross(a[0, 0], b[0]), np.cross(a[0, 0], b[0]))
    np.testing.assert_array_equal(length(a), np.linalg.norm(a, axis=-1))
    for shape in [(9,), (5, 8), (3, 4, 11)]:
        v = rng.normal(size=shape)
        v[rng.random(shape) < 0.1] = np.nan              # not counted, as by nanmedian
        w = (rng.random(shape) < 0.7).astype(float)
        w[..., -1] = 0.0                                 # (all counted: np.median's own path)
        if len(shape) > 1:
            rows = w.reshape(-1, shape[-1])              # (a view)
            rows[0] = 0.0                                # a row with nothing counted
            rows[1] = np.eye(shape[-1])[2]               # and one with a single point
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # nanmedian of an empty row
            expected = np.nanmedian(np.where(w > 0, v, np.nan), axis=-1)
        np.testing.assert_array_equal(_median(v, w), expected)


def test_a_quick_plane_fit_is_the_least_squares_plane_of_its_inliers():
    """A plane's closed form (the PCA plane) is its least-squares fit: the quick fit is that of
    all the points, then that of the points within 3σ (MAD) of it."""
    from fitting.initial import quick_fit
    from hardware_sim.surface_samples import sample_plane

    rng = np.random.default_rng(4)
    points = sample_plane(rng, [0.1, -0.2, 1], 3.0, 400, centre=[0, 0, 3], size=(30, 20),
                          sigma=0.2)[0]
    points[:20] += [0.0, 0.0, 4.0]                        # outliers off the face
    theta = quick_fit("plane", points)

    def pca(p):
        c = p.mean(axis=0)
        n = np.linalg.eigh((p - c).T @ (p - c))[1][:, 0]
        return n, n @ c

    n, d = pca(points)
    r = points @ n - d
    spread = 1.4826 * np.median(np.abs(r - np.median(r)))
    n, d = pca(points[np.abs(r - np.median(r)) <= 3 * spread])
    if n @ theta[:3] < 0:
        n, d = -n, -d
    np.testing.assert_allclose(theta, np.r_[n, d], atol=1e-9)
    assert not np.isin(np.arange(20), np.flatnonzero(np.abs(points @ n - d) <= 3 * spread)).any()
