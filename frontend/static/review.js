// The review page: the session list with each session's real outcome; a session's timeline
// (canvas), events, the recorded top view at the scrubber's time with its overlays, legend and
// evidence boxes, play / pause / frame steps; labelling a window (POST / PATCH / DELETE
// /api/labels) and exporting a dataset (POST /api/export). Keyboard shortcuts and the words
// and times shown come from review_logic.js (no DOM there, unit-tested under node).
import {
  ApiError,
  api,
  applyRoles,
  can,
  detailText,
  fmtEpisode,
  h,
  $,
  LAYER_HINTS,
  LAYER_NAMES,
  requireLogin,
  showError,
  showNotice,
  withButton,
} from "/static/app.js";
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
  outcomeOf,
  SHORTCUTS,
  stepFrame,
} from "./review_logic.js";
import { EVENT_COLORS, Timeline } from "./timeline.js";

const PAGE = 50;

const st = {
  sessions: [],
  offset: 0,
  id: null,
  session: null,
  tl: null,
  events: [],
  labels: [],
  t: 0,
  playing: false,
  editing: null,
  frame: { want: null, loading: false, shown: null, objectUrl: null },
  loadToken: 0,
};

let timeline;

// ------------------------------------------------------------------ sessions

function statusText(s) {
  return s === "ended_abnormally" ? "ended abnormally" : (s ?? "–");
}

/** How long a session ran: its session time when stored, else its wall-clock span. */
function duration(s) {
  const cell = s.outcome?.cell_seconds;
  if (typeof cell === "number" && Number.isFinite(cell)) return fmtSessionTime(cell);
  return s.ended_at ? fmtWallSpan(s.started_at, s.ended_at) : "";
}

function sessionItem(s) {
  const abnormal = s.status === "ended_abnormally";
  const outcome = outcomeOf(s);
  return h(
    "button",
    {
      type: "button",
      class: `session-item${abnormal ? " abnormal" : ""}${s.id === st.id ? " selected" : ""}`,
      testid: `session-${s.id}`,
      dataset: { status: s.status ?? "", id: s.id },
      onclick: () => selectSession(s.id),
    },
    h(
      "span",
      { class: "line1" },
      h("strong", {}, `#${s.id}`),
      h(
        "span",
        { class: `badge status-${s.status}`, testid: `session-status-${s.id}` },
        statusText(s.status),
      ),
    ),
    h("span", { class: "small" }, fmtEpisode(s.episode) || s.driver || ""),
    h(
      "span",
      {
        class: `small outcome tone-${outcome.tone}`,
        testid: `session-outcome-${s.id}`,
        dataset: { tone: outcome.tone },
        title: outcome.title,
      },
      outcome.text,
    ),
    h(
      "span",
      { class: "small muted", testid: `session-when-${s.id}`, title: fmtWallTimeExact(s.started_at) },
      [fmtWallTime(s.started_at), duration(s)].filter(Boolean).join(" · "),
    ),
  );
}

async function loadSessions(reset = true) {
  if (reset) st.offset = 0;
  const page = await api("/api/sessions", { query: { limit: PAGE, offset: st.offset } });
  st.sessions = reset ? page : st.sessions.concat(page);
  st.offset += page.length;
  const host = $("sessions");
  host.replaceChildren(...st.sessions.map(sessionItem));
  if (!st.sessions.length) host.append(h("div", { class: "empty" }, "No sessions recorded yet."));
  $("sessions-more").hidden = page.length < PAGE;
}

// ------------------------------------------------------------------ one session

