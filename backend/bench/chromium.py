"""The system Chromium that the dashboard's browser tests and ``patchmon bench dashboard`` drive
through Playwright (Debian's ``chromium-headless-shell`` or ``chromium``; Playwright's own
browser download cannot work offline), and the flags it needs on a closed network."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

CHROMIUM_CANDIDATES = ("/usr/bin/chromium-headless-shell", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""Without the background-networking flags Chromium keeps dialling hosts it cannot reach."""


def chromium_executable() -> str | None:
    """The Chromium to drive (``PATCHMON_CHROMIUM`` names another; None: there is none)."""
    env = os.environ.get("PATCHMON_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for path in CHROMIUM_CANDIDATES:
        if Path(path).is_file():
            return path
    for name in ("chromium-headless-shell", "chromium"):
        found = shutil.which(name)
        if found:
            return found
    return None


__all__ = ["CHROMIUM_ARGS", "CHROMIUM_CANDIDATES", "chromium_executable"]
