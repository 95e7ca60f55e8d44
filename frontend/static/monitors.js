// The monitors page: every monitor version the cell can run (which one runs now, what it was
// made from and on what data, its figures), promote and roll back (admin), recalibrate and
// retrain as background jobs (the estimate first), the jobs with their progress, and the
// comparison of a version with the active one on the labelled sessions: both tables and the
// windows where they differ, each with its frame and a link to Review at that time.
import { api, applyRoles, can, h, $, requireLogin, showError, showNotice, withButton } from "/static/app.js";
import { fmtSessionTime, fmtWallTime, fmtWallTimeExact } from "./review_logic.js";

const st = {
  versions: [],
  promotions: [],
  jobs: [],
  compare: null, // {candidate, current, jobId}
  pollTimer: null,
  seenDone: new Set(),
};

// ------------------------------------------------------------------ words

/** A version's kind in words. */
export const KIND_WORDS = {
  shipped: "shipped",
  imported: "imported",
  calibrated: "recalibrated from labels",
  trained: "retrained",
};

const JOB_WORDS = { calibrate: "recalibration", train: "retraining", compare: "comparison" };
const STATUS_WORDS = {
  queued: "waiting to start",
  running: "running",
  done: "done",
  failed: "failed",
  cancelled: "cancelled",
};

function pct(x, digits = 1) {
  return typeof x === "number" && Number.isFinite(x) ? `${(100 * x).toFixed(digits)}%` : "–";
}

function num(x, digits = 3) {
  return typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) : "–";
}

