"""Video in and out through PyAV: decoding one episode's span of an mp4 (AV1, H.264, any codec
FFmpeg decodes) and encoding frames the way LeRobot does (yuv420p, a short GOP)."""

from __future__ import annotations

from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np
import numpy.typing as npt

from patchmon.errors import DatasetError


def _av():
    try:
        import av
    except ImportError as exc:  # pragma: no cover - a dependency of patchmon
        raise DatasetError("LeRobot videos need PyAV (pip install 'av>=15,<16')") from exc
    return av


def decode_span(
    path: Path, t0: float, t1: float | None, *, fps: float
) -> Iterator[tuple[float, npt.NDArray[np.uint8]]]:
    """Frames of ``path`` whose time lies in ``[t0, t1)`` (half a frame of slack each side):
    ``(time - t0, (h, w, 3) uint8 RGB)`` in order. A missing or undecodable file is a
    :class:`DatasetError` naming it."""
    av = _av()
    if not path.is_file():
        raise DatasetError(f"{path} is missing: the LeRobot dataset is incomplete")
    half = 0.5 / fps
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise DatasetError(f"{path} holds no video stream")
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            if t0 > half:
                c.seek(int(max(t0 - half, 0.0) / s.time_base), stream=s, backward=True)
            for fr in c.decode(s):
                if fr.pts is None:
                    continue
                t = float(fr.pts * s.time_base)
                if t < t0 - half:
                    continue
                if t1 is not None and t >= t1 - half:
                    break
                yield t - t0, fr.to_ndarray(format="rgb24")
    except DatasetError:
        raise
    except Exception as exc:  # av.error.* (InvalidDataError, ...), OSError
        raise DatasetError(f"{path} could not be decoded ({exc}); the video is corrupt") from exc


class VideoEncoder:
    """Writes RGB frames to one mp4 (``codec``: ``h264`` through libx264 by default, or
    ``libsvtav1``; yuv420p; keyframe every ``gop`` frames — LeRobot's defaults are AV1 with
    g=2, crf=30)."""

    def __init__(
        self, path: Path, fps: float, *, codec: str = "libx264", gop: int = 2, crf: int = 23
    ) -> None:
        av = _av()
        self.path = path
        self._c = av.open(str(path), mode="w")
        rate = Fraction(fps).limit_denominator(1000)
        opts = {"g": str(gop), "crf": str(crf)}
        if codec == "libsvtav1":
            opts["preset"] = "12"
        self._s = self._c.add_stream(codec, rate=rate, options=opts)
        self._s.pix_fmt = "yuv420p"
        self._s.time_base = Fraction(1, int(round(float(rate) * 1000)))
        self._rate = rate
        self._n = 0
        self._opened = False

    def write(self, rgb: npt.NDArray[np.uint8]) -> None:
        av = _av()
        h, w = rgb.shape[:2]
        if not self._opened:
            self._s.width, self._s.height = w, h
            self._opened = True
        fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        fr.pts = int(round(self._n / float(self._rate) / self._s.time_base))
        fr.time_base = self._s.time_base
        self._n += 1
        for p in self._s.encode(fr):
            self._c.mux(p)

    def close(self) -> None:
        for p in self._s.encode():
            self._c.mux(p)
        self._c.close()


def codec_name(codec: str) -> str:
    """The stream codec LeRobot's info.json names for an encoder (``libx264`` → ``h264``)."""
    return {"libx264": "h264", "libopenh264": "h264", "libsvtav1": "av1", "libaom-av1": "av1"}.get(
        codec, codec
    )
