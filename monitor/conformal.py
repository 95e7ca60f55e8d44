"""Split-conformal thresholds with the false-alarm rate they guarantee.

Given ``n`` scores of clean calibration windows and a level α, the split-conformal threshold
is the ``k``-th smallest score with ``k = ⌈(n+1)(1−α)⌉``. For a new clean window exchangeable
with the calibration windows, ``P(score > threshold) ≤ α`` (over the calibration draw and
the new window). The rate a given calibration set realises is itself random: for continuous
scores it follows ``Beta(n+1−k, k)``, whose mean ``(n+1−k)/(n+1)`` is the expected
false-alarm rate and whose central interval says how far one calibration may land from it.
When ``k > n`` (fewer than ``1/α − 1`` windows) no calibration score is high enough and the
threshold is +∞: nothing can be promised at that α with that little clean data.

The rank is the one FIPER's baseline uses (:func:`monitor.baselines.conformal_rank`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import stats

DEFAULT_CONFIDENCE = 0.9
"""The central interval's probability for the realised false-alarm rate."""


def conformal_rank(n: int, alpha: float) -> int:
    """``k = ⌈(n+1)(1−α)⌉``, the rank (1-based, ascending) of the threshold among ``n``
    calibration scores (above ``n`` when ``n < 1/α − 1``)."""
    _check_alpha(alpha)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return math.ceil(round((n + 1) * (1.0 - alpha), 9))


def windows_needed(alpha: float) -> int:
    """The fewest calibration scores for which the rank is at most their number."""
    _check_alpha(alpha)
    n = max(1, math.ceil(1.0 / alpha - 1.0 - 1e-9))
    while conformal_rank(n, alpha) > n:  # guards the rounding at the boundary
        n += 1
    return n


def _check_alpha(alpha: float) -> None:
    if not (isinstance(alpha, int | float) and 0.0 < float(alpha) < 1.0):
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")


@dataclass(frozen=True)
class ConformalThreshold:
    """A split-conformal threshold and what it promises (see the module docstring)."""

    threshold: float
    """The ``rank``-th smallest score, or +∞ when ``rank > n``."""
    alpha: float
    n: int
    """Calibration scores."""
    rank: int
    """``k = ⌈(n+1)(1−α)⌉``."""
    expected_rate: float
    """``(n+1−k)/(n+1)``, the mean of the realised false-alarm rate (NaN when ``k > n``)."""
    interval: tuple[float, float]
    """The central ``confidence`` interval of ``Beta(n+1−k, k)`` (NaN when ``k > n``)."""
    confidence: float
    reason: str = ""
    """Why the threshold is +∞ (empty when it is finite)."""

    @property
    def finite(self) -> bool:
        return math.isfinite(self.threshold)

    def guarantee(self, what: str = "window") -> str:
        """The promise in one sentence."""
        if not self.finite:
            return self.reason
        lo, hi = self.interval
        return (
            f"For a new clean {what} exchangeable with the {self.n} calibration {what}s, "
            f"P(score > {self.threshold:.4g}) ≤ α = {self.alpha:g}; the false-alarm rate this "
            f"calibration realises has mean {self.expected_rate:.4f} and lies in "
            f"[{lo:.4f}, {hi:.4f}] with probability {self.confidence:g} "
            f"(Beta({self.n + 1 - self.rank}, {self.rank}))."
        )

    def to_dict(self) -> dict:
        """JSON-ready (an infinite threshold and the rate it cannot state as None)."""
        fin = self.finite
        return {
            "threshold": self.threshold if fin else None,
            "alpha": self.alpha,
            "n": self.n,
            "rank": self.rank,
            "expected_rate": self.expected_rate if fin else None,
            "interval": list(self.interval) if fin else None,
            "confidence": self.confidence,
            "reason": self.reason,
            "guarantee": self.guarantee(),
        }


def rate_law(n: int, rank: int) -> stats.rv_continuous | None:
    """The law ``Beta(n+1−k, k)`` of the realised false-alarm rate of the ``k``-th smallest of
    ``n`` continuous exchangeable scores; None when ``k > n`` (the threshold is +∞)."""
    if not 1 <= rank <= n:
        return None
    return stats.beta(n + 1 - rank, rank)


def conformal_threshold(
    scores: Sequence[float] | npt.ArrayLike,
    alpha: float,
    *,
    confidence: float = DEFAULT_CONFIDENCE,
    what: str = "clean window",
) -> ConformalThreshold:
    """The split-conformal threshold of ``scores`` (calibration scores, any shape, flattened;
    +∞ is a valid score, NaN is not) at level ``alpha``, with the law of the false-alarm rate
    it realises. ``what`` names a score's unit in the reason given when ``rank > n``."""
    _check_alpha(alpha)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    s = np.asarray(scores, dtype=np.float64).ravel()
    if s.size == 0:
        raise ValueError("conformal_threshold: no calibration scores")
    bad = int(np.count_nonzero(np.isnan(s)))
    if bad:
        raise ValueError(f"conformal_threshold: {bad} of {s.size} scores are NaN")
    n = int(s.size)
    k = conformal_rank(n, alpha)
    law = rate_law(n, k)
    if law is None:
        need = windows_needed(alpha)
        return ConformalThreshold(
            threshold=math.inf,
            alpha=float(alpha),
            n=n,
            rank=k,
            expected_rate=math.nan,
            interval=(math.nan, math.nan),
            confidence=confidence,
            reason=(
                f"{n} {what}s cannot bound α = {alpha:g}: the conformal rank "
                f"⌈(n+1)(1−α)⌉ = {k} exceeds n; α = {alpha:g} needs at least {need} {what}s "
                f"(or raise α to at least {1.0 / (n + 1):.3g})"
            ),
        )
    lo, hi = law.interval(confidence)
    return ConformalThreshold(
        threshold=float(np.sort(s)[k - 1]),
        alpha=float(alpha),
        n=n,
        rank=k,
        expected_rate=(n + 1 - k) / (n + 1),
        interval=(float(lo), float(hi)),
        confidence=confidence,
    )


__all__ = [
    "DEFAULT_CONFIDENCE",
    "ConformalThreshold",
    "conformal_rank",
    "conformal_threshold",
    "rate_law",
    "windows_needed",
]
