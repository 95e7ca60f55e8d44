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
ATTEMPTS = 3
"""Injected C4 episodes to try: one may end before the latch fills on a starved CPU (the
monitor's detection rate is the benchmark's business, not this test's)."""
PENDING_OR_NEXT_EPISODE = """([sid]) => {
  const approve = document.querySelector('[data-testid="approve-right"]');
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return (approve !== null && approve.checkVisibility()) || now !== sid;
}"""
NEW_C4_EPISODE = """([before]) => {
  const sid = document.querySelector('[data-testid="live-session"]').textContent;
  const ep = document.querySelector('[data-testid="live-episode"]').textContent;
  return sid !== before && sid !== "–" && ep.startsWith("C4");
}"""
RESUME_MS = 300_000
"""For the human skill to clear the hand and the router to release the arm."""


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

    # inject C4 (a hand that stays on the right arm's path); the monitor triggers and the
    # router holds the arm and asks a human (pending until approved)
    approve = page.get_by_test_id("approve-right")
    for attempt in range(1, ATTEMPTS + 1):
        before = page.get_by_test_id("live-session").text_content()
        page.get_by_test_id("inject-scenario").select_option("C4")
        page.get_by_test_id("inject-arm").select_option("right")
        page.get_by_test_id("inject-variant").select_option("hand")
        page.get_by_test_id("inject-submit").click()
        expect(page.get_by_test_id("inject-result")).to_be_visible()
        page.wait_for_function(NEW_C4_EPISODE, arg=[before], timeout=TRIGGER_MS)
        sid = page.get_by_test_id("live-session").text_content()
        page.wait_for_function(PENDING_OR_NEXT_EPISODE, arg=[sid], timeout=TRIGGER_MS)
        if approve.is_visible():
            break
        print(f"attempt {attempt}: C4 episode (session {sid}) ended without an intervention")
    expect(approve).to_be_visible()
    expect(page.get_by_test_id("mode-right")).to_have_text(re.compile(r"^(human_int|hold)$"))
    banner = page.get_by_test_id("trigger-banner")
    expect(banner).to_be_visible()
    expect(banner).to_have_attribute("data-arm", "right")
    expect(page.get_by_test_id("arm-right")).to_have_class(re.compile(r"\bpending\b"))
    item = page.locator('[data-testid^="intervention-"][data-arm="right"]')
    expect(item).to_have_count(1)
    expect(page.get_by_test_id("pending-count")).to_have_text("1")

    _view_connected(page, lambda: page.get_by_test_id("view-toggle").click())
    expect(page.get_by_test_id("view-paused")).to_be_hidden()
    shot(page, "live_pending_intervention", figure="dashboard_live.png")
    _pause_view(page)

    approve.click()
    expect(page.get_by_test_id("notice")).to_contain_text("approved")
    expect(item).to_have_count(0)
    expect(page.get_by_test_id("mode-right")).to_have_text("run", timeout=RESUME_MS)
    expect(page.get_by_test_id("pending-count")).to_have_text("0")
    shot(page, "live_resumed")
    assert not [p for p in page.problems if p.startswith("pageerror")], page.problems
