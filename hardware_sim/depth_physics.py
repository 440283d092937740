"""The simulated OAK-D's physics and faults as plain values (:class:`DepthPhysics`,
:class:`CameraFaults`): what a config's ``[sim.camera]`` tables hold. No device or ray-casting
library is loaded here, so that a config reads without depthai and open3d."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthPhysics", "CameraFaults", "RESOLUTIONS"]

RESOLUTIONS = {"400p": (640, 400), "800p": (1280, 800)}


@dataclass(frozen=True)
class DepthPhysics:
    """Stereo depth physics of an OAK-D class camera.

    resolution : "400p" (640×400) or "800p" (1280×800), the OV9282 mono modes.
    focal_px_800p : focal length at 1280×800; OAK-D's OV9282 with 71.9° HFOV gives ≈ 880 px.
    baseline_mm : OAK-D stereo baseline, 7.5 cm.
    subpixel_bits : StereoDepth subpixel fractional bits, 3 by default (3–5 available).
    disparity_noise_px : σ of the disparity error of block matching, all its parts together;
        0.05–0.4 px reported, 0.1 typical on textured surfaces at subpixel precision (a textured
        stereo table scan, PCL's ``table_scene_mug_stereo_textured``, measures 0.08 px).
    noise_correlation_px : σ (px) of the Gaussian that correlates neighbouring errors of the
        fine part (the matching window: neighbours share most of their error).
    long_range_px, long_range_share : a second, smooth part of the error (σ of its Gaussian,
        px; its share of the variance): rectification and calibration residue that bends a
        whole plane. With the fine part's 3 px, these reproduce what
        :mod:`acquisition.depth_noise` measures on the textured stereo scan: autocorrelation
        0.94, 0.80, 0.60, 0.38, 0.25, 0.20 at 1, 3, 5, 8, 20, 40 px (sim: 0.91, 0.75, 0.58,
        0.38, 0.26, 0.21), correlation length 8.2 px (8.5), 38 % of the variance above a
        15 px moving average (38 %). Kinect-class scans (mOSD tables) keep more: 0.3-0.5 at
        20-40 px.
    static_share : the share of the fine part that is the same in every frame of a static
        scene (the texture decides the matching error, not the sensor's noise); the long-range
        part is static too. Averaging frames of one view removes only the rest. Single frames
        cannot measure it: 0.5 is an assumption, to be measured with a real OAK-D on a still
        scene (σ of the mean of N frames against N).
    extended_disparity : search 190 px of disparity instead of 95: halves the minimum depth.
    grazing_start_deg, grazing_limit_deg : matches start to fail at this incidence angle and all
        fail beyond the limit (foreshortened texture).
    flying_pixel_probability : chance that a pixel on a depth edge takes a depth between the two
        sides (the matching window straddles the edge).
    depth_edge_mm : depth jump between neighbours that counts as an edge.
    fps : frame rate of the depth stream.
    """

    resolution: str = "400p"
    focal_px_800p: float = 880.0
    baseline_mm: float = 75.0
    subpixel_bits: int = 3
    disparity_noise_px: float = 0.1
    noise_correlation_px: float = 3.0
    long_range_px: float = 40.0
    long_range_share: float = 0.35
    static_share: float = 0.5
    extended_disparity: bool = True
    grazing_start_deg: float = 70.0
    grazing_limit_deg: float = 82.0
    flying_pixel_probability: float = 0.3
    depth_edge_mm: float = 15.0
    fps: float = 15.0

    @property
    def size(self) -> tuple[int, int]:
        if self.resolution not in RESOLUTIONS:
            raise ValueError(f"unknown resolution {self.resolution!r}; use 400p or 800p")
        return RESOLUTIONS[self.resolution]

    @property
    def max_disparity_px(self) -> float:
        """95 px (standard search) or 190 px (extended disparity)."""
        return 190.0 if self.extended_disparity else 95.0

    def focal_px(self) -> float:
        return self.focal_px_800p * self.size[0] / 1280.0

    def min_depth_mm(self) -> float:
        """Nothing closer than f·B/d_max is returned."""
        return self.focal_px() * self.baseline_mm / self.max_disparity_px

    def depth_sigma_mm(self, z_mm) -> np.ndarray:
        """σ_z ≈ z²·σ_d/(f·B): the depth noise the disparity noise causes at depth z."""
        return np.asarray(z_mm, float) ** 2 * self.disparity_noise_px / (self.focal_px() * self.baseline_mm)


@dataclass
class CameraFaults:
    """drop_probability: a frame is lost (its sequence number skipped); zero_probability: a frame
    arrives with every pixel invalid; stall_after_frames / stall_s: after that many frames the
    stream stops for ``stall_s`` seconds (a stalled queue: ``get`` times out)."""

    drop_probability: float = 0.0
    zero_probability: float = 0.0
    stall_after_frames: int | None = None
    stall_s: float = 0.0