async function selectSession(id) {
  id = Number(id);
  const token = ++st.loadToken;
  pause();
  st.id = id;
  st.tl = null;
  cancelEdit();
  for (const el of document.querySelectorAll(".session-item")) {
    el.classList.toggle("selected", Number(el.dataset.id) === id);
  }
  history.replaceState(null, "", `#session=${id}`);
  $("session-title").textContent = `Session #${id}`;
  $("session-meta").textContent = "loading…";
  $("session-outcome").hidden = true;
  resetLabelForm();
  $("export-submit").disabled = false;
  timeline.setData(null);

  const [session, tl, events, labels] = await Promise.allSettled([
    api(`/api/sessions/${id}`),
    api(`/api/sessions/${id}/timeline`),
    api(`/api/sessions/${id}/events`),
    api("/api/labels", { query: { session_id: id } }),
  ]);
  if (token !== st.loadToken) return;
  st.session = session.status === "fulfilled" ? session.value : null;
  if (st.session) {
    const s = st.session;
    const outcome = outcomeOf(s);
    $("session-title").textContent = `Session #${id} · ${statusText(s.status)}`;
    const out = $("session-outcome");
    out.textContent = outcome.text;
    out.title = outcome.title;
    out.className = `rv-outcome tone-${outcome.tone}`;
    out.dataset.tone = outcome.tone;
    out.hidden = false;
    const meta = $("session-meta");
    meta.textContent = [
      fmtEpisode(s.episode),
      s.monitor,
      s.driver,
      `started ${fmtWallTime(s.started_at)}`,
      duration(s),
    ]
      .filter(Boolean)
      .join(" · ");
    meta.title = `started ${fmtWallTimeExact(s.started_at)}`;
  } else {
    $("session-meta").textContent = session.reason.message;
  }
  st.events = events.status === "fulfilled" ? events.value : [];
  if (tl.status === "fulfilled") {
    st.tl = tl.value;
    if (!st.events.length && Array.isArray(st.tl.events)) st.events = st.tl.events;
  } else {
    showError(`timeline: ${tl.reason.message}`);
  }
  renderEvents();
  st.labels = labels.status === "fulfilled" ? labels.value : [];
  renderLabels();

  const scrub = $("scrub");
  const canPlay = !!st.tl && st.tl.t1 > st.tl.t0;
  $("play").disabled = !canPlay;
  scrub.disabled = !st.tl;
  $("label-submit").disabled = !st.tl;
  if (st.tl) {
    scrub.min = st.tl.t0;
    scrub.max = st.tl.t1;
    scrub.step = st.tl.rate_hz > 0 ? 1 / st.tl.rate_hz : 0.01;
    timeline.setData(st.tl, st.events);
    timeline.setLabels(st.labels);
    seek(st.tl.t0);
  } else {
    $("frame").hidden = true;
    $("frame-empty").hidden = false;
    $("frame-empty").textContent = "No recording to show.";
    renderBoxes(null);
  }
}

// ------------------------------------------------------------------ time, frames, playback

function seek(t, { fromScrub = false } = {}) {
  if (!st.tl) return;
  st.t = Math.min(st.tl.t1, Math.max(st.tl.t0, t));
  if (!fromScrub) $("scrub").value = st.t;
  const time = $("scrub-time");
  time.textContent = `${fmtSessionTime(st.t, 2)} / ${fmtSessionTime(st.tl.t1, 2)}`;
  time.title = `${fmtSessionTimeExact(st.t)} of ${fmtSessionTimeExact(st.tl.t1)}`;
  $("scrub").dataset.t = st.t.toFixed(3);
  timeline.setCursor(st.t);
  requestFrame();
}

function layers() {
  return ["P", "X", "K"].filter((l) => $(`layer-${l}`).checked).join(",");
}

function frameUrl(t) {
  const q = new URLSearchParams({ t: t.toFixed(3), layers: layers() });
  return `/api/sessions/${st.id}/frame?${q}`;
}

/** One frame request in flight at a time; the newest wanted time wins. */
function requestFrame() {
  st.frame.want = frameUrl(st.t);
  if (!st.frame.loading) loadFrame();
}

