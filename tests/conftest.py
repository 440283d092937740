"""Test-wide settings and helpers: no attached OAK-D here, so depthai's USB warning is noise;
station configs derived from config/sim.toml with some [scan] keys changed."""

import os
from pathlib import Path

os.environ.setdefault("DEPTHAI_LEVEL", "error")

from acquisition.config import write_config_variant  # noqa: E402  (after the depthai setting)

REPO = Path(__file__).resolve().parents[1]


def station_config(directory: Path, **scan) -> Path:
    """config/sim.toml with the given ``[scan]`` keys replaced, written into ``directory``."""
    return write_config_variant(Path(directory) / "station.toml", scan)
