"""The structure of a depth sensor's error, measured on a flat surface in an organized cloud.

One estimator for every sensor, real or simulated, so their figures compare: give it an
organized cloud (h, w, 3) in the camera frame (mm, NaN where invalid) and a mask of the pixels
that see one plane (a table, a platter), and it measures

* the depth noise: the RMS of the residuals of a robust plane fit (beyond 4 robust σ left
  out), as depth error σ_z and as the disparity error σ_d = σ_z·f·B/z² that produces it at
  each pixel's depth (px; comparable between sensors and distances);
* its spatial correlation: the residuals' autocorrelation along image rows and columns at lags
  of 1-40 px, and the lag where it falls below 1/e (the correlation length, px);
* how much of it is smooth: the share of the variance left after a 15 px moving average is
  taken away (the fine part; the rest is correlated beyond a matching window);
* disparity quantisation: the typical step between the distinct disparities f·B/z that at
  least 0.1 % of the pixels hold (px);
* flying pixels: the share of pixels between two neighbours across a depth edge (a jump of
  more than ``edge_fraction`` of the depth) that sit inside the gap, far from both sides;
* holes: the share of invalid pixels inside the plane's region (its mask closed by 7 px).

``focal_px`` and ``baseline_mm`` are the sensor's (a Kinect: 575 px at 640×480 and a 75 mm
projector-camera baseline; an OAK-D at 400P: 440 px and 75 mm).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import binary_closing, uniform_filter

__all__ = ["DepthNoise", "measure_depth_noise", "organized_from_depth", "robust_plane"]

LAGS = (1, 2, 3, 5, 8, 12, 20, 30, 40)
FINE_WINDOW_PX = 15


@dataclass
class DepthNoise:
    """Measured error structure (see the module docstring); mm, px."""

    pixels: int
    depth_mm: float                    # median depth of the plane
    sigma_z_mm: float                  # RMS of the plane residuals along z
    sigma_d_px: float                  # the disparity error that gives that σ_z at that depth
    correlation: dict                  # lag px -> autocorrelation of the residuals
    correlation_length_px: float       # lag where the autocorrelation falls below 1/e
    fine_share: float                  # variance share above a 15 px moving average
    disparity_step_px: float           # typical step between distinct disparities
    flying_share: float                # pixels inside the gap at depth edges, of edge pixels
    hole_share: float                  # invalid pixels inside the plane's region

    def to_dict(self) -> dict:
        return asdict(self)


def organized_from_depth(depth_mm: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Back-project a depth image (h, w; mm, 0 invalid) through intrinsics ``k`` (3×3) to an
    organized cloud (h, w, 3) in the camera frame, NaN where invalid."""
    h, w = depth_mm.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    z = np.where(depth_mm > 0, depth_mm.astype(float), np.nan)
    return np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], axis=-1)


def robust_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane through ``points`` (n, 3, mm) by PCA, refitted four times on the points within 4
    robust σ (1.4826·median |distance|): unit normal, centroid, inliers (n,)."""
    keep = np.ones(len(points), bool)
    for _ in range(4):
        centre = points[keep].mean(axis=0)
        normal = np.linalg.eigh(np.cov((points[keep] - centre).T))[1][:, 0]
        dist = (points - centre) @ normal
        spread = 1.4826 * np.median(np.abs(dist[keep]))
        keep = np.abs(dist) <= 4.0 * max(spread, 1e-9)
    return normal, centre, keep


def _plane_residuals(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust plane through ``points`` (n, 3): signed residuals along z (mm) and the inliers."""
    normal, centre, keep = robust_plane(points)
    # the distance along the normal, as a depth error: divide by the normal's z component
    return (points - centre) @ normal / max(abs(normal[2]), 1e-3), keep


def _autocorrelation(image: np.ndarray, lag: int) -> float:
    """Correlation of the residual image with itself shifted by ``lag`` px along rows and
    columns (pairs where both are valid)."""
    num = den_a = den_b = 0.0
    for a, b in ((image[:, :-lag], image[:, lag:]), (image[:-lag, :], image[lag:, :])):
        both = np.isfinite(a) & np.isfinite(b)
        x, y = a[both], b[both]
        num += float(x @ y)
        den_a += float(x @ x)
        den_b += float(y @ y)
    return num / np.sqrt(max(den_a * den_b, 1e-300))


