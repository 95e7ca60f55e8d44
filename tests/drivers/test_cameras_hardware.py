"""CameraRig on a real camera. Skipped unless ``PATCHMON_CAMERA`` names one::

    PATCHMON_CAMERA=/dev/video0 pytest -q -p no:cacheprovider tests/drivers/test_cameras_hardware.py
    PATCHMON_CAMERA=0 PATCHMON_CAMERA_SIZE=1280x720 PATCHMON_CAMERA_FOURCC=MJPG pytest ...

``PATCHMON_CAMERA``: a device index or path (``/dev/v4l/by-id/...`` works). ``PATCHMON_CAMERA_SIZE``
(default ``640x480``): the size to ask the device for and to deliver. ``PATCHMON_CAMERA_FOURCC``
(optional): pixel format, e.g. ``MJPG``. List cameras and their formats with
``v4l2-ctl --list-devices`` and ``v4l2-ctl -d /dev/video0 --list-formats-ext``.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.cameras import CameraRig, CamerasConfig, CameraSource, CaptureSettings

DEVICE = os.environ.get("PATCHMON_CAMERA")
pytestmark = pytest.mark.skipif(
    not DEVICE,
    reason="no camera: set PATCHMON_CAMERA=/dev/video0 (or an index) to run the hardware test",
)


def _config() -> CamerasConfig:
    w, _, h = os.environ.get("PATCHMON_CAMERA_SIZE", "640x480").partition("x")
    src = CameraSource.parse("top", DEVICE, int(w), int(h), base_dir=Path.cwd())
    fourcc = os.environ.get("PATCHMON_CAMERA_FOURCC") or None
    return CamerasConfig({"top": src}, CaptureSettings(tolerance_s=0.1, fourcc=fourcc))


def test_a_real_camera_delivers_fresh_rgb_images_at_30_hz_and_stops() -> None:
    cfg = _config()
    src = cfg.sources["top"]
    with CameraRig(cfg) as rig:
        sets = []
        for _ in range(60):  # 2 s at 30 Hz
            sets.append(rig.read())
            time.sleep(1 / 30)
    ok = [r for r in sets if r.top is not None]
    assert len(ok) >= 0.9 * len(sets), [r.problems for r in sets if r.top is None][:3]
    for r in ok:
        assert r.top.shape == (src.height, src.width, 3) and r.top.dtype == np.uint8
        assert 0 <= r.now - r.stamps["top"] <= 0.1
    stamps = sorted({r.stamps["top"] for r in ok})
    assert len(stamps) >= 20, "the camera delivered fewer than 10 images per second"
    # sensor noise: two images a second apart are never bit-identical on a live camera
    assert not np.array_equal(ok[0].top, ok[-1].top), "the camera repeats one picture"
    assert not [t for t in threading.enumerate() if t.name == "camera-top" and t.is_alive()]
