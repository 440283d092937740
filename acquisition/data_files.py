"""Reading the station's data files (session JSON, configs and profiles in TOML) as untrusted
input: a size limit before parsing (a file this program wrote is far below it), and a damaged or
oversized file named in one line of the caller's error type. No format that can run code (no
pickle) is read anywhere."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

__all__ = ["read_json", "read_toml", "MAX_JSON_BYTES", "MAX_TOML_BYTES", "DEFAULT_CONFIG"]

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "sim.toml"   # the sim station

MAX_JSON_BYTES = 256 * 2 ** 20     # a 10⁴-view session's registration.json is a few MB
MAX_TOML_BYTES = 2 ** 20           # configs, profiles, constraint files: a few kB


def _text(path: Path, limit: int, error: type[Exception]) -> str:
    size = path.stat().st_size
    if size > limit:
        raise error(f"{path} is {size / 1e6:.1f} MB, over the {limit / 1e6:g} MB such a file "
                    "may hold: not a file of this kind")
    return path.read_text(encoding="utf-8")


def read_json(path: str | Path, error: type[Exception], limit: int = MAX_JSON_BYTES):
    """A JSON file's content; ``error`` (the caller's exception type) names a file that is
    over ``limit`` bytes, not UTF-8 or not JSON. A missing file raises FileNotFoundError."""
    path = Path(path)
    try:
        return json.loads(_text(path, limit, error))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path} is damaged ({exc})") from exc


def read_toml(path: str | Path, error: type[Exception], limit: int = MAX_TOML_BYTES) -> dict:
    """A TOML file's tables, as :func:`read_json` does for JSON."""
    path = Path(path)
    try:
        return tomllib.loads(_text(path, limit, error))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from exc
