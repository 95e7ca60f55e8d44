"""CameraRig against real OpenCV capture of real video files (written with cv2.VideoWriter in
the test's tmp dir; FFV1, lossless, so a frame's pixels come back exactly).

Each frame encodes which camera it is and its index: the left half is the camera's tag
colour (RGB, so a BGR/RGB swap shows), the right half is grey level ``16 + 4 * index``.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.cameras import (
    CameraOpenError,
    CameraRig,
    CamerasConfig,
    CameraSet,
    CameraSizeError,
    CameraSource,
    CaptureSettings,
)
from patchmon.contracts import ArmState, Frame, PolicyContext
from patchmon.errors import DriverError, NotConnectedError, PatchmonError

W, H = 64, 48
TAGS = {"top": (200, 30, 40), "wrist_left": (30, 200, 40), "wrist_right": (40, 30, 200)}
"""RGB tag colour per camera."""


def write_video(
    path: Path, n: int, fps: float, *, size: tuple[int, int] = (W, H), tag=(200, 30, 40)
) -> Path:
    """``n`` frames at ``fps``; frame k: left half ``tag`` (RGB), grey 16 + 4k (k < 60)."""
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))
    assert out.isOpened(), "OpenCV cannot write FFV1 here"
    for k in range(n):
        img = np.empty((h, w, 3), np.uint8)
        img[:, : w // 2] = tag[::-1]  # BGR for OpenCV
        img[:, w // 2 :] = 16 + 4 * k
        out.write(img)
    out.release()
    return path


def index_of(img: np.ndarray) -> int:
    """The frame index encoded in an image."""
    return round((int(img[H // 2, -4, 1]) - 16) / 4)


def rig_config(
    tmp_path: Path, fps: dict[str, float], n: dict[str, int], **capture
) -> CamerasConfig:
    sources = {}
    for name in TAGS:
        path = write_video(tmp_path / f"{name}.avi", n[name], fps[name], tag=TAGS[name])
        sources[name] = CameraSource(name, str(path), "file", W, H)
    return CamerasConfig(sources, CaptureSettings(**capture))


def camera_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("camera-") and t.is_alive()]


@pytest.fixture(autouse=True)
def _no_thread_left_behind():
    yield
    deadline = time.monotonic() + 2.0
    while camera_threads() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not camera_threads(), "a camera thread outlived its rig"


def read_for(rig: CameraRig, seconds: float, period: float) -> list[CameraSet]:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        out.append(rig.read())
        time.sleep(period)
    return out


def test_three_cameras_give_one_synced_rgb_set_per_tick(tmp_path: Path) -> None:
    cfg = rig_config(tmp_path, dict.fromkeys(TAGS, 30.0), dict.fromkeys(TAGS, 24), tolerance_s=0.2)
    with CameraRig(cfg) as rig:
        sets = read_for(rig, 0.5, 0.04)
    assert len(sets) >= 6
    seen = set()
    for r in sets:
        assert r.ok, r.problems
        assert r.problem() == ""
        for name in TAGS:
            img = r.images[name]
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            assert tuple(int(v) for v in img[H // 2, 4]) == TAGS[name]  # RGB, not BGR
            assert not img.flags.writeable
            assert abs(r.now - r.stamps[name]) <= 0.2
        assert r.top is r.images["top"]
        assert r.wrist["left"] is r.images["wrist_left"]
        assert r.wrist["right"] is r.images["wrist_right"]
        idx = [index_of(r.images[n]) for n in TAGS]
        assert max(idx) - min(idx) <= 2, f"cameras out of step: {idx}"
        seen.add(idx[0])
    assert len(seen) >= 5, "the images did not advance with time"


def test_a_slow_camera_goes_none_past_the_tolerance_never_reused(tmp_path: Path) -> None:
    """Top at 4 fps (one image every 0.25 s), tolerance 0.08 s, read at ~50 Hz: between its
    images the top camera is None with a problem; no image is handed out older than 0.08 s."""
    fps = {"top": 4.0, "wrist_left": 30.0, "wrist_right": 30.0}
    cfg = rig_config(
        tmp_path, fps, {"top": 4, "wrist_left": 30, "wrist_right": 30}, tolerance_s=0.08
    )
    with CameraRig(cfg) as rig:
        sets = read_for(rig, 0.7, 0.02)
    top_ok = [r for r in sets if r.top is not None]
    top_none = [r for r in sets if r.top is None]
    assert top_ok and top_none
    for r in top_ok:
        assert r.now - r.stamps["top"] <= 0.08
    for r in top_none:
        assert r.stamps["top"] is None
        assert "camera 'top' delivered nothing for" in r.problems["top"]
        assert "(tolerance 0.08 s)" in r.problems["top"]
    # the other cameras keep delivering meanwhile (a load spike may starve one read)
    assert sum(r.wrist["left"] is not None for r in top_none) >= 0.8 * len(top_none)
    # each top image is served for at most the tolerance (plus one read period) after its stamp
    by_index: dict[int, list[float]] = {}
    for r in top_ok:
        by_index.setdefault(index_of(r.top), []).append(r.now)
    assert len(by_index) >= 2, "the slow camera never delivered a second image"
    for times in by_index.values():
        assert max(times) - min(times) <= 0.08 + 0.03


def test_a_missing_source_is_a_clear_error_at_connect(tmp_path: Path) -> None:
    good = write_video(tmp_path / "good.avi", 5, 30.0)
    srcs = {
        "top": CameraSource("top", str(tmp_path / "nope.avi"), "file", W, H),
        "wrist_left": CameraSource("wrist_left", str(good), "file", W, H),
        "wrist_right": CameraSource("wrist_right", "/dev/video97", "device", W, H),
    }
    rig = CameraRig(CamerasConfig(srcs))
    with pytest.raises(CameraOpenError) as err:
        rig.connect()
    msg = str(err.value)
    assert f"camera 'top' could not be opened from {tmp_path / 'nope.avi'}" in msg
    assert "does not exist" in msg
    assert "camera 'wrist_right' could not be opened from /dev/video97" in msg
    assert "v4l2-ctl --list-devices" in msg
    assert "wrist_left" not in msg
    assert isinstance(err.value, DriverError) and isinstance(err.value, PatchmonError)
    assert not rig.is_connected
    with pytest.raises(NotConnectedError, match="before connect"):
        rig.read()


def test_a_device_index_that_does_not_open(tmp_path: Path) -> None:
    srcs = {"top": CameraSource("top", 63, "index", W, H)}
    with pytest.raises(
        CameraOpenError, match=r"camera 'top' could not be opened from device index 63"
    ):
        CameraRig(CamerasConfig(srcs, CaptureSettings(open_timeout_s=2.0))).connect()


def test_a_file_that_is_not_a_video(tmp_path: Path) -> None:
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all" * 100)
    srcs = {"top": CameraSource("top", str(junk), "file", W, H)}
    with pytest.raises(CameraOpenError, match="camera 'top' could not be opened from"):
        CameraRig(CamerasConfig(srcs)).connect()


def test_a_video_that_ends_goes_none_with_ended_and_joins(tmp_path: Path) -> None:
    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(
        tmp_path, fps, {"top": 6, "wrist_left": 59, "wrist_right": 59}, tolerance_s=0.06
    )
    rig = CameraRig(cfg)
    rig.connect()
    try:
        time.sleep(0.45)  # top's 6 frames last 0.2 s
        r = rig.read()
        assert r.top is None and r.wrist["left"] is not None
        assert "ended after 6 frame(s)" in r.problems["top"]
        assert "loop_video" in r.problems["top"]
        assert rig.status()["top"]["state"] == "ended"
    finally:
        t0 = time.monotonic()
        rig.disconnect()
        took = time.monotonic() - t0
    assert took < 1.0
    assert not camera_threads()
    assert all(not s["thread"] for s in rig.status().values())
    rig.disconnect()  # idempotent
    with pytest.raises(NotConnectedError):
        rig.read()


def test_loop_video_keeps_delivering_past_the_end(tmp_path: Path) -> None:
    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(tmp_path, fps, dict.fromkeys(TAGS, 5), tolerance_s=0.1, loop_video=True)
    with CameraRig(cfg) as rig:
        sets = read_for(rig, 0.5, 0.03)
    assert all(r.ok for r in sets[1:]), [r.problems for r in sets if not r.ok]
    idx = [index_of(r.top) for r in sets]
    assert max(idx) == 4 and any(b < a for a, b in zip(idx, idx[1:], strict=False)), idx


def test_per_read_delivers_every_frame_in_order_then_ends(tmp_path: Path) -> None:
    """video_rate = "per_read": one new frame per read() however slow the reads are."""
    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(tmp_path, fps, dict.fromkeys(TAGS, 5), tolerance_s=0.2, video_rate="per_read")
    with CameraRig(cfg) as rig:
        got = []
        for _ in range(5):
            r = rig.read()
            assert r.ok, r.problems
            assert all(r.stamps[n] == r.now for n in TAGS)
            got.append([index_of(r.images[n]) for n in TAGS])
            time.sleep(0.07)  # two frame periods: real-time playback would skip frames
        last = rig.read()
    assert got == [[k, k, k] for k in range(5)]
    assert last.top is None and "ended after 5 frame(s)" in last.problems["top"]


def test_a_live_source_that_dies_is_none_and_retried_until_it_is_back(tmp_path: Path) -> None:
    """A stream (a file:// URL through FFmpeg, the one live source that runs here) that stops
    delivering: None + problem, the thread reopens it every retry_s; while its source is gone
    the problem says it cannot be reopened; once back, it delivers again. Nothing raises."""
    path = write_video(tmp_path / "cam.avi", 10, 30.0)
    src = CameraSource.parse("top", f"file://{path}", W, H, base_dir=tmp_path)
    assert src.kind == "stream"
    cfg = CamerasConfig({"top": src}, CaptureSettings(tolerance_s=0.05, retry_s=0.3))
    with CameraRig(cfg) as rig:
        time.sleep(0.1)  # the stream runs dry at once (no pacing): 10 frames, then nothing
        r = rig.read()
        assert (
            r.top is None
            and "stopped delivering images; reopening every 0.3 s" in r.problems["top"]
        )
        path.rename(tmp_path / "gone.avi")
        time.sleep(0.7)
        r = rig.read()
        assert r.top is None and "cannot be reopened" in r.problems["top"]
        frames = rig.status()["top"]["frames"]
        (tmp_path / "gone.avi").rename(path)
        time.sleep(0.7)
        assert rig.status()["top"]["frames"] > frames, "the camera was not reopened"
        assert rig.status()["top"]["thread"]


def test_same_aspect_is_resized_and_logged_once(tmp_path: Path, caplog) -> None:
    big = write_video(tmp_path / "big.avi", 10, 30.0, size=(2 * W, 2 * H), tag=TAGS["top"])
    cfg = CamerasConfig({"top": CameraSource("top", str(big), "file", W, H)})
    with caplog.at_level(logging.WARNING, logger="drivers.cameras"), CameraRig(cfg) as rig:
        sets = read_for(rig, 0.2, 0.03)
    assert all(r.top.shape == (H, W, 3) for r in sets if r.top is not None)
    assert tuple(int(v) for v in sets[0].top[H // 2, 4]) == TAGS["top"]
    resized = [m for m in caplog.messages if "resizing each to the cell's 64x48" in m]
    assert len(resized) == 1, caplog.messages


def test_another_aspect_ratio_is_rejected_at_connect(tmp_path: Path) -> None:
    square = write_video(tmp_path / "square.avi", 5, 30.0, size=(W, W))
    cfg = CamerasConfig({"top": CameraSource("top", str(square), "file", W, H)})
    with pytest.raises(
        CameraSizeError, match=r"delivers 64x64 images but the cell TOML says 64x48"
    ):
        CameraRig(cfg).connect()


def test_a_missing_top_image_makes_the_monitor_and_router_hold(tmp_path: Path) -> None:
    """End to end from the camera layer: a CameraRig set whose top camera ended goes into a
    real Frame; the real "none" monitor's missing-camera check fails safe and the real router
    holds both arms. The same frame with every image present runs (so this can fail)."""
    from monitor.base import NullMonitor
    from patchmon.skills import SkillLibrary
    from router.availability import RobotState
    from router.router import Router

    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(
        tmp_path, fps, {"top": 3, "wrist_left": 59, "wrist_right": 59}, tolerance_s=0.1
    )
    home = np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0, 0.07])
    arms = {a: ArmState(home, np.zeros(7), 0.0) for a in ("left", "right")}
    policy = {a: PolicyContext("act", np.tile(home, (100, 1)), 0) for a in ("left", "right")}
    robots = {a: RobotState() for a in ("left", "right")}

    def tick(r: CameraSet, seq: int, router: Router):
        frame = Frame(seq, seq / 30, r.top, r.wrist, arms, policy)
        sigs = NullMonitor().step(frame)
        return sigs, router.step(sigs, robots, SkillLibrary(), now=frame.t, contexts=policy)

    router = Router()
    with CameraRig(cfg) as rig:
        first = rig.read()
        assert first.ok, first.problems
        sigs, dec = tick(first, 0, router)
        assert all(s.clear for s in sigs.values())
        assert {d.mode for d in dec.values()} == {"run"}
        time.sleep(0.3)  # the top video (3 frames) has ended
        later = rig.read()
    assert later.top is None and "ended" in later.problems["top"]
    assert later.wrist["left"] is not None
    sigs, dec = tick(later, 1, router)
    for arm in ("left", "right"):
        assert sigs[arm].failsafe and sigs[arm].y
        assert "camera" in sigs[arm].reason
        assert dec[arm].mode == "hold" and dec[arm].extras.get("failsafe") is True


def test_a_tick_time_off_the_monotonic_clock_is_explained(tmp_path: Path) -> None:
    cfg = rig_config(tmp_path, dict.fromkeys(TAGS, 30.0), dict.fromkeys(TAGS, 30), tolerance_s=0.05)
    with CameraRig(cfg) as rig:
        r = rig.read(now=1.0)  # a session clock, not time.monotonic()
    assert not r.ok and r.now == 1.0
    assert "is `now` on the time.monotonic() clock?" in r.problems["top"]


def test_the_camera_check_command(tmp_path: Path, capsys) -> None:
    """python -m drivers.cameras CELL.toml: per-camera report, exit 0; a missing file: exit 2
    with one line naming it; a simulated cell: exit 2 (no sources)."""
    from drivers.cameras.__main__ import main

    text = ""
    for name, tag in TAGS.items():
        write_video(tmp_path / f"{name}.avi", 30, 30.0, tag=tag)
        text += f'[cameras.{name}]\nwidth = {W}\nheight = {H}\nsource = "{name}.avi"\n'
    cell = tmp_path / "cell.toml"
    cell.write_text(text)
    assert main([str(cell), "--seconds", "0.3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and out[0].startswith("top") and "images/s, 64x48" in out[0]
    (tmp_path / "top.avi").unlink()
    assert main([str(cell), "--seconds", "0.3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and "camera 'top' could not be opened" in err[0]
        and "does not exist" in err[0]
    )
    sim = tmp_path / "sim.toml"
    sim.write_text(f"[cameras.top]\nwidth = {W}\nheight = {H}\n")
    assert main([str(sim)]) == 2
    assert "names no camera sources" in capsys.readouterr().err
