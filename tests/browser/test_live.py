"""THE end to end, as two operators at two screen sizes watching one cell: a laptop (1280×800)
and a desktop (1920×1080) open the live page (viser's client loads in the iframe through /view/
and opens its websocket through /view); the laptop's operator injects a C4 obstacle on the
right arm's path; both see the trigger banner and the router hold the arm for a person, with
what Approve will do; the laptop's operator approves, the desktop's page shows the request
resolved by them (who and when), and the arm resumes (mode ``run``). At every step each named
element is inside the viewport (its bounding box within the window, no scrolling) at both sizes.

The real PATCH monitor runs on the CPU: the simulation runs slower than real time on a small,
busy machine, so the waits are minutes of wall time (for seconds of episode). While waiting the
test pauses the 3D views with the page's own toggle: headless Chromium renders them in software
and would take a core from the server (they stay shown only while taking the docs' figures)."""

import os
import re

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow

TRIGGER_MS = 300_000
"""For the injected episode to begin and the monitor to trigger on it."""
RESUME_MS = 300_000
"""For the human skill to clear the hand and the monitor and router to release the arm."""
SEEDS = (9, 7, 8)
"""The injected episodes, in order: C4 on the right arm, the seed's own obstacle. The cell runs
in lockstep (the world waits for the monitor), so an episode replays the same frames every time
up to the operator's click: seed 9 is one whose evidence clears after the simulated human
removed the box (measured: trigger 4.1 s, resume 6.0 s); 7 and 8 are fallbacks (in 7 the
evidence stays above the release threshold after the removal: Table 2's known weakness)."""
ATTEMPTS = len(SEEDS)
"""Injected C4 episodes to try. On a starved CPU an episode (20 s of simulation) may end
before the latch fills, or before the monitor releases the arm after the human cleared the
hand; each such episode is reported and the next one (another seed) tried. The monitor's
detection and release rates are the benchmark's business; this test needs one full cycle."""
FIGURES = os.environ.get("PATCHMON_SAVE_FIGURES") == "1"
"""Take the docs' figures: the 3D views stay shown the whole cycle (slower: software-rendered
WebGL beside the server), so the figures show the same moments the checks see."""
LAPTOP = {"width": 1280, "height": 800}
DESKTOP = {"width": 1920, "height": 1080}
TOP_BAR_MAX_PX = 48
PANEL_PX = {1280: 400, 1920: 480}
"""The side panel's width per viewport width (the 3D view is sized for it)."""
PENDING_OR_NEXT_EPISODE = """([sid]) => {
  const approve = document.querySelector('[data-testid="approve-right"]');
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return (approve !== null && approve.checkVisibility()) || now !== sid;
}"""
RESUMED_OR_NEXT_EPISODE = """([sid]) => {
  const mode = document.querySelector('[data-testid="mode-right"]').dataset.mode;
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return mode === "run" || now !== sid;
}"""
NEW_C4_EPISODE = """([before]) => {
  const sid = document.querySelector('[data-testid="live-session"]').textContent;
  const ep = document.querySelector('[data-testid="live-episode"]').textContent;
  return sid !== before && sid !== "–" && ep.startsWith("C4");
}"""
JARGON = re.compile(r"human_int|\blatch|\by\b|TRIGGERED|peer_robot_int|self_recovery")
"""Terms the panel shows only in hovers."""


def _view_connected(page, action) -> None:
    """Run ``action``; viser's client loads in the iframe and its websocket (through /view)
    opens and receives the scene."""
    with page.expect_websocket(lambda ws: re.search(r"/view/?$", ws.url), timeout=90_000) as ws:
        action()
    ws.value.wait_for_event("framereceived", timeout=60_000)
    frame = page.frame_locator('[data-testid="view-frame"]')
    expect(frame.locator("#root > *").first).to_be_attached(timeout=60_000)


def _pause_view(page) -> None:
    page.get_by_test_id("view-toggle").click()
    expect(page.get_by_test_id("view-paused")).to_be_visible()
    expect(page.get_by_test_id("view-wrap")).to_have_attribute("data-paused", "true")
    expect(page.get_by_test_id("view-frame")).to_have_count(0)