async function loadFrame() {
  const f = st.frame;
  const url = f.want;
  const t = st.t;
  if (!url || url === f.shown) return;
  f.loading = true;
  try {
    const res = await fetch(url, { credentials: "same-origin" });
    if (!res.ok) {
      let detail = null;
      try {
        detail = (await res.json()).detail;
      } catch {
        /* not JSON */
      }
      throw new ApiError(res.status, detailText(detail, res.status));
    }
    const info = frameInfo(res.headers);
    const blob = await res.blob();
    const img = $("frame");
    const objectUrl = URL.createObjectURL(blob);
    await new Promise((resolve) => {
      img.onload = img.onerror = resolve;
      img.src = objectUrl;
    });
    if (f.objectUrl) URL.revokeObjectURL(f.objectUrl);
    f.objectUrl = objectUrl;
    f.shown = url;
    img.dataset.t = t.toFixed(3);
    img.dataset.layers = layers();
    img.dataset.frameT = info.t === null ? "" : info.t.toFixed(6);
    img.hidden = false;
    $("frame-empty").hidden = true;
    if (info.width && info.height) {
      $("frame-stage").style.setProperty("--ar", String(info.width / info.height));
    }
    renderFrameFacts(info);
    const shownLayers = new URL(url, location.href).searchParams.get("layers") ?? "";
    renderBoxes(shownLayers.split(",").includes("K") ? info : null);
  } catch (err) {
    f.shown = url;
    $("frame").hidden = true;
    $("frame-empty").hidden = false;
    $("frame-empty").textContent = `No frame at t = ${fmtSessionTime(t, 2)}: ${err.message}`;
    renderFrameFacts(null);
    renderBoxes(null);
  } finally {
    f.loading = false;
  }
  if (f.want !== f.shown) loadFrame();
}

/** What the frame's response headers say (backend/data/review.py frame_view). */
function frameInfo(headers) {
  const num = (v) => (v !== null && v !== "" && Number.isFinite(Number(v)) ? Number(v) : null);
  const [w, hgt] = (headers.get("X-Frame-Size") ?? "").split("x").map(Number);
  let evidence = {};
  try {
    evidence = JSON.parse(headers.get("X-Evidence") || "{}") ?? {};
  } catch {
    evidence = {};
  }
  return {
    t: num(headers.get("X-Frame-T")),
    wall: num(headers.get("X-Frame-Wall")),
    width: w > 0 ? w : null,
    height: hgt > 0 ? hgt : null,
    evidence,
  };
}

function renderFrameFacts(info) {
  const ft = $("frame-time");
  const fw = $("frame-wall");
  ft.textContent = info?.t != null ? fmtSessionTime(info.t, 2) : "–";
  ft.title = info?.t != null ? `the recorded frame's session time: ${fmtSessionTimeExact(info.t)}` : "";
  fw.textContent = info?.wall != null ? fmtWallTime(info.wall) : "–";
  fw.title = info?.wall != null ? fmtWallTimeExact(info.wall) : "";
}

/** Each arm's evidence box over the frame (in % of the image, so it follows its size). */
function renderBoxes(info) {
  const host = $("frame-boxes");
  if (!info || !info.width || !info.height) {
    host.replaceChildren();
    return;
  }
  const boxes = Object.entries(info.evidence ?? {}).map(([arm, ev]) => {
    const [x0, y0, x1, y1] = ev.box;
    const pct = (v, n) => `${Math.max(0, Math.min(100, (100 * v) / n)).toFixed(3)}%`;
    const style = [
      `left:${pct(Math.min(x0, x1), info.width)}`,
      `top:${pct(Math.min(y0, y1), info.height)}`,
      `width:${pct(Math.abs(x1 - x0), info.width)}`,
      `height:${pct(Math.abs(y1 - y0), info.height)}`,
    ].join(";");
    const state = ev.y ? "triggered" : "below the threshold";
    return h(
      "div",
      {
        class: `rv-box arm-${arm}${ev.y ? "" : " pending"}`,
        testid: `evidence-box-${arm}`,
        dataset: { arm, triggered: String(!!ev.y) },
        style,
        title: `${arm} arm ${LAYER_NAMES.K}, ${state}: ${LAYER_HINTS.K}`,
      },
      h("span", {}, h("b", {}, `${arm} · ${LAYER_NAMES.K}`), ev.y ? " · triggered" : ""),
    );
  });
  host.replaceChildren(...boxes);
}

let rafId = 0;

