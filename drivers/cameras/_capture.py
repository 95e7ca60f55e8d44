"""One camera's capture thread: open the source, grab images, stamp them, keep a small ring.

Private to :mod:`drivers.cameras`; :class:`~drivers.cameras.rig.CameraRig` owns one
:class:`Grabber` per camera. The thread owns its ``cv2.VideoCapture`` (it opens, reads and
releases it; no other thread touches it), so a camera that hangs or dies cannot block the
control loop: the loop only ever takes a lock for a few microseconds to copy out a reference.

Clock: every image is stamped with the rig's clock (``time.monotonic()`` unless a test passes
a simulated one) taken right after ``grab()`` returned (before the image is decoded), i.e. when
the image reached this process. That lags the exposure by the device's and the driver's
latency (typically one to two frame periods for USB cameras); OpenCV gives no exposure
timestamp that is reliable across backends. A file played ``per_read`` has no capture time:
its image is stamped with the ``now`` of the read that took it. A file played at its frame
rate, the reopen retries and the tolerance are kept on the same clock.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import threading
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.cameras.config_cameras import CameraSource, CaptureSettings
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ImageArray

log = logging.getLogger(__name__)

ASPECT_TOLERANCE = 0.01
"""Relative aspect-ratio difference up to which a device's size is resized to the cell's."""
LIVE_READ_TIMEOUT_MS = 1000
"""How long one ``grab()`` of a device or stream is asked to block at most before it counts as
a failure (``CAP_PROP_READ_TIMEOUT_MSEC``; FFmpeg honours it, a backend that ignores it keeps
its own timeout, which only delays the failure report: the rig's reads never wait on it)."""

_API = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "gstreamer": cv2.CAP_GSTREAMER,
}


class OpenFailure(Exception):
    """A source could not be opened; the message says why (private, turned into a
    :class:`~drivers.cameras.rig.CameraOpenError` by the rig)."""


class SizeMismatch(Exception):
    """A device delivers images whose aspect ratio is not the cell's (private)."""


@dataclass(frozen=True)
class Pick:
    """What one camera contributes to one tick: the image (None when there is none within
    the tolerance), its stamp (the rig's clock, s), and why it is None."""

    image: ImageArray | None
    stamp: float | None
    problem: str | None


def to_rgb(frame: np.ndarray, width: int, height: int, name: str, warned: list[bool]) -> ImageArray:
    """An OpenCV image (BGR, BGRA or gray, any size) as ``(height, width, 3)`` uint8 RGB.

    A different size with the same aspect ratio (within :data:`ASPECT_TOLERANCE`) is resized
    (``INTER_AREA`` down, ``INTER_LINEAR`` up; logged once through ``warned``); another aspect
    ratio raises :class:`SizeMismatch` (resizing would break the cell's intrinsics).
    """
    if frame.dtype != np.uint8:
        frame = cv2.convertScaleAbs(frame)
    if frame.ndim == 2:
        rgb = cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    elif frame.shape[2] == 4:
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGRA2RGB)
    elif frame.shape[2] == 1:
        rgb = cv2.cvtColor(frame[:, :, 0], cv2.COLOR_GRAY2RGB)
    else:
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    if (w, h) != (width, height):
        want, got = width / height, w / h
        if abs(got - want) / want > ASPECT_TOLERANCE:
            raise SizeMismatch(
                f"camera {name!r} delivers {w}x{h} images but the cell TOML says "
                f"{width}x{height} (aspect {got:.3f} vs {want:.3f}); resizing would break the "
                f"camera's intrinsics: set cameras.{name}.width/height (and its intrinsics) to "
                f"the device's size, or set the device to {width}x{height}"
            )
        if not warned[0]:
            warned[0] = True
            log.warning(
                "camera %r delivers %dx%d images; resizing each to the cell's %dx%d "
                "(set the device or the cell TOML to one size to save the resize)",
                name,
                w,
                h,
                width,
                height,
            )
        interp = cv2.INTER_AREA if w > width else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (width, height), interpolation=interp)
    rgb = np.ascontiguousarray(rgb)
    rgb.flags.writeable = False
    return rgb


