"""CameraRig: the cell's cameras, each captured in its own thread, read as one set per tick.

::

    cfg = CamerasConfig.from_cell_toml("cells/lab.toml")     # None for a simulated cell
    with CameraRig(cfg) as rig:
        r = rig.read()             # now = the rig's clock (time.monotonic())
        r.top, r.wrist["left"]     # (H, W, 3) uint8 RGB, or None
        r.problems                 # {"top": "camera 'top' delivered nothing for 0.52 s ..."}

Guarantees: an image is returned for a tick only when it was grabbed within
``capture.tolerance_s`` of the tick's ``now``; otherwise that camera is None and
``problems[camera]`` says why (the monitor then fails safe and holds both arms). The same
image is never handed out once it is older than the tolerance. :meth:`CameraRig.read` never
raises for a camera that is late, dead, or a file that ended; it blocks for no longer than a
lock (or, for files played ``per_read``, the tolerance per camera). A camera that dies
mid-run is reopened every ``capture.retry_s`` seconds by its thread until it comes back or
the rig disconnects. Not guaranteed: that a live camera's picture is *fresh* when the device
keeps delivering the same picture with new timestamps (a frozen sensor), and exposure-time
accuracy of stamps (see :mod:`drivers.cameras._capture`).

Every time here (stamps, ``now``, the tolerance, the open timeout, retries, video pacing) is on
the rig's ``clock``: :data:`~patchmon.clock.SYSTEM_CLOCK` unless a test passes a simulated one.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

from drivers.cameras._capture import Grabber
from drivers.cameras.config_cameras import CamerasConfig
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, ImageArray
from patchmon.errors import DriverError, NotConnectedError

log = logging.getLogger(__name__)


class CaptureError(DriverError):
    """A camera of the rig failed in a way the rig cannot report as a missing image."""


class CameraOpenError(CaptureError):
    """A camera's source did not open at :meth:`CameraRig.connect`, or delivered no image in
    ``capture.open_timeout_s``. The message names the camera, its source and what to check."""


class CameraSizeError(CaptureError):
    """A camera delivers images of another aspect ratio than the cell TOML's width/height."""


@dataclass(frozen=True)
class CameraSet:
    """One synchronised set of images for one control tick.

    ``now``: the tick's time (the rig's clock, s). ``images[camera]``: ``(H, W, 3)`` uint8
    RGB (read-only) or None. ``stamps[camera]``: when that image was grabbed (same clock,
    ``|now - stamp| <= tolerance``) or None. ``problems[camera]``: why a camera is None (only
    cameras that are None appear).
    """

    now: float
    images: Mapping[str, ImageArray | None]
    stamps: Mapping[str, float | None]
    problems: Mapping[str, str]

    @property
    def top(self) -> ImageArray | None:
        """The top camera's image, or None."""
        return self.images.get("top")

    @property
    def wrist(self) -> dict[str, ImageArray | None]:
        """Each arm's wrist image (camera ``wrist_<arm>``), or None."""
        return {arm: self.images.get(f"wrist_{arm}") for arm in ARMS}

    @property
    def ok(self) -> bool:
        """Every camera delivered an image for this tick."""
        return not self.problems

    def problem(self) -> str:
        """Every problem in one line ("" when there is none)."""
        return "; ".join(self.problems[k] for k in sorted(self.problems))


