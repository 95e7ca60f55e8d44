// The live page: polls GET /api/live (~4 Hz) and shows per arm its state in plain words (the
// precise term in the hover), ρ against the threshold, where the trigger stands and why; a
// banner when an arm triggers; what waits for a person, with what Approve and Deny will do, and
// what other operators decided; the pace of the cell; start / stop; the inject form.
// With cell agents (GET /api/cells lists one), a cell list on top: each cell's health, state
// and pending count; the selected cell's status, controls and view (an agent cell's view is its
// newest top-camera JPEG); every cell's pending requests, each naming its cell, Approve
// disabled (with the reason) while that cell's agent is not connected.
import {
  ARMS,
  LAYER_HINTS,
  LAYER_NAMES,
  api,
  applyRoles,
  can,
  fmt,
  fmtBox,
  fmtEpisode,
  fmtTime,
  h,
  $,
  requireLogin,
  showError,
  showNotice,
  withButton,
} from "/static/app.js";

const POLL_MS = 250;
/** Polls between two reads of the cell list (~1 Hz). */
const CELLS_EVERY = 4;
/** An agent cell's view image: read at most this often (the agent sends ≤ 1 frame a second). */
const VIEW_MS = 700;
const VARIANTS = {
  C1: [],
  C2: [],
  C3: ["hand", "towel", "foam"],
  C4: ["hand", "box", "foam"],
  rack: [],
};
/** Scenarios that take a target arm (rack always knocks the left arm's rack). */
const TARGETED = new Set(["C3", "C4"]);
/** Each arm's colour in the overlays (patchmon/overlay.py ARM_COLORS). */
const ARM_RGB = { left: [40, 140, 255], right: [255, 140, 0] };
/** The arm badge's short word per state (the card's state line says it in full). */
const BADGE = {
  run: "running",
  hold: "holding",
  self_recovery: "recovering",
  peer_robot_int: "peer help",
  human_int: "person",
};

const view = {
  status: null,
  lastY: {},
  lastTriggerKey: undefined,
  /** id → the intervention's element in the pending list */
  items: new Map(),
  arms: {},
  pollCount: 0,
  banner: null,
  /** id → the intervention's row from GET /api/interventions (t, mode, box, requested_at) */
  details: new Map(),
  /** id → what this page's operator was told when their decision came too late */
  late: new Map(),
  /** ids this page decided (kept out of the list until the server's list drops them too) */
  decided: new Set(),
};

/** The local 3D view's iframe, to make anew (after a pause, or back from an agent cell). */
let viewTemplate = null;

/** The cells of this dashboard (GET /api/cells); off while only a local cell runs. */
const fleet = {
  /** GET /api/cells answered with at least one agent cell: the cell list is shown */
  on: false,
  /** GET /api/cells is not served here (the page is the single-cell page) */
  absent: false,
  cells: [],
  byName: new Map(),
  /** the selected cell's name (null: the local cell) */
  selected: null,
  /** cell name → its newest status (the selected one's, and those with pending requests) */
  statuses: new Map(),
  /** session id → its cell's name (an intervention names its session) */
  sessionCell: new Map(),
  /** the newest pending rows of every cell (GET /api/interventions?status=pending) */
  pending: null,
  /** polls so far (the cell list is read every CELLS_EVERY-th) */
  tick: 0,
  /** the agent view: the cell shown, the object URL shown, the frame's wall and session time */
  viewName: null,
  viewUrl: null,
  viewWall: null,
  viewT: null,
  viewKey: null,
  viewLoop: 0,
};

const rgb = (arm) => `rgb(${ARM_RGB[arm].join(",")})`;
const cap = (word) => word.charAt(0).toUpperCase() + word.slice(1);

/** An ISO time as the wall clock's HH:MM:SS (local time; the full date in the hover). */
function clock(iso) {
  const d = new Date(iso);
  if (!iso || Number.isNaN(d.getTime())) return String(iso ?? "–");
  return d.toLocaleTimeString(undefined, { hour12: false });
}

// ------------------------------------------------------------------ legend

function buildLegend() {
  const host = $("overlay-legend");
  const swatch = (cls, style = {}) => {
    const el = h("i", { class: cls });
    Object.assign(el.style, style);
    return el;
  };
  const item = (key, ...marks) =>
    h(
      "span",
      { class: "item", title: LAYER_HINTS[key], testid: `legend-${key}` },
      ...marks,
      LAYER_NAMES[key],
    );
  const both = (fn) => ARMS.map((arm) => fn(arm));
  host.replaceChildren(
    item("P", ...both((arm) => swatch("tint", { background: rgb(arm) }))),
    item("X", swatch("heat")),
    item("K", ...both((arm) => swatch("outline", { borderColor: rgb(arm) }))),
    h(
      "span",
      { class: "item arms-key", title: "Each arm's colour in the overlays and the 3D view" },
      ...ARMS.flatMap((arm) => [swatch("dot", { background: rgb(arm) }), `${arm} `]),
    ),
  );
}

// ------------------------------------------------------------------ arm cards