def _size(page) -> str:
    v = page.viewport_size
    return f"{v['width']}x{v['height']}"


SNAPSHOT = """(sels) => Object.fromEntries(sels.map((sel) => {
  const all = document.querySelectorAll(sel);
  const el = all[0];
  if (!el) return [sel, null];
  const r = el.getBoundingClientRect();
  return [sel, {n: all.length, visible: el.checkVisibility(), text: el.innerText.trim(),
    cls: el.className, data: {...el.dataset},
    box: {x: r.x, y: r.y, width: r.width, height: r.height}}];
}))"""
"""Each selector's first element: count, visibility, text, class, data-*, box (one round trip:
a page busy rendering the 3D view answers each call slowly, and the pending window is short)."""


def _sel(name: str) -> str:
    return name if name[0] in "[.#" else f'[data-testid="{name}"]'


def _snapshot(page, *names) -> dict:
    sels = [_sel(n) for n in names]
    got = page.evaluate(SNAPSHOT, sels)
    return {n: got[s] for n, s in zip(names, sels, strict=True)}


SLOW_NOTES = (
    "The cell runs at 0.41\u00d7 real time on this computer.\n"
    "The monitor is 1.3 s behind: arms hold on a stale signal."
)


def _snapshot_with_notes(page, *names) -> dict:
    """:func:`_snapshot` with the page's two pace notes shown (what a busy computer shows), set
    and read in one evaluation so no status update comes between."""
    sels = [_sel(n) for n in names]
    js = (
        "([sels, notes]) => { const n = document.querySelector('[data-testid=\"rate-notes\"]');"
        f" n.textContent = notes; n.hidden = false; return ({SNAPSHOT})(sels); }}"
    )
    got = page.evaluate(js, [sels, SLOW_NOTES])
    return {n: got[s] for n, s in zip(names, sels, strict=True)}


def _in_viewport(page, step: str, *names, snap: dict | None = None) -> dict:
    """Each named element (a test id or a CSS selector) is visible and its box lies inside the
    viewport: an operator sees it without scrolling. Returns the snapshot."""
    v = page.viewport_size
    snap = snap if snap is not None else _snapshot(page, *names)
    for name in names:
        e = snap[name]
        assert e is not None and e["visible"], f"{step} at {_size(page)}: {name} not visible: {e}"
        b = e["box"]
        inside = (
            b["x"] >= -0.5
            and b["y"] >= -0.5
            and b["x"] + b["width"] <= v["width"] + 0.5
            and b["y"] + b["height"] <= v["height"] + 0.5
        )
        assert inside, (
            f"{step} at {_size(page)}: {name} is not inside the viewport: {b}\n"
            + _panel_layout(page)
        )
    return snap


PANEL_LAYOUT = """() => [
  ...document.querySelectorAll('[data-testid="live-panel"] > *, .arms > .card')]
  .filter((e) => e.offsetParent !== null)
  .map((e) => { const b = e.getBoundingClientRect();
    return `${Math.round(b.y)}+${Math.round(b.height)} ${e.dataset.testid || e.className}: `
      + e.innerText.replace(/\\s+/g, " ").slice(0, 140); })
  .join("\\n")"""


def _panel_layout(page) -> str:
    """The panel's shown blocks, top to bottom: y+height, name, text (for a failed layout)."""
    try:
        return "the panel:\n" + page.evaluate(PANEL_LAYOUT)
    except Exception as exc:  # the page went away: the message stays the assertion's own
        return f"(the panel's layout could not be read: {exc})"


def _no_jargon(page, step: str) -> None:
    text = page.get_by_test_id("live-panel").inner_text()
    hit = JARGON.search(text)
    assert hit is None, f"{step} at {_size(page)}: {hit.group(0)!r} on screen in:\n{text}"


