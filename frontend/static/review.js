// The review page: the session list; a session's timeline (canvas), events, the recorded top
// view at the scrubber's time with layer toggles, play / pause; labelling a window
// (POST / PATCH / DELETE /api/labels) and exporting a dataset (POST /api/export).
import {
  ApiError,
  api,
  applyRoles,
  can,
  detailText,
  fmt,
  fmtEpisode,
  fmtTime,
  h,
  $,
  requireLogin,
  showError,
  showNotice,
  withButton,
} from "/static/app.js";
import { EVENT_COLORS, Timeline } from "/static/timeline.js";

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
  return s === "ended_abnormally" ? "⚠ ended abnormally" : (s ?? "–");
}

function duration(s) {
  if (!s.started_at || !s.ended_at) return "";
  const dt = (new Date(s.ended_at) - new Date(s.started_at)) / 1000;
  return Number.isFinite(dt) ? `${dt.toFixed(0)} s` : "";
}

function outcomeText(o) {
  if (o == null || o === "") return "";
  if (typeof o === "string") return o;
  if (typeof o === "object") {
    if ("success" in o) return o.success ? "success" : "failed";
    return Object.entries(o)
      .slice(0, 3)
      .map(([k, v]) => `${k}: ${typeof v === "object" ? JSON.stringify(v) : v}`)
      .join(", ");
  }
  return String(o);
}

function sessionItem(s) {
  const abnormal = s.status === "ended_abnormally";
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
      { class: "small muted" },
      [fmtTime(s.started_at), duration(s), outcomeText(s.outcome)].filter(Boolean).join(" · "),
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
    $("session-title").textContent = `Session #${id} · ${statusText(s.status)}`;
    $("session-meta").textContent = [fmtEpisode(s.episode), s.monitor, s.driver]
      .filter(Boolean)
      .join(" · ");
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
    scrub.step = st.tl.rate_hz > 0 ? Math.min(0.05, 1 / st.tl.rate_hz) : 0.01;
    timeline.setData(st.tl, st.events);
    timeline.setLabels(st.labels);
    seek(st.tl.t0);
  } else {
    $("frame").hidden = true;
    $("frame-empty").hidden = false;
    $("frame-empty").textContent = "No recording to show.";
  }
}

// ------------------------------------------------------------------ time, frames, playback

function seek(t, { fromScrub = false } = {}) {
  if (!st.tl) return;
  st.t = Math.min(st.tl.t1, Math.max(st.tl.t0, t));
  if (!fromScrub) $("scrub").value = st.t;
  $("scrub-time").textContent = `${st.t.toFixed(2)} / ${st.tl.t1.toFixed(2)} s`;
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
    img.hidden = false;
    $("frame-empty").hidden = true;
  } catch (err) {
    f.shown = url;
    $("frame").hidden = true;
    $("frame-empty").hidden = false;
    $("frame-empty").textContent = `No frame at t = ${t.toFixed(2)} s: ${err.message}`;
  } finally {
    f.loading = false;
  }
  if (f.want !== f.shown) loadFrame();
}

let rafId = 0;

function play() {
  if (!st.tl || st.playing) return;
  if (st.t >= st.tl.t1 - 1e-6) seek(st.tl.t0);
  st.playing = true;
  $("play").textContent = "❚❚ Pause";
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
  $("play").textContent = "▶ Play";
  $("play").dataset.playing = "false";
}

// ------------------------------------------------------------------ events

/** An event's data in a few words (the whole of it on hover). */
function eventSummary(e) {
  const d = e.data ?? e;
  if (d == null || typeof d !== "object") return d == null ? "" : String(d);
  const parts = [];
  if (d.from !== undefined || d.to !== undefined) parts.push(`${d.from ?? "?"} → ${d.to ?? "?"}`);
  else if (d.mode) parts.push(d.mode);
  if (typeof d.rho === "number") parts.push(`ρ ${fmt(d.rho)}`);
  for (const k of ["skill", "intervention_id", "status"]) if (d[k] != null) parts.push(`${k} ${d[k]}`);
  return parts.join(" · ");
}

function eventTitle(e) {
  const d = e.data ?? {};
  return typeof d === "object" && d.reason ? d.reason : JSON.stringify(d);
}