function buildArmCards() {
  const tpl = document.getElementById("arm-template");
  const host = tpl.parentElement;
  for (const arm of ARMS) {
    const card = tpl.content.firstElementChild.cloneNode(true);
    card.dataset.testid = `arm-${arm}`;
    card.dataset.arm = arm;
    card.style.setProperty("--arm", rgb(arm));
    const part = (role) => card.querySelector(`[data-role="${role}"]`);
    part("name").textContent = `${arm} arm`;
    for (const role of ["mode", "state", "rho", "progress", "skill", "why"]) {
      part(role).dataset.testid = `${role}-${arm}`;
    }
    part("rho-label").title =
      "ρ_t (eq. 7): the evidence in the arm's corridor / its threshold ρ_on (the bar's mark)";
    host.append(card);
    view.arms[arm] = { card, part };
  }
}

function renderArm(arm, a) {
  const { card, part } = view.arms[arm];
  const mode = a?.mode ?? "–";
  const key = a?.failsafe ? "failsafe" : mode;
  const badge = part("mode");
  const yours = mode === "human_int" && a?.approval === "pending";
  badge.textContent = a?.failsafe ? "fail-safe" : yours ? "needs you" : (BADGE[mode] ?? "–");
  badge.className = `badge mode-${a?.failsafe ? "hold" : mode}`;
  badge.dataset.mode = mode;
  badge.title = a?.state_term ?? "";
  card.dataset.mode = mode;
  card.dataset.state = key;
  part("state").textContent = a?.state ?? "–";
  part("state").title = a?.state_term ?? "";

  const rho = a?.rho;
  const thr = a?.threshold;
  part("rho").textContent =
    typeof rho === "number" ? `${fmt(rho)} / ${fmt(thr)}` : "no signal yet";
  part("rho").title = typeof thr === "number" ? `ρ ${fmt(rho)}, threshold ${fmt(thr)}` : "";
  const bar = part("bar");
  const full = typeof thr === "number" && thr > 0 ? 2 * thr : 1;
  const frac = typeof rho === "number" ? Math.max(0, Math.min(1, rho / full)) : 0;
  bar.querySelector(".fill").style.width = `${(frac * 100).toFixed(1)}%`;
  bar.querySelector(".thr").style.left = typeof thr === "number" && thr > 0 ? "50%" : "100%";
  bar.classList.toggle("over", typeof rho === "number" && typeof thr === "number" && rho > thr);

  const l = a?.latch;
  part("progress").textContent = a?.progress ?? "";
  part("progress").title = l
    ? `latch (eq. 8): rise ${l.count_on}/${l.n_on} active frames, release ${l.count_off}/${l.n_off} ` +
      `release frames; y = ${a.y}` +
      (a.latched ? `; router: ${a.clear_ticks ?? 0}/${a.release_window ?? "?"} clear ticks` : "")
    : "";
  part("skill").textContent = a?.skill_text ?? "";
  part("skill").hidden = !a?.skill_text;
  part("skill").title = a?.skill ? `skill ${a.skill}, actor ${a.actor}` : "";
  // a pending request says why in its own (wider) card
  const quiet = (mode === "run" && !a?.failsafe) || a?.pending_intervention;
  part("why").textContent = quiet ? "" : (a?.why ?? "");
  part("why").title = a?.reason ? `the router's reason: ${a.reason}` : "";
  part("why").dataset.failsafe = a?.failsafe ? "true" : "false";
  card.dataset.y = a?.y ? "true" : "false";
  card.classList.toggle("triggered", !!a?.y);
  card.classList.toggle("pending", !!a?.pending_intervention);
}

// ------------------------------------------------------------------ trigger banner

function showBanner(arm, a, t) {
  const banner = $("trigger-banner");
  const when = typeof t === "number" ? ` at t = ${t.toFixed(1)} s` : "";
  const rho = a && typeof a.rho === "number" ? `ρ ${fmt(a.rho)} > threshold ${fmt(a.threshold)}` : "";
  view.banner = { arm, head: `${cap(arm)} arm stopped${when}: something is in its path`, rho };
  banner.dataset.arm = arm;
  banner.classList.remove("resolved");
  banner.hidden = false;
  bannerText(a);
}

function bannerText(a, cleared = false) {
  if (!view.banner) return;
  const now = a?.state ? `. Now: ${a.state}` : "";
  $("trigger-text").textContent = `${view.banner.head}${now}${cleared ? " (path clear)" : ""}.`;
  $("trigger-text").title = [view.banner.rho, a?.state_term ? `router mode ${a.state_term}` : ""]
    .filter(Boolean)
    .join("; ");
}

function updateBanner(s) {
  const arms = s.arms ?? {};
  const first = view.pollCount === 0;
  for (const arm of ARMS) {
    const y = !!arms[arm]?.y;
    if (y && !view.lastY[arm]) showBanner(arm, arms[arm], arms[arm]?.triggered_at ?? s.t);
    view.lastY[arm] = y;
  }
  const lt = s.last_trigger;
  const key = lt ? `${lt.session_id}:${lt.arm}:${lt.t}` : null;
  if (!first && key && key !== view.lastTriggerKey && !arms[lt.arm]?.y) {
    // a trigger that came and went between two polls
    showBanner(lt.arm, arms[lt.arm], lt.t);
  }
  view.lastTriggerKey = key;
  const banner = $("trigger-banner");
  if (!banner.hidden && view.banner) {
    const cleared = !ARMS.some((arm) => arms[arm]?.y);
    banner.classList.toggle("resolved", cleared);
    bannerText(arms[view.banner.arm], cleared);
  }
}