function fmtSeconds(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "unknown";
  if (s < 90) return `${Math.max(1, Math.round(s))} s`;
  if (s < 5400) return `${Math.round(s / 60)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

/** The sentence of what α promises. */
export function alphaMeans(alpha) {
  const a = Number(alpha);
  if (!(a > 0 && a < 1)) return "α must lie between 0 and 1 (e.g. 0.05).";
  const need = Math.max(1, Math.ceil(1 / a - 1 - 1e-9));
  return (
    `At most ${pct(a, a < 0.01 ? 2 : 1)} of clean windows raise a false alarm, in expectation ` +
    `(split conformal on the clean windows; it needs at least ${need} of them).`
  );
}

/** What a version was made from (its data), one short line and the whole on hover. */
function dataSummary(data) {
  if (!data || typeof data !== "object" || !Object.keys(data).length) return ["–", ""];
  const parts = [];
  const sessions = data.session_ids ?? data.sessions;
  if (Array.isArray(sessions)) parts.push(`${sessions.length} session${sessions.length === 1 ? "" : "s"}`);
  for (const [k, word] of [
    ["n_windows", "windows"],
    ["windows", "windows"],
    ["n_frames", "frames"],
    ["frames", "frames"],
  ]) {
    if (typeof data[k] === "number") parts.push(`${data[k]} ${word}`);
  }
  if (typeof data.alpha === "number") parts.push(`α = ${data.alpha}`);
  if (data.mode) parts.push(data.mode === "scratch" ? "from scratch" : "fine-tuned");
  if (typeof data.epochs === "number") parts.push(`${data.epochs} epochs`);
  if (data.base_data) parts.push(`with ${String(data.base_data).split("/").filter(Boolean).pop()}`);
  if (data.dataset && typeof data.dataset === "string") parts.push(data.dataset);
  return [parts.join(" · ") || "see hover", JSON.stringify(data, null, 1)];
}

/** The newest compare result stored on a version (metrics.compare), or null. */
function latestCompare(metrics) {
  const c = metrics?.compare;
  if (!c || typeof c !== "object") return null;
  if (c.candidate || c.current) return c;
  const keys = Object.keys(c).sort((a, b) => Number(b) - Number(a));
  return keys.length ? c[keys[0]] : null;
}

/** A version's key figures, one short line and the whole on hover. */
function figures(metrics) {
  if (!metrics || typeof metrics !== "object" || !Object.keys(metrics).length) return ["–", ""];
  const parts = [];
  const cal = metrics.calibration;
  const conf = cal ? (cal.conformal ?? conformalOf(cal)) : null;
  if (conf && typeof conf.expected_rate === "number") {
    parts.push(`expected false alarms ${pct(conf.expected_rate)}`);
  } else if (cal) {
    parts.push(`no guarantee at α = ${cal.alpha ?? conf?.alpha ?? "?"} (${cal.n_windows ?? "?"} clean windows)`);
  }
  if (cal && typeof cal.false_alarm_rate_after === "number") {
    parts.push(
      `false alarms on its windows ${pct(cal.false_alarm_rate_before)} to ${pct(cal.false_alarm_rate_after)}`,
    );
  }
  const cmp = latestCompare(metrics);
  const mine = cmp?.candidate?.rates ?? cmp?.candidate ?? null;
  if (mine) {
    const fpr = ["FPR_C1", "FPR_C2", "FPR_C3"].map((k) => mine[k]).filter((x) => typeof x === "number");
    if (fpr.length) parts.push(`false alarms ${pct(Math.max(...fpr))} (worst of C1–C3)`);
    if (typeof mine.TPR_C4 === "number") parts.push(`detects ${pct(mine.TPR_C4)} of C4`);
  }
  const tr = metrics.train;
  if (tr && typeof tr === "object") {
    const nll = Object.values(tr.arms ?? {}).filter((a) => typeof a?.val_nll_after === "number");
    if (nll.length) {
      const fmt = (k) => nll.map((a) => num(a[k], 3)).join(" / ");
      parts.push(`validation NLL ${fmt("val_nll_before")} to ${fmt("val_nll_after")}`);
    }
    if (typeof tr.wall_seconds === "number") parts.push(`trained in ${fmtSeconds(tr.wall_seconds)}`);
  }
  return [parts.join(" · ") || "see hover", JSON.stringify(metrics, null, 1)];
}

/** The conformal part of a calibration report (the object with ``guarantee``), or null. */
function conformalOf(report) {
  if (!report || typeof report !== "object") return null;
  if ("guarantee" in report || "expected_rate" in report) return report;
  for (const v of Object.values(report)) {
    if (v && typeof v === "object" && !Array.isArray(v)) {
      const found = conformalOf(v);
      if (found) return found;
    }
  }
  return null;
}

// ------------------------------------------------------------------ confirm

function confirmDialog(title, text, ok = "Yes") {
  const dlg = $("confirm");
  $("confirm-title").textContent = title;
  $("confirm-text").textContent = text;
  $("confirm-ok").textContent = ok;
  return new Promise((resolve) => {
    let settled = false;
    const done = (v) => {
      if (settled) return;
      settled = true;
      $("confirm-ok").onclick = $("confirm-cancel").onclick = dlg.oncancel = null;
      if (dlg.open) dlg.close();
      resolve(v);
    };
    $("confirm-ok").onclick = () => done(true);
    $("confirm-cancel").onclick = () => done(false);
    dlg.oncancel = () => done(false); // Escape
    dlg.showModal();
  });
}

// ------------------------------------------------------------------ versions

function activeVersion() {
  return st.versions.find((v) => v.active) ?? null;
}

/** The version a rollback returns to (the one promoted before the active one), or null. */
function rollbackTarget() {
  const ids = st.promotions.filter((p) => p.cell === null).map((p) => p.version_id);
  if (!ids.length) return null;
  return ids.slice(1).find((v) => v !== ids[0]) ?? null;
}

function versionRow(v) {
  const [dataText, dataTitle] = dataSummary(v.data);
  const [figText, figTitle] = figures(v.metrics);
  const parent = v.parent_id != null ? `#${v.parent_id}` : "–";
  const actions = h("td", { class: "mo-actions" });
  if (!v.active && can("admin")) {
    actions.append(
      h(
        "button",
        {
          type: "button",
          class: "small primary",
          testid: `promote-${v.id}`,
          title: "Make it the active version: the cell switches at its next episode",
          onclick: (ev) => promote(v, ev.currentTarget),
        },
        "Promote",
      ),
    );
  }
  const act = activeVersion();
  if (!v.active && act) {
    actions.append(
      h(
        "button",
        {
          type: "button",
          class: "small",
          testid: `compare-${v.id}`,
          title: `Replay the labelled sessions with #${v.id} and the active #${act.id}`,
          onclick: () => openCompare(v.id, act.id),
        },
        "Compare with active",
      ),
    );
  }
  if (v.metrics?.calibration) {
    actions.append(
      h(
        "button",
        { type: "button", class: "small link", testid: `report-${v.id}`, onclick: () => showCalibration(v) },
        "report",
      ),
    );
  }
  return h(
    "tr",
    {
      class: v.active ? "active" : "",
      testid: `version-${v.id}`,
      dataset: { active: String(v.active), kind: v.kind, id: v.id },
    },
    h("td", { class: "mono" }, `#${v.id}`),
    h(
      "td",
      {},
      h("div", { class: "row mo-what" },
        v.active ? h("span", { class: "badge mo-active", testid: `version-active-${v.id}`, title: "The live cell runs this version (a promotion takes effect at the next episode)" }, "active") : null,
        h("span", { testid: `version-kind-${v.id}`, title: `kind: ${v.kind}` }, KIND_WORDS[v.kind] ?? v.kind),
      ),
      h("div", { class: "small muted mono ellipsis", title: `${v.path}\nSHA-256 ${v.sha256}\nmonitor ${v.monitor}` },
        `${v.monitor} · ${v.sha256.slice(0, 10)}`),
      v.note ? h("div", { class: "small", testid: `version-note-${v.id}` }, v.note) : null,
    ),
    h("td", {}, parent),
    h("td", { class: "small", title: dataTitle, testid: `version-data-${v.id}` }, dataText),
    h("td", { class: "small", title: figTitle, testid: `version-figures-${v.id}` }, figText),
    h(
      "td",
      { class: "small mo-when", title: fmtWallTimeExact(v.created_at) },
      h("div", {}, v.created_by_name ?? "the system"),
      h("div", { class: "muted" }, fmtWallTime(v.created_at)),
    ),
    actions,
  );
}

