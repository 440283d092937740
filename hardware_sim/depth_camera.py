"""A simulated OAK-D depth camera: ray casts the bench (open3d ``RaycastingScene``) at the table's
physical angle and delivers genuine ``depthai.ImgFrame`` depth frames (RAW16, millimetres)
through depthai's own output queues, from a host-only pipeline (no device), with a genuine
``depthai.CalibrationHandler``.

Physics (every number a :class:`DepthPhysics` field with its source): depth from quantised
disparity ``z = f·B/d`` with ``d`` in steps of 1/2^k px; disparity noise with spatial correlation
(block matching), so σ_z grows as z²; nothing closer than f·B/d_max; holes at grazing incidence
and where the right camera cannot see the point (occlusion); flying pixels at depth edges;
invalid pixels 0.
"""

from __future__ import annotations

import datetime
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import depthai as dai
import numpy as np
import open3d as o3d
from scipy.ndimage import gaussian_filter

from .depth_physics import CameraFaults, DepthPhysics
from .world import World

__all__ = ["DepthPhysics", "CameraFaults", "SimDepthCamera", "oak_d_calibration", "render_depth",
           "disparity_error",
           "REFERENCE_SOCKET", "RIGHT_SOCKET"]

REFERENCE_SOCKET = dai.CameraBoardSocket.CAM_B   # left mono: the rectified reference camera
RIGHT_SOCKET = dai.CameraBoardSocket.CAM_C


def oak_d_calibration(physics: DepthPhysics = DepthPhysics()) -> dai.CalibrationHandler:
    """A ``CalibrationHandler`` describing the simulated OAK-D: rectified mono pair (zero
    distortion), intrinsics at 1280×800 (depthai scales them to 640×400), baseline 7.5 cm."""
    calib = dai.CalibrationHandler()
    f = physics.focal_px_800p
    k = [[f, 0.0, 640.0], [0.0, f, 400.0], [0.0, 0.0, 1.0]]
    for socket in (REFERENCE_SOCKET, RIGHT_SOCKET):
        calib.setCameraIntrinsics(socket, k, 1280, 800)
        calib.setDistortionCoefficients(socket, [0.0] * 14)
        calib.setCameraType(socket, dai.CameraModel.Perspective)
        calib.setFov(socket, float(np.degrees(2 * np.arctan(640.0 / f))))
    b_cm = physics.baseline_mm / 10.0
    calib.setCameraExtrinsics(REFERENCE_SOCKET, RIGHT_SOCKET, np.eye(3).tolist(), [-b_cm, 0, 0],
                              [-b_cm, 0, 0])
    calib.setStereoLeft(REFERENCE_SOCKET, np.eye(3).tolist())
    calib.setStereoRight(RIGHT_SOCKET, np.eye(3).tolist())
    calib.setBoardInfo("OAK-D (simulated)", "SIM-OAK-D", "R1M0E1", "", "", "", 0, 0)
    return calib


def _intrinsics(physics: DepthPhysics, calib: dai.CalibrationHandler) -> np.ndarray:
    w, h = physics.size
    return np.array(calib.getCameraIntrinsics(REFERENCE_SOCKET, w, h))


