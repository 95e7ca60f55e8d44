"""Shared fixtures. MuJoCo must render offscreen (EGL) before anything imports it."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from patchmon.cell import CellConfig, load_cell  # noqa: E402


@pytest.fixture(scope="session")
def cell() -> CellConfig:
    """The default simulated two-Piper cell (patchmon/cells/sim_two_piper.toml)."""
    return load_cell()


def pytest_configure(config: pytest.Config) -> None:
    # registered here too, so that --strict-markers accepts the mark without pytest-xdist
    config.addinivalue_line("markers", "xdist_group(name): tests that run on one xdist worker")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """`make test` runs the suite on two pytest-xdist workers (``-n 2 --dist loadgroup``): a
    test file stays on one worker, so its module fixtures (a scenario's episodes, a fitted
    monitor) are built once, and the browser tests share one worker, so one dashboard server and
    one Chromium serve them all."""
    root = config.rootpath
    for item in items:
        rel = item.path.relative_to(root) if item.path.is_relative_to(root) else item.path
        browser = rel.parts[:2] == ("tests", "browser")
        item.add_marker(pytest.mark.xdist_group("browser" if browser else rel.as_posix()))
