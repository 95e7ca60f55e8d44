"""Appearance randomisation: the training look, and an unseen-deployment look.

The "unseen" split changes what the cameras see and nothing the physics does: a different
table mat (colour family and texture), different lighting (oblique, warm), different clutter
shapes and a different obstacle type (a foam-paper sheet). None of it ever appears in
training data: training draws only from :func:`train_appearance`.

"drift" (the stress split) is the training look seen by a top camera that has moved since it
was calibrated (:data:`DRIFT_M`, :data:`DRIFT_RAD`): the monitor is still told the calibrated
pose, so its corridor and self-motion maps are drawn a few pixels off what the image shows.
"""

from __future__ import annotations

import numpy as np

from drivers.sim.scene import Appearance
from patchmon.errors import ConfigError

APPEARANCES = ("train", "unseen", "drift")
DRIFT_M = (0.01, 0.025)
"""Top-camera drift of the "drift" look: a translation of this length range (m), any direction."""
DRIFT_RAD = (0.0087, 0.026)
"""... and a rotation of this angle range (rad, 0.5–1.5°) about a random axis."""


def _jitter(rng: np.random.Generator, rgb, amount: float) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.0, 1.0)
    return tuple(float(v) for v in c)


def train_appearance(rng: np.random.Generator) -> Appearance:
    """Cool mats (greens, blue-greys, greys), flat or faint grid, light from nearly overhead."""
    base = [(0.22, 0.36, 0.30), (0.25, 0.30, 0.36), (0.33, 0.34, 0.35), (0.20, 0.32, 0.26)][
        int(rng.integers(4))
    ]
    mat1 = _jitter(rng, base, 0.03)
    mat2 = _jitter(rng, mat1, 0.015)
    tilt = rng.uniform(0.0, 0.25, 2)
    return Appearance(
        mat_rgb1=mat1,
        mat_rgb2=mat2,
        mat_builtin="flat" if rng.random() < 0.6 else "checker",
        mat_mark="none",
        light_dir=(float(tilt[0]), float(tilt[1]), -1.0),
        light_diffuse=float(rng.uniform(0.6, 0.8)),
        light_rgb=(1.0, 1.0, 1.0),
        ambient=float(rng.uniform(0.3, 0.4)),
        cup_rgb=_jitter(rng, (0.85, 0.85, 0.82), 0.05),
        rack_rgb=_jitter(rng, (0.55, 0.38, 0.22), 0.04),
        towel_rgb=_jitter(rng, (0.20, 0.45, 0.80), 0.05),
        unseen=False,
    )


def unseen_appearance(rng: np.random.Generator) -> Appearance:
    """Warm wood/terracotta/beige mats with a printed grid, oblique warm light."""
    base = [(0.55, 0.40, 0.28), (0.62, 0.30, 0.24), (0.70, 0.64, 0.52)][int(rng.integers(3))]
    mat1 = _jitter(rng, base, 0.03)
    mat2 = _jitter(rng, np.asarray(mat1) * 0.85, 0.02)
    ang = rng.uniform(0, 2 * np.pi)
    return Appearance(
        mat_rgb1=mat1,
        mat_rgb2=mat2,
        mat_builtin="checker",
        mat_mark="edge",
        light_dir=(float(0.7 * np.cos(ang)), float(0.7 * np.sin(ang)), -1.0),
        light_diffuse=float(rng.uniform(0.75, 0.95)),
        light_rgb=(1.0, 0.88, 0.72),
        ambient=float(rng.uniform(0.22, 0.3)),
        cup_rgb=_jitter(rng, (0.85, 0.85, 0.82), 0.05),
        rack_rgb=_jitter(rng, (0.55, 0.38, 0.22), 0.04),
        towel_rgb=_jitter(rng, (0.20, 0.45, 0.80), 0.05),
        unseen=True,
    )


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / max(float(np.linalg.norm(v)), 1e-9)


def drift_appearance(rng: np.random.Generator) -> Appearance:
    """The training look (the same draws), seen by a top camera moved 1–2.5 cm and turned
    0.5–1.5° since its calibration."""
    ap = train_appearance(rng)
    # drawn from a side stream, so the scene's later draws (its placement) stay those of the
    # training look: the same world, seen from the drifted camera
    peek = np.random.Generator(type(rng.bit_generator)())
    peek.bit_generator.state = rng.bit_generator.state
    side = np.random.default_rng([int(peek.integers(2**62)), 0xD21F7])
    t = _unit(side) * side.uniform(*DRIFT_M)
    r = _unit(side) * side.uniform(*DRIFT_RAD)
    ap.top_drift = tuple(float(v) for v in (*t, *r))
    return ap


def make_appearance(kind: str, rng: np.random.Generator) -> Appearance:
    if kind == "train":
        return train_appearance(rng)
    if kind == "drift":
        return drift_appearance(rng)
    if kind == "unseen":
        return unseen_appearance(rng)
    raise ConfigError(f"appearance must be one of {APPEARANCES}, got {kind!r}")
