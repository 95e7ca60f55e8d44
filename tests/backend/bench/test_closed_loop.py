"""The closed-loop study's episode plan and metrics (docs/benchmark.md, "Closed loop"), on
hand-built session timelines: every rule of the metrics, checked by hand."""

from __future__ import annotations

import math

import pytest

from backend.bench.closed_loop import (
    ClosedLoopConfig,
    Episode,
    plan_episodes,
    score_session,
    summarize,
)
from backend.runtime.session import SessionResult, TickSummary
from patchmon.errors import ConfigError

DT = 1 / 30


def _session(modes, hits, success=True, arm="right", monitor="patch") -> SessionResult:
    other = "left" if arm == "right" else "right"
    ticks = [
        TickSummary(
            seq=k,
            t=k * DT,
            mode={arm: m, other: "run"},
            y={arm: m != "run", other: False} if k % 2 == 0 else {arm: None, other: None},
            failsafe={arm: False, other: False},
            present={arm: h, other: False},
            in_corridor={arm: h, other: False},
            success={arm: success, other: True},
        )
        for k, (m, h) in enumerate(zip(modes, hits, strict=True))
    ]
    return SessionResult(
        {},
        monitor,
        len(ticks),
        len(ticks) * DT,
        1.0,
        12.5,
        {arm: success, other: True},
        [],
        [],
        ticks,
    )


EP = Episode("disturbed", "C4", "box", "right", "both", 1)


def test_plan_is_matched_and_disjoint():
    eps = plan_episodes(8)
    assert len(eps) == 8 + 2 + 2
    assert [e.scenario for e in eps[:3]] == ["C4", "C4", "rack"]
    assert len({e.seed for e in eps}) == len(eps)
    assert plan_episodes(8) == eps  # the same episodes for every monitor
    with pytest.raises(ConfigError):
        plan_episodes(0)


def test_correct_hold_resume_and_completion():
    modes = ["run"] * 10 + ["hold"] * 20 + ["human_int"] * 20 + ["hold"] * 5 + ["run"] * 10
    hits = [False] * 8 + [True] * 40 + [False] * 17
    o = score_session(EP, _session(modes, hits))
    assert o.signal_ok and o.resume_ok and o.completed and o.why == ""
    assert o.t_hit == pytest.approx(8 * DT) and o.t_hold == pytest.approx(10 * DT)
    assert o.t_clear == pytest.approx(48 * DT) and o.t_resume == pytest.approx(55 * DT)
    assert o.modes == ["run", "hold", "human_int", "hold", "run"]


def test_missed_early_uncleared_and_resumed_into_the_obstacle():
    hits = [False] * 8 + [True] * 30
    missed = score_session(EP, _session(["run"] * 38, hits, success=False))
    assert not missed.signal_ok and not missed.resume_ok and "missed" in missed.why
    early = score_session(EP, _session(["run"] * 3 + ["hold"] * 35, hits))
    assert not early.signal_ok and "before the disturbance" in early.why
    stuck = score_session(EP, _session(["run"] * 10 + ["hold"] * 28, hits, success=False))
    assert stuck.signal_ok and not stuck.resume_ok and "never cleared" in stuck.why
    into = score_session(EP, _session(["run"] * 10 + ["hold"] * 10 + ["run"] * 18, hits))
    assert into.signal_ok and not into.resume_ok and "still in the corridor" in into.why


def test_distractor_false_holds_and_the_summary():
    c3 = Episode("distractor", "C3", None, "left", "both", 2)
    calm = score_session(c3, _session(["run"] * 20, [False] * 20, arm="left"))
    held = score_session(c3, _session(["run"] * 5 + ["hold"] * 15, [False] * 20, arm="left"))
    assert calm.false_hold is False and held.false_hold is True
    good = score_session(
        EP,
        _session(
            ["run"] * 10 + ["hold"] * 30 + ["run"] * 10, [False] * 8 + [True] * 30 + [False] * 12
        ),
    )
    from dataclasses import asdict

    rows = summarize(
        [asdict(good), asdict(calm), asdict(held)], ClosedLoopConfig(monitors=("patch",))
    )
    r = rows[0]
    assert (r["signal"], r["resume"], r["complete"], r["n"]) == (1, 1, 1, 1)
    assert (r["false_holds"], r["n_distractors"]) == (1, 2)
    assert r["ms"] == pytest.approx(12.5) and r["hz"] == pytest.approx(80.0)
    assert r["t_obstruction_to_hold_s"] == pytest.approx(2 * DT)
    assert math.isfinite(r["t_clear_to_resume_s"])


def test_development_splits_are_disjoint_from_the_study_split():
    study = {e.seed for e in plan_episodes(20)}
    dev1 = plan_episodes(20, seed=1)
    assert min(e.seed for e in dev1) == 501_000
    assert not study & {e.seed for e in dev1}
    assert not {e.seed for e in dev1} & {e.seed for e in plan_episodes(20, seed=2)}
    # the same scenario cycle on every split
    assert [e.scenario for e in dev1] == [e.scenario for e in plan_episodes(20)]


def test_cli_seed_selects_the_split(monkeypatch, tmp_path, capsys):
    import backend.bench.closed_loop as cl
    from backend.cli import main

    seen = {}

    def fake_run(out, cfg, progress=None):
        seen["seed"] = cfg.seed
        return {"table": [], "results": [], "wall_s": 0.0}

    monkeypatch.setattr(cl, "run_closed_loop", fake_run)
    monkeypatch.setattr(cl, "format_table", lambda rows: "")
    for args, want in (([], 0), (["--seed", "1"], 1)):
        out = tmp_path / f"o{want}"
        try:
            main(["bench", "closed-loop", "--out", str(out), "--monitors", "patch", *args])
        except SystemExit as exc:
            assert not exc.code, capsys.readouterr()
        assert seen.pop("seed") == want


def test_cli_threads_reach_every_session_process(monkeypatch, tmp_path, capsys):
    """``--threads`` is the torch thread count of each session process (1 by default: two
    workers share two cores), set by the worker initialiser."""
    import torch

    import backend.bench.closed_loop as cl
    from backend.cli import main

    seen = {}
    monkeypatch.setattr(cl, "run_closed_loop", lambda out, cfg, progress=None: seen.update(
        threads=cfg.threads) or {"table": [], "results": [], "wall_s": 0.0})  # fmt: skip
    monkeypatch.setattr(cl, "format_table", lambda rows: "")
    for args, want in (([], 1), (["--threads", "2"], 2)):
        try:
            main(["bench", "closed-loop", "--out", str(tmp_path / f"t{want}"), *args])
        except SystemExit as exc:
            assert not exc.code, capsys.readouterr()
        assert seen.pop("threads") == want
    before = torch.get_num_threads()
    try:
        cl._worker_init({}, threads=2)
        assert torch.get_num_threads() == 2
        cl._worker_init({}, threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