class CameraRig:
    """The cameras of a cell (see the module docstring). Use as a context manager or call
    :meth:`connect` / :meth:`disconnect`. ``clock``: what every time of the rig is on."""

    def __init__(self, config: CamerasConfig, *, clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self.clock = clock
        self._grabbers: dict[str, Grabber] = {}
        self._connected = False
        self._missing: set[str] = set()

    @property
    def names(self) -> tuple[str, ...]:
        """The camera names, in the cell TOML's order."""
        return tuple(self.config.sources)

    @property
    def is_connected(self) -> bool:
        return self._connected

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Open every camera and start its capture thread; return once each delivered its
        first image.

        Raises :class:`CameraOpenError` (every failing camera named, with its source and what
        to check) or :class:`CameraSizeError`; on error no thread is left running.
        """
        if self._connected:
            raise CaptureError("the camera rig is already connected; disconnect() it first")
        cap = self.config.capture
        clock = self.clock
        self._grabbers = {n: Grabber(s, cap, clock) for n, s in self.config.sources.items()}
        for g in self._grabbers.values():
            g.start()
        deadline = clock.monotonic() + cap.open_timeout_s
        errors: list[str] = []
        size_errors: list[str] = []
        for name, g in self._grabbers.items():
            src = g.src.describe()
            if not g.wait_first(max(0.0, deadline - clock.monotonic())):
                errors.append(
                    f"camera {name!r} ({src}) opened but delivered no image within "
                    f"{cap.open_timeout_s:.1f} s; check that no other program uses it and "
                    "that its pixel format (capture.fourcc) is one it supports "
                    "(`v4l2-ctl -d DEVICE --list-formats-ext`)"
                )
            elif g.open_error is not None:
                errors.append(f"camera {name!r} could not be opened from {src}: {g.open_error}")
            elif g.size_error is not None:
                size_errors.append(g.size_error)
        if errors or size_errors:
            self._stop_all()
            if errors:
                raise CameraOpenError("; ".join(errors + size_errors))
            raise CameraSizeError("; ".join(size_errors))
        self._connected = True
        self._missing = set()
        log.info(
            "camera rig connected: %s (tolerance %.3f s)",
            ", ".join(f"{n}={g.src.describe()}" for n, g in self._grabbers.items()),
            cap.tolerance_s,
        )

    def disconnect(self) -> None:
        """Stop every capture thread (each joined within ``capture.stop_timeout_s``) and
        release the devices. Safe to call any number of times."""
        if not self._connected:
            return
        self._connected = False
        self._stop_all()
        log.info("camera rig disconnected")

    def _stop_all(self) -> None:
        timeout = self.config.capture.stop_timeout_s
        for g in self._grabbers.values():
            g.stop(timeout)

    def __enter__(self) -> CameraRig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ------------------------------------------------------------------ reading
    def read(self, now: float | None = None) -> CameraSet:
        """The images for a control tick at ``now`` (seconds on the rig's clock; default: now).
        Per camera the kept image nearest to ``now`` within ``capture.tolerance_s``,
        else None and a problem string. Never raises for a late or dead camera."""
        if not self._connected:
            raise NotConnectedError(
                "CameraRig.read() before connect() (or after disconnect()); call connect() "
                "first or use `with CameraRig(cfg) as rig:`"
            )
        t = self.clock.monotonic() if now is None else float(now)
        images: dict[str, ImageArray | None] = {}
        stamps: dict[str, float | None] = {}
        problems: dict[str, str] = {}
        for name, g in self._grabbers.items():
            p = g.pick(t)
            images[name], stamps[name] = p.image, p.stamp
            if p.problem is not None:
                problems[name] = p.problem
        self._log_transitions(problems)
        return CameraSet(t, images, stamps, problems)

    def _log_transitions(self, problems: Mapping[str, str]) -> None:
        now_missing = set(problems)
        for name in sorted(now_missing - self._missing):
            log.warning("%s; the monitor holds the arms until it is back", problems[name])
        for name in sorted(self._missing - now_missing):
            log.info("camera %r delivers images again", name)
        self._missing = now_missing

    def status(self) -> dict[str, dict[str, object]]:
        """Per camera: its capture state (``opening``/``ok``/``failed``/``ended``/``stopped``),
        its detail, images grabbed so far, and whether its thread runs (for a status page)."""
        return {
            n: {"state": g.state, "detail": g.detail, "frames": g.frames, "thread": g.alive}
            for n, g in self._grabbers.items()
        }


__all__ = ["CameraOpenError", "CameraRig", "CameraSet", "CameraSizeError", "CaptureError"]