function renderVersions() {
  const body = $("versions").querySelector("tbody");
  body.replaceChildren(...st.versions.map(versionRow));
  $("versions-empty").hidden = st.versions.length > 0;
  const act = activeVersion();
  const summary = $("active-summary");
  summary.textContent = act
    ? `the cell runs #${act.id} (${KIND_WORDS[act.kind] ?? act.kind})`
    : "no version promoted yet";
  const back = rollbackTarget();
  const rb = $("rollback");
  rb.disabled = back == null;
  rb.title =
    back == null
      ? "Nothing to roll back to: no earlier version ran"
      : `Run #${back} again (the version before the active one); the cell switches at its next episode`;
  for (const id of ["calib-version", "train-version"]) {
    const sel = $(id);
    const keep = sel.value;
    sel.replaceChildren(
      ...st.versions.map((v) =>
        h("option", { value: String(v.id) }, `#${v.id} ${KIND_WORDS[v.kind] ?? v.kind}${v.active ? " (active)" : ""}`),
      ),
    );
    sel.value = keep && st.versions.some((v) => String(v.id) === keep) ? keep : String(act?.id ?? st.versions[0]?.id ?? "");
  }
  applyRoles($("versions"));
}

async function loadVersions() {
  const [versions, promotions] = await Promise.all([api("/api/monitors"), api("/api/monitors/promotions")]);
  st.versions = versions;
  st.promotions = promotions;
  renderVersions();
}

async function promote(v, button) {
  const act = activeVersion();
  const ok = await confirmDialog(
    `Promote version #${v.id}?`,
    `The cell switches to #${v.id} (${KIND_WORDS[v.kind] ?? v.kind}) at its next episode` +
      (act ? `; #${act.id} runs until then.` : ".") +
      " Roll back returns to the version before it.",
    "Promote",
  );
  if (!ok) return;
  await withButton(button, async () => {
    await api(`/api/monitors/${v.id}/promote`, { method: "POST", body: {} });
    showNotice(`Version #${v.id} promoted: the cell switches at its next episode.`);
    await loadVersions();
  });
}

async function rollback(button) {
  const act = activeVersion();
  const back = rollbackTarget();
  const ok = await confirmDialog(
    "Roll back?",
    `The cell switches back to #${back ?? "?"} at its next episode` +
      (act ? ` (#${act.id} runs until then).` : "."),
    "Roll back",
  );
  if (!ok) return;
  await withButton(button, async () => {
    const v = await api("/api/monitors/rollback", { method: "POST" });
    showNotice(`Rolled back to #${v.id}: the cell switches at its next episode.`);
    await loadVersions();
  });
}

