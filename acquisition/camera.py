"""Depth cameras: the depthai (OAK-D) backend and the simulated one, behind one host-side path.

Both deliver ``depthai.ImgFrame`` depth frames (RAW16, millimetres) through a depthai output queue
and describe the device with a ``depthai.CalibrationHandler``; everything from the frame onwards
(conversion, intrinsics, averaging a view, re-capturing bad frames) is :class:`QueueCamera`, the
same code for both. Only the OAK-D pipeline construction (:class:`DepthaiCamera.start`) needs a
device and is not exercised by the tests.
"""

from __future__ import annotations

import contextlib
import datetime
import time

import depthai as dai
import numpy as np

from .errors import CameraError, CameraLost, CameraTimeout
from .frames import CaptureSettings, DepthFrame, StereoSettings, View

__all__ = ["DepthFrame", "View", "CaptureSettings", "QueueCamera", "DepthaiCamera", "SimCamera",
           "frame_from_imgframe", "intrinsics_for"]

REFERENCE_SOCKET = dai.CameraBoardSocket.CAM_B   # depth is aligned to the left mono camera


def frame_from_imgframe(frame: dai.ImgFrame) -> DepthFrame:
    """Host-side conversion of a depthai RAW16 depth frame."""
    if frame.getType() != dai.ImgFrame.Type.RAW16:
        raise CameraError(f"expected a RAW16 depth frame, got {frame.getType()}")
    depth = np.asarray(frame.getFrame(), dtype=np.uint16)
    return DepthFrame(depth.copy(), int(frame.getSequenceNum()),
                      frame.getTimestamp().total_seconds())


@contextlib.contextmanager
def _stream_lost():
    """A closed queue (depthai closes a lost device's queues) as :class:`CameraLost`."""
    try:
        yield
    except (dai.MessageQueue.QueueException, RuntimeError) as exc:
        raise CameraLost(f"the camera's stream ended ({exc})") from exc


def intrinsics_for(calibration: dai.CalibrationHandler, width: int, height: int,
                   socket=REFERENCE_SOCKET) -> np.ndarray:
    """The reference camera's 3×3 intrinsics at the frame size (depthai scales them)."""
    return np.array(calibration.getCameraIntrinsics(socket, width, height), dtype=float)


class QueueCamera:
    """A depth camera seen through a depthai output queue (both backends).

    Subclasses set ``queue`` (a ``dai.MessageQueue``) and ``calibration`` in :meth:`start`.
    """

    backend = "queue"

    def __init__(self, capture: CaptureSettings = CaptureSettings()):
        self.capture = capture
        self.queue = None
        self.calibration: dai.CalibrationHandler | None = None
        self.reconnects = 0

    def start(self) -> "QueueCamera":
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def describe(self) -> dict:
        eeprom = self.calibration.getEepromData() if self.calibration else None
        return {"backend": self.backend,
                "product": eeprom.productName if eeprom else None,
                "board": eeprom.boardName if eeprom else None,
                "baseline_cm": self.calibration.getBaselineDistance() if self.calibration else None}

    def next_frame(self, timeout_s: float | None = None) -> DepthFrame:
        """The next frame from the queue, or :class:`CameraTimeout`."""
        timeout_s = self.capture.frame_timeout_s if timeout_s is None else timeout_s
        with _stream_lost():
            message = self.queue.get(datetime.timedelta(seconds=timeout_s))
        if message is None:
            raise CameraTimeout(f"no depth frame within {timeout_s:.1f} s: the stream stalled "
                                "(check the USB cable and power; a USB2 port may be too slow)")
        return frame_from_imgframe(message)

    def flush(self) -> None:
        """Drop the frames queued so far (taken while the table was moving)."""
        with _stream_lost():
            while self.queue.tryGet() is not None:
                pass

    def connect(self) -> "QueueCamera":
        """:meth:`start`, trying for ``reconnect_s`` while the device is not there yet (a link
        that dropped as the station connects), then :class:`CameraLost`."""
        try:
            return self.start()
        except (CameraError, RuntimeError):
            self.reconnect()
            return self

    def reconnect(self) -> None:
        """Open the camera again after its link dropped, trying for ``reconnect_s``."""
        deadline = time.monotonic() + self.capture.reconnect_s
        while True:
            try:
                self.stop()
                self.start()
                self.reconnects += 1
                return
            except (CameraError, RuntimeError) as exc:
                if time.monotonic() > deadline:
                    raise CameraLost(f"the camera went away and did not come back within "
                                     f"{self.capture.reconnect_s:.0f} s ({exc}); check its USB "
                                     "cable (a USB3 port, a powered hub) and resume the scan") from exc
                time.sleep(0.25)

    def capture_view(self) -> View:
        """Wait ``settle_s``, drop the frames exposed before, average ``frames`` good frames into
        one view. If the camera's link drops, it is opened again and the view captured from the
        start (no frame of a view comes from before the drop)."""
        try:
            return self._capture_view()
        except CameraLost:
            self.reconnect()
            return self._capture_view()

    def _capture_view(self) -> View:
        # a frame exposed before the table had settled may still be on its way (the device's
        # pipeline, or the host node rendering it): frames are taken by their exposure time
        # (depthai's host-synced steady clock, Python's monotonic one), not by their arrival
        settled = time.monotonic() + self.capture.settle_s
        time.sleep(self.capture.settle_s)
        self.flush()
        frames, rejected = [], 0
        while len(frames) < self.capture.frames:
            frame = self.next_frame()
            if frame.timestamp_s < settled:
                continue
            if frame.valid_fraction < self.capture.min_valid_fraction:
                rejected += 1
                if rejected > self.capture.max_retries:
                    raise CameraError(
                        f"{rejected} frames in a row with under "
                        f"{100 * self.capture.min_valid_fraction:.0f}% valid depth: is the part "
                        "in view, within the depth range, lit and not covered?")
                continue
            frames.append(frame)
        stack = np.stack([f.depth for f in frames]).astype(np.float32)
        valid = stack > 0
        count = valid.sum(axis=0)
        total = np.where(valid, stack, 0).sum(axis=0)
        keep = count >= max(1, int(np.ceil(self.capture.min_votes * len(frames))))
        mean = np.where(keep, total / np.maximum(count, 1), 0).astype(np.float32)
        h, w = mean.shape
        return View(mean, np.where(keep, count, 0).astype(np.uint8),
                    intrinsics_for(self.calibration, w, h), [f.sequence for f in frames],
                    [f.timestamp_s for f in frames], rejected)