function renderEvents() {
  const host = $("events");
  if (!st.events.length) {
    host.replaceChildren(h("div", { class: "empty" }, "No events."));
    return;
  }
  const rows = st.events.map((e, i) =>
    h(
      "tr",
      { testid: `event-${e.id ?? i}`, dataset: { kind: e.kind }, onclick: () => seek(e.t) },
      h("td", { class: "mono" }, fmt(e.t, 2)),
      h("td", {}, e.arm ?? "–"),
      h("td", { style: `color:${EVENT_COLORS[e.kind] ?? "inherit"}` }, e.kind),
      h("td", { class: "mono ellipsis", title: eventTitle(e) }, eventSummary(e)),
    ),
  );
  host.replaceChildren(
    h(
      "table",
      {},
      h("thead", {}, h("tr", {}, h("th", {}, "t (s)"), h("th", {}, "arm"), h("th", {}, "kind"), h("th", {}, ""))),
      h("tbody", {}, rows),
    ),
  );
}

// ------------------------------------------------------------------ labels

function labelItem(lab) {
  const author = lab.created_by_name ?? lab.created_by ?? "?";
  const editor = lab.updated_by_name ?? lab.updated_by;
  const who = `by ${author} · ${fmtTime(lab.created_at)}`;
  const edited =
    editor != null && lab.updated_at && lab.updated_at !== lab.created_at
      ? ` · edited by ${editor} ${fmtTime(lab.updated_at)}`
      : "";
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
      dataset: { cls: lab.cls, arm: lab.arm },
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
      h("span", { class: "mono small grow" }, `${fmt(lab.t0, 2)}–${fmt(lab.t1, 2)} s`),
      h("span", { dataset: { needs: "operator" } }, edit, del),
    ),
    lab.note ? h("div", { class: "small", testid: `label-note-${lab.id}` }, lab.note) : null,
    h("div", { class: "small muted", testid: `label-author-${lab.id}` }, who + edited),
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

function setupLabelForm() {
  const t0 = $("label-t0");
  const t1 = $("label-t1");
  $("set-t0").addEventListener("click", () => {
    t0.value = st.t.toFixed(2);
    syncSelection();
  });
  $("set-t1").addEventListener("click", () => {
    t1.value = st.t.toFixed(2);
    syncSelection();
  });
  for (const el of [t0, t1, $("label-arm")]) el.addEventListener("change", syncSelection);
  $("label-cancel").addEventListener("click", () => {
    cancelEdit();
    renderLabels();
  });
  $("label-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (st.id == null) return;
    const a = Number.parseFloat(t0.value);
    const b = Number.parseFloat(t1.value);
    if (!Number.isFinite(a) || !Number.isFinite(b)) {
      showError("Set t0 and t1 (drag on the timeline, or use the scrubber buttons).");
      return;
    }
    if (b <= a) {
      showError("t1 must be after t0.");
      return;
    }
    const body = {
      arm: $("label-arm").value,
      t0: a,
      t1: b,
      cls: $("label-cls").value,
      note: $("label-note").value.trim(),
    };
    await withButton($("label-submit"), async () => {
      if (st.editing != null) {
        const lab = await api(`/api/labels/${st.editing}`, { method: "PATCH", body });
        showNotice(`Label #${lab?.id ?? st.editing} saved.`);
        cancelEdit();
      } else {
        const lab = await api("/api/labels", { method: "POST", body: { session_id: st.id, ...body } });
        showNotice(`Label #${lab.id} added (${lab.cls}, ${lab.arm} arm).`);
        $("label-note").value = "";
      }
      await reloadLabels();
    });
  });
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
  document.addEventListener("keydown", (ev) => {
    if (ev.target.closest("input, select, textarea") || !st.tl) return;
    if (ev.key === " ") {
      ev.preventDefault();
      st.playing ? pause() : play();
    } else if (ev.key === "ArrowRight" || ev.key === "ArrowLeft") {
      const step = (ev.shiftKey ? 1 : 0.1) * (ev.key === "ArrowRight" ? 1 : -1);
      pause();
      seek(st.t + step);
    }
  });
  setupLabelForm();
  if (!can("operator")) for (const b of document.querySelectorAll("[data-needs] button")) b.disabled = true;
  applyRoles(document);

  await loadSessions(true);
  const m = /session=(\d+)/.exec(location.hash);
  if (m) await selectSession(Number(m[1]));
}

main().catch((err) => showError(err.message));
