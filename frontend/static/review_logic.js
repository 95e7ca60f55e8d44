// The review page's pure logic (no DOM): a session's outcome in words, session and wall times
// for people, the timeline's one ρ scale, the keyboard shortcuts and the step to the next
// recorded frame. review.js and timeline.js draw with it; tests/frontend runs it under node.

export const ARMS = ["left", "right"];

/** The label classes, in shortcut order (key 1 is C1, ...). backend/data/db.py LABEL_CLASSES. */
export const LABEL_CLASSES = [
  { cls: "C1", name: "clean" },
  { cls: "C2", name: "clutter" },
  { cls: "C3", name: "passing" },
  { cls: "C4", name: "blocking" },
];

// ------------------------------------------------------------------ times

/**
 * Session time (s) for people: `4.1 s` under a minute, `1:02.5` (m:ss.s) under an hour,
 * `1:02:03.4` beyond; "–" for a missing or non-finite value.
 */
export function fmtSessionTime(t, digits = 1) {
  if (typeof t !== "number" || !Number.isFinite(t)) return "–";
  const sign = t < 0 ? "-" : "";
  const scale = 10 ** digits;
  const a = Math.round(Math.abs(t) * scale) / scale;
  if (a < 60) return `${sign}${a.toFixed(digits)} s`;
  const h = Math.floor(a / 3600);
  const m = Math.floor((a - 3600 * h) / 60);
  const s = (a - 3600 * h - 60 * m).toFixed(digits);
  const ss = s.padStart(digits > 0 ? digits + 3 : 2, "0");
  return h > 0
    ? `${sign}${h}:${String(m).padStart(2, "0")}:${ss}`
    : `${sign}${m}:${ss}`;
}

/** The precise session time, for a hover: `4.133 s`. */
export function fmtSessionTimeExact(t) {
  return typeof t === "number" && Number.isFinite(t) ? `${t.toFixed(3)} s` : "–";
}

/** A wall time (ISO-8601 text, a Date, or epoch seconds) as a Date, or null. */
export function toDate(v) {
  if (v instanceof Date) return Number.isNaN(v.getTime()) ? null : v;
  if (typeof v === "number") return Number.isFinite(v) ? new Date(v * 1000) : null;
  if (typeof v === "string" && v) {
    const d = new Date(v);
    return Number.isNaN(d.getTime()) ? null : d;
  }
  return null;
}

const pad2 = (n) => String(n).padStart(2, "0");

/** A wall time as local date and time, `2026-12-24 19:40:05`; "–" when it is not a time. */
export function fmtWallTime(v) {
  const d = toDate(v);
  if (!d) return "–";
  return (
    `${d.getFullYear()}-${pad2(d.getMonth() + 1)}-${pad2(d.getDate())} ` +
    `${pad2(d.getHours())}:${pad2(d.getMinutes())}:${pad2(d.getSeconds())}`
  );
}

/** The precise wall time, for a hover: ISO-8601 UTC with milliseconds and epoch seconds. */
export function fmtWallTimeExact(v) {
  const d = toDate(v);
  if (!d) return "";
  const epoch = typeof v === "number" ? v : d.getTime() / 1000;
  return `${d.toISOString()} (UTC) · ${epoch} s since 1970`;
}

/** A wall-clock span in seconds between two wall times (`fmtSessionTime` of it), or "". */
export function fmtWallSpan(a, b) {
  const da = toDate(a);
  const db = toDate(b);
  if (!da || !db) return "";
  return fmtSessionTime((db - da) / 1000, 0);
}

// ------------------------------------------------------------------ outcome

const END_WORDS = {
  completed: "completed",
  timeout: "timed out",
  stopped: "stopped",
  injected: "stopped for a new scenario",
  disk_full: "stopped: disk full",
  error: "error",
};

/**
 * A session's outcome in words, from its `status` and stored `outcome` (backend/runtime/live.py:
 * `{success: {arm: bool} | null, end, ticks, cell_seconds, faults, interventions}`, or `{end,
 * error}` / `{reason}` when it did not end normally).
 *
 * Returns `{text, tone, title}`: `tone` is `ok` (every arm completed), `bad` (an arm failed or
 * the session ended abnormally), `live` (running) or `muted`; `title` holds the stored facts.
 */