class SimCamera(QueueCamera):
    """The simulated OAK-D of a :class:`hardware_sim.bench.SimulatedBench` (already streaming)."""

    backend = "sim"

    def __init__(self, sim_camera, capture: CaptureSettings = CaptureSettings()):
        super().__init__(capture)
        self._sim = sim_camera

    def start(self) -> "SimCamera":
        if self._sim.queue is None or self._sim.queue.isClosed():
            self._sim.start()
        self.queue, self.calibration = self._sim.queue, self._sim.calibration
        return self

    def stop(self) -> None:
        self._sim.stop()


class DepthaiCamera(QueueCamera):
    """A real OAK-D over USB: two mono cameras into StereoDepth, depth aligned to the left
    (reference) camera, intrinsics from the device's own calibration."""

    backend = "depthai"

    def __init__(self, stereo: StereoSettings = StereoSettings(),
                 capture: CaptureSettings = CaptureSettings(), device_id: str | None = None):
        super().__init__(capture)
        self.stereo, self.device_id = stereo, device_id
        self._pipeline = None

    def start(self) -> "DepthaiCamera":  # pragma: no cover - needs an attached OAK-D
        try:
            device = dai.Device(dai.DeviceInfo(self.device_id)) if self.device_id else dai.Device()
        except RuntimeError as exc:
            raise CameraError(f"no OAK-D found ({exc}); check the USB cable (USB3 port), and on "
                              "Linux the udev rule for Luxonis devices (03e7)") from exc
        pipeline = dai.Pipeline(device)
        w, h = self.stereo.resolution
        left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        stereo = pipeline.create(dai.node.StereoDepth)
        left.requestOutput((w, h), fps=self.stereo.fps).link(stereo.left)
        right.requestOutput((w, h), fps=self.stereo.fps).link(stereo.right)
        stereo.setDefaultProfilePreset(getattr(dai.node.StereoDepth.PresetMode, self.stereo.preset))
        stereo.setSubpixel(self.stereo.subpixel)
        stereo.setLeftRightCheck(self.stereo.left_right_check)
        stereo.setExtendedDisparity(self.stereo.extended_disparity)
        stereo.setDepthAlign(REFERENCE_SOCKET)
        self.queue = stereo.depth.createOutputQueue(maxSize=4, blocking=False)
        self.calibration = device.readCalibration()
        pipeline.start()
        self._pipeline = pipeline
        return self

    def stop(self) -> None:  # pragma: no cover - needs an attached OAK-D
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None