// ------------------------------------------------------------------ interventions

function interventionItem(iv) {
  const reason = h("input", {
    testid: `deny-reason-${iv.arm}`,
    placeholder: "why deny (optional)",
    maxlength: 500,
    "aria-label": "Reason for denying (optional)",
  });
  const offlineId = `offline-${iv.id}`;
  const approve = h(
    "button",
    { type: "button", class: "good", testid: `approve-${iv.arm}`, dataset: { intervention: iv.id } },
    "Approve",
  );
  const deny = h(
    "button",
    { type: "button", class: "danger", testid: `deny-${iv.arm}`, dataset: { intervention: iv.id } },
    "Deny",
  );
  approve.addEventListener("click", () => decide(iv.id, "approve", approve));
  deny.addEventListener("click", () => decide(iv.id, "deny", deny, reason.value.trim()));
  const el = h(
    "div",
    { class: "intervention", testid: `intervention-${iv.id}`, dataset: { arm: iv.arm } },
    h("div", { class: "small cell-name", "data-role": "cell", testid: `intervention-cell-${iv.id}`, hidden: true }),
    h("div", { class: "title", "data-role": "title" }),
    h("div", { class: "small muted", "data-role": "why", testid: `pending-why-${iv.arm}` }),
    h("div", { class: "small", "data-role": "approve-means", testid: `approve-means-${iv.arm}` }),
    h("div", { class: "small next", "data-role": "next", testid: `next-step-${iv.arm}` }),
    h("div", { class: "small offline", "data-role": "offline", id: offlineId, testid: offlineId, hidden: true }),
    h("div", { class: "row actions", dataset: { needs: "operator" } }, approve, deny, reason),
  );
  applyRoles(el);
  return el;
}

/**
 * The pending requests. `armsOf(iv)` gives the arms' status of the cell that asked; with the
 * cell list on, each request names its cell, and `offlineOf(iv)` says why its cell cannot take a
 * decision now (Approve and Deny are then disabled, the reason shown beside them).
 */
function renderInterventions(list, armsOf, offlineOf = () => "") {
  const host = $("interventions");
  const ids = new Set(list.map((iv) => iv.id));
  for (const [id, el] of view.items) {
    if (!ids.has(id)) {
      el.remove();
      view.items.delete(id);
    }
  }
  for (const iv of list) {
    let el = view.items.get(iv.id);
    if (!el) {
      el = interventionItem(iv);
      view.items.set(iv.id, el);
      host.append(el);
    }
    const a = armsOf(iv)[iv.arm] ?? {};
    const cellLine = el.querySelector('[data-role="cell"]');
    cellLine.hidden = !fleet.on;
    if (fleet.on) {
      const cell = iv.cell ?? "";
      el.dataset.cell = cell;
      cellLine.textContent = cell ? `cell ${cell}` : "cell: looking it up…";
    }
    const t = typeof iv.t === "number" ? ` since t = ${iv.t.toFixed(1)} s` : "";
    const title = el.querySelector('[data-role="title"]');
    title.textContent = `${cap(iv.arm)} arm: waiting for a person${t}`;
    const box = fmtBox(iv.box);
    title.title =
      `intervention #${iv.id} (${iv.mode ?? "human_int"}), session ${iv.session_id ?? "–"}, ` +
      `requested ${fmtTime(iv.requested_at)}` + (box ? `; evidence box ${box}` : "");
    el.querySelector('[data-role="why"]').textContent = a.why ? `Why: ${a.why}` : "";
    el.querySelector('[data-role="why"]').title = a.reason ? `the router's reason: ${a.reason}` : "";
    el.querySelector('[data-role="approve-means"]').textContent = a.approve_means ?? "";
    const offline = offlineOf(iv);
    const line = el.querySelector('[data-role="offline"]');
    line.textContent = offline;
    line.hidden = !offline;
    el.dataset.offline = offline ? "true" : "false";
    const approve = el.querySelector(`[data-testid="approve-${iv.arm}"]`);
    const deny = el.querySelector(`[data-testid="deny-${iv.arm}"]`);
    for (const b of [approve, deny]) {
      if (offline) {
        b.disabled = true;
        b.setAttribute("aria-describedby", line.id);
      } else if (b.dataset.offline === "true") {
        b.disabled = !can("operator");
        b.removeAttribute("aria-describedby");
      }
      b.dataset.offline = offline ? "true" : "false";
    }
    deny.title = offline || (a.deny_means ?? "");
    approve.title = offline || (a.approve_means ?? "");
    el.querySelector('[data-role="next"]').textContent = a.next_step ? `Next: ${a.next_step}` : "";
  }
  $("pending-count").textContent = String(list.length);
  $("pending-count").classList.toggle("pending", list.length > 0);
  $("interventions-empty").hidden = list.length > 0;
}

