"""Shared fixtures. MuJoCo must render offscreen (EGL) before anything imports it."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from patchmon.cell import CellConfig, load_cell  # noqa: E402


@pytest.fixture(scope="session")
def cell() -> CellConfig:
    """The default simulated two-Piper cell (patchmon/cells/sim_two_piper.toml)."""
    return load_cell()
