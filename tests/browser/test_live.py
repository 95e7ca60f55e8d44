"""THE end to end: an operator opens the live page (viser's client loads in the iframe through
/view/ and opens its websocket through /view), injects a C4 hand on the right arm's path, sees
the trigger banner and the router hold the arm for a human, approves the intervention, and sees
the arm resume (mode ``run``).

The real PATCH monitor runs on the CPU: the simulation runs slower than real time on a small,
busy machine, so the waits are minutes of wall time (for seconds of episode). While waiting the
test pauses the 3D view with the page's own toggle: headless Chromium renders it in software
and would take a core from the server."""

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
PENDING_OR_NEXT_EPISODE = """([sid]) => {
  const approve = document.querySelector('[data-testid="approve-right"]');
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return (approve !== null && approve.checkVisibility()) || now !== sid;
}"""
RESUMED_OR_NEXT_EPISODE = """([sid]) => {
  const mode = document.querySelector('[data-testid="mode-right"]').textContent;
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return mode === "run" || now !== sid;
}"""
NEW_C4_EPISODE = """([before]) => {
  const sid = document.querySelector('[data-testid="live-session"]').textContent;
  const ep = document.querySelector('[data-testid="live-episode"]').textContent;
  return sid !== before && sid !== "–" && ep.startsWith("C4");
}"""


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


def test_inject_trigger_approve_resume(page, server, login, shot):
    name, password = server.operator
    _view_connected(page, lambda: login(page, name, password))
    expect(page.get_by_test_id("live-running")).to_have_attribute("data-running", "true")
    expect(page.get_by_test_id("mode-right")).not_to_have_text("–")
    _pause_view(page)

    misses = []
    figure_taken = False
    for attempt in range(1, ATTEMPTS + 1):
        sid = _inject_c4_right(page, seed=SEEDS[attempt - 1])
        # the monitor triggers; the router holds the arm and asks a human (pending until
        # approved, so the checks below cannot race the episode)
        page.wait_for_function(PENDING_OR_NEXT_EPISODE, arg=[sid], timeout=TRIGGER_MS)
        if not page.get_by_test_id("approve-right").is_visible():
            misses.append(f"attempt {attempt}: session {sid} ended without an intervention")
            continue
        _check_pending(page)
        if not figure_taken:
            figure_taken = True
            _view_connected(page, lambda: page.get_by_test_id("view-toggle").click())
            expect(page.get_by_test_id("view-paused")).to_be_hidden()
            page.locator(".panel").evaluate("panel => panel.scrollTo(0, 0)")  # inject scrolled
            shot(page, "live_pending_intervention", figure="dashboard_live.png")
            _pause_view(page)

        page.get_by_test_id("approve-right").click()
        expect(page.get_by_test_id("notice")).to_contain_text("approved")
        expect(page.locator('[data-testid^="intervention-"][data-arm="right"]')).to_have_count(0)
        # the arm resumes in the same episode
        page.wait_for_function(RESUMED_OR_NEXT_EPISODE, arg=[sid], timeout=RESUME_MS)
        if page.get_by_test_id("live-session").text_content() == sid:
            expect(page.get_by_test_id("mode-right")).to_have_text("run")
            expect(page.get_by_test_id("pending-count")).to_have_text("0")
            shot(page, "live_resumed")
            break
        misses.append(
            f"attempt {attempt}: approved, but session {sid} ended before the right arm resumed"
        )
    else:
        pytest.fail("no injected C4 episode ran the whole cycle:\n" + "\n".join(misses))
    for miss in misses:
        print(miss)
    # the operator stops the cell (the running session ends) and starts it again
    page.get_by_test_id("live-stop").click()
    expect(page.get_by_test_id("live-running")).to_have_attribute(
        "data-running", "false", timeout=90_000
    )
    expect(page.get_by_test_id("live-start")).to_be_enabled()
    page.get_by_test_id("live-start").click()
    expect(page.get_by_test_id("live-running")).to_have_attribute(
        "data-running", "true", timeout=90_000
    )
    assert not [p for p in page.problems if p.startswith("pageerror")], page.problems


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
    """The trigger banner, the held arm and its pending intervention."""
    expect(page.get_by_test_id("approve-right")).to_be_visible()
    expect(page.get_by_test_id("mode-right")).to_have_text(re.compile(r"^(human_int|hold)$"))
    banner = page.get_by_test_id("trigger-banner")
    expect(banner).to_be_visible()
    # the banner follows the newest trigger: the cup arm's monitor may fire too (a false hold
    # when the towel arm swings past it); the right arm's own card says it is the one pending
    expect(banner).to_have_attribute("data-arm", re.compile(r"^(left|right)$"))
    expect(page.get_by_test_id("arm-right")).to_have_class(re.compile(r"\bpending\b"))
    expect(page.locator('[data-testid^="intervention-"][data-arm="right"]')).to_have_count(1)
    expect(page.get_by_test_id("pending-count")).to_have_text("1")
