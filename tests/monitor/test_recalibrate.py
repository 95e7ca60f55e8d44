"""Recalibration from clean spans: the window score against the real Latch, and end to end on a
real simulated recording with the shipped PATCH checkpoint."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.episode import EpisodeConfig
from monitor import DEFAULT_CHECKPOINT
from monitor.base import NullMonitor
from monitor.conformal import conformal_threshold
from monitor.equations import Latch, LatchConfig
from monitor.patch import PatchMonitor
from monitor.recalibrate import (
    CleanSpan,
    RecalibrationCancelled,
    RecalibrationError,
    recalibrate,
    rho_thresholds,
    window_scores,
)

Q = np.zeros(7)
R_BAR = np.ones((4, 4))  # every patch in the region: the region condition never blocks


def _run_latch(rho, cfg: LatchConfig, occluded=None, tau=None) -> tuple[list[bool], list[str]]:
    latch = Latch(cfg)
    ys, gates = [], []
    for i, r in enumerate(rho):
        occ = bool(occluded[i]) if occluded is not None else False
        s = latch.update(R_BAR, r, Q, Q if tau is None else tau[i], occluded=occ)
        ys.append(s.y)
        gates.append(s.gated)
    return ys, gates


def _per_tick(rho, cfg, gated=None) -> np.ndarray:
    return window_scores(rho, [(t, t + 1) for t in range(len(rho))], cfg, gated)


def _sequences(seed: int, n: int = 30, T: int = 120):
    """ρ sequences with bursts of several heights and lengths over a low floor."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        rho = rng.uniform(0.0, 0.12, T)
        for _ in range(rng.integers(1, 5)):
            a = int(rng.integers(0, T - 5))
            b = min(T, a + int(rng.integers(2, 30)))
            rho[a:b] = rng.uniform(0.1, 0.9) + rng.normal(0, 0.05, b - a)
        yield np.clip(rho, 0.0, 1.0)


@pytest.mark.parametrize("rise_hold", [True, False])
def test_the_window_score_bounds_every_rise_of_the_real_latch(rise_hold):
    """Wherever Latch_int rises at ρ_on (ρ_off at the ratio), the tick's score is ≥ ρ_on; and
    the score is tight: at ρ_on just below it the latch is up by that tick."""
    base = LatchConfig(rho_on=0.25, rho_off=0.1, n_on=6, n_off=4, rise_hold=rise_hold)
    kappa = base.rho_off / base.rho_on
    rises = 0
    for rho in _sequences(1):
        r = _per_tick(rho, base)
        for rho_on in (0.15, 0.3, 0.45, 0.6, 0.75):
            cfg = LatchConfig(**{**base.__dict__, "rho_on": rho_on, "rho_off": kappa * rho_on})
            ys, _ = _run_latch(rho, cfg)
            for t in range(len(rho)):
                if ys[t] and (t == 0 or not ys[t - 1]):
                    rises += 1
                    assert r[t] >= rho_on, (t, r[t], rho_on)
        for t in np.flatnonzero(r > 0.05)[::7]:
            level = r[t] * (1 - 1e-9)
            cfg = LatchConfig(**{**base.__dict__, "rho_on": level, "rho_off": kappa * level})
            assert _run_latch(rho[: t + 1], cfg)[0][t], (t, r[t])
    assert rises > 50  # the sequences exercised the rule


def test_a_window_score_counts_the_run_begun_before_it():
    cfg = LatchConfig(rho_on=0.2, rho_off=0.08, n_on=5, n_off=3)
    rho = [0.0] * 5 + [0.6] * 3 + [0.5] * 2 + [0.0] * 5
    ys, _ = _run_latch(rho, cfg)
    assert ys.index(True) == 9
    s = window_scores(rho, [(0, 5), (5, 8), (8, 11), (11, 15)], cfg)
    # the rise in [8, 11) needs the three ticks before it: min of the 5 counted ticks is 0.5
    assert s.tolist() == [0.0, 0.0, 0.5, 0.0]
    # a hysteresis hold (ρ between ρ_off and ρ_on) keeps the count, an increment needs ρ_on
    rho = [0.6] * 3 + [0.1] * 4 + [0.6] * 2
    assert _per_tick(rho, cfg)[-1] == pytest.approx(0.25)  # 0.1 / κ, κ = 0.4


