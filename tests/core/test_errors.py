"""One error model: every error patchmon raises on purpose is a PatchmonError, and keeps the
built-in type callers already catch."""

from __future__ import annotations

import importlib
import inspect

import pytest

from patchmon import errors
from patchmon.errors import (
    CheckpointError,
    ConfigError,
    DatasetError,
    DriverError,
    FrozenError,
    NotConnectedError,
    OutputExistsError,
    PatchmonError,
)

# The modules whose error classes must join the model; the core ones each define one
CORE = (
    "patchmon.camera",
    "patchmon.cell",
    "patchmon.contracts",
    "patchmon.kinematics",
    "patchmon.policy",
    "patchmon.recording",
)
MODULES = (*CORE, "monitor.patch", "monitor.encoders", "monitor.training", "drivers.sim.world")


@pytest.mark.parametrize(
    ("cls", "builtin"),
    [
        (ConfigError, ValueError),
        (OutputExistsError, FileExistsError),
        (DatasetError, ValueError),
        (CheckpointError, ValueError),
        (DriverError, RuntimeError),
        (NotConnectedError, DriverError),
        (FrozenError, RuntimeError),
    ],
)
def test_shared_errors_keep_their_builtin_type(cls: type, builtin: type) -> None:
    assert issubclass(cls, PatchmonError) and issubclass(cls, builtin)
    with pytest.raises(builtin, match="what to do"):
        raise cls("what was wrong; what to do")


def test_exit_code_is_two() -> None:
    assert PatchmonError.exit_code == 2
    assert ConfigError("x").exit_code == 2


def test_all_is_the_public_surface() -> None:
    public = {n for n, v in vars(errors).items() if inspect.isclass(v) and n[0] != "_"}
    assert set(errors.__all__) == public


@pytest.mark.parametrize("name", MODULES)
def test_every_error_class_derives_from_patchmon_error(name: str) -> None:
    module = importlib.import_module(name)
    found = [
        v
        for v in vars(module).values()
        if inspect.isclass(v)
        and issubclass(v, Exception)
        and v.__module__.startswith(module.__name__)
        and v.__name__.endswith("Error")
    ]
    assert found or name not in CORE, f"{name} defines no error class"
    assert all(issubclass(c, PatchmonError) for c in found), found
