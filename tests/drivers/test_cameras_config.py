"""Camera configuration from the cell TOML: sources, relative paths, [capture], bad keys.

Parsing only (no capture): every error must be a one-line ConfigError that says what to do.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.cameras import CameraConfigError, CamerasConfig, CaptureSettings
from patchmon.cell import DEFAULT_CELL, load_cell
from patchmon.errors import ConfigError

SIZES = {"top": (64, 48), "wrist_left": (32, 24), "wrist_right": (32, 24)}


def _cell(tmp_path: Path, sources: dict[str, str], extra: str = "", sizes=SIZES) -> Path:
    text = ""
    for name, (w, h) in sizes.items():
        text += f"[cameras.{name}]\nwidth = {w}\nheight = {h}\n"
        if name in sources:
            text += f"source = {sources[name]}\n"
        text += "\n"
    path = tmp_path / "cell.toml"
    path.write_text(text + extra)
    return path


def test_the_simulated_cell_has_no_camera_sources() -> None:
    assert CamerasConfig.from_cell_toml(DEFAULT_CELL) is None


def test_every_kind_of_source(tmp_path: Path) -> None:
    path = _cell(
        tmp_path,
        {"top": "2", "wrist_left": '"/dev/v4l/by-id/usb-cam-video-index0"', "wrist_right": '"7"'},
    )
    cfg = CamerasConfig.from_cell_toml(path)
    assert cfg is not None
    top, left, right = (cfg.sources[n] for n in ("top", "wrist_left", "wrist_right"))
    assert (top.kind, top.source, top.width, top.height) == ("index", 2, 64, 48)
    assert (left.kind, left.source, left.arm) == (
        "device",
        "/dev/v4l/by-id/usb-cam-video-index0",
        "left",
    )
    assert (right.kind, right.source, right.arm) == ("index", 7, "right")
    assert top.arm is None and cfg.capture == CaptureSettings() and cfg.path == path


def test_relative_files_resolve_beside_the_toml_and_urls_are_streams(tmp_path: Path) -> None:
    sub = tmp_path / "cell"
    sub.mkdir()
    path = _cell(
        sub,
        {
            "top": '"videos/top.avi"',
            "wrist_left": f'"{tmp_path}/abs.avi"',
            "wrist_right": '"rtsp://10.0.0.5/right"',
        },
    )
    cfg = CamerasConfig.from_cell_toml(path)
    assert cfg.sources["top"].kind == "file"
    assert cfg.sources["top"].source == str((sub / "videos" / "top.avi").resolve())
    assert cfg.sources["wrist_left"].source == str((tmp_path / "abs.avi").resolve())
    assert cfg.sources["wrist_right"].kind == "stream"
    assert cfg.sources["wrist_right"].live and not cfg.sources["top"].live


def test_capture_table(tmp_path: Path) -> None:
    path = _cell(
        tmp_path,
        {"top": "0", "wrist_left": "1", "wrist_right": "2"},
        '[capture]\ntolerance_s = 0.05\nfourcc = "MJPG"\nbuffer_size = 1\nloop_video = true\n'
        'video_rate = "per_read"\nretry_s = 0.5\n',
    )
    cap = CamerasConfig.from_cell_toml(path).capture
    assert (cap.tolerance_s, cap.fourcc, cap.buffer_size) == (0.05, "MJPG", 1)
    assert (cap.loop_video, cap.video_rate, cap.retry_s) == (True, "per_read", 0.5)


def test_unknown_capture_key_lists_the_valid_ones(tmp_path: Path) -> None:
    path = _cell(
        tmp_path,
        {"top": "0", "wrist_left": "1", "wrist_right": "2"},
        "[capture]\ntolerence_s = 1\n",
    )
    with pytest.raises(CameraConfigError) as err:
        CamerasConfig.from_cell_toml(path)
    msg = str(err.value)
    assert "'tolerence_s'" in msg and "did you mean 'tolerance_s'" in msg
    assert "valid keys: tolerance_s, ring_size, fourcc" in msg and str(path) in msg


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ("tolerance_s = -0.1", "capture.tolerance_s must be > 0"),
        ('tolerance_s = "fast"', "must be a number of seconds"),
        ('video_rate = "fast"', "realtime, per_read"),
        ('fourcc = "MJPEG"', "four characters"),
        ("buffer_size = 0", "positive integer"),
        ('loop_video = "yes"', "true or false"),
        ('backend = "dshow"', "auto, any, v4l2"),
        ("ring_size = 0", "1..64"),
    ],
)
def test_bad_capture_values(tmp_path: Path, line: str, words: str) -> None:
    path = _cell(
        tmp_path, {"top": "0", "wrist_left": "1", "wrist_right": "2"}, f"[capture]\n{line}\n"
    )
    with pytest.raises(CameraConfigError, match=words):
        CamerasConfig.from_cell_toml(path)


@pytest.mark.parametrize(
    ("sources", "words"),
    [
        ({"top": "0"}, "wrist_left, wrist_right have no `source` while top do"),
        ({"top": "-1", "wrist_left": "1", "wrist_right": "2"}, "a device index is 0 or more"),
        ({"top": "true", "wrist_left": "1", "wrist_right": "2"}, "must be a device index"),
        ({"top": "1.5", "wrist_left": "1", "wrist_right": "2"}, "must be a device index"),
        ({"top": '""', "wrist_left": "1", "wrist_right": "2"}, "is empty"),
    ],
)
def test_bad_sources(tmp_path: Path, sources: dict[str, str], words: str) -> None:
    with pytest.raises(CameraConfigError, match=words):
        CamerasConfig.from_cell_toml(_cell(tmp_path, sources))


def test_a_misspelt_source_key_is_not_ignored(tmp_path: Path) -> None:
    path = _cell(tmp_path, {"top": "0", "wrist_left": "1", "wrist_right": "2"})
    path.write_text(path.read_text().replace("source = 2", "sorce = 2"))
    with pytest.raises(CameraConfigError, match=r"cameras.wrist_right: unknown key 'sorce' \(did"):
        CamerasConfig.from_cell_toml(path)


def test_a_source_needs_the_image_size(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text("[cameras.top]\nwidth = 64\nsource = 0\n")
    with pytest.raises(CameraConfigError, match="cameras.top has a source but no height"):
        CamerasConfig.from_cell_toml(path)


def test_capture_without_sources_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(CameraConfigError, match=r"\[capture\] is given but no"):
        CamerasConfig.from_cell_toml(_cell(tmp_path, {}, "[capture]\ntolerance_s = 0.1\n"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[cameras.top\n")
    with pytest.raises(CameraConfigError, match="is not valid TOML"):
        CamerasConfig.from_cell_toml(bad)
    with pytest.raises(CameraConfigError, match="cannot read cell config"):
        CamerasConfig.from_cell_toml(tmp_path / "nope.toml")
    assert issubclass(CameraConfigError, ConfigError)


def test_the_shipped_cell_with_sources_still_loads_in_patchmon_cell(tmp_path: Path) -> None:
    """A real cell is the sim TOML plus `source` keys and [capture]: patchmon.cell must still
    accept it (it ignores `source`, keeps [capture] in extras) and the sizes come from it."""
    text = DEFAULT_CELL.read_text()
    for name, src in (("top", "0"), ("wrist_left", '"/dev/video2"'), ("wrist_right", '"r.avi"')):
        text = text.replace(f"[cameras.{name}]\n", f"[cameras.{name}]\nsource = {src}\n")
    text += "\n[capture]\ntolerance_s = 0.08\n"
    path = tmp_path / "lab.toml"
    path.write_text(text)
    cell = load_cell(path)
    assert cell.extras["capture"] == {"tolerance_s": 0.08}
    cfg = CamerasConfig.from_cell_toml(path)
    assert (cfg.sources["top"].width, cfg.sources["top"].height) == (640, 480)
    assert (cfg.sources["wrist_left"].width, cfg.sources["wrist_left"].height) == (320, 240)
    assert cfg.sources["wrist_right"].source == str(tmp_path / "r.avi")
    assert cfg.capture.tolerance_s == 0.08
