// Unit tests of the review page's pure logic (frontend/static/review_logic.js), run by
// tests/frontend/test_review_logic.py through `node --test` with TZ=UTC.
import assert from "node:assert/strict";
import test from "node:test";

import {
  eventWords,
  falseAlarmSpan,
  fmtSessionTime,
  fmtSessionTimeExact,
  fmtWallSpan,
  fmtWallTime,
  fmtWallTimeExact,
  keyAction,
  labelProblems,
  niceCeil,
  outcomeOf,
  reasonSentence,
  rhoScale,
  stepFrame,
  thresholdsDiffer,
} from "../../frontend/static/review_logic.js";

const ended = (outcome, status = "ended") => ({ status, outcome });

test("a session whose arms both failed reads failed, not success", () => {
  const o = outcomeOf(ended({ success: { left: false, right: false }, end: "timeout", ticks: 180 }));
  assert.equal(o.text, "failed");
  assert.equal(o.tone, "bad");
  assert.match(o.title, /end: timeout/);
  assert.match(o.title, /left no, right no/);
});

test("each arm's outcome is its own", () => {
  assert.equal(outcomeOf(ended({ success: { left: true, right: true }, end: "completed" })).text, "completed");
  assert.equal(outcomeOf(ended({ success: { left: true, right: true }, end: "completed" })).tone, "ok");
  assert.equal(
    outcomeOf(ended({ success: { left: false, right: true }, end: "timeout" })).text,
    "left failed · right completed",
  );
  assert.equal(outcomeOf(ended({ success: { left: false, right: false }, end: "stopped" })).text, "stopped");
  assert.equal(
    outcomeOf(ended({ success: { left: true, right: false }, end: "injected" })).text,
    "stopped for a new scenario · left completed · right not done",
  );
  assert.equal(outcomeOf(ended({ success: null, end: "timeout" })).text, "timed out");
  assert.equal(outcomeOf({ status: "running", outcome: null }).text, "running");
  assert.equal(outcomeOf({ status: "running", outcome: null }).tone, "live");
});

test("an abnormal end says why", () => {
  const o = outcomeOf(ended({ end: "error", error: "camera lost" }, "ended_abnormally"));
  assert.equal(o.text, "ended abnormally: camera lost");
  assert.equal(o.tone, "bad");
  assert.equal(outcomeOf(ended({ reason: "process gone (abandoned)" }, "ended_abnormally")).text,
    "ended abnormally: process gone (abandoned)");
  assert.equal(outcomeOf(ended({ end: "disk_full", error: "ENOSPC" }, "ended_abnormally")).text,
    "stopped: disk full");
});

test("session times read as seconds, then minutes", () => {
  assert.equal(fmtSessionTime(4.133), "4.1 s");
  assert.equal(fmtSessionTime(0), "0.0 s");
  assert.equal(fmtSessionTime(59.96), "1:00.0");
  assert.equal(fmtSessionTime(62.5), "1:02.5");
  assert.equal(fmtSessionTime(3723.44), "1:02:03.4");
  assert.equal(fmtSessionTime(125, 0), "2:05");
  assert.equal(fmtSessionTime(Number.NaN), "–");
  assert.equal(fmtSessionTime(null), "–");
  assert.equal(fmtSessionTimeExact(4.1333333), "4.133 s");
});

test("wall times read as a local date and time, never epoch seconds", () => {
  // TZ=UTC (set by the runner): local time is UTC
  assert.equal(fmtWallTime(1798106256.378971), "2026-12-24 09:57:36");
  assert.equal(fmtWallTime("2026-12-24T19:40:05.250000+00:00"), "2026-12-24 19:40:05");
  assert.equal(fmtWallTime("not a time"), "–");
  assert.equal(fmtWallTime(undefined), "–");
  assert.match(fmtWallTimeExact(1798106256.378971), /^2026-12-24T09:57:36\.378Z \(UTC\) · 1798106256\.378971 s/);
  assert.equal(fmtWallSpan("2026-12-24T19:40:00Z", "2026-12-24T19:41:02Z"), "1:02");
});

test("both lanes share one rho scale that holds every value and the threshold", () => {
  const tl = {
    threshold: { left: 0.2, right: 0.2 },
    rho: { left: [[0, 0.01], [1, 0.42]], right: [[0, 0.3], [1, 1.04], [2, null]] },
  };
  const s = rhoScale(tl);
  assert.equal(s.max, 2); // one scale for both lanes: 1.04 rounded up to a nice number
  assert.deepEqual(s.ticks, [0, 1, 2]);
  assert.deepEqual(s.thresholds, { left: 0.2, right: 0.2 });
  assert.equal(rhoScale({ threshold: { left: 0.2, right: 0.2 }, rho: { left: [[0, 0.02]], right: [] } }).max, 0.5);
  assert.equal(rhoScale({}).max, 1);
  assert.equal(thresholdsDiffer({ left: 0.2, right: 0.2 }), false);
  assert.equal(thresholdsDiffer({ left: 0.2, right: 0.16 }), true);
  assert.equal(niceCeil(0.42), 0.5);
  assert.equal(niceCeil(0.2), 0.2);
  assert.equal(niceCeil(1.04), 2);
});

