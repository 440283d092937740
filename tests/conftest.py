"""Test-wide settings and helpers: no attached OAK-D here, so depthai's USB warning is noise;
station configs derived from config/sim.toml with some [scan] keys changed."""

import os
from pathlib import Path

os.environ.setdefault("DEPTHAI_LEVEL", "error")

REPO = Path(__file__).resolve().parents[1]


def station_config(directory: Path, **scan) -> Path:
    """config/sim.toml with the given ``[scan]`` keys replaced, written into ``directory``."""
    lines = []
    for line in (REPO / "config" / "sim.toml").read_text().splitlines():
        key = line.split("=")[0].strip()
        lines.append(f"{key} = {scan[key]}" if key in scan else line)
    path = Path(directory) / "station.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
