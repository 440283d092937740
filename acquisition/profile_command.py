"""``scan2model sensor-profile``: measure a depth sensor's profile (its lateral scale and the
systematic tilt of a surface) on clouds it made of square-cornered boxes, and write it as the
TOML that ``scan2model fit --sensor`` reads."""

from __future__ import annotations

from pathlib import Path

from .cloud_io import read_cloud
from .progress import StageProgress
from .sensor_profile import MeasuredProfile, box_faces, measure_profile, pinhole_focal_px

__all__ = ["run_sensor_profile"]


def run_sensor_profile(clouds: list[str], out: str, name: str | None = None,
                       units: str | None = None, lateral: bool = True,
                       progress: str | None = None) -> MeasuredProfile:
    """Segment each cloud (a box, or boxes, on a floor or table, as the sensor gave it: camera
    frame, the camera at the origin), take its largest planar faces
    (:func:`acquisition.sensor_profile.box_faces`), measure the profile on all of them
    (:func:`acquisition.sensor_profile.measure_profile`; with ``lateral``, the lateral scale
    too) and write it to ``out`` named ``name`` (default: the clouds' names). ``units`` as for
    ``fit``; ``progress``: "quiet", "lines" or "bar" (None: a bar on a terminal)."""
    faces = []
    with StageProgress("sensor-profile", progress) as stages:
        for path in clouds:
            stages.stage(f"segmenting {Path(path).name}")
            points = read_cloud(path, units).points
            if lateral and pinhole_focal_px(points) is None:
                stages.note(f"{Path(path).name}: its points lie on no pinhole's pixel rays (a "
                            "registered, resampled or moved cloud?); a lateral scale holds only "
                            "for a cloud in its camera's frame")
            faces.append(box_faces(points))
            stages.note(f"{Path(path).name}: {len(faces[-1])} planar faces")
        stages.stage("measuring the profile")
        measured = measure_profile(faces, lateral)
        stages.stage(f"writing {Path(out).name}")
        Path(out).write_text(measured.toml(name or ", ".join(Path(c).stem for c in clouds)))
    return measured