function play() {
  if (!st.tl || st.playing) return;
  if (st.t >= st.tl.t1 - 1e-6) seek(st.tl.t0);
  st.playing = true;
  $("play").textContent = "Pause";
  $("play").dataset.playing = "true";
  let last = performance.now();
  const tick = (now) => {
    if (!st.playing) return;
    const speed = Number($("play-speed").value) || 1;
    const t = st.t + ((now - last) / 1000) * speed;
    last = now;
    seek(t);
    if (st.t >= st.tl.t1) pause();
    else rafId = requestAnimationFrame(tick);
  };
  rafId = requestAnimationFrame(tick);
}

function pause() {
  st.playing = false;
  cancelAnimationFrame(rafId);
  $("play").textContent = "Play";
  $("play").dataset.playing = "false";
}

// ------------------------------------------------------------------ events

function renderEvents() {
  const host = $("events");
  if (!st.events.length) {
    host.replaceChildren(h("div", { class: "empty" }, "No events."));
    return;
  }
  const words = st.events.map(eventWords);
  const rows = st.events.map((e, i) =>
    h(
      "tr",
      { testid: `event-${e.id ?? i}`, dataset: { kind: e.kind }, onclick: () => seek(e.t) },
      h("td", { class: "mono", title: fmtSessionTimeExact(e.t) }, fmtSessionTime(e.t, 2)),
      h("td", {}, e.arm ?? "–"),
      h("td", { style: `color:${EVENT_COLORS[e.kind] ?? "inherit"}`, title: e.kind }, words[i].kind),
      h(
        "td",
        { title: words[i].title, testid: `event-text-${e.id ?? i}` },
        words[i].text,
        e.kind === "trigger" && e.arm && can("operator") ? falseAlarmButton(e, i) : null,
      ),
    ),
  );
  host.replaceChildren(
    h(
      "table",
      {},
      h("thead", {}, h("tr", {}, h("th", {}, "time"), h("th", {}, "arm"), h("th", {}, "what"), h("th", {}, ""))),
      h("tbody", {}, rows),
    ),
  );
}

/** "false alarm?" on a trigger: the label form pre-filled around it, the box ticked. */
function falseAlarmButton(e, i) {
  return h(
    "button",
    {
      type: "button",
      class: "link small",
      testid: `event-fa-${e.id ?? i}`,
      title: "Label this trigger a false alarm: the monitor triggered and nothing needed a person",
      onclick: (ev) => {
        ev.stopPropagation();
        const span = falseAlarmSpan(st.events, i, st.tl ?? {});
        cancelEdit();
        $("label-t0").value = span.t0.toFixed(2);
        $("label-t1").value = span.t1.toFixed(2);
        $("label-arm").value = span.arm;
        if (!["C1", "C2", "C3"].includes($("label-cls").value)) $("label-cls").value = "C1";
        syncFalseAlarm();
        $("label-false-alarm").checked = true;
        syncSelection();
        recheckProblems();
        seek(e.t);
        $("label-form").scrollIntoView({ block: "nearest" });
        $("label-cls").focus();
      },
    },
    "false alarm?",
  );
}

// ------------------------------------------------------------------ labels

