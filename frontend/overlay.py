"""The top-view overlays of the live view (corridor P, innovation X, evidence 𝒦).

One implementation, in :mod:`backend.overlay` (the review endpoint draws recorded frames with
it, and the backend may not import the frontend); re-exported here for the view.
"""

from backend.overlay import (
    ARM_COLORS,
    LAYERS,
    OverlayError,
    compose_top,
    encode_jpeg,
    normalize_map,
    upsample,
)

__all__ = [
    "ARM_COLORS",
    "LAYERS",
    "OverlayError",
    "compose_top",
    "encode_jpeg",
    "normalize_map",
    "upsample",
]
