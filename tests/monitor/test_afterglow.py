"""Presence, not afterglow: a C3 passer-by that stays the longest its event definition allows
(``C3_MAX_IN_CORRIDOR``, shorter than n_on) does not latch after it has left (real MuJoCo,
the shipped PATCH checkpoint, the closed loop without approval).

The episode is a development case of the rule (docs/benchmark.md, "Re-settling while a rise is
counted"): without it, the latch rose 0.16 s after the hand had left the corridor."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

import drivers.sim.scenarios as scenarios
from backend.runtime.executor import ExecutorConfig
from backend.runtime.session import run_sim_session
from drivers.sim.episode import EpisodeConfig


@pytest.mark.slow
def test_a_transient_at_its_longest_stay_does_not_latch_after_it_left(monkeypatch):
    from monitor import make_monitor

    plan = scenarios.Scenario._clear_transient

    def longest(self, place, hits, lead, enter, dwell, exit_, policies):
        dwell = scenarios.C3_MAX_IN_CORRIDOR - scenarios.C3_PASSAGE  # the longest allowed
        return plan(self, place, hits, lead, enter, dwell, exit_, policies)

    monkeypatch.setattr(scenarios.Scenario, "_clear_transient", longest)
    cfg = EpisodeConfig(
        task="both", scenario="C3", variant="hand", target_arm="right", seed=800003, seconds=6.5
    )
    ticks = []
    run_sim_session(
        cfg,
        make_monitor("patch"),
        executor=ExecutorConfig(approve_after_s=None),
        on_tick=ticks.append,
    )
    inside = [t.frame.t for t in ticks if t.truth and t.truth.arms["right"].in_corridor]
    assert inside, "the passer-by never entered the right arm's corridor"
    assert 1.0 < inside[-1] - inside[0] < scenarios.C3_MAX_IN_CORRIDOR  # a long stay, < n_on
    signals = [t.signals["right"] for t in ticks if t.signals]
    assert not any(s.y for s in signals), "the passer-by latched the right arm"
    gated = {s.latch.gated for s in signals}
    assert "departed" in gated  # the rule acted: its afterglow was not counted
    assert max(s.latch.count_on for s in signals) >= 18  # and it came close (of n_on = 24)