function labelItem(lab) {
  const author = lab.created_by_name ?? lab.created_by ?? "?";
  const editor = lab.updated_by_name ?? lab.updated_by;
  const who = `by ${author} · ${fmtWallTime(lab.created_at)}`;
  const edited =
    editor != null && lab.updated_at && lab.updated_at !== lab.created_at
      ? ` · edited by ${editor} ${fmtWallTime(lab.updated_at)}`
      : "";
  const whoTitle = [
    `created ${fmtWallTimeExact(lab.created_at)}`,
    edited ? `edited ${fmtWallTimeExact(lab.updated_at)}` : "",
  ]
    .filter(Boolean)
    .join("\n");
  const del = h(
    "button",
    { type: "button", class: "link small", testid: `label-delete-${lab.id}` },
    "delete",
  );
  del.addEventListener("click", (ev) => {
    ev.stopPropagation();
    if (del.dataset.armed !== "true") {
      del.dataset.armed = "true";
      del.textContent = "confirm delete";
      setTimeout(() => {
        del.dataset.armed = "false";
        del.textContent = "delete";
      }, 4000);
      return;
    }
    withButton(del, async () => {
      await api(`/api/labels/${lab.id}`, { method: "DELETE" });
      if (st.editing === lab.id) cancelEdit();
      showNotice(`Label #${lab.id} deleted.`);
      await reloadLabels();
    });
  });
  const edit = h(
    "button",
    { type: "button", class: "link small", testid: `label-edit-${lab.id}` },
    "edit",
  );
  edit.addEventListener("click", (ev) => {
    ev.stopPropagation();
    startEdit(lab);
  });
  const el = h(
    "div",
    {
      class: `label-item${st.editing === lab.id ? " editing" : ""}`,
      testid: `label-${lab.id}`,
      dataset: { cls: lab.cls, arm: lab.arm, falseAlarm: String(!!lab.false_alarm) },
      onclick: () => {
        timeline.setSelection({ t0: lab.t0, t1: lab.t1, arm: lab.arm });
        seek(lab.t0);
      },
    },
    h(
      "div",
      { class: "line1" },
      h("span", { class: "badge", testid: `label-cls-${lab.id}` }, lab.cls),
      h("span", { testid: `label-arm-${lab.id}` }, `${lab.arm} arm`),
      lab.false_alarm
        ? h(
            "span",
            {
              class: "badge rv-fa-badge",
              testid: `label-fa-${lab.id}`,
              title: "the monitor triggered and nothing needed a person",
              style: "border-color:var(--warn);color:#ffe1a0",
            },
            "false alarm",
          )
        : null,
      h(
        "span",
        {
          class: "mono small grow",
          title: `${fmtSessionTimeExact(lab.t0)} to ${fmtSessionTimeExact(lab.t1)}`,
        },
        `${fmtSessionTime(lab.t0, 2).replace(/ s$/, "")}–${fmtSessionTime(lab.t1, 2)}`,
      ),
      h("span", { dataset: { needs: "operator" } }, edit, del),
    ),
    lab.note ? h("div", { class: "small", testid: `label-note-${lab.id}` }, lab.note) : null,
    h("div", { class: "small muted", testid: `label-author-${lab.id}`, title: whoTitle }, who + edited),
  );
  applyRoles(el);
  return el;
}

function renderLabels() {
  const host = $("labels");
  $("labels-count").textContent = String(st.labels.length);
  if (!st.labels.length) {
    host.replaceChildren(h("div", { class: "empty" }, "No labels for this session."));
  } else {
    const sorted = [...st.labels].sort((a, b) => a.t0 - b.t0 || a.id - b.id);
    host.replaceChildren(...sorted.map(labelItem));
  }
  timeline?.setLabels(st.labels);
}

async function reloadLabels() {
  if (st.id == null) return;
  st.labels = await api("/api/labels", { query: { session_id: st.id } });
  renderLabels();
}

function startEdit(lab) {
  st.editing = lab.id;
  $("label-t0").value = lab.t0;
  $("label-t1").value = lab.t1;
  $("label-cls").value = lab.cls;
  $("label-arm").value = lab.arm;
  $("label-note").value = lab.note ?? "";
  syncFalseAlarm();
  $("label-false-alarm").checked = !!lab.false_alarm;
  $("label-form-title").textContent = `Edit label #${lab.id}`;
  $("label-submit").textContent = "Save label";
  $("label-cancel").hidden = false;
  timeline.setSelection({ t0: lab.t0, t1: lab.t1, arm: lab.arm });
  renderLabels();
}

function cancelEdit() {
  st.editing = null;
  $("label-form-title").textContent = "Label a window";
  $("label-submit").textContent = "Add label";
  $("label-cancel").hidden = true;
}

/** The form as a new session starts it: nothing chosen (the operator picks class and arm). */
function resetLabelForm() {
  for (const id of ["label-t0", "label-t1", "label-cls", "label-arm", "label-note"]) $(id).value = "";
  $("label-false-alarm").checked = false;
  syncFalseAlarm();
  showProblems([]);
}