def test_an_occlusion_hold_counts_sustained_contact_whatever_rho_is():
    """The occlusion hold counts occluded ticks of a rise being counted in sustained contact
    (and holds the count through other occluded ticks): the score takes the gates the replay's
    latch showed and bounds that rise too."""
    cfg = LatchConfig(rho_on=0.2, rho_off=0.08, n_on=5, n_off=3, effort_gate=10.0,
                      transient_frames=1)  # fmt: skip
    rho = [0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    occ = [False, False, False, True, True, True, True, True, False]
    push = np.r_[0, 15.0, 0, 0, 0, 0, 0]
    tau = [Q, Q, Q, Q, push, push, push, push, Q]  # a transient's first tick, then contact
    ys, gates = _run_latch(rho, cfg, occ, tau)
    assert gates[3] == gates[4] == "occluded" and gates[5] == "occluded-contact"
    assert ys[7] and not ys[6]
    assert _per_tick(rho, cfg)[7] == 0.0  # without the gates the rise is not seen
    assert _per_tick(rho, cfg, gates)[7] >= cfg.rho_on
    # hidden without contact holds the count but never counts: no rise
    ys, gates = _run_latch(rho, cfg, occ)
    assert not any(ys) and gates[3:8] == ["occluded"] * 5
    assert _per_tick(rho, cfg, gates)[7] < cfg.rho_on


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """5 s of the cell under the unseen appearance with clutter near the left arm's path: the
    shipped checkpoint raises a false alarm on the left arm at t ≈ 4 s."""
    from drivers.sim.dataset import record_episode

    rec = tmp_path_factory.mktemp("recal") / "c2_near.mcap"
    cfg = EpisodeConfig(scenario="C2", variant="near", seed=1, seconds=5.0, appearance="unseen")
    record_episode(cfg, rec)
    return rec


def _spans(rec: Path) -> list[CleanSpan]:
    return [
        CleanSpan(rec, "left", 0.0, 2.3, "clean_session", session_id=1),
        CleanSpan(rec, "right", 0.0, 2.3, "C1", session_id=1),  # a C1 label: a clean session
        CleanSpan(rec, "left", 2.3, 5.0, "false_alarm", session_id=1, label_id=7),
    ]


@pytest.fixture(scope="module")
def checkpoint() -> PatchMonitor:
    return PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)


@pytest.fixture(scope="module")
def recalibrated(recording, checkpoint):
    calls = []
    new, report = recalibrate(
        checkpoint,
        _spans(recording),
        alpha=0.05,
        window_ticks=5,
        progress=lambda *a: calls.append(a),
        cancelled=lambda: False,
    )
    return new, report, calls


def test_recalibration_removes_the_false_alarm_and_reports_it(recalibrated, checkpoint):
    new, rep, calls = recalibrated
    old = checkpoint.config.latch
    json.dumps(rep, allow_nan=False)
    for key in (
        "arms",
        "rho_on_before",
        "rho_on_after",
        "rho_off_before",
        "rho_off_after",
        "n_windows",
        "windows_by_source",
        "k",
        "alpha",
        "conformal",
        "percentile_reference",
        "false_alarm_rate_before",
        "false_alarm_rate_after",
        "guarantee",
        "windows",
    ):
        assert key in rep, key
    for arm in ("left", "right"):
        a = rep["arms"][arm]
        assert a["eta_after"] >= a["eta_before"] and a["s_eta_after"] >= a["s_eta_before"]
        assert a["n_residuals"] > 0
        assert new.calibration[arm].eta == a["eta_after"]
        assert new.calibration[arm].s_eta == a["s_eta_after"]
    fa = [w for w in rep["windows"] if w["source"] == "false_alarm"]
    assert rep["windows_by_source"] == {"clean_session": 7, "false_alarm": len(fa), "C1": 7}
    assert rep["n_windows"] == len(rep["windows"]) == rep["conformal"]["n"]
    # the checkpoint false-alarms on the span; the recalibrated monitor does not
    assert rep["false_alarms_before"] >= 1 and any(w["false_alarm_before"] for w in fa)
    assert rep["false_alarms_after"] == 0 and rep["false_alarm_rate_after"] == 0.0
    top = max(w["score"] for w in fa)
    assert top >= old.rho_on  # the span's score bounds the rise it had
    assert new.config.latch.rho_on == rep["rho_on_after"] > top > rep["rho_on_before"]
    assert rep["conformal"]["threshold"] == pytest.approx(top)  # k = n at α = 0.05, n = 22
    assert new.config.latch.rho_off / new.config.latch.rho_on == pytest.approx(
        old.rho_off / old.rho_on
    )
    assert rep["conformal"]["expected_rate"] == pytest.approx(1 / (rep["n_windows"] + 1))
    assert "at most α = 0.05" in rep["guarantee"] and "exchangeable" in rep["guarantee"]
    # the same F_θ; everything else of the latch as it was
    assert new.models is checkpoint.models and new.encoder is checkpoint.encoder
    assert new.config.latch.n_on == old.n_on and new.config.lam == checkpoint.config.lam
    stages = {c[0] for c in calls}
    refit = any(
        (a["eta_after"], a["s_eta_after"]) != (a["eta_before"], a["s_eta_before"])
        for a in rep["arms"].values()
    )
    want = {"replay-checkpoint", "replay-recalibrated"} | (
        {"replay-calibrated"} if refit else set()
    )
    assert stages == want