// ------------------------------------------------------------------ calibration report

function showCalibration(v) {
  const cal = v.metrics?.calibration ?? {};
  $("calibration-title").textContent = `Recalibration report of #${v.id}`;
  const parts = [];
  const arms = cal.arms && typeof cal.arms === "object" ? Object.entries(cal.arms) : [];
  const row = (sym, hint, before, after, show = (x) => num(x, 4)) =>
    h(
      "tr",
      {},
      h("td", { title: hint }, sym),
      h("td", { class: "mono" }, show(before)),
      h("td", { class: "mono" }, show(after)),
    );
  const rows = [];
  for (const [arm, r] of arms) {
    rows.push(row(`η (${arm})`, "the innovation threshold η of eq. 3, from clean residuals", r.eta_before, r.eta_after));
    rows.push(row(`s_η (${arm})`, "the innovation scale s_η of eq. 3", r.s_eta_before, r.s_eta_after));
  }
  rows.push(row("ρ_on", "the latch's trigger threshold on the risk ρ", cal.rho_on_before, cal.rho_on_after));
  rows.push(row("ρ_off", "the latch's release threshold on ρ", cal.rho_off_before, cal.rho_off_after));
  rows.push(
    row(
      "false alarms on these windows",
      "the share of the calibration windows where the latch rose",
      cal.false_alarm_rate_before,
      cal.false_alarm_rate_after,
      pct,
    ),
  );
  parts.push(
    h(
      "table",
      { class: "mo-table mo-small", testid: "calibration-table" },
      h("thead", {}, h("tr", {}, h("th", {}, ""), h("th", {}, "before"), h("th", {}, "after"))),
      h("tbody", {}, rows),
    ),
  );
  const conf = cal.conformal ?? conformalOf(cal) ?? {};
  const iv = Array.isArray(conf.interval) ? conf.interval : null;
  const bySource = cal.windows_by_source
    ? Object.entries(cal.windows_by_source)
        .filter(([, n]) => n)
        .map(([k, n]) => `${n} from ${SOURCE_WORDS[k] ?? k.replace(/_/g, " ")}`)
        .join(", ")
    : "";
  parts.push(
    h(
      "dl",
      { class: "kv", testid: "calibration-conformal" },
      h("dt", {}, "clean windows"),
      h("dd", {}, `${cal.n_windows ?? conf.n ?? "–"}${bySource ? ` (${bySource})` : ""}`),
      h("dt", {}, "α"),
      h("dd", {}, String(cal.alpha ?? conf.alpha ?? "–")),
      h("dt", { title: "The false-alarm rate on new clean windows this calibration gives, in expectation" }, "expected false alarms"),
      h("dd", { testid: "calibration-expected" }, pct(conf.expected_rate, 2)),
      h("dt", {}, `${Math.round(100 * (conf.confidence ?? 0.9))}% interval`),
      h("dd", {}, iv ? `${pct(iv[0], 2)} to ${pct(iv[1], 2)}` : "–"),
    ),
  );
  const guarantee = cal.guarantee ?? conf.guarantee;
  if (guarantee) parts.push(h("p", { class: "small", testid: "calibration-guarantee" }, guarantee));
  for (const w of cal.warnings ?? []) parts.push(h("p", { class: "small msg warn" }, String(w)));
  $("calibration-body").replaceChildren(...parts);
  $("calibration").hidden = false;
  $("calibration").scrollIntoView({ block: "nearest" });
}

// ------------------------------------------------------------------ jobs

function jobTitle(j) {
  const p = j.params ?? {};
  const what = JOB_WORDS[j.kind] ?? j.kind;
  if (j.kind === "compare") return `${what} of #${p.candidate_id ?? "?"} with #${p.current_id ?? "active"}`;
  if (j.kind === "train") return `${what} of #${p.version_id ?? "active"} (${p.mode === "scratch" ? "from scratch" : "fine-tune"}, ${p.epochs ?? "?"} epochs)`;
  return `${what} of #${p.version_id ?? "active"} at α = ${p.alpha ?? 0.05}`;
}

