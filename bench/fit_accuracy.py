"""Constrained against unconstrained fits, against the constrained Cramér-Rao bound.

For each synthetic part (random pose, Gaussian noise along the normals) and each of its designed
quantities (a plate thickness, a bore radius, a countersink or chamfer angle, axis positions and
tilts), prints the RMS error of independent (unconstrained) fits, of the constrained fit, the
constrained CRB, and the ratios.

    python bench/fit_accuracy.py [--trials 40] [--sigma 0.2]
"""

from __future__ import annotations

import argparse

import numpy as np

from fitting import Model
from hardware_sim.synthetic_parts import PARTS, random_pose


def _fit(part, constrained: bool, solver: str = "slsqp") -> Model:
    model = Model(solver=solver)
    for sid, points in part.points.items():
        model.add_surface(sid, part.truth[sid].kind, points)
    if constrained:
        model.add_constraints(part.constraints)
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--sigma", type=float, default=0.2, help="noise, mm")
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    print(f"sigma {args.sigma} mm, {args.trials} trials per part; errors are RMS over trials; "
          f"ratio = error / constrained CRB (1 is the best any unbiased estimator can do)")
    print(f"{'part':<16} {'quantity':<20} {'unconstr':>10} {'constr':>10} {'CRB':>10}"
          f" {'unc/CRB':>8} {'con/CRB':>8} {'unc/con':>8}")
    all_ratios = []
    for name, make in PARTS.items():
        err_u, err_c, z_c, crbs, worst = {}, {}, {}, {}, 0.0
        for _ in range(args.trials):
            part = make(rng, sigma=args.sigma, pose=random_pose(rng))
            free, tied = _fit(part, False), _fit(part, True)
            worst = max([worst] + [r.residual for r in tied.records])
            bound = Model.at_truth({s: (part.truth[s], part.true_points[s]) for s in part.truth},
                                   part.constraints)
            for q, f in part.quantities.items():
                true = f(part.truth)
                crb = bound.quantity_std(f, sigma2=args.sigma ** 2)
                e_u = f({s: free.surface(s) for s in free.surface_ids}) - true
                e_c = f({s: tied.surface(s) for s in tied.surface_ids}) - true
                err_u.setdefault(q, []).append(e_u)
                err_c.setdefault(q, []).append(e_c)
                z_c.setdefault(q, []).append(e_c / crb)
                crbs.setdefault(q, []).append(crb)
        for q in err_u:
            rms_u = np.sqrt(np.mean(np.square(err_u[q])))
            rms_c = np.sqrt(np.mean(np.square(err_c[q])))
            crb = np.sqrt(np.mean(np.square(crbs[q])))
            ratio_c = np.sqrt(np.mean(np.square(z_c[q])))
            all_ratios.append(ratio_c)
            print(f"{name:<16} {q:<20} {rms_u:10.5f} {rms_c:10.5f} {crb:10.5f}"
                  f" {rms_u / crb:8.2f} {ratio_c:8.2f} {rms_u / rms_c:8.2f}")
        print(f"{name:<16} largest relation residual {worst:.1e}")
    print(f"mean constrained error / CRB over all quantities: {np.mean(all_ratios):.3f}")


if __name__ == "__main__":
    main()
