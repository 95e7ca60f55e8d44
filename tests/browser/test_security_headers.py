"""The pages and the proxied viser client work under their Content-Security-Policy (no
violation in any frame), and another site cannot frame the dashboard."""

import contextlib
import re

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow

CSP_LISTENER = """
window.__cspViolations = [];
document.addEventListener("securitypolicyviolation", (e) => {
  window.__cspViolations.push(`${e.violatedDirective} ${e.blockedURI} (${e.documentURI})`);
});
"""


def _violations(page) -> list[str]:
    found = [p for p in page.problems if "Content Security Policy" in p or "unsafe-" in p]
    for frame in page.frames:
        with contextlib.suppress(Exception):  # a frame that navigated away meanwhile
            found += frame.evaluate("() => window.__cspViolations || []")
    return found


def test_the_pages_and_the_view_load_under_their_csp(page, server, login):
    page.add_init_script(CSP_LISTENER)
    r = page.goto("/login")
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert r.headers["x-frame-options"] == "DENY"
    name, password = server.operator
    with page.expect_websocket(lambda ws: re.search(r"/view/?$", ws.url), timeout=90_000) as ws:
        login(page, name, password)
    ws.value.wait_for_event("framereceived", timeout=60_000)
    view = page.frame_locator('[data-testid="view-frame"]')
    expect(view.locator("#root > *").first).to_be_attached(timeout=60_000)
    expect(view.locator("canvas").first).to_be_attached(timeout=60_000)
    page.wait_for_timeout(3000)  # the scene's first messages render (a violation shows then)
    assert not _violations(page), _violations(page)
    page.get_by_test_id("view-toggle").click()  # the software-rendered view costs a core
    page.goto("/review")
    expect(page.get_by_test_id("sessions")).to_be_visible()
    expect(page.get_by_test_id("timeline-canvas")).to_be_attached()
    assert not _violations(page), _violations(page)


def test_another_site_cannot_frame_the_dashboard(page, server):
    def refused(message) -> bool:
        return "frame-ancestors" in message.text and server.url in message.text

    with page.expect_console_message(refused, timeout=30_000):
        page.set_content(f'<iframe src="{server.url}/login" width="400" height="300"></iframe>')
    for frame in page.frames:
        assert frame.locator('[data-testid="login-form"]').count() == 0, frame.url