function jobItem(j) {
  const pr = j.progress ?? {};
  const done = j.status === "done";
  const frac = done ? 1 : pr.total > 0 ? Math.max(0, Math.min(1, (pr.done ?? 0) / pr.total)) : null;
  const running = j.status === "running" || j.status === "queued";
  const line = [];
  if (done) {
    const took = (Date.parse(j.ended_at) - Date.parse(j.started_at)) / 1000;
    if (Number.isFinite(took)) line.push(`took ${fmtSeconds(took)}`);
  } else {
    if (pr.stage) line.push(pr.stage);
    if (pr.total > 0) line.push(`${pr.done ?? 0}/${pr.total}`);
    if (running && typeof pr.eta_s === "number") line.push(`about ${fmtSeconds(pr.eta_s)} left`);
    if (running && pr.message) line.push(pr.message);
  }
  const actions = h("span", { class: "row mo-job-actions" });
  if (can("admin") && running) {
    actions.append(h("button", { type: "button", class: "small", testid: `job-cancel-${j.id}`, onclick: (ev) => jobAction(j, "cancel", ev.currentTarget) }, "Cancel"));
  }
  if (can("admin") && (j.status === "cancelled" || j.status === "failed")) {
    actions.append(h("button", { type: "button", class: "small", testid: `job-resume-${j.id}`, title: "Go on from its saved state", onclick: (ev) => jobAction(j, "resume", ev.currentTarget) }, "Resume"));
  }
  const newId = j.result?.version_id;
  if (j.status === "done" && newId != null) {
    actions.append(h("a", { href: `#version-${newId}`, testid: `job-version-${j.id}`, onclick: (ev) => { ev.preventDefault(); highlightVersion(newId); } }, `version #${newId}`));
  }
  if (j.kind === "compare" && j.status === "done") {
    actions.append(h("button", { type: "button", class: "small link", testid: `job-show-${j.id}`, onclick: () => showCompareJob(j) }, "show"));
  }
  return h(
    "div",
    { class: `mo-job status-${j.status}`, testid: `job-${j.id}`, dataset: { status: j.status, kind: j.kind } },
    h("div", { class: "row" },
      h("strong", { class: "grow" }, `#${j.id} ${jobTitle(j)}`),
      h("span", { class: `badge job-${j.status}`, testid: `job-status-${j.id}`, title: j.status }, STATUS_WORDS[j.status] ?? j.status),
    ),
    running || frac !== null
      ? h("div", { class: "mo-bar", testid: `job-progress-${j.id}`, dataset: { done: String(pr.done ?? 0), total: String(pr.total ?? 0) }, title: pr.message || "" },
          h("div", { class: "fill", style: `width:${frac === null ? 0 : (100 * frac).toFixed(1)}%` }))
      : null,
    line.length ? h("div", { class: "small muted", testid: `job-stage-${j.id}` }, line.join(" · ")) : null,
    j.error ? h("div", { class: "small msg error", testid: `job-error-${j.id}` }, j.error) : null,
    h("div", { class: "row small muted" },
      h("span", { class: "grow", title: fmtWallTimeExact(j.created_at) }, `by ${j.created_by_name ?? "the system"} · ${fmtWallTime(j.created_at)}`),
      actions,
    ),
  );
}

function renderJobs() {
  const host = $("jobs");
  host.replaceChildren(...(st.jobs.length ? st.jobs.map(jobItem) : [h("div", { class: "empty" }, "No jobs yet.")]));
}

async function loadJobs() {
  try {
    st.jobs = await api("/api/jobs", { query: { limit: 30 } });
  } catch (err) {
    if (err.status === 503) {
      $("jobs").replaceChildren(h("div", { class: "empty" }, "This server runs no jobs."));
      return;
    }
    throw err;
  }
  renderJobs();
  let newlyDone = false;
  for (const j of st.jobs) {
    if (j.status === "done" && !st.seenDone.has(j.id)) {
      if (st.seenDone.size || st.jobsLoaded) newlyDone = true;
      st.seenDone.add(j.id);
    }
  }
  st.jobsLoaded = true;
  if (newlyDone) await loadVersions();
  if (st.compare?.jobId != null) {
    const j = st.jobs.find((x) => x.id === st.compare.jobId);
    if (j) renderCompareJob(j);
  }
  schedulePoll();
}

