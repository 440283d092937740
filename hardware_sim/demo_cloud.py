"""The demo cloud for ``scan2model fit``: a bored, countersunk plate sampled with noise, written
as a labelled PLY (with normals), its constraint TOML and its truth.

    python -m hardware_sim.demo_cloud DIR

Deterministic (fixed seed): the files in ``hardware_sim/demo/`` are what this writes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .synthetic_parts import bored_block, random_pose

__all__ = ["write_demo", "DEMO_DIR"]

DEMO_DIR = Path(__file__).parent / "demo"
SIGMA = 0.2  # mm


def write_demo(directory: str | Path = DEMO_DIR) -> dict[str, Path]:
    """Write ``bored_block.ply``, ``bored_block.toml`` and ``bored_block_truth.json``."""
    import open3d as o3d

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2026)
    part = bored_block(rng, sigma=SIGMA, pose=random_pose(rng), n=3000)
    ids = {name: f"S{k}" for k, name in enumerate(part.points)}
    points = np.vstack(list(part.points.values()))
    normals = np.vstack(list(part.normals.values()))
    labels = np.concatenate([np.full(len(p), k, np.int32) for k, p in enumerate(part.points.values())])
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    cloud.point.normals = o3d.core.Tensor(normals.astype(np.float32))
    cloud.point.label = o3d.core.Tensor(labels[:, None])
    paths = {"cloud": directory / "bored_block.ply", "constraints": directory / "bored_block.toml",
             "truth": directory / "bored_block_truth.json"}
    o3d.t.io.write_point_cloud(str(paths["cloud"]), cloud)
    lines = ["# Designed relations of the demo plate (surface ids are the cloud's labels).",
             "# Surface types are left to the fitter.", ""]
    for c in part.constraints:
        lines += ["[[constraint]]", f'type = "{c.type}"',
                  "surfaces = [" + ", ".join(f'"{ids[s]}"' for s in c.surfaces) + "]", ""]
    paths["constraints"].write_text("\n".join(lines))
    truth = {ids[name]: {"name": name, "type": p.kind,
                         "theta": [float(v) for v in p.to_vector()]} for name, p in part.truth.items()}
    paths["truth"].write_text(json.dumps({"sigma": SIGMA, "surfaces": truth}, indent=2))
    return paths


if __name__ == "__main__":
    write_demo(sys.argv[1] if len(sys.argv) > 1 else DEMO_DIR)