def _layout(page) -> None:
    """The layout the 3D view is sized for: top bar ≤ 48 px, the view fills the left part
    below it, the panel 400 px wide (480 px above 1400 px)."""
    v = page.viewport_size
    bar = page.locator(".topbar").bounding_box()
    assert bar["height"] <= TOP_BAR_MAX_PX, bar
    view = page.get_by_test_id("view-frame").bounding_box()
    panel = page.get_by_test_id("live-panel").bounding_box()
    assert panel["width"] == pytest.approx(PANEL_PX[v["width"]], abs=1), panel
    assert view["x"] == pytest.approx(0, abs=1) and view["y"] == pytest.approx(bar["height"], abs=1)
    assert view["x"] + view["width"] == pytest.approx(panel["x"], abs=2), (view, panel)
    assert view["y"] + view["height"] == pytest.approx(v["height"], abs=1), view


def test_two_operators_inject_trigger_approve_resume(page, new_page, server, login, shot):
    laptop = page  # the conftest's page is 1280×800
    assert laptop.viewport_size == LAPTOP
    desktop = new_page(DESKTOP)
    pages = (laptop, desktop)
    name, password = server.operator
    other, other_password = server.second_operator
    _view_connected(laptop, lambda: login(laptop, name, password))
    _view_connected(desktop, lambda: login(desktop, other, other_password))
    for pg in pages:
        expect(pg.get_by_test_id("live-running")).to_have_attribute("data-running", "true")
        expect(pg.get_by_test_id("mode-right")).not_to_have_text("–")
        _layout(pg)
        _in_viewport(pg, "start", "view-frame", "arm-left", "arm-right", "inject-submit")
        _in_viewport(pg, "start", "overlay-legend", "legend-P", "legend-X", "legend-K")
        expect(pg.get_by_test_id("legend-X")).to_have_text("innovation")
        if not FIGURES:
            _pause_view(pg)

    misses = []
    figures_taken = False
    for attempt in range(1, ATTEMPTS + 1):
        sid = _inject_c4_right(laptop, seed=SEEDS[attempt - 1])
        _in_viewport(laptop, "inject", "inject-submit", "inject-result")
        # the monitor triggers; the router holds the arm and asks a person (pending until
        # approved, so the checks below cannot race the episode)
        laptop.wait_for_function(PENDING_OR_NEXT_EPISODE, arg=[sid], timeout=TRIGGER_MS)
        if not laptop.get_by_test_id("approve-right").is_visible():
            misses.append(f"attempt {attempt}: session {sid} ended without an intervention")
            continue
        for pg in pages:
            _check_pending(pg)
        for pg in pages:  # with FIGURES the docs' figures (the 3D views stayed shown)
            figure = f"dashboard_live_pending_{_size(pg)}.png" if not figures_taken else None
            shot(pg, f"live_pending_{_size(pg)}", figure=figure if FIGURES else None)
            if FIGURES:
                _in_viewport(pg, "pending (view shown)", "view-frame")
        figures_taken = True

        laptop.get_by_test_id("approve-right").click()
        expect(laptop.get_by_test_id("notice")).to_contain_text("approved")
        for pg in pages:
            expect(pg.locator('[data-testid^="intervention-"][data-arm="right"]')).to_have_count(0)
            # who decided and when, on both operators' pages (the desktop's did not click)
            resolved = pg.get_by_test_id("resolved-right")
            expect(resolved).to_contain_text(re.compile(rf"approved by {name} at \d\d:\d\d:\d\d"))
            _in_viewport(pg, "approved", "resolved-right", "arm-right", "inject-submit")
        # the arm resumes in the same episode
        laptop.wait_for_function(RESUMED_OR_NEXT_EPISODE, arg=[sid], timeout=RESUME_MS)
        if laptop.get_by_test_id("live-session").text_content() == sid:
            for pg in pages:
                expect(pg.get_by_test_id("mode-right")).to_have_attribute("data-mode", "run")
                expect(pg.get_by_test_id("state-right")).to_have_text("running the policy")
                expect(pg.get_by_test_id("pending-count")).to_have_text("0")
                _in_viewport(pg, "resumed", "arm-left", "arm-right", "inject-submit")
                _no_jargon(pg, "resumed")
            for pg in pages:
                if FIGURES:
                    _in_viewport(pg, "resumed (view shown)", "view-frame")
                figure = f"dashboard_live_resumed_{_size(pg)}.png" if FIGURES else None
                shot(pg, f"live_resumed_{_size(pg)}", figure=figure)
            break
        misses.append(
            f"attempt {attempt}: approved, but session {sid} ended before the right arm resumed"
        )
    else:
        pytest.fail("no injected C4 episode ran the whole cycle:\n" + "\n".join(misses))
    for miss in misses:
        print(miss)
    # the operator stops the cell (the running session ends) and starts it again
    laptop.get_by_test_id("live-stop").click()
    expect(laptop.get_by_test_id("live-running")).to_have_attribute(
        "data-running", "false", timeout=90_000
    )
    expect(laptop.get_by_test_id("live-start")).to_be_enabled()
    laptop.get_by_test_id("live-start").click()
    expect(laptop.get_by_test_id("live-running")).to_have_attribute(
        "data-running", "true", timeout=90_000
    )
    for pg in pages:
        assert not [p for p in pg.problems if p.startswith("pageerror")], pg.problems