/** The session's decided interventions, who decided and when (other operators' too). */
function renderResolved(resolved) {
  const host = $("resolved");
  const newest = new Map();
  for (const r of resolved ?? []) newest.set(r.arm, r);
  const rows = [...newest.values()].map((r) => {
    const verb = r.status === "denied" ? "denied" : "approved";
    const done = r.status === "done" ? "; the person's work is done" : "";
    const late = view.late.get(r.id);
    return h(
      "div",
      {
        class: `resolved-item ${verb}`,
        testid: `resolved-${r.arm}`,
        dataset: { intervention: r.id, status: r.status, by: r.by ?? "" },
        title: `intervention #${r.id}, decided ${fmtTime(r.at)}`,
      },
      `${cap(r.arm)} arm's request: ${verb} by ${r.by ?? "the system"} at ${clock(r.at)}${done}` +
        (late ? ` (your ${late} came after it)` : "") +
        ".",
    );
  });
  host.replaceChildren(...rows);
}

async function decide(id, verb, button, reason = "") {
  const body = verb === "deny" && reason ? { reason } : verb === "deny" ? {} : undefined;
  if (button) button.disabled = true;
  try {
    const el = view.items.get(id);
    const iv = await api(`/api/interventions/${id}/${verb}`, { method: "POST", body });
    if (el) {
      el.remove();
      view.items.delete(id);
      view.decided.add(id);
    }
    const cell = fleet.on && el?.dataset.cell ? ` (cell ${el.dataset.cell})` : "";
    showNotice(
      `The ${iv?.arm ?? ""} arm's request ${verb === "approve" ? "approved" : "denied"}${cell}.`,
    );
  } catch (err) {
    if (err.status === 409 && /is not connected/.test(err.message)) {
      showError(err.message); // the cell's agent is away: nothing was decided
    } else if (err.status === 409) {
      // someone decided first: show what they decided (from the status), not an error
      view.late.set(id, verb === "approve" ? "approval" : "denial");
      showNotice(err.message);
    } else {
      showError(err.message);
    }
  } finally {
    if (button) button.disabled = false;
  }
  try {
    await pollOnce();
  } catch {
    /* the poll loop reports the connection */
  }
}

// ------------------------------------------------------------------ status

function render(s) {
  view.status = s;
  const running = $("live-running");
  running.textContent = s.running ? "running" : "stopped";
  running.className = `badge ${s.running ? "status-running" : "status-ended"}`;
  running.dataset.running = s.running ? "true" : "false";
  $("live-session").textContent = s.session_id ?? "–";
  $("live-t").textContent = typeof s.t === "number" ? `${s.t.toFixed(1)} s` : "–";
  $("live-episode").textContent = fmtEpisode(s.episode) || "–";
  $("live-monitor").textContent = s.monitor ?? "–";
  const parts = [
    typeof s.loop_hz === "number" ? `cell ${s.loop_hz.toFixed(1)} Hz` : null,
    typeof s.monitor_hz === "number" ? `monitor ${s.monitor_hz.toFixed(1)} Hz` : null,
    typeof s.realtime_ratio === "number" ? `${s.realtime_ratio.toFixed(2)}\u00d7 real time` : null,
    typeof s.monitor_age_s === "number" ? `monitor ${s.monitor_age_s.toFixed(2)} s behind` : null,
  ];
  $("live-rates").textContent = parts.filter(Boolean).join(" · ") || "–";
  const notes = s.rate_notes ?? [];
  $("rate-notes").textContent = notes.map((n) => n[0].toUpperCase() + n.slice(1) + ".").join("\n");
  $("rate-notes").hidden = notes.length === 0;
  $("rate-notes").title = $("live-rates").textContent;
  $("live-error").textContent = s.error ? `live cell: ${s.error}` : "";
  $("live-error").hidden = !s.error;
  $("live-start").disabled = !!s.running;
  $("live-stop").disabled = !s.running;
  $("live-start").hidden = !!s.running;
  $("live-stop").hidden = !s.running;
  // a real rig's latched arm faults (watchdog, e-stop): reconnecting is the operator's call
  const faults = Object.entries(s.arm_faults ?? {}).filter(([, why]) => why);
  $("arm-faults").hidden = faults.length === 0;
  $("arm-faults-text").textContent = faults.map(([arm, why]) => `${arm} arm faulted: ${why}`).join("\n");
  // why a camera's image is missing, in the driver's words (the monitor then holds)
  const problems = Object.values(s.sensor_problems ?? {});
  $("sensor-problems").hidden = problems.length === 0;
  $("sensor-problems").textContent = problems.join("\n");

  renderStorage(s.storage);
  for (const arm of ARMS) renderArm(arm, s.arms?.[arm]);
  renderResolved(s.resolved);
  updateBanner(s);
  view.pollCount += 1;
}

