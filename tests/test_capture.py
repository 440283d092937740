"""Capturing views from the simulated OAK-D through the same host code as the real one: frame
averaging with invalid pixels masked, bad frames re-captured, a stalled stream a clear error."""

import numpy as np
import pytest
from scipy.ndimage import maximum_filter, minimum_filter

from acquisition.camera import CaptureSettings, SimCamera, frame_from_imgframe
from acquisition.errors import CameraError, CameraTimeout
from hardware_sim.depth_camera import CameraFaults, DepthPhysics, SimDepthCamera
from hardware_sim.parts import make_part
from hardware_sim.world import World


def _camera(capture=CaptureSettings(frames=4, settle_s=0.0), **faults):
    sim = SimDepthCamera(World(make_part("stepped_block")), lambda: 20.0,
                         physics=DepthPhysics(fps=30.0), faults=CameraFaults(**faults))
    return SimCamera(sim, capture)


def test_a_view_averages_frames_and_its_noise_drops_as_root_n():
    with _camera(CaptureSettings(frames=1, settle_s=0.0)) as cam:
        single = [cam.capture_view() for _ in range(2)]
    with _camera(CaptureSettings(frames=8, settle_s=0.0)) as cam:
        averaged = [cam.capture_view() for _ in range(2)]

    # the noise of the part's faces: off its depth edges, where a frame's flying pixels (tens of
    # mm, one pixel in hundreds) would make the spread of a few pixels' luck (2.3-3.5 over seeds)
    depth = averaged[0].depth_mm
    valid = depth > 0
    span = maximum_filter(np.where(valid, depth, 0), 5) - minimum_filter(np.where(valid, depth, 1e9), 5)
    faces = minimum_filter(valid, 5) & (span < 20.0)

    def spread(views):
        a, b = views[0].depth_mm, views[1].depth_mm
        both = faces & (a > 0) & (b > 0)
        return np.std(a[both] - b[both]) / np.sqrt(2)

    ratio = spread(single) / spread(averaged)
    assert 2.5 < ratio < 3.2                  # √8 ≈ 2.83; 2.73-2.91 over eight camera seeds
    view = averaged[0]
    assert view.intrinsics[0, 0] == pytest.approx(440.0)
    assert len(view.sequences) == 8 and view.valid_count.max() == 8


def test_empty_frames_are_captured_again():
    cam = _camera(zero_probability=0.5)
    with cam:
        view = cam.capture_view()
    assert view.rejected_frames > 0 and len(view.sequences) == 4
    assert (view.depth_mm > 0).mean() > 0.02


def test_only_empty_frames_is_a_clear_error():
    with _camera(zero_probability=1.0) as cam:
        with pytest.raises(CameraError, match="valid depth: is the part in view"):
            cam.capture_view()


def test_stalled_stream_is_a_timeout_naming_the_cause():
    capture = CaptureSettings(frames=4, settle_s=0.0, frame_timeout_s=0.5)
    with _camera(capture, stall_after_frames=0, stall_s=5.0) as cam:
        with pytest.raises(CameraTimeout, match="no depth frame within 0.5 s"):
            cam.capture_view()


def test_dropped_frames_still_give_a_full_view():
    with _camera(drop_probability=0.3) as cam:
        view = cam.capture_view()
    assert len(view.sequences) == 4 and max(np.diff(view.sequences)) >= 1


def test_only_raw16_frames_are_depth():
    import depthai as dai
    frame = dai.ImgFrame()
    frame.setType(dai.ImgFrame.Type.GRAY8)
    with pytest.raises(CameraError, match="RAW16"):
        frame_from_imgframe(frame)
