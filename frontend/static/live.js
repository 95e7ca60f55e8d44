// The live page: polls GET /api/live (~4 Hz) and shows per arm the router mode, ρ against the
// threshold, the latch counts and any fail-safe; a banner when an arm's signal y turns true;
// pending interventions with Approve / Deny; start / stop; the inject form.
import {
  ARMS,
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
const VARIANTS = {
  C1: [],
  C2: [],
  C3: ["hand", "towel", "foam"],
  C4: ["hand", "box", "foam"],
  rack: [],
};
/** Scenarios that take a target arm (rack always knocks the left arm's rack). */
const TARGETED = new Set(["C3", "C4"]);

const view = {
  status: null,
  lastY: {},
  lastTriggerKey: undefined,
  decided: new Set(),
  /** id → the intervention's element in the pending list */
  items: new Map(),
  arms: {},
  pollCount: 0,
  banner: null,
  /** id → the intervention's row from GET /api/interventions (t, mode, box, requested_at) */
  details: new Map(),
};

// ------------------------------------------------------------------ arm cards

function buildArmCards() {
  const tpl = document.getElementById("arm-template");
  const host = tpl.parentElement;
  for (const arm of ARMS) {
    const card = tpl.content.firstElementChild.cloneNode(true);
    card.dataset.testid = `arm-${arm}`;
    card.dataset.arm = arm;
    const part = (role) => card.querySelector(`[data-role="${role}"]`);
    part("name").textContent = arm;
    part("name").title = `the ${arm} arm`;
    const roles = ["mode", "rho", "latch", "y", "skill", "failsafe", "pending", "box"];
    for (const role of [...roles, "approve", "deny"]) part(role).dataset.testid = `${role}-${arm}`;
    part("approve").addEventListener("click", (ev) => decideForArm(arm, "approve", ev.target));
    part("deny").addEventListener("click", (ev) => decideForArm(arm, "deny", ev.target));
    host.append(card);
    view.arms[arm] = { card, part };
  }
}

function renderArm(arm, a, pending) {
  const { card, part } = view.arms[arm];
  const mode = a?.mode ?? "–";
  const badge = part("mode");
  badge.textContent = mode;
  badge.className = `badge mode-${mode}`;
  badge.dataset.mode = mode;
  card.dataset.mode = mode;

  const rho = a?.rho;
  const thr = a?.threshold;
  part("rho").textContent = `${fmt(rho)} / thr ${fmt(thr)}`;
  const bar = part("bar");
  const full = typeof thr === "number" && thr > 0 ? 2 * thr : 1;
  const frac = typeof rho === "number" ? Math.max(0, Math.min(1, rho / full)) : 0;
  bar.querySelector(".fill").style.width = `${(frac * 100).toFixed(1)}%`;
  bar.querySelector(".thr").style.left = typeof thr === "number" && thr > 0 ? "50%" : "100%";
  bar.classList.toggle("over", typeof rho === "number" && typeof thr === "number" && rho > thr);

  const l = a?.latch;
  part("latch").textContent = l
    ? `on ${l.count_on ?? 0}/${l.n_on ?? "?"} · off ${l.count_off ?? 0}/${l.n_off ?? "?"}`
    : "–";
  part("y").textContent = a ? (a.y ? "TRIGGERED" : "clear") : "–";
  part("y").dataset.y = a?.y ? "true" : "false";
  const skill = [a?.skill, a?.actor && a.actor !== a.skill ? `by ${a.actor}` : null]
    .filter(Boolean)
    .join(" ");
  part("skill").textContent = skill;
  part("skill-row").hidden = !skill;
  const reason = a?.failsafe ? `fail-safe: ${a.reason || "holding"}` : a?.reason || "";
  part("failsafe").textContent = reason;
  part("failsafe").title = reason;
  part("failsafe").classList.toggle("muted", !a?.failsafe);
  part("failsafe").dataset.failsafe = a?.failsafe ? "true" : "false";
  card.classList.toggle("triggered", !!a?.y);

  const p = pending;
  part("pending").hidden = !p;
  card.classList.toggle("pending", !!p);
  if (p) {
    const box = fmtBox(p.box ?? a?.box);
    part("box").textContent =
      `intervention #${p.id} pending (${p.mode ?? mode})` + (box ? ` · box ${box}` : "");
    part("approve").dataset.intervention = p.id;
    part("deny").dataset.intervention = p.id;
  }
}

// ------------------------------------------------------------------ trigger banner

function showBanner(arm, a, t) {
  const banner = $("trigger-banner");
  const when = typeof t === "number" ? ` at t = ${t.toFixed(1)} s` : "";
  const rho = a && typeof a.rho === "number" ? ` · ρ ${fmt(a.rho)} > ${fmt(a.threshold)}` : "";
  view.banner = { arm, head: `Trigger: ${arm} arm${when}${rho}` };
  banner.dataset.arm = arm;
  banner.classList.remove("resolved");
  banner.hidden = false;
  bannerText(a);
}

function bannerText(a, cleared = false) {
  if (!view.banner) return;
  const mode = a?.mode ? ` → ${a.mode}` : "";
  $("trigger-text").textContent = `${view.banner.head}${mode}${cleared ? " · signal cleared" : ""}`;
}

function updateBanner(s) {
  const arms = s.arms ?? {};
  const first = view.pollCount === 0;
  for (const arm of ARMS) {
    const y = !!arms[arm]?.y;
    if (y && !view.lastY[arm]) showBanner(arm, arms[arm], s.t);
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
    testid: `deny-reason-${iv.id}`,
    placeholder: "reason for denying (optional)",
    maxlength: 500,
  });
  const approve = h(
    "button",
    { type: "button", class: "good", testid: `approve-${iv.id}` },
    "Approve",
  );
  const deny = h("button", { type: "button", class: "danger", testid: `deny-${iv.id}` }, "Deny");
  approve.addEventListener("click", () => decide(iv.id, "approve", approve));
  deny.addEventListener("click", () => decide(iv.id, "deny", deny, reason.value.trim()));
  const el = h(
    "div",
    { class: "intervention", testid: `intervention-${iv.id}`, dataset: { arm: iv.arm } },
    h("div", { class: "title", "data-role": "title" }),
    h("div", { class: "small mono", "data-role": "detail" }),
    h("div", { class: "small", "data-role": "box" }),
    h("div", { class: "row", dataset: { needs: "operator" } }, approve, deny),
    h("div", { dataset: { needs: "operator" } }, reason),
  );
  applyRoles(el);
  return el;
}