/** The data dir's storage; a full disk's hold (no session may start) in the panel's top line. */
function renderStorage(st) {
  const hold = st?.hold ?? "";
  $("storage-hold").textContent = hold;
  $("storage-hold").hidden = !hold;
  $("storage-warning").textContent = st?.warning ? `storage: ${st.warning}` : "";
  $("storage-warning").hidden = !st?.warning;
  if (!st) {
    $("live-storage").textContent = "–";
    return;
  }
  const mb = (x) => (typeof x === "number" ? (x >= 1000 ? `${(x / 1000).toFixed(1)} GB` : `${x.toFixed(0)} MB`) : "?");
  const limits = [st.keep_gb ? `${st.keep_gb} GB` : null, st.keep_days ? `${st.keep_days} d` : null]
    .filter(Boolean)
    .join(" / ");
  const pruned = st.last_pruned
    ? ` · pruned ${st.last_pruned.session_ids.length} (${mb(st.last_pruned.freed_mb)}) ${fmtTime(st.last_pruned.at)}`
    : "";
  $("live-storage").textContent =
    `${mb(st.free_mb)} free · recordings ${mb(st.recordings_mb)}` +
    (limits ? ` · keep ${limits}` : "") +
    pruned;
}

/** A control's answer: the cell's status (rendered at once), else the next poll shows it. */
function renderResult(s) {
  if (s && typeof s === "object" && "arms" in s) render(s);
}

function setConnection(ok, text) {
  const el = $("conn-status");
  el.textContent = text;
  el.classList.toggle("lost", !ok);
  el.dataset.ok = ok ? "true" : "false";
}

/** The single-cell page: the local cell's status and its pending requests. */
async function pollLocal() {
  const s = await api("/api/live");
  render(s);
  let pending = s.pending;
  const missing = Array.isArray(pending) && pending.some((iv) => !view.details.has(iv.id));
  if (!Array.isArray(pending) || missing || (pending.length && view.pollCount % 4 === 0)) {
    // the full rows (t, mode, box, requested_at) at ~1 Hz while any is pending
    const rows = await api("/api/interventions", { query: { status: "pending" } });
    view.details = new Map(rows.map((iv) => [iv.id, iv]));
    if (!Array.isArray(pending)) pending = rows;
  }
  pending = pending.map((iv) => ({ ...view.details.get(iv.id), ...iv }));
  renderInterventions(
    pending.filter((iv) => (iv.status ?? "pending") === "pending"),
    () => s.arms ?? {},
  );
  setConnection(true, s.running ? "live" : "idle");
}

async function pollOnce() {
  const tick = fleet.tick++;
  if (tick % CELLS_EVERY === 0) await pollCells();
  if (!fleet.on) {
    await pollLocal();
    return;
  }
  const row = selectedRow() ?? localRow();
  if (row === null) {
    renderInterventions([], () => ({}));
    setConnection(true, "no cell");
    return;
  }
  const s = await api(statusPath(row));
  fleet.statuses.set(row.name, s);
  render(s);
  renderLink(row, s);
  await pollPending(tick, row);
  setConnection(true, s.running ? "live" : "idle");
}

async function pollLoop() {
  for (;;) {
    const started = performance.now();
    try {
      await pollOnce();
    } catch (err) {
      setConnection(false, err.status ? `error: ${err.message}` : "connection lost");
    }
    const period = document.hidden ? 1000 : POLL_MS;
    const wait = Math.max(30, period - (performance.now() - started));
    await new Promise((r) => setTimeout(r, wait));
  }
}

// ------------------------------------------------------------------ cells

const enc = encodeURIComponent;
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/** The local cell's row of GET /api/cells (null: this process runs none). */
function localRow() {
  return fleet.cells.find((c) => c.kind === "local") ?? null;
}

/** The selected cell's row (null: the local cell, or none is listed). */
function selectedRow() {
  return fleet.selected === null ? null : (fleet.byName.get(fleet.selected) ?? null);
}

function agentSelected() {
  return selectedRow()?.kind === "agent";
}

/** Where a cell's status is (the local cell's: /api/live) and its controls (`verb`). */
function statusPath(row, verb = "") {
  if (row?.kind === "agent") return `/api/cells/${enc(row.name)}${verb ? `/${verb}` : ""}`;
  return verb ? `/api/live/${verb}` : "/api/live";
}

/** The selected cell's control route. */
function controlPath(verb) {
  return statusPath(fleet.on ? (selectedRow() ?? localRow()) : null, verb);
}

/** Seconds as "12 s ago" / "5 min ago"; past an hour the wall clock of `iso`. */
function ago(seconds, iso) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return iso ? `at ${clock(iso)}` : "";
  if (seconds < 90) return `${Math.max(0, Math.round(seconds))} s ago`;
  if (seconds < 3600) return `${Math.round(seconds / 60)} min ago`;
  return iso ? `at ${fmtTime(iso)}` : `${Math.round(seconds / 3600)} h ago`;
}

function lastSeen(row) {
  return row?.last_seen ? `last seen ${ago(row.age_s, row.last_seen)}` : "never connected";
}

/** Why a cell takes no decision now ("" while it can: the local cell, a connected agent). */
function offlineText(row) {
  if (!row || row.kind !== "agent" || row.connected) return "";
  return `${row.name} is not connected (${lastSeen(row)}); its arms stay held.`;
}

/** GET /api/cells at ~1 Hz: the cell list shows once an agent cell is registered, its token
 * not revoked (or when
 * this process runs no cell of its own). A server without the route keeps the single-cell page. */