function schedulePoll() {
  clearTimeout(st.pollTimer);
  const busy = st.jobs.some((j) => j.status === "queued" || j.status === "running");
  st.pollTimer = setTimeout(() => loadJobs().catch((e) => showError(e.message)), busy ? 1500 : 10000);
}

async function jobAction(j, action, button) {
  await withButton(button, async () => {
    await api(`/api/jobs/${j.id}/${action}`, { method: "POST" });
    showNotice(action === "cancel" ? `Job #${j.id} cancelled.` : `Job #${j.id} resumed.`);
    await loadJobs();
  });
}

function highlightVersion(id) {
  const row = $(`version-${id}`);
  if (!row) return;
  row.scrollIntoView({ block: "nearest" });
  row.classList.add("flash");
  setTimeout(() => row.classList.remove("flash"), 2000);
}

function sessionIds(text) {
  const ids = String(text ?? "")
    .split(/[\s,]+/)
    .filter(Boolean)
    .map(Number);
  if (ids.some((x) => !Number.isInteger(x) || x < 1)) throw new Error("sessions: give session ids (e.g. 3, 5, 8) or leave it empty for every labelled session");
  return ids.length ? ids : null;
}

async function submitJob(kind, params, button) {
  await withButton(button, async () => {
    const j = await api("/api/jobs", { method: "POST", body: { kind, params } });
    showNotice(`Job #${j.id} (${JOB_WORDS[kind]}) queued.`);
    await loadJobs();
    return j;
  });
}

function setupForms() {
  const alpha = $("calib-alpha");
  const means = () => ($("calib-alpha-means").textContent = alphaMeans(alpha.value));
  alpha.addEventListener("input", means);
  means();
  $("calib-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    let ids;
    try {
      ids = sessionIds($("calib-sessions").value);
    } catch (err) {
      showError(err.message);
      return;
    }
    const params = { version_id: Number($("calib-version").value), alpha: Number(alpha.value) };
    if (ids) params.session_ids = ids;
    await submitJob("calibrate", params, $("calib-submit"));
  });

  const trainParams = () => {
    const params = {
      version_id: Number($("train-version").value),
      mode: $("train-mode").value,
      epochs: Number($("train-epochs").value),
    };
    const base = $("train-base").value.trim();
    if (base) params.base_data = base;
    return params;
  };
  const stale = () => {
    $("train-start").disabled = true;
    $("train-start").title = "Estimate first";
    $("train-estimate-result").hidden = true;
  };
  for (const id of ["train-version", "train-mode", "train-epochs", "train-base"]) {
    $(id).addEventListener("input", stale);
    $(id).addEventListener("change", stale);
  }
  $("train-estimate").addEventListener("click", (ev) =>
    withButton(ev.currentTarget, async () => {
      const est = await api("/api/jobs/estimate", { method: "POST", body: { kind: "train", params: trainParams() } });
      const out = $("train-estimate-result");
      out.replaceChildren(...estimateWords(est));
      out.hidden = false;
      $("train-start").disabled = false;
      $("train-start").title = "Start the training job in the background";
    }),
  );
  $("train-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if ($("train-start").disabled) return;
    await submitJob("train", trainParams(), $("train-start"));
    stale();
  });
}

/** An estimate (JobEstimate) in words: frames, windows, time; the whole on hover. */
function estimateWords(est) {
  const what = [];
  const n = (k, word) => `${k} ${word}${k === 1 ? "" : "s"}`;
  if (est.sessions != null) what.push(n(est.sessions, "session"));
  if (est.frames != null) what.push(n(est.frames, "frame"));
  if (est.windows != null) what.push(`${n(est.windows, "window")} per arm`);
  const lines = [
    h(
      "div",
      { testid: "train-estimate-text", title: JSON.stringify(est.detail ?? {}, null, 1) },
      `${what.join(", ") || "its data"}; about ${fmtSeconds(est.seconds)} on this server.`,
    ),
  ];
  const how = est.detail?.measured?.how;
  if (how) lines.push(h("div", { class: "muted" }, `measured: ${how}`));
  return lines;
}

// ------------------------------------------------------------------ compare

