"""CameraRig against real OpenCV capture of real video files (written with cv2.VideoWriter in
the test's tmp dir; FFV1, lossless, so a frame's pixels come back exactly).

Each frame encodes which camera it is and its index: the left half is the camera's tag
colour (RGB, so a BGR/RGB swap shows), the right half is grey level ``16 + 4 * index``.

The rig runs on a simulated clock: video pacing, stamps, the tolerance and the retries all keep
its time, and a test moves it with ``clock.sleep(dt)``, which returns once every capture thread
has grabbed what was due by then. Decoding and opening stay real; only time is simulated, so
what each read returns is exact on a busy machine too.
"""

from __future__ import annotations

import logging
import threading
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
from patchmon.clock import SimulatedClock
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
    for t in camera_threads():
        t.join(timeout=5.0)
    assert not camera_threads(), "a camera thread outlived its rig"


def sim_rig(cfg: CamerasConfig, start: float = 0.0) -> tuple[CameraRig, SimulatedClock]:
    clock = SimulatedClock(start)
    return CameraRig(cfg, clock=clock), clock


def read_every(
    rig: CameraRig, clock: SimulatedClock, seconds: float, period: float
) -> list[CameraSet]:
    """A read at once and then every ``period`` of clock time for ``seconds`` (each capture
    thread first caught up with the clock)."""
    clock.settle(threads=len(rig.names))
    out = [rig.read()]
    for _ in range(round(seconds / period)):
        clock.sleep(period)
        out.append(rig.read())
    return out