def test_the_recalibrated_monitor_saves_and_loads(recalibrated, tmp_path):
    new, rep, _ = recalibrated
    path = tmp_path / "recal.pt"
    new.save(path, extra={"recalibration": {"alpha": rep["alpha"]}})
    back = PatchMonitor.from_checkpoint(path)
    assert back.config == new.config
    assert {a: (c.eta, c.s_eta) for a, c in back.calibration.items()} == {
        a: (c.eta, c.s_eta) for a, c in new.calibration.items()
    }
    assert back.extra["recalibration"]["alpha"] == 0.05
    back.freeze()


def test_too_few_windows_for_alpha_keep_rho_on_and_say_how_many_are_needed(recording, checkpoint):
    """η and s_η never go below the checkpoint's (a low percentile keeps both), and a level
    α the windows cannot bound keeps ρ_on with the reason: one replay, nothing changed."""
    calls = []
    new, rep = recalibrate(
        checkpoint,
        _spans(recording),
        alpha=0.001,
        percentile=1.0,
        window_ticks=5,
        progress=lambda *a: calls.append(a[0]),
    )
    assert set(calls) == {"replay-checkpoint"}
    for arm in ("left", "right"):
        a = rep["arms"][arm]
        assert a["eta_clean"] < a["eta_before"] == a["eta_after"] and a["eta_kept"]
        assert a["s_eta_kept"] and a["s_eta_after"] == a["s_eta_before"]
    assert rep["rho_on_after"] == checkpoint.config.latch.rho_on
    assert new.config.latch == checkpoint.config.latch
    assert rep["conformal"]["threshold"] is None and rep["windows_needed"] == 999
    assert "999" in rep["rho_reason"] and "No guarantee" in rep["guarantee"]
    json.dumps(rep, allow_nan=False)


def test_rho_on_is_raised_strictly_above_the_threshold_and_never_lowered():
    latch = LatchConfig(rho_on=0.2, rho_off=0.08)
    on, off, why = rho_thresholds(conformal_threshold([0.1, 0.3, 0.4567], 0.25), latch)
    assert (on, why) == (0.4568, "") and off == pytest.approx(0.4568 * 0.4)
    on, off, why = rho_thresholds(conformal_threshold([0.1, 0.2, 0.3, 0.4], 0.2), latch)
    assert on == 0.4001 > 0.4  # on the grid: strictly above, as the latch rises on ρ ≥ ρ_on
    on, off, why = rho_thresholds(conformal_threshold([0.05, 0.1], 0.4), latch)
    assert (on, off) == (0.2, 0.08) and "below the checkpoint" in why
    on, off, why = rho_thresholds(conformal_threshold([0.5, 1.0], 0.4), latch)
    assert (on, off) == (0.2, 0.08) and "ceiling" in why
    on, off, why = rho_thresholds(conformal_threshold([0.5, 0.6], 0.05), latch)
    assert (on, off) == (0.2, 0.08) and "needs at least 19" in why