def _flying_share(z: np.ndarray, edge_fraction: float) -> float:
    """Of the pixels whose two neighbours (along a row or a column) differ by more than
    ``edge_fraction`` of the depth, the share lying inside the gap by more than a quarter of it
    from both sides."""
    flying = edges = 0
    for left, mid, right in ((z[:, :-2], z[:, 1:-1], z[:, 2:]), (z[:-2, :], z[1:-1, :], z[2:, :])):
        ok = np.isfinite(left) & np.isfinite(mid) & np.isfinite(right)
        gap = np.abs(right - left)
        edge = ok & (gap > edge_fraction * mid)
        inside = np.minimum(np.abs(mid - left), np.abs(mid - right)) > 0.25 * gap
        edges += int(edge.sum())
        flying += int((edge & inside).sum())
    return flying / max(edges, 1)


def measure_depth_noise(cloud: np.ndarray, plane_mask: np.ndarray, focal_px: float,
                        baseline_mm: float, edge_fraction: float = 0.05) -> DepthNoise:
    """Measure the error structure of an organized ``cloud`` (h, w, 3; mm, NaN invalid) on the
    pixels of ``plane_mask`` (h, w) that see one plane (see the module docstring)."""
    cloud = np.asarray(cloud, float)
    valid = np.isfinite(cloud).all(axis=-1)
    on_plane = plane_mask & valid
    if on_plane.sum() < 500:
        raise ValueError(f"only {int(on_plane.sum())} valid pixels on the plane: need 500 or more")
    residuals, keep = _plane_residuals(cloud[on_plane])
    image = np.full(plane_mask.shape, np.nan)
    image[np.flatnonzero(on_plane)[keep] // plane_mask.shape[1],
          np.flatnonzero(on_plane)[keep] % plane_mask.shape[1]] = residuals[keep]
    r = residuals[keep]
    z = cloud[..., 2][on_plane][keep]
    sigma_z = float(np.sqrt(np.mean(r ** 2)))
    depth = float(np.median(z))
    correlation = {lag: _autocorrelation(image, lag) for lag in LAGS}
    length = float(LAGS[-1])
    for (l0, c0), (l1, c1) in zip(list(correlation.items())[:-1], list(correlation.items())[1:]):
        if c1 < np.exp(-1.0) <= c0:
            length = l0 + (c0 - np.exp(-1.0)) / max(c0 - c1, 1e-12) * (l1 - l0)
            break
    if correlation[LAGS[0]] < np.exp(-1.0):
        length = float(LAGS[0]) * correlation[LAGS[0]] / np.exp(-1.0)
    filled = np.where(np.isfinite(image), image, 0.0)
    weight = uniform_filter(np.isfinite(image).astype(float), FINE_WINDOW_PX)
    smooth = uniform_filter(filled, FINE_WINDOW_PX) / np.maximum(weight, 1e-9)
    fine = (image - smooth)[np.isfinite(image)]
    fb = focal_px * baseline_mm
    disparities, counts = np.unique(np.round(fb / z, 4), return_counts=True)
    steps = np.diff(disparities[counts >= 1e-3 * len(z)])     # levels, not stray values
    step = float(np.median(steps[steps > 1e-3])) if np.any(steps > 1e-3) else float("nan")
    region = binary_closing(plane_mask, structure=np.ones((7, 7), bool))
    holes = float((region & ~valid).sum() / max(region.sum(), 1))
    return DepthNoise(pixels=int(keep.sum()), depth_mm=depth, sigma_z_mm=sigma_z,
                      sigma_d_px=float(np.sqrt(np.mean((r * fb / z ** 2) ** 2))),
                      correlation=correlation,
                      correlation_length_px=float(length),
                      fine_share=float(np.mean(fine ** 2) / max(np.mean(r ** 2), 1e-300)),
                      disparity_step_px=step, flying_share=_flying_share(cloud[..., 2], edge_fraction),
                      hole_share=holes)