export function outcomeOf(session) {
  const status = session?.status ?? null;
  const o = session?.outcome;
  const facts = outcomeFacts(o);
  if (status === "running") return { text: "running", tone: "live", title: facts || "running" };
  if (typeof o === "string" && o) return { text: o, tone: "muted", title: o };
  const out = o && typeof o === "object" ? o : {};
  if (status === "ended_abnormally" || out.error || out.reason) {
    const why = out.error || out.reason || END_WORDS[out.end] || "no reason stored";
    const text = out.end === "disk_full" ? END_WORDS.disk_full : `ended abnormally: ${why}`;
    return { text, tone: "bad", title: facts || text };
  }
  const success = out.success && typeof out.success === "object" ? out.success : null;
  const arms = success ? ARMS.filter((a) => a in success) : [];
  const stoppedEarly = ["stopped", "injected", "disk_full"].includes(out.end);
  let text;
  let tone = "muted";
  if (arms.length) {
    const done = arms.filter((a) => success[a] === true);
    if (stoppedEarly) {
      const parts = [END_WORDS[out.end]];
      if (done.length === arms.length) parts.push("tasks completed");
      else if (done.length) parts.push(...arms.map((a) => `${a} ${success[a] ? "completed" : "not done"}`));
      text = parts.join(" · ");
    } else if (done.length === arms.length) {
      text = "completed";
      tone = "ok";
    } else if (!done.length) {
      text = "failed";
      tone = "bad";
    } else {
      text = arms.map((a) => `${a} ${success[a] ? "completed" : "failed"}`).join(" · ");
      tone = "bad";
    }
  } else if (out.end) {
    text = END_WORDS[out.end] ?? out.end;
    tone = out.end === "completed" ? "ok" : "muted";
  } else {
    text = status === "ended" ? "ended" : "–";
  }
  return { text, tone, title: facts || text };
}

/** The stored outcome as one precise line (for a hover). */
function outcomeFacts(o) {
  if (o == null || typeof o !== "object") return typeof o === "string" ? o : "";
  const parts = [];
  if (o.end) parts.push(`end: ${o.end}`);
  if (o.success && typeof o.success === "object") {
    parts.push(
      "task success: " +
        Object.entries(o.success)
          .map(([a, v]) => `${a} ${v ? "yes" : "no"}`)
          .join(", "),
    );
  } else if ("success" in o) {
    parts.push("task success: not known");
  }
  if (typeof o.ticks === "number") parts.push(`${o.ticks} ticks`);
  if (typeof o.cell_seconds === "number") parts.push(`${fmtSessionTimeExact(o.cell_seconds)} session time`);
  if (typeof o.faults === "number") parts.push(`${o.faults} fault(s)`);
  if (typeof o.interventions === "number") parts.push(`${o.interventions} intervention(s)`);
  if (o.error) parts.push(`error: ${o.error}`);
  if (o.reason) parts.push(o.reason);
  return parts.join(" · ");
}

// ------------------------------------------------------------------ the timeline's scale

/** The smallest "nice" number (1, 2, 2.5 or 5 × 10^k) at or above x > 0. */
export function niceCeil(x) {
  if (!(x > 0) || !Number.isFinite(x)) return 1;
  const mag = 10 ** Math.floor(Math.log10(x));
  for (const m of [1, 2, 2.5, 5, 10]) if (m * mag >= x * (1 - 1e-9)) return m * mag;
  return 10 * mag;
}

/**
 * One ρ scale for every lane of a timeline: `{max, ticks, thresholds}`. `max` covers every arm's
 * largest finite ρ and twice its largest threshold (so the threshold sits at most half way up),
 * rounded up to a nice number; `ticks` are 0, max / 2 and max; `thresholds` is each arm's own
 * threshold (null where the recording has none).
 */
export function rhoScale(tl) {
  const thresholds = {};
  let top = 0;
  for (const arm of ARMS) {
    const thr = tl?.threshold?.[arm];
    thresholds[arm] = typeof thr === "number" && Number.isFinite(thr) ? thr : null;
    if (thresholds[arm] !== null && thresholds[arm] > 0) top = Math.max(top, 2 * thresholds[arm]);
    for (const p of tl?.rho?.[arm] ?? []) {
      const r = p?.[1];
      if (typeof r === "number" && Number.isFinite(r) && r > top) top = r;
    }
  }
  const max = niceCeil(top > 0 ? top : 1);
  return { max, ticks: [0, max / 2, max], thresholds };
}

