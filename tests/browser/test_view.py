"""The live view's per-client state in a real browser: two logged-in browsers open the 3D view
(``/view/``, through the authenticated proxy); one unticks "corridor P" in its own "Top view"
folder, and only its own checkbox changes. A reload is a new client with the default layers."""

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow


def _open_view(browser, server, login):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.url)
    page = ctx.new_page()
    name, password = server.operator
    login(page, name, password)
    page.goto("/view/")
    return ctx, page


WALL_JS = """() => {
  for (const el of document.querySelectorAll('input')) {
    if (/^1[0-9]{9}\\.[0-9]{6}$/.test(el.value)) return el.value;
  }
  return null;
}"""


def _corridor_box(page):
    return page.get_by_role("checkbox", name="corridor P")


def _publishes(page, n: int) -> None:
    """Wait until the shared "Frame wall time" field has changed ``n`` times (n publishes that
    the server sent this client after this call)."""
    for _ in range(n):
        before = page.evaluate(WALL_JS)
        page.wait_for_function(f"([b]) => ({WALL_JS})() !== b", arg=[before], timeout=90_000)


def test_a_browser_unticking_a_layer_changes_only_its_own_view(browser, server, login, shot):
    ctx_a, a = _open_view(browser, server, login)
    ctx_b, b = _open_view(browser, server, login)
    try:
        for page in (a, b):
            expect(_corridor_box(page)).to_be_checked(timeout=90_000)
        # the per-client folder sits between the shared frame fields and the arms' folders
        text = a.locator("#root").inner_text()
        assert text.index("Frame wall time") < text.index("Top view") < text.index("Left arm")
        # force: skip the wait for a "stable" element, which software WebGL on a busy machine
        # can hold up for long; the state check below is what counts
        _corridor_box(a).uncheck(force=True, timeout=90_000)
        expect(_corridor_box(a)).not_to_be_checked()
        # publishes the server sent after A's change (a shared checkbox would have reached B
        # before them): B's box is still ticked
        _publishes(a, 2)
        _publishes(b, 2)
        expect(_corridor_box(b)).to_be_checked()
        shot(a, "view_client_a_corridor_off")
        a.reload()
        expect(_corridor_box(a)).to_be_checked(timeout=90_000)  # a new client: defaults
        expect(_corridor_box(b)).to_be_checked()
    finally:
        ctx_a.close()
        ctx_b.close()
