"""The calibration's one error type."""

from __future__ import annotations

from patchmon.errors import PatchmonError


class CalibrationError(PatchmonError, ValueError):
    """Calibration input is unusable (no board found, too few images, a bad pose file...)."""