def _rays(k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
    return d.reshape(-1, 3)


def _scene(meshes) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for vertices, triangles in meshes:
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                            o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def _cast(scene, origins: np.ndarray, directions: np.ndarray):
    rays = np.hstack([np.broadcast_to(origins, directions.shape), directions]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy().astype(float), hit["primitive_normals"].numpy().astype(float)


def view_geometry(world: World, table_angle_deg: float, physics: DepthPhysics, k: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What every frame of one view shares, per pixel (row-major): the depth along its ray (mm,
    inf where it meets nothing), whether it meets the scene, whether the right camera sees that
    point too (else an occlusion hole), and the chance that its match fails at its incidence
    (foreshortened texture: from ``grazing_start_deg`` to all beyond ``grazing_limit_deg``)."""
    w, h = physics.size
    scene = _scene(world.scene_in_camera(table_angle_deg))
    rays = _rays(k, (w, h))
    t, normals = _cast(scene, np.zeros(3), rays)   # rays have unit z: the ray parameter is the depth
    hit = np.isfinite(t) & (t > 0)
    right = np.array([physics.baseline_mm, 0.0, 0.0])
    to_point = rays * np.where(hit, t, 0.0)[:, None] - right
    dist = np.linalg.norm(to_point, axis=1)
    t_r, _ = _cast(scene, right, to_point / np.maximum(dist, 1e-9)[:, None])
    seen = hit & ~(t_r < dist - 0.5)
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, rays / np.linalg.norm(rays, axis=1)[:, None]))
    incidence = np.degrees(np.arccos(np.clip(cos_inc, 0, 1)))
    p_fail = np.clip((incidence - physics.grazing_start_deg)
                     / (physics.grazing_limit_deg - physics.grazing_start_deg), 0, 1)
    for array in (t, hit, seen, p_fail):
        array.flags.writeable = False        # shared by the frames of the view
    return t, hit, seen, p_fail


def render_depth(world: World, table_angle_deg: float, physics: DepthPhysics,
                 k: np.ndarray, rng: np.random.Generator, ideal: bool = False,
                 geometry: tuple | None = None) -> np.ndarray:
    """One depth image (h, w) uint16 in millimetres, 0 where invalid, of ``world`` at the given
    physical table angle, seen by the reference camera with intrinsics ``k``.

    ``ideal`` skips noise, quantisation, holes and flying pixels (the exact depth, rounded to mm).
    The static part of the error (:func:`disparity_error`) is drawn from ``world.seed`` and the
    angle, so frames of one view share it. ``geometry``: the view's :func:`view_geometry`, if
    already cast for an earlier frame."""
    w, h = physics.size
    t, hit, seen, p_fail = geometry or view_geometry(world, table_angle_deg, physics, k)
    z = t.copy()
    valid = hit if ideal else seen & (rng.random(len(z)) >= p_fail)
    z = np.where(valid, z, 0.0).reshape(h, w)
    valid = valid.reshape(h, w)
    if ideal:
        return np.round(z).astype(np.uint16)
    fb = physics.focal_px() * physics.baseline_mm
    disparity = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
    noise = disparity_error(physics, (h, w), rng, _view_key(world, table_angle_deg))
    steps = 2 ** physics.subpixel_bits
    disparity = np.round((disparity + noise) * steps) / steps
    valid &= (disparity > 0) & (disparity <= physics.max_disparity_px)
    depth = np.where(valid, fb / np.where(valid, disparity, 1.0), 0.0)
    depth = _flying_pixels(depth, valid, physics, rng)
    return np.clip(np.round(depth), 0, 65535).astype(np.uint16)


def _view_key(world: World, table_angle_deg: float) -> tuple[int, int]:
    """The seed of a view's static error: the same for every frame at one table angle (to
    0.001°) on one bench."""
    return world.seed, int(round(table_angle_deg * 1000)) % 2 ** 32


def _unit_field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Gaussian-correlated noise of zero mean and unit variance over the frame (a mean offset
    of the whole frame would be a depth-scale error, which this model leaves out)."""
    field = gaussian_filter(rng.standard_normal(shape), sigma_px)
    field -= field.mean()
    return field / max(field.std(), 1e-12)


@lru_cache(maxsize=4)
def _static_error(physics: DepthPhysics, shape: tuple[int, int], view_key: tuple[int, int]
                  ) -> np.ndarray:
    """The static parts of a view's disparity error (px, before the frame's scaling): the
    long-range part and the static share of the fine part, drawn from the view's own stream
    (``view_key``, :func:`_view_key`) once and kept for its frames (read-only)."""
    rng = np.random.default_rng(list(view_key))
    long_share, static = physics.long_range_share, physics.static_share
    out = (np.sqrt(long_share) * _unit_field(rng, shape, physics.long_range_px)
           + np.sqrt((1 - long_share) * static) * _unit_field(rng, shape, physics.noise_correlation_px))
    out.flags.writeable = False
    return out


def disparity_error(physics: DepthPhysics, shape: tuple[int, int], rng: np.random.Generator,
                    view_key: tuple[int, int]) -> np.ndarray:
    """One frame's disparity error (px, shape h × w): a fine part correlated over the matching
    window, partly static (the view's, :func:`_static_error`) and partly new each frame
    (``rng``), and a static long-range part; σ ``disparity_noise_px`` in all."""
    fresh = (1 - physics.long_range_share) * (1 - physics.static_share)
    total = (_static_error(physics, shape, view_key)
             + np.sqrt(fresh) * _unit_field(rng, shape, physics.noise_correlation_px))
    return total * physics.disparity_noise_px / max(total.std(), 1e-12)


def _flying_pixels(depth: np.ndarray, valid: np.ndarray, physics: DepthPhysics,
                   rng: np.random.Generator) -> np.ndarray:
    """Pixels beside a much farther valid neighbour take a depth between the two sides."""
    out = depth.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            neighbour = np.roll(depth, shift, axis=axis)
            nvalid = np.roll(valid, shift, axis=axis)
            edge = valid & nvalid & (neighbour - depth > physics.depth_edge_mm)
            pick = edge & (rng.random(depth.shape) < physics.flying_pixel_probability)
            alpha = rng.uniform(0.2, 0.8, depth.shape)
            out[pick] = depth[pick] + alpha[pick] * (neighbour[pick] - depth[pick])
    return out


class _DepthSource(dai.node.ThreadedHostNode):
    """Host node producing the simulated depth stream on its ``depth`` output."""

    def __init__(self):
        super().__init__()
        self.depth = self.createOutput()
        self._camera: SimDepthCamera | None = None

    def run(self):
        cam = self._camera
        try:
            self._stream(cam)
        finally:
            cam._finished.set()

    def _stream(self, cam: "SimDepthCamera") -> None:
        period = 1.0 / (cam.physics.fps * cam.time_scale)
        seq, sent = 0, 0
        next_time = time.monotonic()
        while self.isRunning() and not cam._stopping.is_set():
            if cam._link_down.is_set():
                if cam.queue is not None:
                    cam.queue.close()
                break
            delay = next_time - time.monotonic()
            if delay > 0 and cam._stopping.wait(delay):
                break
            next_time += period
            faults = cam.faults
            if faults.stall_after_frames is not None and sent == faults.stall_after_frames:
                sent += 1
                cam._stopping.wait(faults.stall_s / cam.time_scale)
                next_time = time.monotonic()
                continue
            stamp = datetime.timedelta(seconds=time.monotonic())
            seq += 1
            queue = cam.queue
            if queue is not None and queue.getSize() >= queue.getMaxSize() - 1:
                # The reader is behind: this frame is dropped here, as the full queue would,
                # and not rendered: a real OAK-D makes its frames on the device, so the host's
                # cores stay free for the station's work while nobody reads (the table moving,
                # registration, the model). Not in depthai's queue either: a frame dropped there
                # is freed under the queue's lock, and a frame made in Python needs the GIL to
                # be freed: with the reader holding the GIL and waiting for that lock, both
                # would wait for ever (seen in a bench run).
                continue
            angle = cam.table_angle()
            depth = cam.render(angle)
            cam.true_angles[seq] = angle
            if cam._rng.random() < faults.drop_probability:
                continue
            if cam._rng.random() < faults.zero_probability:
                depth = np.zeros_like(depth)
            self.depth.send(_img_frame(depth, seq, stamp))
            sent += 1


def _img_frame(depth: np.ndarray, seq: int, stamp: datetime.timedelta) -> dai.ImgFrame:
    frame = dai.ImgFrame()
    frame.setType(dai.ImgFrame.Type.RAW16)
    frame.setWidth(depth.shape[1])
    frame.setHeight(depth.shape[0])
    frame.setStride(depth.shape[1] * 2)
    frame.setData(np.ascontiguousarray(depth, dtype=np.uint16).view(np.uint8).ravel())
    frame.setSequenceNum(seq)
    frame.setTimestamp(stamp)
    frame.setTimestampDevice(stamp)
    frame.setInstanceNum(int(REFERENCE_SOCKET))
    return frame


@dataclass
class SimDepthCamera:
    """The simulated camera on the bench.

    ``table_angle`` returns the physical table angle (degrees), e.g. the firmware simulator's
    ``table_angle_deg``. After :meth:`start`, frames arrive on :attr:`queue` (a depthai
    ``MessageQueue`` with ``get()`` / ``tryGet()``); :attr:`calibration` is the device's
    ``CalibrationHandler``.
    """

    world: World
    table_angle: Callable[[], float]
    physics: DepthPhysics = field(default_factory=DepthPhysics)
    faults: CameraFaults = field(default_factory=CameraFaults)
    seed: int = 0
    queue_size: int = 4
    time_scale: float = 1.0

    def __post_init__(self):
        self.calibration = oak_d_calibration(self.physics)
        self.intrinsics = _intrinsics(self.physics, self.calibration)
        self._rng = np.random.default_rng(self.seed)
        self._render_lock = threading.Lock()
        self._geometry: tuple | None = None         # (angle, view_geometry) of the last frame
        self._stopping = threading.Event()
        self._finished = threading.Event()
        self._pipeline = None
        self.queue = None
        self.true_angles: dict[int, float] = {}   # sequence number -> physical angle rendered
        self._offline_until: float | None = None  # monotonic time the USB link is back
        self._link_down = threading.Event()

    def render(self, table_angle_deg: float, ideal: bool = False) -> np.ndarray:
        """One depth image (uint16 mm) at the given physical angle (thread-safe); the rays are
        cast once while the table stands at one angle (the frames of a view differ only by
        their noise)."""
        with self._render_lock:
            if self._geometry is None or self._geometry[0] != table_angle_deg:
                self._geometry = (table_angle_deg, view_geometry(
                    self.world, table_angle_deg, self.physics, self.intrinsics))
            return render_depth(self.world, table_angle_deg, self.physics, self.intrinsics,
                                self._rng, ideal, self._geometry[1])

    def start(self) -> "SimDepthCamera":
        """Open the device and start streaming; while its link is down (:meth:`disconnect`)
        a ``RuntimeError`` as depthai raises for a device it cannot find."""
        if self._offline_until is not None and time.monotonic() < self._offline_until:
            raise RuntimeError("No available devices (the simulated OAK-D is disconnected)")
        self._offline_until = None
        self._link_down.clear()
        self._pipeline = dai.Pipeline(createImplicitDevice=False)
        source = self._pipeline.create(_DepthSource)
        source._camera = self
        self.queue = source.depth.createOutputQueue(maxSize=self.queue_size, blocking=False)
        self._stopping.clear()
        self._finished.clear()
        self._pipeline.start()
        return self

    def disconnect(self, for_s: float) -> None:
        """The USB link drops: the stream ends and its queue is closed (a reader's ``get``
        raises ``MessageQueue.QueueException``); :meth:`start` fails for ``for_s`` camera
        seconds. The stream's own thread closes it: the pipeline is stopped by its reader
        (:meth:`stop`), never from another thread while a frame is being made."""
        self._offline_until = time.monotonic() + for_s / self.time_scale
        self._link_down.set()

    def stop(self) -> None:
        """Stop the stream. The host node's loop is let finish first: depthai's
        ``Pipeline.stop()`` joins node threads without releasing the GIL."""
        self._stopping.set()
        if self._pipeline is not None:
            self._finished.wait(timeout=10)
            self._pipeline.stop()
            self._pipeline = None

    def __enter__(self) -> "SimDepthCamera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