/** Whether the arms' thresholds differ (then each lane names its own). */
export function thresholdsDiffer(thresholds) {
  const vals = ARMS.map((a) => thresholds[a]).filter((v) => v !== null && v !== undefined);
  return vals.some((v) => Math.abs(v - vals[0]) > 1e-12);
}

// ------------------------------------------------------------------ frames

/**
 * The time of the recorded frame `dir` frames from `t` (frames lie at t0 + k / rate_hz, the
 * review server picks the nearest), clamped to [t0, t1].
 */
export function stepFrame(t, dir, tl) {
  const rate = tl?.rate_hz > 0 ? tl.rate_hz : 30;
  const t0 = tl?.t0 ?? 0;
  const t1 = tl?.t1 ?? t0;
  const k = Math.round((t - t0) * rate) + Math.sign(dir) * Math.max(1, Math.abs(Math.round(dir)));
  return Math.min(t1, Math.max(t0, t0 + k / rate));
}

// ------------------------------------------------------------------ keyboard

/** The page's shortcuts, in the order the "Keys" hint and docs/dashboard.md list them. */
export const SHORTCUTS = [
  { keys: ["Space"], does: "play / pause", more: "play or pause the recording" },
  { keys: ["←", "→"], does: "one frame", more: "one recorded frame back / on" },
  { keys: ["1–4"], does: "class", more: "the label's class C1–C4" },
  { keys: ["L", "R"], does: "arm", more: "the label's arm, left / right" },
  { keys: ["[", "]"], does: "t0 / t1", more: "the label's t0 / t1 at the current time" },
];

const TEXT_INPUTS = new Set([
  "", "text", "number", "search", "email", "password", "url", "tel", "date", "time",
  "datetime-local", "month", "week",
]);

/** True when keys typed into `el` are text (an input of a text kind, a textarea, a select, or an
 * editable element): shortcuts are then left to the field. */
export function isTyping(el) {
  if (!el || typeof el !== "object") return false;
  const tag = String(el.tagName ?? "").toUpperCase();
  if (tag === "TEXTAREA" || tag === "SELECT") return true;
  if (tag === "INPUT") return TEXT_INPUTS.has(String(el.type ?? "").toLowerCase());
  return el.isContentEditable === true;
}

/**
 * The action of a key press (a KeyboardEvent or `{key, ctrlKey, metaKey, altKey, target}`), or
 * null: `{do: "play"}`, `{do: "step", dir: ±1}`, `{do: "cls", value: "C1"}`, `{do: "arm",
 * value: "left"}`, `{do: "t0"}` / `{do: "t1"}`. Keys with Ctrl, Meta or Alt, and keys typed in
 * a text field, are not shortcuts.
 */
export function keyAction(ev) {
  if (!ev || ev.ctrlKey || ev.metaKey || ev.altKey) return null;
  if (isTyping(ev.target)) return null;
  const k = ev.key;
  if (k === " " || k === "Spacebar") return { do: "play" };
  if (k === "ArrowRight") return { do: "step", dir: 1 };
  if (k === "ArrowLeft") return { do: "step", dir: -1 };
  if (/^[1-9]$/.test(k ?? "")) {
    const c = LABEL_CLASSES[Number(k) - 1];
    return c ? { do: "cls", value: c.cls } : null;
  }
  const low = typeof k === "string" ? k.toLowerCase() : "";
  if (low === "l") return { do: "arm", value: "left" };
  if (low === "r") return { do: "arm", value: "right" };
  if (k === "[") return { do: "t0" };
  if (k === "]") return { do: "t1" };
  return null;
}

// ------------------------------------------------------------------ the label form

/**
 * What is missing or wrong in a label form's values (`{t0, t1, cls, arm}` as the fields hold
 * them), as sentences an operator can act on; empty when the label can be saved.
 */
export function labelProblems({ t0, t1, cls, arm }) {
  const out = [];
  const a = Number.parseFloat(t0);
  const b = Number.parseFloat(t1);
  if (!Number.isFinite(a) || !Number.isFinite(b)) {
    out.push("Set t0 and t1: drag a window on the timeline, or use [ and ] at the scrubber's time.");
  } else if (b <= a) {
    out.push("t1 must be after t0.");
  }
  if (!LABEL_CLASSES.some((c) => c.cls === cls)) out.push("Choose a class (keys 1–4).");
  if (!ARMS.includes(arm)) out.push("Choose the arm (keys L / R).");
  return out;
}