/** A false alarm is a window where nothing needed a person: not for C4 (the box off there). */
function syncFalseAlarm() {
  const box = $("label-false-alarm");
  const c4 = $("label-cls").value === "C4";
  box.disabled = c4;
  if (c4) box.checked = false;
  $("label-false-alarm-field").title = c4
    ? "not for C4: a blocking object needed a person"
    : "the monitor triggered and nothing needed a person";
}

/** The form's problems under it (and its fields marked), or none. */
function showProblems(problems) {
  const box = $("label-problem");
  box.textContent = problems.join(" ");
  box.hidden = !problems.length;
  const bad = new Set(
    problems.flatMap((p) =>
      /class/.test(p) ? ["label-cls"] : /arm/.test(p) ? ["label-arm"] : ["label-t0", "label-t1"],
    ),
  );
  for (const id of ["label-t0", "label-t1", "label-cls", "label-arm"]) {
    $(id).setAttribute("aria-invalid", String(bad.has(id)));
  }
}

function formValues() {
  return {
    t0: $("label-t0").value,
    t1: $("label-t1").value,
    cls: $("label-cls").value,
    arm: $("label-arm").value,
  };
}

/** After a field changed: the problems shown shrink to those still there. */
function recheckProblems() {
  if ($("label-problem").hidden) return;
  showProblems(labelProblems(formValues()));
}

function setupLabelForm() {
  const t0 = $("label-t0");
  const t1 = $("label-t1");
  $("set-t0").addEventListener("click", () => setEnd("t0"));
  $("set-t1").addEventListener("click", () => setEnd("t1"));
  for (const el of [t0, t1, $("label-arm")]) el.addEventListener("change", syncSelection);
  for (const el of [t0, t1, $("label-arm"), $("label-cls")]) {
    el.addEventListener("change", recheckProblems);
  }
  $("label-cls").addEventListener("change", syncFalseAlarm);
  $("label-cancel").addEventListener("click", () => {
    cancelEdit();
    renderLabels();
  });
  $("label-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (st.id == null) return;
    const values = formValues();
    const problems = labelProblems(values);
    showProblems(problems);
    if (problems.length) return;
    const body = {
      arm: values.arm,
      t0: Number.parseFloat(values.t0),
      t1: Number.parseFloat(values.t1),
      cls: values.cls,
      note: $("label-note").value.trim(),
      false_alarm: values.cls !== "C4" && $("label-false-alarm").checked,
    };
    await withButton($("label-submit"), async () => {
      if (st.editing != null) {
        const lab = await api(`/api/labels/${st.editing}`, { method: "PATCH", body });
        showNotice(`Label #${lab?.id ?? st.editing} saved.`);
        cancelEdit();
        $("label-cls").value = "";
        $("label-arm").value = "";
        $("label-false-alarm").checked = false;
      } else {
        const lab = await api("/api/labels", { method: "POST", body: { session_id: st.id, ...body } });
        const fa = lab.false_alarm ? ", false alarm" : "";
        showNotice(`Label #${lab.id} added (${lab.cls}, ${lab.arm} arm${fa}).`);
        $("label-note").value = "";
        $("label-cls").value = "";
        $("label-arm").value = "";
        $("label-false-alarm").checked = false;
      }
      await reloadLabels();
    });
  });
}

/** t0 or t1 of the form at the scrubber's time. */
function setEnd(which) {
  if (!st.tl) return;
  $(`label-${which}`).value = st.t.toFixed(2);
  syncSelection();
  recheckProblems();
}

function syncSelection() {
  const a = Number.parseFloat($("label-t0").value);
  const b = Number.parseFloat($("label-t1").value);
  if (Number.isFinite(a) && Number.isFinite(b) && b > a) {
    timeline.setSelection({ t0: a, t1: b, arm: $("label-arm").value });
  }
}

// ------------------------------------------------------------------ export