def open_capture(src: CameraSource, settings: CaptureSettings) -> cv2.VideoCapture:
    """Open ``src`` with OpenCV and apply the ``[capture]`` device settings.

    Raises :class:`OpenFailure` with what to check when it does not open."""
    backend = settings.backend
    if src.kind == "file":
        if not os.path.exists(src.source):
            raise OpenFailure(f"the video file {src.source} does not exist")
        if not os.path.isfile(src.source):
            raise OpenFailure(f"{src.source} is not a video file")
        api = cv2.CAP_FFMPEG if backend == "auto" else _API[backend]
        cap = cv2.VideoCapture(str(src.source), api)
        hint = "is it a video OpenCV's FFmpeg can decode (try `ffprobe FILE`)?"
    elif src.kind == "stream":
        api = cv2.CAP_FFMPEG if backend == "auto" else _API[backend]
        ms = int(settings.open_timeout_s * 1000)
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
            ms,
            cv2.CAP_PROP_READ_TIMEOUT_MSEC,
            LIVE_READ_TIMEOUT_MS,
        ]
        cap = cv2.VideoCapture(str(src.source), api, params)
        hint = "is the stream up and reachable from this machine?"
    else:
        target: int | str = src.source
        if src.kind == "device":
            path = str(src.source)
            if not os.path.exists(path):
                raise OpenFailure(
                    f"the device {path} does not exist; list the cameras with "
                    "`v4l2-ctl --list-devices` (package v4l-utils) and check the cable"
                )
            if not os.access(path, os.R_OK | os.W_OK):
                raise OpenFailure(
                    f"no permission to open {path}; add your user to the `video` group "
                    "(`sudo usermod -aG video $USER`, then log in again)"
                )
            real = os.path.realpath(path)
            m = re.fullmatch(r"/dev/video(\d+)", real)
            target = int(m.group(1)) if m else real
        linux = sys.platform.startswith("linux")
        api = (cv2.CAP_V4L2 if linux else cv2.CAP_ANY) if backend == "auto" else _API[backend]
        cap = cv2.VideoCapture(target, api)
        hint = (
            "check that it is plugged in and not used by another program, that you may open "
            "it (the `video` group), and which devices exist: `v4l2-ctl --list-devices`"
        )
    if not cap.isOpened():
        cap.release()
        raise OpenFailure(f"OpenCV could not open it; {hint}")
    if src.live:
        if settings.fourcc is not None:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*settings.fourcc))
        if src.kind != "stream":
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, src.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, src.height)
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, LIVE_READ_TIMEOUT_MS)
        if settings.buffer_size is not None:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, settings.buffer_size)
    return cap