async function pollCells() {
  if (fleet.absent) return;
  let rows;
  try {
    rows = await api("/api/cells");
  } catch (err) {
    if (err.status === 404 && !fleet.on) fleet.absent = true;
    return; // the status poll reports a lost connection
  }
  if (!Array.isArray(rows)) return;
  // a revoked cell can no longer connect: it is not listed here (`patchmon admin cell list` and
  // Review still have it and its sessions)
  rows = rows.filter((r) => !r.revoked);
  const wasOn = fleet.on;
  fleet.cells = rows;
  fleet.byName = new Map(rows.map((r) => [r.name, r]));
  fleet.on = rows.some((r) => r.kind === "agent") || localRow() === null;
  if (fleet.selected !== null && !fleet.byName.has(fleet.selected)) fleet.selected = null;
  if (fleet.on && fleet.selected === null && localRow() === null && rows.length) {
    fleet.selected = rows[0].name;
  }
  renderCells();
  if (fleet.on !== wasOn || fleet.on) setViewFor();
}

function cellItem(row) {
  const part = (role, cls, testid) =>
    h("span", { class: cls, "data-role": role, testid: testid ? `${testid}-${row.name}` : null });
  const el = h(
    "button",
    { type: "button", class: "cell-item", testid: `cell-${row.name}`, dataset: { cell: row.name } },
    h(
      "span",
      { class: "line1" },
      h("span", { class: "dot", "aria-hidden": "true" }),
      h("span", { class: "name" }, row.name),
      part("kind", "badge kind", "cell-kind"),
      part("health", "health grow", "cell-health"),
      part("pending", "badge", "cell-pending"),
    ),
    part("info", "line2 ellipsis", "cell-info"),
  );
  el.addEventListener("click", () => select(row.name));
  return el;
}

function renderCells() {
  $("cells").hidden = !fleet.on;
  if (!fleet.on) {
    $("cell-offline").hidden = true;
    for (const el of document.querySelectorAll("[data-cell-field]")) el.hidden = true;
    return;
  }
  const host = $("cell-list");
  const chosen = fleet.selected ?? localRow()?.name;
  const els = new Map([...host.children].map((el) => [el.dataset.cell, el]));
  for (const [name, el] of els) if (!fleet.byName.has(name)) el.remove();
  for (const row of fleet.cells) {
    const el = els.get(row.name) ?? cellItem(row);
    host.append(el); // in the list's order
    const part = (role) => el.querySelector(`[data-role="${role}"]`);
    const agent = row.kind === "agent";
    const up = !agent || !!row.connected;
    el.dataset.kind = row.kind;
    el.dataset.connected = up ? "true" : "false";
    el.setAttribute("aria-pressed", row.name === chosen ? "true" : "false");
    part("kind").textContent = agent ? "agent" : "local";
    part("kind").title = agent
      ? "Runs on its own robot PC (patchmon agent); its arms' safety stays there"
      : "Runs in this server's process";
    part("health").textContent = !agent ? "this server" : up ? "connected" : `disconnected · ${lastSeen(row)}`;
    part("health").title = agent && row.last_seen ? `last sync ${fmtTime(row.last_seen)}` : "";
    const n = Number(row.pending ?? 0);
    part("pending").textContent = `${n} waiting`;
    part("pending").classList.toggle("pending", n > 0);
    const info = [
      row.state ?? (row.running ? "running" : row.running === false ? "stopped" : null),
      fmtEpisode(row.episode),
      row.session_id ? `session ${row.session_id}` : null,
      row.monitor_version_id ? `monitor v${row.monitor_version_id}` : null,
      row.host ?? row.agent?.host ?? null,
    ].filter(Boolean);
    part("info").textContent = info.join(" · ") || "–";
    part("info").title = part("info").textContent;
    el.title = `Show ${row.name}${agent ? "" : " (this server's cell)"}`;
  }
  $("cells-empty").hidden = fleet.cells.length > 0;
  const away = fleet.cells.filter((r) => r.kind === "agent" && !r.connected).length;
  const count = fleet.cells.length;
  $("cells-summary").textContent =
    `${count} cell${count === 1 ? "" : "s"}` + (away ? ` · ${away} not connected` : "");
}

function select(name) {
  const local = localRow();
  const next = local && name === local.name ? null : name;
  if (next === fleet.selected) return;
  fleet.selected = next;
  // a fresh start for the newly shown cell: no banner carried over from the other one
  view.lastY = {};
  view.lastTriggerKey = undefined;
  view.banner = null;
  view.pollCount = 0;
  $("trigger-banner").hidden = true;
  renderCells();
  setViewFor();
  pollOnce().catch(() => {});
}

/** The selected cell's link: a disconnected agent's cell says so, and takes no controls. */
function renderLink(row, s) {
  const off = offlineText(row);
  $("cell-offline").textContent = off;
  $("cell-offline").hidden = !off;
  $("live-cell").textContent =
    row.kind === "agent"
      ? `${row.name} (agent${row.host ?? s?.link?.agent?.host ? ` on ${row.host ?? s.link.agent.host}` : ""}, ${row.connected ? "connected" : lastSeen(row)})`
      : `${row.name} (this server)`;
  for (const el of document.querySelectorAll("[data-cell-field]")) el.hidden = false;
  for (const id of ["live-start", "live-stop", "inject-submit", "reconnect"]) {
    const b = $(id);
    if (off) {
      b.disabled = true;
      b.dataset.offline = "true";
    } else if (b.dataset.offline === "true") {
      b.dataset.offline = "false";
      if (id === "inject-submit" || id === "reconnect") b.disabled = !can("operator");
    }
  }
}