const COLUMNS = [
  ["FPR_C1", "false alarms C1", "false-positive rate on clean windows (C1)"],
  ["FPR_C2", "false alarms C2", "false-positive rate on clutter outside the corridor (C2)"],
  ["FPR_C3", "false alarms C3", "false-positive rate on passing objects (C3)"],
  ["TNR", "quiet when clean", "true-negative rate over C1–C3"],
  ["TPR_C4", "detects C4", "true-positive rate on blocking objects (C4)"],
  ["BalAcc", "balanced accuracy", "(TNR + TPR_C4) / 2"],
];
/** Where a scored window's truth came from, in words. */
const SOURCE_WORDS = {
  label: "labels",
  intervention: "interventions",
  false_alarm: "false-alarm labels",
  clean_session: "clean sessions",
};
const GROUPS = [
  ["false_alarm_removed", "False alarms that go away", "good"],
  ["false_alarm_added", "False alarms added", "bad"],
  ["detection_lost", "Detections lost", "bad"],
  ["detection_gained", "Detections gained", "good"],
];

/** The windows of one change: ``changed`` filtered by it (or a list under its plural name). */
function changedOf(r, key) {
  if (Array.isArray(r.changed)) return r.changed.filter((w) => w.change === key);
  const plural = key.replace(/^false_alarm_/, "false_alarms_").replace(/^detection_/, "detections_");
  return Array.isArray(r[plural]) ? r[plural] : [];
}

function openCompare(candidate, current) {
  st.compare = { candidate, current, jobId: null };
  $("compare").hidden = false;
  $("compare-title").textContent = `Compare #${candidate} with the active #${current}`;
  $("compare-explain").textContent =
    "Replays the labelled sessions with both versions and scores each window by its label " +
    "(and approved interventions); the four lists below are the windows where they differ.";
  $("compare-tables").replaceChildren();
  $("compare-groups").replaceChildren();
  const done = st.jobs.find(
    (j) =>
      j.kind === "compare" &&
      j.params?.candidate_id === candidate &&
      (j.params?.current_id ?? current) === current &&
      j.status !== "failed" &&
      j.status !== "cancelled",
  );
  const start = $("compare-start");
  start.hidden = !can("admin");
  start.disabled = false;
  if (done) {
    st.compare.jobId = done.id;
    renderCompareJob(done);
  } else {
    $("compare-status").textContent = can("admin") ? "not run yet" : "not run yet (an admin runs it)";
  }
  $("compare").scrollIntoView({ block: "nearest" });
}

function showCompareJob(j) {
  const p = j.params ?? {};
  openCompare(p.candidate_id, p.current_id ?? activeVersion()?.id);
  st.compare.jobId = j.id;
  renderCompareJob(j);
}

function renderCompareJob(j) {
  const status = $("compare-status");
  $("compare-start").hidden = !can("admin") || j.status === "queued" || j.status === "running" || j.status === "done";
  if (j.status !== "done") {
    const pr = j.progress ?? {};
    status.textContent = `job #${j.id}: ${STATUS_WORDS[j.status] ?? j.status}${pr.stage ? ` · ${pr.stage}` : ""}${pr.total > 0 ? ` ${pr.done ?? 0}/${pr.total}` : ""}`;
    if (j.error) status.textContent += ` · ${j.error}`;
    return;
  }
  status.textContent = `job #${j.id}: done ${fmtWallTime(j.ended_at)}`;
  if (status.dataset.shown === String(j.id)) return;
  status.dataset.shown = String(j.id);
  renderCompareResult(j.result ?? {});
}

function metricTable(name, t, testid) {
  const rates = t?.rates ?? t ?? {};
  const counts = t?.counts?.by_class ?? t?.windows ?? null;
  const sources = t?.counts?.by_source ?? t?.sources ?? null;
  const rows = COLUMNS.map(([k, word, hint]) =>
    h("tr", {}, h("td", { title: `${k}: ${hint}` }, word), h("td", { class: "mono", testid: `${testid}-${k}` }, pct(rates[k]))),
  );
  const countText = (obj) =>
    obj && typeof obj === "object"
      ? Object.entries(obj)
          .map(([k, v]) => `${SOURCE_WORDS[k] ?? k} ${v}`)
          .join(" · ")
      : "–";
  return h(
    "div",
    { class: "mo-cmp-table", testid },
    h("h3", {}, name),
    h("table", { class: "mo-table mo-small" }, h("tbody", {}, rows)),
    h("div", { class: "small muted", title: "labelled windows per class" }, `windows: ${countText(counts)}`),
    h("div", { class: "small muted", title: "where each window's truth came from: an operator's label, an intervention's outcome, or the simulator" }, `from: ${countText(sources)}`),
  );
}

