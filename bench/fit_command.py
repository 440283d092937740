"""``scan2model fit`` as a user runs it, on a labelled 10⁶-point cloud: wall time, start-up,
the stages, peak memory, against an unconstrained scipy ``least_squares`` of the same surfaces
in this process (one problem, every point a residual, as in ``fit_speed.py``).

The cloud: three synthetic parts side by side (a stepped block, a bored block with a
countersink, a boss with a spherical cap: 13 surfaces — planes, two cylinders, a cone, a sphere)
sampled with 0.1 mm noise, written as a binary PLY with a ``label`` per point, and a constraint
file of 7 of their designed relations. The command runs as a subprocess with ``--no-discover``.

Prints: wall s; start-up s (the same command on 2000 points: its wall time outside its stages —
interpreter, imports, exit); read s; fit s; model.json s (its covariances and writing: the rest
of the wall time); fit s (surfaces alone and the relations); peak RSS of the command (MB); the
scipy baseline s and fit / scipy. Targets: wall ≤ 2 s, start-up ≤ 0.5 s, peak RSS < 1 GB, the
fit ≥ 10× faster than the baseline.

    python bench/fit_command.py [--points 1000000] [--out /tmp/fit_command]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from acquisition.cloud_io import write_cloud_ply
from fit_speed import scipy_unconstrained
from fitting import Model
from hardware_sim.synthetic_parts import bored_block, boss_with_cap, random_pose, stepped_block

REPO = Path(__file__).resolve().parents[1]
RELATIONS = 7


def bench_cloud(points: int, seed: int = 0):
    """(points (n, 3) mm, labels (n,), surface kinds per label, relations on S-ids)."""
    rng = np.random.default_rng(seed)
    builders = (stepped_block, bored_block, boss_with_cap)
    per_surface = points // 13
    parts = [b(rng, n=per_surface, pose=random_pose(rng)) for b in builders]
    for k, part in enumerate(parts):          # side by side, 120 mm apart
        for sid in part.points:
            part.points[sid] = part.points[sid] + [120.0 * k, 0, 0]
    clouds, labels, kinds, ids = [], [], [], {}
    for k, part in enumerate(parts):
        for sid, pts in part.points.items():
            ids[(k, sid)] = f"S{len(kinds)}"
            labels.append(np.full(len(pts), len(kinds)))
            kinds.append(part.truth[sid].kind)
            clouds.append(pts)
    relations = [(c.type, [ids[(k, s)] for s in c.surfaces], c.value)
                 for k, part in enumerate(parts) for c in part.constraints]
    # the bored block's and the boss' relations first (they hold the curved surfaces)
    relations = relations[6:] + relations[:6]
    return np.vstack(clouds), np.concatenate(labels), kinds, relations[:RELATIONS]


def constraint_toml(kinds: list[str], relations) -> str:
    lines = ["[surfaces]"] + [f'S{k} = "{kind}"' for k, kind in enumerate(kinds)]
    for kind, surfaces, value in relations:
        lines += ["", "[[constraint]]", f'type = "{kind}"',
                  "surfaces = [" + ", ".join(f'"{s}"' for s in surfaces) + "]"]
        if value is not None:
            lines.append(f"value = {value}")
    return "\n".join(lines) + "\n"


def _fit(cloud: Path, options: list[str], out: Path) -> tuple[float, float, dict]:
    """``scan2model fit CLOUD --no-discover`` as a subprocess: (wall s, wall outside the
    command's stages, its stage seconds)."""
    cmd = [sys.executable, "-m", "acquisition.cli", "fit", str(cloud), *options, "--no-discover",
           "--quiet", "--out", str(out)]
    start = time.perf_counter()
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if run.returncode:
        sys.exit(f"fit failed ({run.returncode}): {run.stderr.strip()}")
    stages = json.loads(out.read_text())["fit"]["stage_seconds"]
    return wall, wall - sum(stages.values()), stages


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10 ** 6)
    parser.add_argument("--out", default="/tmp/fit_command")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    points, labels, kinds, relations = bench_cloud(args.points)
    write_cloud_ply(out / "cloud.ply", points, labels=labels)
    (out / "constraints.toml").write_text(constraint_toml(kinds, relations))
    # start-up: the same command on 2000 points of one plane, its wall time outside its stages
    write_cloud_ply(out / "tiny.ply", points[labels == 0][:2000], labels=np.zeros(2000, int))
    (out / "tiny.toml").write_text('[surfaces]\nS0 = "plane"\n')
    startup = _fit(out / "tiny.ply", ["--constraints", str(out / "tiny.toml")], out / "tiny.json")[1]
    wall, outside, stages = _fit(out / "cloud.ply", ["--constraints", str(out / "constraints.toml")],
                                 out / "model.json")
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    other = wall - sum(stages.values())
    surfaces = Model(trim_sigma=None)
    for k, kind in enumerate(kinds):
        surfaces.add_surface(f"S{k}", kind, points[labels == k])
    baseline = scipy_unconstrained(surfaces)
    print(f"{len(points)} points, {len(kinds)} surfaces, {len(relations)} relations "
          f"(--no-discover)")
    print(f"{'wall s':>7} {'start-up s':>10} {'read s':>7} {'fit s':>6} {'model.json s':>12} "
          f"{'peak MB':>8} | {'scipy s':>8} {'fit/scipy':>9}")
    print(f"{wall:>7.2f} {startup:>10.2f} {stages['read']:>7.2f} {stages['fit']:>6.2f} "
          f"{max(other - startup, 0.0):>12.2f} {peak_mb:>8.0f} | {baseline:>8.2f} "
          f"{stages['fit'] / baseline:>9.3f}")
    verdict = [("wall ≤ 2 s", wall <= 2.0), ("start-up ≤ 0.5 s", startup <= 0.5),
               ("peak < 1 GB", peak_mb < 1024), ("fit ≥ 10× faster than scipy",
                                                 stages["fit"] * 10 <= baseline)]
    print("targets: " + ", ".join(f"{name} {'met' if ok else 'MISSED'}" for name, ok in verdict))


if __name__ == "__main__":
    main()
