"""Cameras of a real cell: OpenCV capture of the top and wrist cameras, each in its own
thread, read as one synchronised set per control tick (see :mod:`drivers.cameras.rig`).

Sources (device index, device path, stream URL or video file) and the ``[capture]`` settings
come from the cell TOML (:mod:`drivers.cameras.config_cameras`). Not a cell driver itself: the
Piper driver (and any other real cell) owns a :class:`CameraRig` beside its arms.
"""

from drivers.cameras.config_cameras import (
    CAMERA_NAMES,
    CameraConfigError,
    CamerasConfig,
    CameraSource,
    CaptureSettings,
)
from drivers.cameras.rig import (
    CameraOpenError,
    CameraRig,
    CameraSet,
    CameraSizeError,
    CaptureError,
)

__all__ = [
    "CAMERA_NAMES",
    "CameraConfigError",
    "CameraOpenError",
    "CameraRig",
    "CameraSet",
    "CameraSizeError",
    "CameraSource",
    "CamerasConfig",
    "CaptureError",
    "CaptureSettings",
]
