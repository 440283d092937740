"""What a depth camera delivers and how it is asked, as plain values: a depth frame, a captured
view, the capture's and the OAK-D stereo engine's settings. No device library is loaded here,
so that sessions, configs and clouds read without depthai (whose import takes 0.2-0.4 s)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthFrame", "View", "CaptureSettings", "StereoSettings"]


@dataclass
class DepthFrame:
    """One depth frame: ``depth`` (h, w) uint16 mm (0 invalid), sequence number, host time (s)."""

    depth: np.ndarray
    sequence: int
    timestamp_s: float

    @property
    def valid_fraction(self) -> float:
        return float(np.count_nonzero(self.depth)) / self.depth.size


@dataclass
class View:
    """A captured view: per-pixel mean depth (float32 mm, 0 invalid) over the frames in which the
    pixel was valid, the count of those frames, the intrinsics (3×3, pixels) and the frames'
    sequence numbers and times."""

    depth_mm: np.ndarray
    valid_count: np.ndarray
    intrinsics: np.ndarray
    sequences: list[int]
    timestamps_s: list[float]
    rejected_frames: int = 0


@dataclass(frozen=True)
class CaptureSettings:
    """frames: frames averaged per view; settle_s: wait after the table stops (vibration);
    min_valid_fraction: a frame with fewer valid pixels is re-captured; max_retries: bad frames
    tolerated per view; frame_timeout_s: longest wait for one frame; min_votes: a pixel is kept
    when valid in at least this share of the frames; reconnect_s: how long to keep trying to
    open the camera again after its link dropped (the view is then captured from the start)."""

    frames: int = 4
    settle_s: float = 0.3
    min_valid_fraction: float = 0.02
    max_retries: int = 8
    frame_timeout_s: float = 2.0
    min_votes: float = 0.5
    reconnect_s: float = 10.0


@dataclass(frozen=True)
class StereoSettings:
    """OAK-D StereoDepth configuration: preset ("HIGH_DETAIL", "HIGH_ACCURACY", "DEFAULT", ...),
    subpixel, left-right check, extended disparity (halves the minimum depth), mono resolution."""

    preset: str = "HIGH_DETAIL"
    subpixel: bool = True
    left_right_check: bool = True
    extended_disparity: bool = True
    resolution: tuple = (640, 400)
    fps: float = 15.0
