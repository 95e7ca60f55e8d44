"""Camera capture configuration, read from the cell TOML.

The cell TOML (``patchmon/cells/*.toml``) already describes each camera's intrinsics and size
in its ``[cameras.<name>]`` table. A real cell adds where the pictures come from::

    [cameras.top]
    source = 0                          # a device index, or
    # source = "/dev/video2"            # a device path (also /dev/v4l/by-id/...), or
    # source = "recordings/top.avi"     # a video file (relative: beside the TOML), or
    # source = "rtsp://10.0.0.5/top"    # a stream URL (anything with "://")
    width = 640                         # the size images are delivered at (cell.py reads it)
    height = 480

    [capture]                           # optional; every key has a default
    tolerance_s = 0.10
    fourcc = "MJPG"
    buffer_size = 1
    loop_video = false
    video_rate = "realtime"             # or "per_read"

``patchmon/cell.py`` ignores ``source`` and keeps ``[capture]`` in ``CellConfig.extras``; this
module reads the raw TOML itself. See :class:`CaptureSettings` for every ``[capture]`` key.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from patchmon.cell import read_cell_toml
from patchmon.errors import ConfigError

SourceKind = Literal["index", "device", "file", "stream"]
VideoRate = Literal["realtime", "per_read"]
VIDEO_RATES: tuple[str, ...] = ("realtime", "per_read")
BACKENDS: tuple[str, ...] = ("auto", "any", "v4l2", "ffmpeg", "gstreamer")
CAMERA_NAMES: tuple[str, ...] = ("top", "wrist_left", "wrist_right")
"""The cameras the monitor needs: the top view and one wrist camera per arm (``wrist_<arm>``)."""


class CameraConfigError(ConfigError):
    """The camera part of a cell TOML is invalid (a bad ``source``, an unknown ``[capture]``
    key, a camera without a source...)."""


@dataclass(frozen=True)
class CameraSource:
    """One camera to capture from.

    ``name``: the camera's name in the cell TOML (``top``, ``wrist_left``, ``wrist_right``).
    ``source``: a device index (int), a device path, a video file (absolute, resolved), or a
    stream URL. ``kind``: which of those it is. ``width``/``height``: the size (px) images are
    delivered at, from the cell TOML (its intrinsics are for this size). ``rate_hz``: the
    camera's nominal frame rate (the pace of a video file whose own fps is unknown).
    """

    name: str
    source: int | str
    kind: SourceKind
    width: int
    height: int
    rate_hz: float = 30.0

    @property
    def arm(self) -> str | None:
        """The arm a wrist camera rides on (``wrist_left`` → ``left``), None for the others."""
        if self.name.startswith("wrist_"):
            return self.name[len("wrist_") :]
        return None

    @property
    def live(self) -> bool:
        """A device or stream (retried when it fails), as opposed to a finite video file."""
        return self.kind != "file"

    def describe(self) -> str:
        """The source as a user wrote it, for messages."""
        return str(self.source) if self.kind != "index" else f"device index {self.source}"

    @staticmethod
    def parse(
        name: str, raw: object, width: int, height: int, *, base_dir: Path, rate_hz: float = 30.0
    ) -> CameraSource:
        """A source from its TOML value (``int``, device path, file path or URL); relative
        file paths are resolved against ``base_dir`` (the TOML's folder). Files are not
        checked here: a missing one is reported at :meth:`CameraRig.connect`."""
        where = f"cameras.{name}.source"
        if isinstance(raw, bool) or not isinstance(raw, int | str):
            raise CameraConfigError(
                f"{where} must be a device index (0, 1...), a device path (/dev/video0), a "
                f"video file path or a stream URL; got {raw!r}"
            )
        if isinstance(raw, int):
            if raw < 0:
                raise CameraConfigError(f"{where} = {raw}: a device index is 0 or more")
            return CameraSource(name, raw, "index", width, height, rate_hz)
        text = raw.strip()
        if not text:
            raise CameraConfigError(f"{where} is empty; give a device index, path or file")
        if text.isdigit():
            return CameraSource(name, int(text), "index", width, height, rate_hz)
        if "://" in text:
            return CameraSource(name, text, "stream", width, height, rate_hz)
        if text.startswith("/dev/"):
            return CameraSource(name, text, "device", width, height, rate_hz)
        path = Path(text).expanduser()
        if not path.is_absolute():
            path = base_dir / path
        return CameraSource(name, str(path.resolve()), "file", width, height, rate_hz)


@dataclass(frozen=True)
class CaptureSettings:
    """The optional ``[capture]`` table of the cell TOML (all cameras share it)."""

    tolerance_s: float = 0.10
    """A camera's image counts for a tick at ``now`` only when ``|now - stamp| <= tolerance_s``
    (s); otherwise the camera is ``None`` with a problem string."""
    ring_size: int = 4
    """Images kept per camera to pick the nearest from."""
    fourcc: str | None = None
    """Pixel format asked of a device, e.g. ``"MJPG"`` or ``"YUYV"`` (None: its default)."""
    buffer_size: int | None = None
    """Frames the device driver queues (``1``: the lowest latency; None: the backend's)."""
    backend: str = "auto"
    """OpenCV capture API (``auto``: V4L2 for devices, FFmpeg for files and streams)."""
    loop_video: bool = False
    """A video file restarts at its end instead of reporting "ended"."""
    video_rate: VideoRate = "realtime"
    """``"realtime"``: a file plays at its own fps like a camera; ``"per_read"``: each
    :meth:`CameraRig.read` takes the file's next frame (a dry run slower than real time still
    sees every frame)."""
    open_timeout_s: float = 5.0
    """How long :meth:`CameraRig.connect` waits for each camera's first image."""
    retry_s: float = 1.0
    """Pause between attempts to reopen a camera that failed mid-run."""
    stop_timeout_s: float = 2.0
    """How long :meth:`CameraRig.disconnect` waits for each thread."""

    def __post_init__(self) -> None:
        for key in ("tolerance_s", "open_timeout_s", "retry_s", "stop_timeout_s"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise CameraConfigError(f"capture.{key} must be a number of seconds, got {v!r}")
            if v <= 0:
                raise CameraConfigError(f"capture.{key} must be > 0 s, got {v!r}")
            object.__setattr__(self, key, float(v))
        if isinstance(self.ring_size, bool) or not isinstance(self.ring_size, int):
            raise CameraConfigError(f"capture.ring_size must be an integer, got {self.ring_size!r}")
        if not 1 <= self.ring_size <= 64:
            raise CameraConfigError(f"capture.ring_size must be 1..64, got {self.ring_size}")
        if self.fourcc is not None and (not isinstance(self.fourcc, str) or len(self.fourcc) != 4):
            raise CameraConfigError(
                f'capture.fourcc must be four characters such as "MJPG" or "YUYV", '
                f"got {self.fourcc!r}"
            )
        if self.buffer_size is not None and (
            isinstance(self.buffer_size, bool)
            or not isinstance(self.buffer_size, int)
            or self.buffer_size < 1
        ):
            raise CameraConfigError(
                f"capture.buffer_size must be a positive integer, got {self.buffer_size!r}"
            )
        if self.backend not in BACKENDS:
            raise CameraConfigError(
                f"capture.backend must be one of {', '.join(BACKENDS)}; got {self.backend!r}"
            )
        if not isinstance(self.loop_video, bool):
            raise CameraConfigError(
                f"capture.loop_video must be true or false, got {self.loop_video!r}"
            )
        if self.video_rate not in VIDEO_RATES:
            raise CameraConfigError(
                f"capture.video_rate must be one of {', '.join(VIDEO_RATES)}; "
                f"got {self.video_rate!r}"
            )

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any], *, where: str = "[capture]") -> CaptureSettings:
        """Settings from a TOML table; an unknown key is an error that lists the valid ones."""
        if not isinstance(raw, Mapping):
            raise CameraConfigError(f"{where} must be a table of settings, got {raw!r}")
        valid = cls.keys()
        unknown = [k for k in raw if k not in valid]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, valid, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise CameraConfigError(
                f"{where}: unknown key {', '.join(hints)}; valid keys: {', '.join(valid)}"
            )
        return cls(**dict(raw))


@dataclass(frozen=True)
class CamerasConfig:
    """Every camera of a cell with its source, and the shared capture settings.

    ``sources``: by camera name. ``capture``: the ``[capture]`` table. ``path``: the cell
    TOML it came from (None when built in code).
    """

    sources: dict[str, CameraSource]
    capture: CaptureSettings = field(default_factory=CaptureSettings)
    path: Path | None = None

    def __post_init__(self) -> None:
        if not self.sources:
            raise CameraConfigError("CamerasConfig needs at least one camera source")

    @staticmethod
    def from_cell_toml(path: Path | str) -> CamerasConfig | None:
        """The cameras of a cell TOML, or None when no ``[cameras.<name>]`` table has a
        ``source`` (a simulated cell). A cell that gives some cameras a source must give one
        to each of ``top``, ``wrist_left`` and ``wrist_right``."""
        path = Path(path)
        raw = read_cell_toml(path, error=CameraConfigError)
        try:
            return CamerasConfig.from_mapping(raw, base_dir=path.parent.resolve(), path=path)
        except CameraConfigError as exc:
            raise CameraConfigError(f"{path}: {exc}") from exc

    @staticmethod
    def from_mapping(
        raw: Mapping[str, Any], *, base_dir: Path, path: Path | None = None
    ) -> CamerasConfig | None:
        """:meth:`from_cell_toml` on an already parsed TOML document."""
        cams = raw.get("cameras", {})
        if not isinstance(cams, Mapping):
            raise CameraConfigError("[cameras] must be a table of camera tables")
        sources: dict[str, CameraSource] = {}
        for name, table in cams.items():
            if not isinstance(table, Mapping):
                raise CameraConfigError(f"cameras.{name} must be a table")
            for key in table:
                if key != "source" and difflib.get_close_matches(key, ["source"], cutoff=0.7):
                    raise CameraConfigError(
                        f"cameras.{name}: unknown key {key!r} (did you mean 'source'?)"
                    )
            if "source" not in table:
                continue
            width, height = _size(name, table)
            rate = table.get("rate_hz", 30.0)
            if isinstance(rate, bool) or not isinstance(rate, int | float) or not rate > 0:
                raise CameraConfigError(f"cameras.{name}.rate_hz must be > 0, got {rate!r}")
            sources[name] = CameraSource.parse(
                name, table["source"], width, height, base_dir=base_dir, rate_hz=float(rate)
            )
        capture_raw = raw.get("capture")
        if not sources:
            if capture_raw is not None:
                raise CameraConfigError(
                    "[capture] is given but no [cameras.<name>] table has a `source`; add "
                    "`source = ...` to each camera (or drop [capture] for a simulated cell)"
                )
            return None
        missing = [n for n in CAMERA_NAMES if n not in sources]
        if missing:
            have = ", ".join(sorted(sources))
            raise CameraConfigError(
                f"camera(s) {', '.join(missing)} have no `source` while {have} do; the monitor "
                f"needs every one of {', '.join(CAMERA_NAMES)} (add `source = ...` to "
                f"[cameras.{missing[0]}])"
            )
        capture = (
            CaptureSettings.from_mapping(capture_raw)
            if capture_raw is not None
            else CaptureSettings()
        )
        return CamerasConfig(sources=sources, capture=capture, path=path)


def _size(name: str, table: Mapping[str, Any]) -> tuple[int, int]:
    try:
        w, h = table["width"], table["height"]
    except KeyError as exc:
        raise CameraConfigError(
            f"cameras.{name} has a source but no {exc.args[0]}; give the image size its "
            "intrinsics are for (width = 640, height = 480)"
        ) from None
    for key, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise CameraConfigError(f"cameras.{name}.{key} must be a positive integer, got {v!r}")
    return int(w), int(h)


__all__ = [
    "BACKENDS",
    "CAMERA_NAMES",
    "CameraConfigError",
    "CameraSource",
    "CamerasConfig",
    "CaptureSettings",
    "VIDEO_RATES",
]