def test_three_cameras_give_one_synced_rgb_set_per_tick(tmp_path: Path) -> None:
    cfg = rig_config(tmp_path, dict.fromkeys(TAGS, 30.0), dict.fromkeys(TAGS, 24), tolerance_s=0.2)
    rig, clock = sim_rig(cfg)
    with rig:
        sets = read_every(rig, clock, 0.5, 0.04)
    assert len(sets) == 13
    seen = set()
    for r in sets:
        assert r.ok, r.problems
        assert r.problem() == ""
        for name in TAGS:
            img = r.images[name]
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            assert tuple(int(v) for v in img[H // 2, 4]) == TAGS[name]  # RGB, not BGR
            assert not img.flags.writeable
            assert r.stamps[name] == r.now  # a frame fell due since the last read: grabbed now
        assert r.top is r.images["top"]
        assert r.wrist["left"] is r.images["wrist_left"]
        assert r.wrist["right"] is r.images["wrist_right"]
        idx = [index_of(r.images[n]) for n in TAGS]
        assert len(set(idx)) == 1, f"cameras out of step: {idx}"
        assert abs(idx[0] - 30.0 * r.now) <= 1.0 + 1e-6  # the frame due at now (30 fps)
        seen.add(idx[0])
    assert len(seen) == len(sets), "the images did not advance with time"


def test_a_slow_camera_goes_none_past_the_tolerance_never_reused(tmp_path: Path) -> None:
    """Top at 4 fps (one image every 0.25 s), tolerance 0.08 s, read at 64 Hz: the top camera
    has an image for 0.08 s after each of its frames and is None with a problem in between;
    the wrist cameras (30 fps) have one on every read."""
    fps = {"top": 4.0, "wrist_left": 30.0, "wrist_right": 30.0}
    cfg = rig_config(
        tmp_path, fps, {"top": 4, "wrist_left": 30, "wrist_right": 30}, tolerance_s=0.08
    )
    rig, clock = sim_rig(cfg)
    with rig:
        sets = read_every(rig, clock, 0.7, 1 / 64)
    # reads at j / 64 s; the top frames are stamped at 0, 0.25 and 0.5 s (16 reads apart)
    assert [r.top is not None for r in sets] == [j % 16 <= 5 for j in range(len(sets))]
    for r in sets:
        assert r.wrist["left"] is not None and r.wrist["right"] is not None
        if r.top is not None:
            assert r.stamps["top"] == int(r.now * 4) / 4 and r.now - r.stamps["top"] <= 0.08
            assert index_of(r.top) == int(r.now * 4)
        else:
            assert r.stamps["top"] is None
            assert "camera 'top' delivered nothing for" in r.problems["top"]
            assert "(tolerance 0.08 s)" in r.problems["top"]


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
    rig, clock = sim_rig(cfg)
    rig.connect()
    try:
        read_every(rig, clock, 0.45, 1 / 60)  # top's 6 frames last 0.2 s
        r = rig.read()
        assert r.top is None and r.wrist["left"] is not None
        assert "ended after 6 frame(s)" in r.problems["top"]
        assert "loop_video" in r.problems["top"]
        assert rig.status()["top"]["state"] == "ended"
    finally:
        rig.disconnect()
    assert not camera_threads()  # joined within capture.stop_timeout_s, not left running
    assert all(not s["thread"] for s in rig.status().values())
    rig.disconnect()  # idempotent
    with pytest.raises(NotConnectedError):
        rig.read()


def test_loop_video_keeps_delivering_past_the_end(tmp_path: Path) -> None:
    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(tmp_path, fps, dict.fromkeys(TAGS, 5), tolerance_s=0.1, loop_video=True)
    rig, clock = sim_rig(cfg)
    with rig:
        sets = read_every(rig, clock, 0.5, 1 / 32)
    assert all(r.ok for r in sets), [r.problems for r in sets if not r.ok]
    idx = [index_of(r.top) for r in sets]
    assert max(idx) == 4 and any(b < a for a, b in zip(idx, idx[1:], strict=False)), idx


def test_per_read_delivers_every_frame_in_order_then_ends(tmp_path: Path) -> None:
    """video_rate = "per_read": one new frame per read() however slow the reads are."""
    fps = dict.fromkeys(TAGS, 30.0)
    cfg = rig_config(tmp_path, fps, dict.fromkeys(TAGS, 5), tolerance_s=0.2, video_rate="per_read")
    rig, clock = sim_rig(cfg)
    with rig:
        got = []
        for _ in range(5):
            r = rig.read()
            assert r.ok, r.problems
            assert all(r.stamps[n] == r.now for n in TAGS)
            got.append([index_of(r.images[n]) for n in TAGS])
            clock.sleep(0.07)  # two frame periods: real-time playback would skip frames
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
    rig, clock = sim_rig(cfg)
    with rig:
        clock.settle(threads=1)  # the stream ran dry at once (no pacing): 10 frames at t = 0
        clock.sleep(0.1)
        r = rig.read()
        assert (
            r.top is None
            and "stopped delivering images; reopening every 0.3 s" in r.problems["top"]
        )
        assert "last image 0.10 s ago" in r.problems["top"]
        path.rename(tmp_path / "gone.avi")
        clock.sleep(0.3)  # t = 0.4: the retry due at 0.3 found no source; next at 0.7
        r = rig.read()
        assert r.top is None and "cannot be reopened" in r.problems["top"]
        frames = rig.status()["top"]["frames"]
        (tmp_path / "gone.avi").rename(path)
        clock.sleep(0.3)  # t = 0.7: the retry reopens it
        assert rig.status()["top"]["frames"] == frames + 10, "the camera was not reopened"
        assert rig.status()["top"]["thread"]


def test_same_aspect_is_resized_and_logged_once(tmp_path: Path, caplog) -> None:
    big = write_video(tmp_path / "big.avi", 10, 30.0, size=(2 * W, 2 * H), tag=TAGS["top"])
    cfg = CamerasConfig({"top": CameraSource("top", str(big), "file", W, H)})
    rig, clock = sim_rig(cfg)
    with caplog.at_level(logging.WARNING, logger="drivers.cameras"), rig:
        sets = read_every(rig, clock, 0.2, 1 / 32)
    assert all(r.ok and r.top.shape == (H, W, 3) for r in sets)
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
    rig, clock = sim_rig(cfg)
    with rig:
        first = rig.read()
        assert first.ok, first.problems
        sigs, dec = tick(first, 0, router)
        assert all(s.clear for s in sigs.values())
        assert {d.mode for d in dec.values()} == {"run"}
        read_every(rig, clock, 0.3, 1 / 60)  # the top video (3 frames) has ended
        later = rig.read()
    assert later.top is None and "ended" in later.problems["top"]
    assert later.wrist["left"] is not None
    sigs, dec = tick(later, 1, router)
    for arm in ("left", "right"):
        assert sigs[arm].failsafe and sigs[arm].y
        assert "camera" in sigs[arm].reason
        assert dec[arm].mode == "hold" and dec[arm].extras.get("failsafe") is True


def test_a_tick_time_off_the_rigs_clock_is_explained(tmp_path: Path) -> None:
    cfg = rig_config(tmp_path, dict.fromkeys(TAGS, 30.0), dict.fromkeys(TAGS, 30), tolerance_s=0.05)
    rig, clock = sim_rig(cfg, start=100.0)
    with rig:
        r = rig.read(now=1.0)  # a session clock, not the rig's
    assert not r.ok and r.now == 1.0
    assert "its newest is 99.00 s later" in r.problems["top"]
    assert "is `now` on the rig's clock, time.monotonic() by default?" in r.problems["top"]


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
    assert main([str(cell), "--seconds", "0.3"], clock=SimulatedClock()) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and out[0].startswith("top") and "images/s, 64x48" in out[0]
    assert all("image on 9/9 ticks" in line for line in out), out
    (tmp_path / "top.avi").unlink()
    assert main([str(cell), "--seconds", "0.3"], clock=SimulatedClock()) == 2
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