/** Every cell's pending requests (GET /api/interventions?status=pending, ~2 Hz), each named by
 * its cell; the asking cells' statuses (why, what Approve does) at ~1 Hz. */
async function pollPending(tick, shown) {
  if (tick % 2 === 0 || fleet.pending === null) {
    const rows = await api("/api/interventions", { query: { status: "pending" } });
    await nameCells(rows);
    const ids = new Set(rows.map((r) => r.id));
    for (const id of view.decided) if (!ids.has(id)) view.decided.delete(id);
    fleet.pending = rows;
    if (tick % CELLS_EVERY === 0) {
      const asking = new Set(rows.map((r) => r.cell).filter((c) => c && c !== shown.name));
      for (const name of asking) {
        const row = fleet.byName.get(name);
        if (!row) continue;
        try {
          fleet.statuses.set(name, await api(statusPath(row)));
        } catch {
          /* keep its last status */
        }
      }
    }
  }
  renderInterventions(
    fleet.pending.filter((iv) => !view.decided.has(iv.id)),
    (iv) => fleet.statuses.get(iv.cell)?.arms ?? {},
    (iv) => offlineText(fleet.byName.get(iv.cell)),
  );
}

/** Each row's cell: its own `cell`, else its session's (GET /api/sessions/{id}, kept). */
async function nameCells(rows) {
  for (const iv of rows) {
    if (iv.cell) continue;
    if (!fleet.sessionCell.has(iv.session_id)) {
      try {
        const run = await api(`/api/sessions/${iv.session_id}`);
        fleet.sessionCell.set(iv.session_id, run.cell);
      } catch {
        continue;
      }
    }
    const cell = fleet.sessionCell.get(iv.session_id);
    // the local cell's sessions carry its cell file's name
    iv.cell = fleet.byName.has(cell) ? cell : (localRow()?.name ?? cell);
  }
}

/** The view for the selected cell: the local cell's 3D view (the iframe), an agent cell's
 * newest top-camera frame (GET /api/cells/{name}/view.jpg, ≤ 1.4 Hz) with its age. */
function setViewFor() {
  const wrap = $("view-wrap");
  const agent = agentSelected();
  const none = fleet.on && localRow() === null && !agent;
  $("cell-view").hidden = !(agent || none);
  $("view-toggle").hidden = agent || none;
  if (agent || none) {
    $("view-frame")?.remove();
    $("view-paused").hidden = true;
  } else {
    const paused = wrap.dataset.paused === "true";
    if (!paused && !$("view-frame") && viewTemplate) wrap.prepend(viewTemplate.cloneNode(false));
    $("view-paused").hidden = !paused;
  }
  if (none) $("cell-view-age").textContent = "No cell to show.";
  const name = agent ? selectedRow().name : null;
  if (name === fleet.viewName) return;
  fleet.viewName = name;
  fleet.viewWall = null;
  fleet.viewT = null;
  fleet.viewKey = null;
  const img = $("cell-view-img");
  img.removeAttribute("src");
  if (fleet.viewUrl) URL.revokeObjectURL(fleet.viewUrl);
  fleet.viewUrl = null;
  if (!none) $("cell-view-age").textContent = "no frame yet";
  fleet.viewLoop += 1;
  if (name) viewLoop(fleet.viewLoop, name);
}

async function viewLoop(gen, name) {
  while (gen === fleet.viewLoop) {
    const started = performance.now();
    try {
      await loadViewFrame(name, gen);
    } catch {
      /* the status poll reports a lost connection */
    }
    renderViewAge();
    const period = document.hidden ? 5000 : VIEW_MS;
    await sleep(Math.max(100, period - (performance.now() - started)));
  }
}

async function loadViewFrame(name, gen) {
  const res = await fetch(`/api/cells/${enc(name)}/view.jpg`, {
    credentials: "same-origin",
    cache: "no-cache",
  });
  if (gen !== fleet.viewLoop) return;
  if (res.status === 404) {
    if (!fleet.viewUrl) $("cell-view-age").textContent = `no frame from ${name} yet`;
    return;
  }
  if (!res.ok) return;
  const wall = Number.parseFloat(res.headers.get("X-Frame-Wall") ?? "");
  const t = Number.parseFloat(res.headers.get("X-Frame-Time") ?? "");
  const blob = await res.blob();
  if (gen !== fleet.viewLoop) return;
  const key = Number.isFinite(wall) ? wall : t;
  if (Number.isFinite(key) && key === fleet.viewKey && fleet.viewUrl) return; // the same frame
  fleet.viewKey = key;
  const url = URL.createObjectURL(blob);
  const img = $("cell-view-img");
  img.src = url;
  img.alt = `${name}'s top camera`;
  if (fleet.viewUrl) URL.revokeObjectURL(fleet.viewUrl);
  fleet.viewUrl = url;
  fleet.viewWall = Number.isFinite(wall) ? wall : null;
  fleet.viewT = Number.isFinite(t) ? t : null;
  $("cell-view").dataset.wall = fleet.viewWall === null ? "" : String(fleet.viewWall);
}