class Grabber:
    """The capture thread of one camera (a daemon thread; see the module docstring).

    States: ``opening`` → ``ok`` (delivering) → ``failed`` (a live source stopped delivering;
    reopened every ``retry_s``) / ``ended`` (a video file reached its end, not looped) /
    ``stopped``. :meth:`pick` never blocks longer than the tolerance (``per_read`` files) or a
    lock (everything else). ``clock`` stamps the images and keeps every wait.
    """

    def __init__(
        self, src: CameraSource, settings: CaptureSettings, clock: Clock = SYSTEM_CLOCK
    ) -> None:
        self.src = src
        self.settings = settings
        self.clock = clock
        self.name = src.name
        self._per_read = src.kind == "file" and settings.video_rate == "per_read"
        self._ring: deque[tuple[float, ImageArray]] = deque(maxlen=settings.ring_size)
        self._cond = threading.Condition()
        self._pending: ImageArray | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._warned = [False]
        self.state = "opening"
        self.detail = ""
        self.open_error: str | None = None
        self.size_error: str | None = None
        self.frames = 0
        self.last_stamp: float | None = None
        self._thread = threading.Thread(target=self._run, name=f"camera-{src.name}", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread.start()

    def wait_first(self, timeout: float) -> bool:
        """Wait until the first image arrived or opening failed; False on timeout."""
        return self.clock.wait(self._first, timeout)

    def stop(self, timeout: float) -> bool:
        """Ask the thread to stop and join it; False if it did not end within ``timeout``."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        alive = self._thread.is_alive()
        if alive:
            log.warning(
                "camera %r: its capture thread did not stop within %.1f s (a blocking read); "
                "it is a daemon thread and ends with the process",
                self.name,
                timeout,
            )
        return not alive

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ reading
    def pick(self, now: float) -> Pick:
        """The image for a tick at ``now`` (the rig's clock, s): the kept image nearest to ``now``
        with ``|now - stamp| <= tolerance_s``, else None and why."""
        tol = self.settings.tolerance_s
        if self._per_read:
            return self._take(now, tol)
        with self._cond:
            ring = list(self._ring)
            state, detail = self.state, self.detail
        best: tuple[float, ImageArray] | None = None
        for stamp, img in ring:
            if abs(now - stamp) <= tol and (best is None or abs(now - stamp) < abs(now - best[0])):
                best = (stamp, img)
        if best is not None:
            return Pick(best[1], best[0], None)
        return Pick(None, None, self._problem(now, ring[-1][0] if ring else None, state, detail))

    def _take(self, now: float, tol: float) -> Pick:
        clock = self.clock
        deadline = clock.monotonic() + tol
        with self._cond:
            while self._pending is None and self.state in ("opening", "ok"):
                left = deadline - clock.monotonic()
                if left <= 0 or self._stop.is_set():
                    break
                clock.wait(self._cond, left)
            img, self._pending = self._pending, None
            state, detail = self.state, self.detail
            if img is not None:
                self.last_stamp = now
                self._cond.notify_all()
                return Pick(img, now, None)
        if state in ("opening", "ok"):
            return Pick(
                None,
                None,
                (
                    f"camera {self.name!r} had no next video frame decoded within the tolerance "
                    f"{tol:.2f} s"
                ),
            )
        return Pick(None, None, self._problem(now, self.last_stamp, state, detail))

    def _problem(self, now: float, newest: float | None, state: str, detail: str) -> str:
        tol = self.settings.tolerance_s
        where = f"camera {self.name!r} ({self.src.describe()})"
        if state == "ended":
            return f"{where} {detail}"
        if state == "failed":
            ago = f"; last image {now - newest:.2f} s ago" if newest is not None else ""
            return f"{where} {detail}{ago}"
        if state == "stopped":
            return f"{where} is not capturing (disconnected)"
        if newest is None:
            return f"camera {self.name!r} has delivered no image yet"
        age = now - newest
        if age >= 0:
            return f"camera {self.name!r} delivered nothing for {age:.2f} s (tolerance {tol:.2f} s)"
        return (
            f"camera {self.name!r} has no image within {tol:.2f} s of t={now:.3f}; its newest "
            f"is {-age:.2f} s later (is `now` on the rig's clock, time.monotonic() by default?)"
        )

    # ------------------------------------------------------------------ thread
    def _set(self, state: str, detail: str = "") -> None:
        with self._cond:
            self.state, self.detail = state, detail
            self._cond.notify_all()

    def _deliver(self, stamp: float, bgr: np.ndarray) -> None:
        try:
            rgb = to_rgb(bgr, self.src.width, self.src.height, self.name, self._warned)
        except SizeMismatch as exc:
            if self.frames == 0:
                self.size_error = str(exc)
                self._first.set()
            self._set("failed", f"rejected an image: {exc}")
            return
        with self._cond:
            if self._per_read:
                while self._pending is not None and not self._stop.is_set():
                    self._cond.wait(0.5)
                self._pending = rgb
            else:
                self._ring.append((stamp, rgb))
                self.last_stamp = stamp
            self.state, self.detail = "ok", ""
            self.frames += 1
            self._cond.notify_all()
        self._first.set()

    def _run(self) -> None:
        try:
            if self.src.live:
                self._run_live()
            else:
                self._run_file()
        except Exception as exc:  # a capture thread must never take the process down
            log.exception("camera %r: capture thread failed", self.name)
            self._set("failed", f"capture thread failed: {exc}")
        finally:
            if self.open_error is None and self.frames == 0:
                self._first.set()
            if self.state in ("opening", "ok"):
                self._set("stopped")

    def _open(self) -> cv2.VideoCapture | None:
        try:
            return open_capture(self.src, self.settings)
        except OpenFailure as exc:
            if self.frames == 0 and self.open_error is None:
                self.open_error = str(exc)
                self._first.set()
            else:
                self._set(
                    "failed",
                    f"cannot be reopened ({exc}); retrying every {self.settings.retry_s:.1f} s",
                )
            return None

    def _run_live(self) -> None:
        retry = self.settings.retry_s
        cap = self._open()
        if cap is None:
            return  # connect() reports the open error
        try:
            while not self._stop.is_set():
                if cap is None:
                    if self.clock.wait(self._stop, retry):
                        break
                    cap = self._open()
                    if cap is not None:
                        log.info("camera %r: reopened %s", self.name, self.src.describe())
                    continue
                if cap.grab():
                    stamp = self.clock.monotonic()
                    ok, bgr = cap.retrieve()
                    if ok and bgr is not None:
                        self._deliver(stamp, bgr)
                        continue
                if self._stop.is_set():
                    break
                log.warning(
                    "camera %r (%s) stopped delivering images; reopening every %.1f s",
                    self.name,
                    self.src.describe(),
                    retry,
                )
                self._set("failed", f"stopped delivering images; reopening every {retry:.1f} s")
                cap.release()
                cap = None
        finally:
            if cap is not None:
                cap.release()

    def _run_file(self) -> None:
        cap = self._open()
        if cap is None:
            return
        try:
            fps = cap.get(cv2.CAP_PROP_FPS)
            if not (math.isfinite(fps) and 0 < fps <= 1000):
                fps = self.src.rate_hz
            period = 1.0 / fps
            clock = self.clock
            k = 0  # frames delivered since t0
            t0 = clock.monotonic()
            in_file = 0
            while not self._stop.is_set():
                if not self._per_read:
                    due = t0 + k * period
                    delay = due - clock.monotonic()
                    if delay > 0 and clock.wait(self._stop, delay):
                        break
                    # behind by more than a frame: drop frames, as a camera would
                    while clock.monotonic() - (t0 + (k + 1) * period) > 0 and cap.grab():
                        k += 1
                        in_file += 1
                ok = cap.grab()
                stamp = clock.monotonic()
                bgr = cap.retrieve()[1] if ok else None
                if bgr is None:
                    if self.settings.loop_video and in_file > 0:
                        cap.release()
                        cap = self._open()
                        if cap is None:
                            return
                        t0, k, in_file = t0 + k * period, 0, 0
                        continue
                    self._set(
                        "ended",
                        f"video file ended after {self.frames} frame(s) "
                        "(set capture.loop_video = true to loop it)",
                    )
                    if self.frames == 0 and self.open_error is None:
                        self.open_error = "the video file has no frame OpenCV can decode"
                    return
                self._deliver(stamp, bgr)
                k += 1
                in_file += 1
        finally:
            if cap is not None:
                cap.release()