function renderInterventions(list) {
  const host = $("interventions");
  const live = list.filter((iv) => !view.decided.has(iv.id));
  const ids = new Set(live.map((iv) => iv.id));
  for (const id of view.decided) if (!list.some((iv) => iv.id === id)) view.decided.delete(id);
  for (const [id, el] of view.items) {
    if (!ids.has(id)) {
      el.remove();
      view.items.delete(id);
    }
  }
  for (const iv of live) {
    let el = view.items.get(iv.id);
    if (!el) {
      el = interventionItem(iv);
      view.items.set(iv.id, el);
      host.append(el);
    }
    el.querySelector('[data-role="title"]').textContent =
      `#${iv.id} · ${iv.arm} arm · ${iv.mode ?? "human_int"}`;
    const t = typeof iv.t === "number" ? `t = ${iv.t.toFixed(1)} s · ` : "";
    el.querySelector('[data-role="detail"]').textContent =
      `${t}session ${iv.session_id ?? "–"} · requested ${fmtTime(iv.requested_at)}`;
    const box = fmtBox(iv.box);
    el.querySelector('[data-role="box"]').textContent = box ? `evidence box ${box}` : "";
  }
  $("pending-count").textContent = String(live.length);
  $("pending-count").classList.toggle("pending", live.length > 0);
  $("interventions-empty").hidden = live.length > 0;
  return live;
}

async function decide(id, verb, button, reason = "") {
  const body = verb === "deny" && reason ? { reason } : verb === "deny" ? {} : undefined;
  await withButton(button, async () => {
    const iv = await api(`/api/interventions/${id}/${verb}`, { method: "POST", body });
    view.decided.add(id);
    const el = view.items.get(id);
    if (el) {
      el.remove();
      view.items.delete(id);
    }
    showNotice(`Intervention #${id} (${iv?.arm ?? ""} arm) ${verb === "approve" ? "approved" : "denied"}.`);
  });
}

