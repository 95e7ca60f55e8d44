"""The CLI's error matrix: an ordinary mistake is one ``error: ...`` line on stderr, exit code 2,
no traceback, and nothing written or overwritten.

The CLI runs in-process through ``backend.cli.main`` (the real entry point: the same error
handling as ``patchmon ...``), and in a subprocess where the process matters (settings read at
import, a real exit status).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from backend.cli import main
from patchmon.cell import load_cell
from patchmon.recording import RecordingWriter


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    """Run ``patchmon ARGS`` in-process; (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_error(code: int, err: str, *needles: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"<dir>"
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 1 s simulated episode, recorded once through the CLI."""
    out = tmp_path_factory.mktemp("rec") / "ep.mcap"
    try:
        main(["sim", "record", "--seconds", "1", "--out", str(out)])
    except SystemExit as exc:
        assert exc.code in (0, None), f"sim record failed with {exc.code}"
    assert out.stat().st_size > 1000 and not out.with_name("ep.mcap.part").exists()
    return out


@pytest.fixture
def empty_recording(tmp_path: Path) -> Path:
    path = tmp_path / "empty.mcap"
    RecordingWriter(path, load_cell(), {"source": "test"}).close()
    return path


@pytest.fixture
def no_train_dataset(tmp_path: Path) -> Path:
    """A well-formed manifest whose episodes are all outside D_train."""
    root = tmp_path / "ds"
    root.mkdir()
    manifest = {
        "version": 1,
        "seed": 0,
        "cell": load_cell().to_dict(),
        "splits": {"eval": 1},
        "episodes": [{"path": "eval/x.mcap", "split": "eval", "episode_id": "eval/x"}],
    }
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["replay", "REC", "--out", "OUT/s.csv", "--arm", "middle"], ["--arm", "left, right"]),
        (["train", "--out", "OUT/c.pt", "--dynamics", "foo"], ["--dynamics", "light, paper"]),
        (["train", "--out", "OUT/c.pt", "--encoder", "resnet"], ["--encoder", "effnet"]),
        (["train", "--out", "OUT/c.pt", "--encoder", "dinov3"], ["--encoder-weights"]),
        (["train", "--out", "OUT/c.pt", "--lr", "0"], ["--lr", "positive"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--image-format", "gif"], ["jpeg, png"]),
        (["sim", "dataset", "--out", "OUT/ds", "--image-format", "bmp"], ["jpeg, png"]),
        (["sim", "dataset", "--out", "OUT/ds", "--train", "-1"], ["--train", "0"]),
        (["sim", "dataset", "--out", "OUT/ds", "--unseen-rack", "-3"], ["--unseen-rack"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--seconds", "0.01"], ["too short", "30 Hz"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--seconds", "nan"], ["--seconds"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--target-arm", "up"], ["left, right"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--scenario", "C9"], ["scenario", "C4"]),
        (["bench", "sim", "--seconds", "0"], ["too short"]),
        (["sim", "session", "--out", "OUT/s.mcap", "--modes", "x"], ["--modes", "human_int"]),
        (["sim", "session", "--out", "OUT/s.mcap", "--belief-fill", "x"], ["memory, prediction"]),
        (["serve", "--driver", "ros"], ["--driver", "sim"]),
        (["bench", "dashboard", "--clients", "a,b"], ["--clients"]),
        (["bench", "speed", "--threads", "0"], ["--threads"]),
        (["sim", "record", "--out", "OUT/e.mcap", "--frobnicate"], ["--frobnicate", "--help"]),
        (["bench", "offline", "--out", "OUT/b", "--data", "OUT/none"], ["manifest.json"]),
    ],
    ids=lambda v: (
        " ".join(v) if isinstance(v, list) and v and v[0] in "replay train sim bench" else None
    ),
)
def test_bad_option_is_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, args: list[str], needles: list[str]
) -> None:
    args = [a.replace("OUT", str(tmp_path)).replace("REC", str(tmp_path / "r.mcap")) for a in args]
    code, _, err = cli(capsys, *args)
    assert_one_error(code, err, *needles)
    assert snapshot(tmp_path) == {}


def test_out_is_a_directory(capsys, tmp_path: Path, recording: Path) -> None:
    (tmp_path / "d").mkdir()
    for args in (
        ["sim", "record", "--seconds", "1", "--out", tmp_path / "d"],
        ["replay", recording, "--out", tmp_path / "d"],
        ["replay", recording, "--out", tmp_path / "s.csv", "--figure", tmp_path / "d"],
    ):
        code, _, err = cli(capsys, *args)
        assert_one_error(code, err, "is a directory")
    assert snapshot(tmp_path) == {"d": b"<dir>"}


def test_out_under_a_file(capsys, tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    code, _, err = cli(capsys, "sim", "record", "--out", tmp_path / "f" / "e.mcap")
    assert_one_error(code, err, "not a directory")


# --------------------------------------------------------------------------- existing outputs


def _entries_only_dataset(root: Path) -> Path:
    """A manifest with an entry in every split (files need not exist for the up-front checks)."""
    root.mkdir()
    eps = [{"path": f"{s}/x.mcap", "split": s} for s in ("train", "clean", "eval", "unseen")]
    (root / "manifest.json").write_text(json.dumps({"episodes": eps}))
    return root


def test_existing_output_needs_force(capsys, tmp_path: Path, recording: Path) -> None:
    ds = _entries_only_dataset(tmp_path / "ds")
    old = tmp_path / "old.bin"
    old.write_bytes(b"precious")
    before = snapshot(tmp_path)
    for args in (
        ["sim", "record", "--seconds", "1", "--out", old],
        ["replay", recording, "--out", old],
        ["replay", recording, "--out", tmp_path / "s.csv", "--figure", old],
        ["train", "--out", old, "--data", ds],
        ["demo", "--headless", "--out", old],
        [
            "demo",
            "--headless",
            "--out",
            tmp_path / "old.mcap",
        ],  # its scores file would be old.scores.csv
    ):
        if args[-1] == tmp_path / "old.mcap":
            (tmp_path / "old.scores.csv").write_bytes(b"precious")
            before = snapshot(tmp_path)
        code, _, err = cli(capsys, *args)
        assert_one_error(code, err, "already exists", "--force")
    assert snapshot(tmp_path) == before


def test_dataset_folder_resumes_without_force_but_refuses_a_stranger(
    capsys, tmp_path: Path, no_train_dataset: Path
) -> None:
    stranger = tmp_path / "stuff"
    stranger.mkdir()
    (stranger / "thesis.tex").write_text("x")
    code, _, err = cli(capsys, "sim", "dataset", "--out", stranger)
    assert_one_error(code, err, "not a dataset folder", "--force")
    # an existing dataset is accepted (the next check, "nothing to build", is what stops it)
    zero = ["--train", "0", "--clean", "0", "--eval-per-class", "0", "--rack", "0"]
    zero += ["--unseen-per-class", "0", "--unseen-rack", "0"]
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, "sim", "dataset", "--out", no_train_dataset, *zero)
    assert_one_error(code, err, "nothing to build")
    code, _, err = cli(capsys, "sim", "dataset", "--out", stranger, "--force", *zero)
    assert_one_error(code, err, "nothing to build")
    assert snapshot(tmp_path) == before


def test_bench_offline_refuses_a_stranger_folder(capsys, tmp_path: Path) -> None:
    ds = _entries_only_dataset(tmp_path / "ds")
    stranger = tmp_path / "out"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("x")
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, "bench", "offline", "--data", ds, "--out", stranger)
    assert_one_error(code, err, "not a benchmark folder", "--force")
    code, _, err = cli(
        capsys, "bench", "offline", "--data", ds, "--out", tmp_path / "o2", "--splits", "eval,dev"
    )
    assert_one_error(code, err, "'dev'")
    assert snapshot(tmp_path) == before


# --------------------------------------------------------------------------- inputs


def test_manifest_without_train_episodes(capsys, tmp_path: Path, no_train_dataset: Path) -> None:
    code, _, err = cli(capsys, "train", "--data", no_train_dataset, "--out", tmp_path / "c.pt")
    assert_one_error(code, err, "no episode in split 'train'")
    assert not (tmp_path / "c.pt").exists() and not (tmp_path / "c.work").exists()


def test_garbage_manifest(capsys, tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text("{not json")
    code, _, err = cli(capsys, "train", "--data", tmp_path, "--out", tmp_path / "c.pt")
    assert_one_error(code, err, "not valid JSON")


def test_recording_with_zero_frames(capsys, tmp_path: Path, empty_recording: Path) -> None:
    code, _, err = cli(capsys, "recording", "info", empty_recording)
    assert_one_error(code, err, "no frames")
    code, _, err = cli(capsys, "replay", empty_recording, "--out", tmp_path / "s.csv")
    assert_one_error(code, err, "no frames")
    assert snapshot(tmp_path) == {"empty.mcap": empty_recording.read_bytes()}


def test_missing_or_garbage_recording(capsys, tmp_path: Path) -> None:
    code, _, err = cli(capsys, "recording", "info", tmp_path / "nope.mcap")
    assert_one_error(code, err, "not found")
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello, not an mcap file\n")
    code, _, err = cli(capsys, "replay", bad, "--out", tmp_path / "s.csv")
    assert_one_error(code, err, "bad.mcap")
    assert not (tmp_path / "s.csv").exists()


def _garbage_ckpts(folder: Path) -> dict[str, Path]:
    text = folder / "notes.pt"
    text.write_text("this is a text file\n")
    noise = folder / "noise.pt"
    noise.write_bytes(os.urandom(4096))
    other = folder / "other.pt"
    torch.save({"format": "something-else", "weights": torch.zeros(3)}, other)
    return {"missing": folder / "none.pt", "text": text, "noise": noise, "other": other}


@pytest.mark.parametrize("kind", ["missing", "text", "noise", "other", "dir"])
def test_bad_checkpoint(capsys, tmp_path: Path, recording: Path, kind: str) -> None:
    ckpts = _garbage_ckpts(tmp_path)
    ckpts["dir"] = tmp_path
    before = snapshot(tmp_path)
    out = tmp_path / "s.csv"
    code, _, err = cli(capsys, "replay", recording, "--out", out, "--ckpt", ckpts[kind])
    line = assert_one_error(code, err, ckpts[kind].name)
    assert "checkpoint" in line or "not found" in line or "not a file" in line
    assert snapshot(tmp_path) == before


def test_bench_speed_checks_the_checkpoint_first(capsys, tmp_path: Path) -> None:
    ckpts = _garbage_ckpts(tmp_path)
    code, _, err = cli(capsys, "bench", "speed", "--ckpt", ckpts["other"], "--frames", "6")
    assert_one_error(code, err, "other.pt", "checkpoint")


# --------------------------------------------------------------------------- failures, bugs


def test_interrupted_record_leaves_no_part(
    capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C mid-recording: exit 130, no ``.part`` left, the old file (with --force) intact."""
    import drivers.sim.dataset as dataset

    def interrupted(cfg, out, **kw):
        Path(str(out) + ".part").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset, "record_episode", interrupted)
    old = tmp_path / "e.mcap"
    old.write_bytes(b"old")
    code, _, _ = cli(capsys, "sim", "record", "--seconds", "1", "--out", old, "--force")
    assert code == 130
    assert snapshot(tmp_path) == {"e.mcap": b"old"}


def test_a_bug_keeps_its_traceback(capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import drivers.sim.dataset as dataset

    def buggy(cfg, out, **kw):
        raise RuntimeError("an internal bug")

    monkeypatch.setattr(dataset, "record_episode", buggy)
    with pytest.raises(RuntimeError, match="an internal bug"):
        main(["sim", "record", "--seconds", "1", "--out", str(tmp_path / "e.mcap")])
    assert snapshot(tmp_path) == {}


def test_subprocess_exit_codes(tmp_path: Path) -> None:
    """The real process: a bad setting in the environment and a usage error, exit 2, one line."""
    env = dict(os.environ, MUJOCO_GL="egl", PATCHMON_MONITOR_STRIDE="0")
    r = subprocess.run(
        [sys.executable, "-m", "backend.cli", "recording", "info", str(tmp_path / "x.mcap")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert_one_error(r.returncode, r.stderr, "monitor_stride", "PATCHMON_MONITOR_STRIDE")
    env.pop("PATCHMON_MONITOR_STRIDE")
    r = subprocess.run(
        [sys.executable, "-m", "backend.cli", "replay", "x.mcap", "--out", "y.csv", "--arm", "up"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert_one_error(r.returncode, r.stderr, "left, right")
    assert snapshot(tmp_path) == {}


def test_train_policy_without_a_dataset_is_one_clear_error(capsys, tmp_path: Path) -> None:
    out = tmp_path / "p.pt"
    code, _, err = cli(
        capsys, "train-policy", "--task", "towel", "--data", str(tmp_path / "none"),
        "--out", str(out), "--threads", "1",
    )  # fmt: skip
    assert_one_error(code, err, "manifest.json", "patchmon sim dataset")
    assert not out.exists()
