"""A few percent of outliers must not drag a surface: the trimmed fit stays with the clean one."""

import numpy as np
import pytest

from fitting import Model
from hardware_sim.surface_samples import sample_cylinder, sample_plane


def _fit(kind, points, trim=3.0):
    model = Model(trim_sigma=trim)
    model.add_surface("S0", kind, points)
    return model


def _plane_with_outliers(rng, fraction):
    points, _, _ = sample_plane(rng, [0.2, -0.1, 1.0], 10.0, 3000, sigma=0.1)
    n_out = int(fraction * len(points))
    # stray points up to 10 mm off the surface, and an edge of a neighbouring orthogonal face
    stray = points[:n_out // 2] + rng.uniform(-10, 10, (n_out // 2, 1)) * np.array([0, 0, 1.0])
    edge, _, _ = sample_plane(rng, [1.0, 0, 0], 20.0, n_out - n_out // 2, centre=[20, 0, 10],
                              size=(40, 6), sigma=0.1)
    return points, np.vstack([points, stray, edge])


@pytest.mark.parametrize("fraction", [0.02, 0.05])
def test_plane_outliers_do_not_drag_it(fraction):
    rng = np.random.default_rng(7)
    clean, dirty = _plane_with_outliers(rng, fraction)
    ref = _fit("plane", clean)
    robust = _fit("plane", dirty)
    plain = _fit("plane", dirty, trim=None)
    std = ref.parameter_std()["S0"]
    d_robust = abs(robust.surface("S0").d - ref.surface("S0").d)
    d_plain = abs(plain.surface("S0").d - ref.surface("S0").d)
    # the robust fit stays within two standard deviations of the clean fit ...
    assert d_robust < 2 * std[3]
    n_ref, n_rob = np.asarray(ref.surface("S0").normal), np.asarray(robust.surface("S0").normal)
    assert np.arccos(min(abs(n_ref @ n_rob), 1.0)) < 2 * np.linalg.norm(std[:3])
    # ... where plain least squares is pulled far away by the same outliers
    assert d_plain > 10 * d_robust


def test_cylinder_outliers_do_not_drag_it():
    rng = np.random.default_rng(8)
    clean, _, _ = sample_cylinder(rng, [0, 0, 0], [0.1, 0.2, 1], 6.0, 3000, arc=(0, np.pi / 2))
    stray = clean[:120] + rng.normal(0, 3.0, (120, 3))
    ref = _fit("cylinder", clean)
    robust = _fit("cylinder", np.vstack([clean, stray]))
    std = ref.parameter_std()["S0"]
    assert abs(robust.surface("S0").radius - ref.surface("S0").radius) < 2 * std[6]
