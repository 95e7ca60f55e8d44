import numpy as np
import pytest

from backend.bench.windows import (
    TickTruth,
    Window,
    arm_class,
    candidate_windows,
    decisions,
    sample_balanced,
)

W = 15


def seq(n, cls, present=(), corridor=()):
    """n ticks; ``present``/``corridor`` are (start, stop) tick ranges."""
    p = np.zeros(n, bool)
    c = np.zeros(n, bool)
    for a, b in present:
        p[a:b] = True
    for a, b in corridor:
        c[a:b] = True
    return [TickTruth(cls, bool(p[k]), bool(c[k] and p[k])) for k in range(n)]


def windows_of(cands, eid, arm=None):
    return [w for ws in cands.values() for w in ws if w.episode_id == eid and arm in (None, w.arm)]


def test_c1_warmup_and_both_tasks():
    truth = {"e": {"left": seq(40, "C1"), "right": seq(40, "C1")}}
    cands = candidate_windows(truth, {"e": {"config": {"scenario": "C1"}}})
    starts = [w.start_tick for w in cands[("towel", "C1")]]
    assert starts == list(range(15, 40 - W + 1))
    assert len(cands[("cup_rack", "C1")]) == len(starts)
    assert all(w.n_ticks == W for w in cands[("towel", "C1")])
    # a shorter warm-up admits earlier windows
    cands = candidate_windows(truth, {"e": {"scenario": "C1"}}, warmup_ticks=0)
    assert cands[("towel", "C1")][0].start_tick == 0


def test_c2_only_present_out_of_corridor_after_settle():
    # clutter appears at tick 10; it touches the corridor during ticks 50..55
    ticks = seq(100, "C2", present=[(10, 100)], corridor=[(50, 56)])
    cands = candidate_windows({"e": {"right": ticks}}, {"e": {"scenario": "C2"}})
    ws = cands[("towel", "C2")]
    assert ws
    for w in ws:
        span = ticks[w.start_tick : w.stop_tick]
        assert all(t.event_present and not t.in_corridor for t in span)
        assert w.start_tick >= 10 + 15
    starts = {w.start_tick for w in ws}
    assert min(starts) == 25
    assert 35 in starts and 36 not in starts and 55 not in starts and 56 in starts


def test_c3_windows_overlap_in_corridor_interval():
    # obstacle present 30..50, in this arm's corridor 35..45, gone from tick 50
    ticks = seq(120, "C3", present=[(30, 50)], corridor=[(35, 45)])
    meta = {"e": {"config": {"scenario": "C3", "target_arm": "right"}}}
    cands = candidate_windows({"e": {"right": ticks, "left": seq(120, None, [(30, 50)])}}, meta)
    ws = cands[("towel", "C3")]
    starts = [w.start_tick for w in ws]
    assert starts == list(range(35 - W + 1, 45))
    for w in ws:
        assert any(t.event_present and t.in_corridor for t in ticks[w.start_tick : w.stop_tick])
    # aftermath windows (after the obstacle left) are in no class; the other arm is excluded
    assert all(w.start_tick < 50 for w in windows_of(cands, "e"))
    assert windows_of(cands, "e", "left") == []


def test_a_c3_transient_that_touched_the_arm_is_excluded():
    """The simulator records the obstacle's peak contact force per arm (``contact_peak_n``);
    a C3 transient that touched its target arm had an execution impact: no C3 windows."""
    ticks = seq(120, "C3", present=[(30, 50)], corridor=[(35, 45)])
    truth = {"e": {"right": ticks}}
    base = {"config": {"scenario": "C3", "target_arm": "right"}}
    touched = {**base, "scenario": {"scenario": "C3", "contact_peak_n": {"right": 24.4}}}
    grazed_peer = {**base, "scenario": {"scenario": "C3", "contact_peak_n": {"left": 3.0}}}
    assert windows_of(candidate_windows(truth, {"e": base}), "e")
    assert windows_of(candidate_windows(truth, {"e": grazed_peer}), "e")
    assert windows_of(candidate_windows(truth, {"e": touched}), "e") == []
    assert arm_class(touched, "right", ticks) is None
    flat = {"scenario": "C3", "target_arm": "right", "contact_peak_n": {"right": 1.0}}
    assert arm_class(flat, "right", ticks) is None  # the offline benchmark's flat entry
    # a C4 obstacle is meant to be run into: contact leaves its class alone
    c4 = {"config": {"scenario": "C4", "target_arm": "right"}, "scenario": touched["scenario"]}
    assert arm_class(c4, "right") == "C4"


def test_c3_respects_warmup():
    ticks = seq(60, "C3", present=[(0, 20)], corridor=[(0, 20)])
    cands = candidate_windows(
        {"e": {"left": ticks}}, {"e": {"scenario": "C3", "target_arm": "left"}}
    )
    assert [w.start_tick for w in cands[("cup_rack", "C3")]] == list(range(15, 20))


def test_c4_all_in_corridor_after_settle_and_other_arm_is_c2():
    n = 150
    # obstacle from tick 20; in the left corridor 25..110 (it leaves at 110: trigger-to-clear)
    left = seq(n, "C4", present=[(20, 110)], corridor=[(25, 110)])
    # the right arm sees it present and, for ticks 60..70, in its corridor
    right = seq(n, "C2", present=[(20, 110)], corridor=[(60, 70)])
    meta = {"e": {"config": {"scenario": "C4", "target_arm": "left"}}}
    cands = candidate_windows({"e": {"left": left, "right": right}}, meta)
    c4 = cands[("cup_rack", "C4")]
    assert [w.start_tick for w in c4] == list(range(25 + 30, 110 - W + 1))
    for w in c4:
        assert all(t.event_present and t.in_corridor for t in left[w.start_tick : w.stop_tick])
    # nothing else drawn from the C4 arm: not C1 after the obstacle left, not C3
    assert {w.cls for w in windows_of(cands, "e", "left")} == {"C4"}
    c2 = cands[("towel", "C2")]
    assert c2 and {w.arm for w in c2} == {"right"}
    for w in c2:
        assert all(t.event_present and not t.in_corridor for t in right[w.start_tick : w.stop_tick])
    assert cands[("towel", "C4")] == []