def test_bad_input_is_a_clear_error(recording, checkpoint, tmp_path):
    with pytest.raises(RecalibrationError, match="no clean spans"):
        recalibrate(checkpoint, [])
    with pytest.raises(RecalibrationError, match="not a PATCH monitor"):
        recalibrate(NullMonitor(), _spans(recording))
    gone = tmp_path / "gone.mcap"
    with pytest.raises(RecalibrationError, match="gone.mcap"):
        recalibrate(checkpoint, [CleanSpan(gone, "left", 0.0, 1.0, "clean_session")])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording")
    with pytest.raises(RecalibrationError, match="junk.mcap"):
        recalibrate(checkpoint, [CleanSpan(junk, "left", 0.0, 1.0, "clean_session")])
    with pytest.raises(RecalibrationError, match="t0 < t1"):
        CleanSpan(recording, "left", 2.0, 1.0, "clean_session")
    with pytest.raises(RecalibrationError, match="arm"):
        CleanSpan(recording, "middle", 0.0, 1.0, "clean_session")
    with pytest.raises(RecalibrationError, match="alpha"):
        recalibrate(checkpoint, _spans(recording), alpha=1.0)
    with pytest.raises(RecalibrationCancelled):
        recalibrate(checkpoint, _spans(recording), cancelled=lambda: True)


def test_spans_with_no_whole_window_are_an_error(recording, checkpoint):
    with pytest.raises(RecalibrationError, match="no window of 400 monitor ticks"):
        clean = [s for s in _spans(recording) if s.source != "false_alarm"]
        recalibrate(checkpoint, clean, window_ticks=400)


def test_a_short_false_alarm_keeps_the_window_of_its_trigger(recording, checkpoint):
    """A trigger that released within a window still gives its window (from its first tick)."""
    fa = [s for s in _spans(recording) if s.source == "false_alarm"]
    short = [dataclasses.replace(fa[0], t1=fa[0].t0 + 0.2)]
    _, rep = recalibrate(checkpoint, short, window_ticks=5, alpha=0.5)
    (w,) = rep["windows"]
    assert w["t0"] >= short[0].t0 and w["t1"] > short[0].t1


def test_a_failsafe_tick_holds_the_count_without_counting():
    cfg = LatchConfig(rho_on=0.2, rho_off=0.08, n_on=5, n_off=3)
    gates = [""] * 3 + ["failsafe"] * 2 + [""] * 2
    rho = [0.5] * 3 + [0.0] * 2 + [0.5] * 2
    r = _per_tick(rho, cfg, gates)
    assert r[4] == 0.0 and r[5] == 0.0  # three and four counting ticks: no rise yet
    assert r[6] == 0.5  # the fifth, across the fail-safe ticks
    assert _per_tick(rho, cfg)[6] == 0.0  # as ρ = 0 ticks they would reset the count


def test_a_labelled_detection_is_kept(recording, checkpoint):
    """The false alarm's span given as a labelled obstruction too: ρ_on may not rise above
    what keeps it detected, and the report says the bound at α then does not hold."""
    spans = _spans(recording)
    fa = next(s for s in spans if s.source == "false_alarm")
    pos = dataclasses.replace(fa, source="C4")
    new, rep = recalibrate(checkpoint, spans, window_ticks=5, positives=[pos])
    p = rep["positives"]
    assert p["spans"] == 1 and p["detected_before"] == 1 and p["detected_after"] == 1
    assert p["capped"] and "No guarantee" in rep["guarantee"]
    assert new.config.latch.rho_on <= p["lowest_level"]
    with pytest.raises(RecalibrationError, match="positives must be CleanSpan"):
        recalibrate(checkpoint, spans, positives=[("x",)])


def test_a_recording_given_by_url_recalibrates_as_its_file(recording, checkpoint, recalibrated):
    """Spans of an uploaded recording (a URL read through fsspec; here fsspec's in-process
    ``memory://`` store) give the same thresholds and windows as the same file by path."""
    from patchmon.recording import location

    url = "memory://recal-test/c2_near.mcap"
    location.copy(recording, url)
    try:
        spans = [dataclasses.replace(s, recording=url) for s in _spans(recording)]
        assert all(s.recording == url for s in spans)
        new, rep = recalibrate(checkpoint, spans, alpha=0.05, window_ticks=5)
    finally:
        location.delete(url)
    by_path, rep_path, _ = recalibrated
    assert new.config.latch == by_path.config.latch
    assert [w["score"] for w in rep["windows"]] == [w["score"] for w in rep_path["windows"]]
    assert {w["recording"] for w in rep["windows"]} == {url}