def _inject_c4_right(page, seed: int | None = None) -> str:
    """Inject C4 on the right arm's path (with ``seed``); its episode's session id."""
    before = page.get_by_test_id("live-session").text_content()
    page.get_by_test_id("inject-scenario").select_option("C4")
    page.get_by_test_id("inject-arm").select_option("right")
    page.get_by_test_id("inject-variant").select_option("")
    if seed is not None:
        page.get_by_test_id("inject-seed").fill(str(seed))
    page.get_by_test_id("inject-submit").click()
    expect(page.get_by_test_id("inject-result")).to_be_visible()
    page.wait_for_function(NEW_C4_EPISODE, arg=[before], timeout=TRIGGER_MS)
    return page.get_by_test_id("live-session").text_content()


def _check_pending(page) -> None:
    """The trigger banner, the held arm in plain words and its pending intervention with what
    Approve will do, all in the viewport (read in one snapshot once Approve shows)."""
    expect(page.get_by_test_id("approve-right")).to_be_visible()
    card = '[data-testid^="intervention-"][data-arm="right"]'
    names = (
        "view-wrap", "trigger-banner", "arm-left", "arm-right", card, "approve-means-right",
        "approve-right", "deny-right", "inject-submit", "overlay-legend", "mode-right",
        "state-right", "skill-right", "progress-right", "pending-count", "live-panel",
    )  # fmt: skip
    snap = _in_viewport(page, "pending", *names[:10], snap=_snapshot(page, *names))
    at = f"pending at {_size(page)}"
    assert snap["mode-right"]["data"]["mode"] in ("human_int", "hold"), (at, snap["mode-right"])
    assert snap["state-right"]["text"] == "waiting for a person", (at, snap["state-right"])
    assert snap["skill-right"]["text"] == (
        "waiting for a person to approve (then: a person (simulated in this cell) clears the path)"
    ), (at, snap["skill-right"])
    progress = (
        r"triggered at t = \d+\.\d s; "
        r"(waiting for the path to clear|clears after \d+ quiet ticks: \d+/\d+)"
    )
    assert re.fullmatch(progress, snap["progress-right"]["text"]), (at, snap["progress-right"])
    assert snap["approve-means-right"]["text"].startswith(
        "Approve: a person (simulated in this cell) removes what blocks the right arm's path"
    ), (at, snap["approve-means-right"])
    # the banner follows the newest trigger: the cup arm's monitor may fire too (a false hold
    # when the towel arm swings past it); the right arm's own card says it is the one pending
    assert snap["trigger-banner"]["data"].get("arm") in ("left", "right"), (at, snap)
    assert re.search(r"\bpending\b", snap["arm-right"]["cls"]), (at, snap["arm-right"])
    assert snap[card]["n"] == 1 and snap["pending-count"]["text"] == "1", (at, snap[card])
    hit = JARGON.search(snap["live-panel"]["text"])
    assert hit is None, f"{at}: {hit.group(0)!r} on screen"
    # on a slow computer the page adds both pace notes (rate_notes): the pending approval must
    # still be in view (they once sat above the arms and pushed it out of a laptop's window)
    slow = _snapshot_with_notes(page, *names[:10])
    _in_viewport(page, "pending on a slow computer", *names[:10], snap=slow)