def test_rack_left_is_c4_right_is_c2():
    assert arm_class({"config": {"scenario": "rack", "target_arm": None}}, "left") == "C4"
    assert arm_class({"config": {"scenario": "rack"}}, "right") == "C2"
    assert arm_class({"scenario": "C3", "target_arm": "left"}, "right") is None
    assert arm_class({"scenario": "C4", "target_arm": "right"}, "left") == "C2"
    # without metadata the ticks' own class is used
    assert arm_class(None, "left", seq(3, "C2")) == "C2"
    with pytest.raises(ValueError):
        arm_class({"scenario": "C1"}, "left", seq(3, "C4"))


def _subset_candidates(n):
    keys = [(t, c) for t in ("cup_rack", "towel") for c in ("C1", "C2", "C3", "C4")]
    arm = {"cup_rack": "left", "towel": "right"}
    return {k: [Window(f"e{j % 7}", arm[k[0]], k[0], k[1], j, W) for j in range(n)] for k in keys}


def test_sample_balanced_exact_deterministic_seeded():
    cands = _subset_candidates(120)
    a, rep = sample_balanced(cands, 50, seed=0)
    assert len(a) == 400
    for key in cands:
        picked = [w for w in a if (w.task, w.cls) == key]
        assert len(picked) == 50 and len(set(picked)) == 50  # without replacement
        assert rep[key]["with_replacement"] is False and rep[key]["n_candidates"] == 120
    b, _ = sample_balanced(cands, 50, seed=0)
    assert a == b
    # input order does not matter
    shuffled = {k: list(reversed(v)) for k, v in cands.items()}
    assert sample_balanced(shuffled, 50, seed=0)[0] == a
    c, _ = sample_balanced(cands, 50, seed=1)
    assert c != a


def test_sample_balanced_flags_with_replacement_and_empty():
    cands = _subset_candidates(120)
    cands[("towel", "C3")] = cands[("towel", "C3")][:20]
    cands[("cup_rack", "C2")] = []
    ws, rep = sample_balanced(cands, 50, seed=3)
    assert rep[("towel", "C3")]["with_replacement"] is True
    assert len([w for w in ws if (w.task, w.cls) == ("towel", "C3")]) == 50
    assert rep[("cup_rack", "C2")]["empty"] is True
    assert rep[("cup_rack", "C2")]["n_sampled"] == 0
    assert len(ws) == 350
    assert rep[("towel", "C1")]["with_replacement"] is False


def test_decisions_any_tick():
    y = np.zeros(40, bool)
    y[20] = True
    ws = [
        Window("e", "left", "cup_rack", "C1", 0, 15),
        Window("e", "left", "cup_rack", "C1", 6, 15),
        Window("e", "left", "cup_rack", "C1", 20, 15),
        Window("e", "left", "cup_rack", "C1", 21, 15),
    ]
    assert decisions(ws, {("e", "left"): y}).tolist() == [False, True, True, False]
    with pytest.raises(ValueError):
        decisions([Window("e", "left", "cup_rack", "C1", 30, 15)], {("e", "left"): y})


def test_ticks_from_recording_takes_every_stride_frame(tmp_path):
    from backend.bench.windows import ticks_from_recording
    from patchmon.cell import load_cell
    from patchmon.contracts import ArmState, ArmTruth, Frame, FrameTruth, PolicyContext
    from patchmon.recording import RecordingWriter

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    chunk = np.zeros((10, 7))

    def frame(seq):
        return Frame(
            seq=seq,
            t=seq / 30.0,
            top=img,
            wrist={"left": img, "right": img},
            arms={
                a: ArmState(q=np.zeros(7), tau=np.zeros(7), gripper_effort=0.0)
                for a in ("left", "right")
            },
            policy={a: PolicyContext(f"act-{a}", chunk, 0) for a in ("left", "right")},
        )

    def truth(seq):
        return FrameTruth(
            "C4",
            "left",
            {
                "left": ArmTruth("C4", seq >= 3, seq >= 4),
                "right": ArmTruth("C2", seq >= 3, False),
            },
        )

    path = tmp_path / "tiny.mcap"
    with RecordingWriter(path, load_cell()) as w:
        for s in range(7):
            w.write(frame(s), truth(s))
    ticks = ticks_from_recording(path, stride=2)  # frames 0, 2, 4, 6
    assert [t.event_present for t in ticks["left"]] == [False, False, True, True]
    assert [t.in_corridor for t in ticks["left"]] == [False, False, True, True]
    assert [t.event_class for t in ticks["right"]] == ["C2"] * 4
    assert not any(t.in_corridor for t in ticks["right"])
    assert len(ticks_from_recording(path, stride=1)["left"]) == 7

    bad = tmp_path / "notruth.mcap"
    with RecordingWriter(bad, load_cell()) as w:
        w.write(frame(0), None)
    with pytest.raises(ValueError, match="no ground truth"):
        ticks_from_recording(bad)
