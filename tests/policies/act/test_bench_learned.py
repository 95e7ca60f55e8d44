"""``patchmon bench sim --policy learned``: the learned policies' clean success beside the
scripted experts' on the same seeds, through the real CLI (real MuJoCo, rendered episodes, a
real — tiny — trained checkpoint); a missing or damaged checkpoint is one error line before
any episode runs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.backend.cli.test_cli_errors import assert_one_error, cli


@pytest.fixture(scope="module")
def towel_dir(tiny_ckpt, tmp_path_factory) -> Path:
    """A checkpoint folder holding the tiny towel policy as ``act_towel.pt``."""
    folder = tmp_path_factory.mktemp("act_ckpts")
    shutil.copy(tiny_ckpt[1], folder / "act_towel.pt")
    return folder


def test_learned_success_is_printed_beside_the_scripted_experts(capsys, towel_dir, encoder):
    code, out, err = cli(
        capsys, "bench", "sim", "--policy", "learned", "--checkpoints", towel_dir,
        "--task", "towel", "--episodes", "1", "--seed", "0", "--threads", "1",
    )  # fmt: skip
    assert code == 0, err
    assert f"act_learned_towel_v1: {towel_dir / 'act_towel.pt'} (20 steps" in out
    rows = [line for line in out.splitlines() if line.strip("│ ").startswith("towel")]
    assert len(rows) == 1, out
    cells = [c.strip() for c in rows[0].strip("│ ").split("│")]
    # a 20-step policy does not fold the towel; the scripted expert does on seed 0
    assert cells[:4] == ["towel", "right", "0/1 = 0.0%", "1/1 = 100.0%"], out
    assert cells[4] == "[0]"
    assert "cup_rack" not in out  # --task towel: the other arm holds and is not scored
    assert "s/episode, rendered" in out
    assert "re-plan every 10 ticks, temporal ensembling m = 0.01" in " ".join(out.split())


def test_a_missing_checkpoint_is_one_error_before_any_episode(capsys, tmp_path):
    code, out, err = cli(
        capsys, "bench", "sim", "--policy", "learned", "--checkpoints", tmp_path, "--episodes", "1"
    )
    assert_one_error(code, err, str(tmp_path / "act_towel.pt"), "not found", "train-policy")
    assert "episodes" not in out and "machine" not in out


def test_a_damaged_checkpoint_is_one_error(capsys, towel_dir, tmp_path):
    bad = tmp_path / "act_towel.pt"
    data = bytearray((towel_dir / "act_towel.pt").read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # zero a stretch inside the weights
    bad.write_bytes(bytes(data))
    code, _, err = cli(
        capsys, "bench", "sim", "--policy", "learned", "--checkpoints", tmp_path,
        "--task", "towel", "--episodes", "1",
    )  # fmt: skip
    assert_one_error(code, err, str(bad), "damaged")


def test_wrong_options_are_one_error(capsys, towel_dir):
    code, _, err = cli(capsys, "bench", "sim", "--checkpoints", towel_dir, "--episodes", "1")
    assert_one_error(code, err, "--checkpoints is for --policy learned")
    code, _, err = cli(capsys, "bench", "sim", "--policy", "expert", "--episodes", "1")
    assert_one_error(code, err, "--policy", "scripted, learned")
    code, _, err = cli(capsys, "bench", "sim", "--policy", "learned", "--task", "cups")
    assert_one_error(code, err, "--task", "towel, cup_rack, both")
    code, _, err = cli(
        capsys, "bench", "sim", "--policy", "learned", "--ensemble", "0.1", "--no-ensemble"
    )
    assert_one_error(code, err, "--ensemble M or --no-ensemble")