async function exportSessions(button, sessionIds) {
  const out = $("export-result");
  out.hidden = true;
  await withButton(button, async () => {
    const body = sessionIds ? { session_ids: sessionIds } : {};
    const r = await api("/api/export", { method: "POST", body });
    out.replaceChildren(
      h("div", {}, "Exported to "),
      h("div", { testid: "export-path" }, r.path),
      h("div", { class: "muted" }, `${r.n_episodes} episode(s) · ${r.n_windows} labelled window(s)`),
      r.splits ? h("div", { class: "muted" }, `splits: ${JSON.stringify(r.splits)}`) : null,
    );
    out.hidden = false;
    out.scrollIntoView({ block: "nearest" });
  });
}

// ------------------------------------------------------------------ main

async function main() {
  try {
    await requireLogin();
  } catch {
    return;
  }
  timeline = new Timeline($("timeline-canvas"), {
    onSeek: (t) => {
      pause();
      seek(t);
    },
    onSelect: (sel) => {
      $("label-t0").value = sel.t0.toFixed(2);
      $("label-t1").value = sel.t1.toFixed(2);
      if (sel.arm) $("label-arm").value = sel.arm;
      recheckProblems();
    },
  });
  $("play").addEventListener("click", () => (st.playing ? pause() : play()));
  $("scrub").addEventListener("input", (ev) => {
    pause();
    seek(Number(ev.target.value), { fromScrub: true });
  });
  for (const l of ["P", "X", "K"]) $(`layer-${l}`).addEventListener("change", requestFrame);
  $("sessions-refresh").addEventListener("click", () =>
    loadSessions(true).catch((e) => showError(e.message)),
  );
  $("sessions-more").addEventListener("click", () =>
    loadSessions(false).catch((e) => showError(e.message)),
  );
  $("export-submit").addEventListener("click", (ev) =>
    st.id != null ? exportSessions(ev.currentTarget, [st.id]) : undefined,
  );
  $("export-all").addEventListener("click", (ev) => exportSessions(ev.currentTarget, null));
  document.addEventListener("keydown", onKey);
  setupLayers();
  renderKeys();
  setupLabelForm();
  if (!can("operator")) for (const b of document.querySelectorAll("[data-needs] button")) b.disabled = true;
  applyRoles(document);

  await loadSessions(true);
  const m = /session=(\d+)/.exec(location.hash);
  const t = /[&#]t=([0-9.]+)/.exec(location.hash);
  if (m) {
    await selectSession(Number(m[1]));
    if (t && st.id === Number(m[1])) seek(Number(t[1]));
  }
}

// ------------------------------------------------------------------ layers, keys

/** The layer toggles and legend named from the one table (LAYER_NAMES; the hint on hover). */
function setupLayers() {
  for (const l of ["P", "X", "K"]) {
    const name = document.querySelector(`[data-layer-name="${l}"]`);
    if (name) name.textContent = LAYER_NAMES[l];
    $(`layer-label-${l}`).title = LAYER_HINTS[l];
  }
}

function renderKeys() {
  const host = $("keys-hint");
  const parts = [h("span", {}, "Keys")];
  for (const s of SHORTCUTS) {
    const item = h("span", { class: "rv-shortcut", title: s.more });
    s.keys.forEach((k, j) => {
      if (j) item.append(" ");
      item.append(h("kbd", {}, k));
    });
    item.append(` ${s.does}`);
    parts.push(item);
  }
  host.replaceChildren(...parts);
}

function onKey(ev) {
  const action = keyAction(ev);
  if (!action) return;
  if (action.do === "cls" || action.do === "arm") {
    if (!can("operator") || st.id == null) return;
    const el = $(action.do === "cls" ? "label-cls" : "label-arm");
    el.value = action.value;
    el.dispatchEvent(new Event("change"));
    ev.preventDefault();
    return;
  }
  if (!st.tl) return;
  ev.preventDefault();
  if (document.activeElement instanceof HTMLButtonElement) document.activeElement.blur();
  if (action.do === "play") {
    st.playing ? pause() : play();
  } else if (action.do === "step") {
    pause();
    seek(stepFrame(st.t, action.dir, st.tl));
  } else if (action.do === "t0" || action.do === "t1") {
    if (can("operator")) setEnd(action.do);
  }
}

main().catch((err) => showError(err.message));