test("a step moves to the next recorded frame", () => {
  const tl = { t0: 0, t1: 3, rate_hz: 30 };
  assert.ok(Math.abs(stepFrame(1.0, 1, tl) - 31 / 30) < 1e-12);
  assert.ok(Math.abs(stepFrame(1.01, -1, tl) - 29 / 30) < 1e-12);
  assert.equal(stepFrame(0, -1, tl), 0);
  assert.equal(stepFrame(3, 1, tl), 3);
});

test("shortcuts pick classes, arms, play and step; text fields keep their keys", () => {
  const body = { tagName: "BODY" };
  assert.deepEqual(keyAction({ key: "1", target: body }), { do: "cls", value: "C1" });
  assert.deepEqual(keyAction({ key: "4", target: body }), { do: "cls", value: "C4" });
  assert.equal(keyAction({ key: "5", target: body }), null);
  assert.deepEqual(keyAction({ key: "L", target: body }), { do: "arm", value: "left" });
  assert.deepEqual(keyAction({ key: "r", target: body }), { do: "arm", value: "right" });
  assert.deepEqual(keyAction({ key: " ", target: body }), { do: "play" });
  assert.deepEqual(keyAction({ key: "ArrowRight", target: body }), { do: "step", dir: 1 });
  assert.deepEqual(keyAction({ key: "ArrowLeft", target: { tagName: "INPUT", type: "range" } }), {
    do: "step",
    dir: -1,
  });
  assert.deepEqual(keyAction({ key: "[", target: body }), { do: "t0" });
  assert.equal(keyAction({ key: "4", target: { tagName: "INPUT", type: "text" } }), null);
  assert.equal(keyAction({ key: " ", target: { tagName: "TEXTAREA" } }), null);
  assert.equal(keyAction({ key: "r", target: { tagName: "SELECT" } }), null);
  assert.equal(keyAction({ key: "r", ctrlKey: true, target: body }), null);
});

test("a label without class or arm is refused with what to do", () => {
  assert.deepEqual(labelProblems({ t0: "1", t1: "2", cls: "C4", arm: "right" }), []);
  const p = labelProblems({ t0: "1", t1: "2", cls: "", arm: "" });
  assert.deepEqual(p, ["Choose a class (keys 1–4).", "Choose the arm (keys L / R)."]);
  assert.match(labelProblems({ t0: "", t1: "2", cls: "C1", arm: "left" })[0], /Set t0 and t1/);
  assert.deepEqual(labelProblems({ t0: "2", t1: "1", cls: "C1", arm: "left" }), ["t1 must be after t0."]);
});

test("an event reads in words, with the precise record on hover", () => {
  const reason =
    "no self-recovery skill can clear the region; peer 'left' not free (gripper effort 12.00 N > " +
    "0.8 N, holding the task object); asking for a human intervention (waiting for approval)";
  const w = eventWords({ kind: "decision", arm: "right", data: { from: "hold", to: "human_int", reason, rho: 0.349 } });
  assert.equal(w.kind, "the router decided");
  assert.match(w.text, /^holding → waiting for a person: No self-recovery skill/);
  assert.match(w.text, /the left arm is not free/);
  assert.ok(w.text.endsWith("asking for a human intervention."), w.text);
  assert.doesNotMatch(w.text, /human_int|peer 'left'/);
  assert.match(w.title, /kind decision · hold → human_int · rho 0\.349/);
  assert.match(w.title, /peer 'left' not free/);
  const unknown = eventWords({ kind: "novel", data: { mode: "dance" } });
  assert.equal(unknown.kind, "novel");
  assert.equal(unknown.text, "dance");
});

test("a reason becomes one sentence", () => {
  assert.equal(reasonSentence("peer 'right' not free"), "The right arm is not free.");
  assert.equal(reasonSentence("  "), "");
  assert.equal(reasonSentence("Done."), "Done.");
});

test("a false alarm's window runs from just before the trigger to the arm's release", () => {
  const events = [
    { t: 1.0, arm: "left", kind: "trigger" },
    { t: 1.5, arm: "right", kind: "release" },
    { t: 2.347, arm: "left", kind: "release" },
  ];
  assert.deepEqual(falseAlarmSpan(events, 0, { t0: 0, t1: 6 }), { arm: "left", t0: 0.5, t1: 2.35 });
  // no release of that arm: a fixed tail, kept inside the recording
  const lone = [{ t: 5.2, arm: "right", kind: "trigger" }];
  assert.deepEqual(falseAlarmSpan(lone, 0, { t0: 0, t1: 6 }), { arm: "right", t0: 4.7, t1: 6 });
  const early = [{ t: 0.2, arm: "right", kind: "trigger" }];
  assert.deepEqual(falseAlarmSpan(early, 0, { t0: 0.1, t1: 6 }), { arm: "right", t0: 0.1, t1: 2.2 });
});