// ------------------------------------------------------------------ events in words

/** A router mode in an operator's words (the mode's name stays in the hover). */
export const MODE_WORDS = {
  run: "running the policy",
  hold: "holding",
  self_recovery: "recovering on its own",
  peer_robot_int: "the other arm helps",
  human_int: "waiting for a person",
};

/** An event kind in an operator's words (the kind's name stays in the hover). */
export const EVENT_WORDS = {
  trigger: "something in its path",
  failsafe: "fail-safe hold",
  decision: "the router decided",
  release: "path clear again",
  resume: "back to the policy",
  fault: "driver fault",
};

/** A mode in words; an unknown one by its name. */
export function modeWords(mode) {
  return MODE_WORDS[mode] ?? (mode == null ? "?" : String(mode));
}

/**
 * The router's reason as a sentence, as the live status writes it (backend/runtime/status.py
 * `sentence`): arms named as arms, capitalised, one full stop.
 */
export function reasonSentence(reason) {
  let text = String(reason ?? "").trim();
  text = text.replace(/\b(?:peer|arm) '(left|right)'/g, "the $1 arm");
  text = text.replace(/\bpolicy '([^']+)'/g, "policy $1");
  text = text.replace(/\b(the (?:left|right) arm) not free\b/g, "$1 is not free");
  text = text.replace(/\s*\(waiting for approval\)$/, "");
  if (!text) return "";
  text = text[0].toUpperCase() + text.slice(1);
  return /[.!?]$/.test(text) ? text : `${text}.`;
}

/**
 * One event in words: `kind` (words for its kind), `text` (the mode change and the reason as a
 * sentence) and `title` (the precise record: kind, modes, ρ, skill, intervention, reason).
 */
export function eventWords(e) {
  const d = e?.data && typeof e.data === "object" ? e.data : (e ?? {});
  const kind = e?.kind ?? d.kind ?? "";
  const parts = [];
  if (d.from !== undefined || d.to !== undefined) {
    parts.push(`${modeWords(d.from)} → ${modeWords(d.to)}`);
  } else if (d.mode) {
    parts.push(modeWords(d.mode));
  }
  const why = reasonSentence(d.reason);
  const text = [parts.join(""), why].filter(Boolean).join(": ");
  const precise = [`kind ${kind}`];
  if (d.from !== undefined || d.to !== undefined) precise.push(`${d.from ?? "?"} → ${d.to ?? "?"}`);
  else if (d.mode) precise.push(`mode ${d.mode}`);
  if (typeof d.rho === "number") precise.push(`rho ${d.rho.toFixed(3)}`);
  for (const k of ["skill", "intervention_id", "status"]) if (d[k] != null) precise.push(`${k} ${d[k]}`);
  if (d.reason) precise.push(`reason: ${d.reason}`);
  return { kind: EVENT_WORDS[kind] ?? kind, text: text || (EVENT_WORDS[kind] ?? kind), title: precise.join(" · ") };
}

// ------------------------------------------------------------------ false alarms

/** Seconds before a trigger that a false-alarm window starts. */
export const FALSE_ALARM_LEAD_S = 0.5;
/** A false-alarm window's length after its trigger when the events show no release. */
export const FALSE_ALARM_TAIL_S = 2.0;

/**
 * The window a "false alarm?" action pre-fills for the trigger `events[i]`: from a little
 * before it to the arm's next release or resume (else FALSE_ALARM_TAIL_S after it), inside
 * the recording's [t0, t1]; times to 0.01 s.
 */
export function falseAlarmSpan(events, i, range) {
  const e = events[i];
  const lo = Number.isFinite(range?.t0) ? range.t0 : 0;
  const hi = Number.isFinite(range?.t1) ? range.t1 : Number.POSITIVE_INFINITY;
  const end = events
    .slice(i + 1)
    .find((x) => x.arm === e.arm && x.t >= e.t && (x.kind === "release" || x.kind === "resume"));
  const t0 = Math.max(lo, e.t - FALSE_ALARM_LEAD_S);
  const t1 = Math.min(hi, end ? end.t : e.t + FALSE_ALARM_TAIL_S);
  const a = Math.floor(t0 * 100 + 1e-6) / 100;
  const b = Math.min(hi, Math.ceil(t1 * 100 - 1e-6) / 100);
  return { arm: e.arm, t0: a, t1: Math.max(a, b) };
}
