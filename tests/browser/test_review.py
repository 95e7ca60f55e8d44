"""Review: pick a recorded session, its timeline draws, scrubbing shows the recorded top view,
a window dragged on the timeline is labelled (C4, right arm, a note), the label shows its
author, and the export's labels.json holds it."""

import json
import re
import time
from pathlib import Path

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow

NOTE = "hand stays on the right arm's path (browser test)"


def _ended_session(page, timeout_s: float = 180.0, min_ticks: int = 30) -> dict:
    """A session that ended with at least ``min_ticks`` recorded (the newest C4 one if any).
    Without one, the running episode is ended by an injection once it has that many ticks."""
    deadline = time.monotonic() + timeout_s
    injected = False
    while time.monotonic() < deadline:
        r = page.request.get("/api/sessions?limit=100")
        assert r.ok, r.text()
        ended = [
            s
            for s in r.json()
            if s["status"] == "ended"
            and s.get("recording")
            and (s.get("outcome") or {}).get("ticks", 0) >= min_ticks
        ]
        if ended:
            c4 = [s for s in ended if "C4" in json.dumps(s.get("episode"))]
            return max(c4 or ended, key=lambda s: s["id"])
        live = page.request.get("/api/live").json()
        if not injected and live.get("ticks", 0) >= min_ticks:
            csrf = page.request.get("/api/auth/me").json()["csrf_token"]
            r = page.request.post(
                "/api/live/inject", data={"scenario": "C1"}, headers={"X-CSRF-Token": csrf}
            )
            assert r.ok, r.text()
            injected = True
        time.sleep(1.0)
    pytest.fail("no session ended in time")


def _find_label(obj, note: str):
    """The dict holding ``note`` anywhere in an exported labels.json."""
    if isinstance(obj, dict):
        if obj.get("note") == note:
            return obj
        obj = list(obj.values())
    if isinstance(obj, list):
        for item in obj:
            found = _find_label(item, note)
            if found is not None:
                return found
    return None


def test_review_label_export(page, server, login, shot):
    name, password = server.operator
    login(page, name, password, next_path="/review")
    session = _ended_session(page)
    sid = session["id"]
    page.reload()

    item = page.get_by_test_id(f"session-{sid}")
    expect(item).to_have_attribute("data-status", "ended")
    item.click()
    expect(item).to_have_class(re.compile(r"\bselected\b"))
    canvas = page.get_by_test_id("timeline-canvas")
    expect(canvas).to_have_attribute("data-drawn", "true", timeout=60_000)

    # scrub to the middle: the recorded frame of that time is shown
    scrub = page.get_by_test_id("scrub")
    t0, t1 = float(scrub.get_attribute("min")), float(scrub.get_attribute("max"))
    assert t1 > t0
    mid = round((t0 + t1) / 2, 1)
    scrub.fill(str(mid))
    frame = page.get_by_test_id("frame")
    expect(frame).to_have_attribute("data-t", re.compile(rf"^{mid:.1f}"), timeout=30_000)
    expect(frame).to_be_visible()
    assert frame.evaluate("img => img.naturalWidth") > 0
    page.get_by_test_id("layer-X").uncheck()
    expect(frame).to_have_attribute("data-layers", "P,K", timeout=30_000)

    # drag a window in the right arm's lane (the lower half of the canvas)
    box = canvas.bounding_box()
    y = box["y"] + box["height"] * 0.68
    page.mouse.move(box["x"] + box["width"] * 0.35, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.65, y, steps=8)
    page.mouse.up()
    lo = float(page.get_by_test_id("label-t0").input_value())
    hi = float(page.get_by_test_id("label-t1").input_value())
    assert t0 <= lo < hi <= t1
    expect(page.get_by_test_id("label-arm")).to_have_value("right")
    page.get_by_test_id("label-cls").select_option("C4")
    page.get_by_test_id("label-note").fill(NOTE)
    page.get_by_test_id("label-submit").click()

    label = page.locator('[data-testid^="label-"][data-cls="C4"]').filter(has_text=NOTE)
    expect(label).to_have_count(1)
    label_id = int(label.get_attribute("data-testid").removeprefix("label-"))
    expect(page.get_by_test_id(f"label-author-{label_id}")).to_contain_text(f"by {name}")
    expect(page.get_by_test_id(f"label-arm-{label_id}")).to_have_text("right arm")
    page.mouse.move(box["x"] + box["width"] * 0.5, y)
    shot(page, "review_labelled", figure="dashboard_review.png")

    # export this session: labels.json holds the label
    page.get_by_test_id("export-submit").click()
    path_el = page.get_by_test_id("export-path")
    expect(path_el).to_be_visible(timeout=60_000)
    out = Path(path_el.text_content().strip())
    if not out.is_absolute():
        out = server.data_dir / out
    labels_json = out / "labels.json"
    listing = sorted(p.name for p in out.iterdir()) if out.is_dir() else "no such folder"
    assert labels_json.is_file(), f"no labels.json in {out}: {listing}"
    exported = _find_label(json.loads(labels_json.read_text()), NOTE)
    assert exported is not None, labels_json.read_text()[:2000]
    assert exported.get("cls") == "C4"
    assert exported.get("arm") == "right"
    assert abs(float(exported["t0"]) - lo) < 0.02 and abs(float(exported["t1"]) - hi) < 0.02
    shot(page, "review_exported")
