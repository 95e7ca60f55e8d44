"""Option groups (``backend.cli._common.option_groups``): a dataclass of options that a command
takes as one parameter is listed by typer as its options, in place, with that command's
defaults, and the command receives the group rebuilt — through typer and from Python."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import pytest
import typer
import typer.main
from typer.testing import CliRunner

from backend.cli import app
from backend.cli._common import option_groups


@dataclass(frozen=True)
class Size:
    width: Annotated[int, typer.Option(min=1, help="Width.")] = 4
    height: Annotated[int, typer.Option(help="Height.")] = 3


seen: list[tuple[str, Size, bool]] = []


@option_groups
def draw(
    name: Annotated[str, typer.Option()],
    size: Size = Size(height=5),
    fill: Annotated[bool, typer.Option("--fill")] = False,
) -> None:
    """Draw a box."""
    seen.append((name, size, fill))


toy = typer.Typer()
toy.command("draw")(draw)
toy.command("other")(lambda: None)  # two commands: a group, as the real CLI is


def _options(command) -> list[tuple[str, object]]:
    return [(p.name, p.default) for p in command.params if p.name != "help"]


def test_a_group_is_listed_in_place_with_the_commands_defaults() -> None:
    command = typer.main.get_command(toy).commands["draw"]
    assert _options(command) == [("name", None), ("width", 4), ("height", 5), ("fill", False)]
    assert command.help == "Draw a box."


def test_typer_and_python_callers_get_the_group_rebuilt() -> None:
    seen.clear()
    r = CliRunner().invoke(toy, ["draw", "--name", "a", "--width", "7", "--fill"])
    assert r.exit_code == 0, r.output
    draw(name="b")  # the command's own defaults
    draw(name="c", size=Size(1, 1))  # the group itself
    draw(name="d", height=9)  # or some of its options
    assert seen == [
        ("a", Size(7, 5), True),
        ("b", Size(4, 5), False),
        ("c", Size(1, 1), False),
        ("d", Size(4, 9), False),
    ]


def test_a_groups_option_keeps_its_checks() -> None:
    r = CliRunner().invoke(toy, ["draw", "--name", "a", "--width", "0"])
    assert r.exit_code == 2 and "--width" in r.output


@pytest.mark.parametrize(
    ("path", "expected"),
    [
        (
            ["sim", "record"],
            [("out", None), ("task", "both"), ("scenario", "C1"), ("seconds", 13.0)]
            + [("seed", 0), ("appearance", "train"), ("target_arm", None)],
        ),
        (
            ["sim", "session"],
            [("out", None), ("task", "both"), ("scenario", "C4"), ("seconds", 20.0)]
            + [("seed", 7), ("target_arm", None)],
        ),
        (
            ["calibrate", "intrinsics"],
            [("images", None), ("cell", None), ("board", "chessboard"), ("cols", 9), ("rows", 6)]
            + [("square_mm", 25.0), ("marker_mm", None), ("dictionary", "4X4_50")],
        ),
        (
            ["calibrate", "extrinsics"],
            [("images", None), ("poses", None), ("arm", None), ("cell", None)]
            + [("board", "charuco"), ("cols", 5), ("rows", 4), ("square_mm", 35.0)],
        ),
    ],
)
def test_the_commands_grouped_options_in_order(path: list[str], expected: list) -> None:
    command = typer.main.get_command(app)
    for name in path:
        command = command.commands[name]
    assert _options(command)[: len(expected)] == expected


def test_calibrates_output_options_close_both_commands() -> None:
    group = typer.main.get_command(app).commands["calibrate"]
    for name in ("intrinsics", "extrinsics"):
        tail = _options(group.commands[name])[-5:]
        assert tail == [
            ("camera", "top"),
            ("out", None),
            ("in_place", False),
            ("force", False),
            ("report", None),
        ]