function diffRow(group, item, i) {
  const mid = (Number(item.t0) + Number(item.t1)) / 2;
  const t = Number.isFinite(mid) ? mid : Number(item.t0) || 0;
  const q = new URLSearchParams({ t: t.toFixed(3), layers: "P,X,K" });
  const link = `/review#session=${item.session_id}&t=${t.toFixed(2)}`;
  return h(
    "a",
    {
      class: "mo-diff",
      href: link,
      testid: `diff-${group}-${i}`,
      dataset: { session: String(item.session_id), arm: item.arm ?? "" },
      title: [
        "Open in Review at this time",
        typeof item.current_max_rho === "number" ? `highest ρ: active ${num(item.current_max_rho)}, candidate ${num(item.candidate_max_rho)}` : "",
      ]
        .filter(Boolean)
        .join("\n"),
    },
    h("img", { src: `/api/sessions/${item.session_id}/frame?${q}`, alt: `session ${item.session_id} at ${fmtSessionTime(t, 1)}`, loading: "lazy", width: 96, height: 72 }),
    h("span", { class: "small" },
      h("strong", {}, `#${item.session_id}`), ` ${item.arm ?? ""} arm · ${item.cls ?? ""}`,
      h("br"),
      h("span", { class: "mono" }, `${fmtSessionTime(Number(item.t0), 1).replace(/ s$/, "")}–${fmtSessionTime(Number(item.t1), 1)}`),
      item.source ? h("span", { class: "muted" }, ` · from ${SOURCE_WORDS[item.source] ?? item.source}`) : null,
    ),
  );
}

function renderCompareResult(r) {
  const cur = st.compare?.current;
  const cand = st.compare?.candidate;
  $("compare-tables").replaceChildren(
    metricTable(`active #${r.current_id ?? cur ?? "?"}`, r.current, "compare-current"),
    metricTable(`candidate #${r.candidate_id ?? cand ?? "?"}`, r.candidate, "compare-candidate"),
  );
  const MAX = 40;
  $("compare-groups").replaceChildren(
    ...GROUPS.map(([key, title, tone]) => {
      const items = changedOf(r, key);
      return h(
        "div",
        { class: `mo-group tone-${tone}`, testid: `compare-group-${key}`, dataset: { n: String(items.length) } },
        h("h3", {}, `${title} `, h("span", { class: "badge", testid: `compare-count-${key}` }, String(items.length))),
        items.length
          ? h("div", { class: "mo-diffs" }, items.slice(0, MAX).map((it, i) => diffRow(key, it, i)))
          : h("div", { class: "empty small" }, "none"),
        items.length > MAX ? h("div", { class: "small muted" }, `and ${items.length - MAX} more`) : null,
      );
    }),
  );
}

async function startCompare(button) {
  if (!st.compare) return;
  const { candidate, current } = st.compare;
  await withButton(button, async () => {
    const j = await api("/api/jobs", { method: "POST", body: { kind: "compare", params: { candidate_id: candidate, current_id: current } } });
    st.compare.jobId = j.id;
    $("compare-status").dataset.shown = "";
    showNotice(`Comparison job #${j.id} queued.`);
    await loadJobs();
  });
}

// ------------------------------------------------------------------ main

async function main() {
  try {
    await requireLogin();
  } catch {
    return;
  }
  $("versions-refresh").addEventListener("click", () => loadVersions().catch((e) => showError(e.message)));
  $("jobs-refresh").addEventListener("click", () => loadJobs().catch((e) => showError(e.message)));
  $("rollback").addEventListener("click", (ev) => rollback(ev.currentTarget));
  $("compare-start").addEventListener("click", (ev) => startCompare(ev.currentTarget));
  $("compare-close").addEventListener("click", () => {
    $("compare").hidden = true;
    st.compare = null;
  });
  $("calibration-close").addEventListener("click", () => ($("calibration").hidden = true));
  setupForms();
  await loadVersions();
  await loadJobs();
}

main().catch((err) => showError(err.message));