/** The view frame's age: from its wall time (``X-Frame-Wall``) when the dashboard gives it,
 * else estimated from the cell's status (how far its session time is past the frame's, at its
 * real-time ratio, plus the status's own age at the dashboard). */
function viewAge() {
  if (fleet.viewWall !== null) return { age: Math.max(0, Date.now() / 1000 - fleet.viewWall), est: false };
  const s = fleet.statuses.get(fleet.viewName);
  if (fleet.viewT === null || typeof s?.t !== "number") return null;
  const ratio = typeof s.realtime_ratio === "number" && s.realtime_ratio > 0.01 ? s.realtime_ratio : 1;
  const link = typeof s.link?.age_s === "number" ? s.link.age_s : 0;
  return { age: Math.max(0, (s.t - fleet.viewT) / ratio + link), est: true };
}

function renderViewAge() {
  if (!fleet.viewName || fleet.viewUrl === null) return;
  const a = viewAge();
  const t = fleet.viewT === null ? "" : ` (t = ${fleet.viewT.toFixed(1)} s)`;
  const off = offlineText(fleet.byName.get(fleet.viewName));
  const old = a === null ? "" : ` ${a.est ? "≈ " : ""}${a.age < 10 ? a.age.toFixed(1) : Math.round(a.age)} s old`;
  $("cell-view-age").textContent =
    `${fleet.viewName}: frame${old}${t}` + (off ? " (not connected: the last frame it sent)" : "");
  $("cell-view-age").title = a?.est
    ? "estimated from the cell's session time and its real-time ratio"
    : "the frame's wall time at the cell against this computer's clock";
  $("cell-view").dataset.age = a === null ? "" : a.age.toFixed(2);
}

// ------------------------------------------------------------------ controls

/** Pause / show the viser view: a paused view's iframe is removed (no rendering, no websocket)
 * and made anew on show. */
function setupViewToggle() {
  const wrap = $("view-wrap");
  const toggle = $("view-toggle");
  const note = $("view-paused");
  const template = $("view-frame").cloneNode(false);
  viewTemplate = template;
  toggle.addEventListener("click", () => {
    const pause = wrap.dataset.paused !== "true";
    wrap.dataset.paused = pause ? "true" : "false";
    if (pause) $("view-frame")?.remove();
    else wrap.prepend(template.cloneNode(false));
    note.hidden = !pause;
    toggle.textContent = pause ? "Show view" : "Pause view";
    toggle.title = pause ? "Show the 3D view again" : "Pause the 3D view (the cell keeps running)";
  });
}

function setupControls() {
  setupViewToggle();
  const reconnect = $("reconnect");
  reconnect.addEventListener("click", () =>
    withButton(reconnect, async () => {
      renderResult(await api(controlPath("reconnect"), { method: "POST", body: {} }));
      showNotice("Reconnected the faulted arm(s).");
    }),
  );
  $("trigger-dismiss").addEventListener("click", () => ($("trigger-banner").hidden = true));
  for (const verb of ["start", "stop"]) {
    const b = $(`live-${verb}`);
    b.addEventListener("click", (ev) => {
      ev.preventDefault(); // inside the session line's <summary>: do not toggle the details
      withButton(b, async () => {
        renderResult(await api(controlPath(verb), { method: "POST" }));
      });
    });
  }

  const scenario = $("inject-scenario");
  const arm = $("inject-arm");
  const variant = $("inject-variant");
  const syncForm = () => {
    const sc = scenario.value;
    arm.disabled = !TARGETED.has(sc);
    variant.replaceChildren(
      h("option", { value: "" }, "random"),
      ...VARIANTS[sc].map((v) => h("option", { value: v }, v)),
    );
    variant.disabled = VARIANTS[sc].length === 0;
  };
  scenario.addEventListener("change", syncForm);
  syncForm();

  const form = $("inject-form");
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const body = { scenario: scenario.value };
    if (!arm.disabled && arm.value) body.arm = arm.value;
    if (!variant.disabled && variant.value) body.variant = variant.value;
    const seed = $("inject-seed").value.trim();
    if (seed !== "") body.seed = Number(seed);
    const result = $("inject-result");
    result.hidden = true;
    await withButton($("inject-submit"), async () => {
      renderResult(await api(controlPath("inject"), { method: "POST", body }));
      const what = [body.scenario, body.arm, body.variant, body.seed !== undefined ? `seed ${body.seed}` : ""]
        .filter(Boolean)
        .join(" · ");
      result.textContent = `Injected ${what}: the current episode ends and the next one runs it.`;
      result.hidden = false;
    });
  });
}

async function main() {
  try {
    await requireLogin();
  } catch {
    return;
  }
  buildLegend();
  buildArmCards();
  applyRoles(document);
  setupControls();
  if (!can("operator")) {
    for (const b of document.querySelectorAll("[data-needs] button")) b.disabled = true;
  }
  pollLoop();
}

main().catch((err) => showError(err.message));