function decideForArm(arm, verb, button) {
  const id = Number(button.dataset.intervention);
  if (!id) return;
  const reason = verb === "deny" ? view.items.get(id)?.querySelector("input")?.value.trim() : "";
  decide(id, verb, button, reason);
}

// ------------------------------------------------------------------ status

function render(s) {
  view.status = s;
  const running = $("live-running");
  running.textContent = s.running ? "running" : "stopped";
  running.className = `badge ${s.running ? "status-running" : "status-ended"}`;
  running.dataset.running = s.running ? "true" : "false";
  $("live-session").textContent = s.session_id ?? "–";
  $("live-t").textContent = typeof s.t === "number" ? `${s.t.toFixed(2)} s` : "–";
  $("live-episode").textContent = fmtEpisode(s.episode) || "–";
  $("live-monitor").textContent = s.monitor ?? "–";
  const loop = typeof s.loop_hz === "number" ? `loop ${s.loop_hz.toFixed(1)} Hz` : null;
  const mon = typeof s.monitor_hz === "number" ? `monitor ${s.monitor_hz.toFixed(1)} Hz` : null;
  $("live-rates").textContent = [loop, mon].filter(Boolean).join(" · ") || "–";
  $("live-error").textContent = s.error ? `live cell: ${s.error}` : "";
  $("live-error").hidden = !s.error;
  $("live-start").disabled = !!s.running;
  $("live-stop").disabled = !s.running;
  // a real rig's latched arm faults (watchdog, e-stop): reconnecting is the operator's call
  const faults = Object.entries(s.arm_faults ?? {}).filter(([, why]) => why);
  $("arm-faults").hidden = faults.length === 0;
  $("arm-faults-text").textContent = faults.map(([arm, why]) => `${arm} arm faulted: ${why}`).join("\n");
  // why a camera's image is missing, in the driver's words (the monitor then holds)
  const problems = Object.values(s.sensor_problems ?? {});
  $("sensor-problems").hidden = problems.length === 0;
  $("sensor-problems").textContent = problems.join("\n");

  renderStorage(s.storage);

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

function renderPending(list) {
  const live = renderInterventions(list);
  const arms = view.status?.arms ?? {};
  for (const arm of ARMS) {
    const a = arms[arm];
    let p = live.find((iv) => iv.arm === arm);
    if (!p && a?.pending_intervention && !view.decided.has(a.pending_intervention)) {
      p = { id: a.pending_intervention, arm, box: a.box, mode: a.mode };
    }
    renderArm(arm, a, p ?? null);
  }
}

function setConnection(ok, text) {
  const el = $("conn-status");
  el.textContent = text;
  el.classList.toggle("lost", !ok);
  el.dataset.ok = ok ? "true" : "false";
}

async function pollOnce() {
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
  renderPending(pending.filter((iv) => (iv.status ?? "pending") === "pending"));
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

// ------------------------------------------------------------------ controls

/** Pause / show the viser view: a paused view's iframe is removed (no rendering, no websocket)
 * and made anew on show. */
function setupViewToggle() {
  const wrap = $("view-wrap");
  const toggle = $("view-toggle");
  const note = $("view-paused");
  const template = $("view-frame").cloneNode(false);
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
      render(await api("/api/live/reconnect", { method: "POST", body: {} }));
      showNotice("Reconnected the faulted arm(s).");
    }),
  );
  $("trigger-dismiss").addEventListener("click", () => ($("trigger-banner").hidden = true));
  for (const verb of ["start", "stop"]) {
    const b = $(`live-${verb}`);
    b.addEventListener("click", () =>
      withButton(b, async () => {
        render(await api(`/api/live/${verb}`, { method: "POST" }));
      }),
    );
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
      const s = await api("/api/live/inject", { method: "POST", body });
      render(s);
      const what = [body.scenario, body.arm, body.variant, body.seed !== undefined ? `seed ${body.seed}` : ""]
        .filter(Boolean)
        .join(" · ");
      result.textContent = `Injected ${what}: the next episode runs it.`;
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
  buildArmCards();
  applyRoles(document);
  setupControls();
  if (!can("operator")) {
    for (const b of document.querySelectorAll("[data-needs] button")) b.disabled = true;
  }
  pollLoop();
}

main().catch((err) => showError(err.message));
