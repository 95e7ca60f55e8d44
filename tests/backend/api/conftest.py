"""The API tests' live service: the ``RecordingLive`` of tests/backend/conftest.py, whose
``status()`` answers in the real service's full shape (an idle ``LiveService``'s status with
the stand-in's ``running``), so the typed ``/api/live`` routes serve it as they serve the real
one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from backend.runtime.live import LiveConfig, LiveService


@pytest.fixture
def live(live: Any, tmp_path: Path) -> Any:
    idle = LiveService(None, tmp_path / "idle", LiveConfig())  # never started

    def status() -> dict[str, Any]:
        return {**idle.status(), "running": live.running}

    live.status = status
    return live
