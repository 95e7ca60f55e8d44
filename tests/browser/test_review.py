"""Review at 1280×800 and 1920×1080, on a real recorded C4 session (the right arm blocked by a
box, seed 7, never approved) that the real store lists as ended with both tasks failed: the
session list says "failed" with readable times; the recorded frame, its evidence box, the
overlay legend, the label form and the export result lie inside the viewport; the label form
starts empty and refuses to save without class and arm; the keys pick class and arm, play,
pause and step one recorded frame (not while typing); the label is exported."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
from playwright.sync_api import expect

from patchmon.overlay import LAYER_HINTS, LAYER_NAMES

pytestmark = pytest.mark.slow

SIZES = [(1280, 800), (1920, 1080)]
RATE_HZ = 30.0
WALL = re.compile(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}")
_OPEN_STORES: list = []
"""The test's store stays open until the process ends (after the server has stopped): the last
connection of a second process to the server's SQLite file, closed while the server runs,
removes its -wal / -shm files under it."""


@pytest.fixture(scope="session")
def failed_session(server) -> dict:
    """A C4 session run and recorded with the real monitor into the server's data folder and
    stored with the real store as the live service stores one: outcome timeout, no task done."""
    from backend.data.store import Store
    from backend.runtime.session import run_sim_session
    from drivers.sim.episode import EpisodeConfig
    from monitor import make_monitor

    rec = server.data_dir / "sessions" / "review-c4-right-box.mcap"
    rec.parent.mkdir(parents=True, exist_ok=True)
    episode = {"task": "both", "scenario": "C4", "seed": 7, "target_arm": "right", "variant": "box"}
    cfg = EpisodeConfig(**episode, seconds=6.0)
    res = run_sim_session(cfg, make_monitor("patch"), record=rec, stop_when_done=False)
    assert res.success == {"left": False, "right": False}, res.success
    (trigger,) = [e for e in res.events if e.arm == "right" and e.from_mode == "run"]
    store = Store(f"sqlite:///{server.data_dir / 'patchmon.db'}")
    _OPEN_STORES.append(store)
    sid = store.begin_session(
        cell="sim",
        driver="sim",
        monitor=res.monitor,
        checkpoint=None,
        recording=str(rec),
        episode=episode,
        pid=os.getpid(),
    )
    store.end_session(
        sid,
        status="ended",
        outcome={
            "success": res.success,
            "end": res.end,
            "ticks": res.n_ticks,
            "cell_seconds": res.cell_seconds,
            "faults": len(res.faults),
            "interventions": 0,
        },
    )
    return {"id": sid, "trigger_t": float(trigger.t), "seconds": res.cell_seconds}


def _in_viewport(page, testid: str) -> dict:
    """The element's box, asserted visible and wholly inside the viewport."""
    el = page.get_by_test_id(testid)
    expect(el).to_be_visible()
    box = el.bounding_box()
    vp = page.viewport_size
    assert box is not None, testid
    inside = (
        box["x"] >= 0
        and box["y"] >= 0
        and box["x"] + box["width"] <= vp["width"] + 0.5
        and box["y"] + box["height"] <= vp["height"] + 0.5
    )
    assert inside, f"{testid} at {box} is not inside the {vp['width']}x{vp['height']} viewport"
    return box


def _open(page, login, server, sid: int, size: tuple[int, int]) -> None:
    page.set_viewport_size({"width": size[0], "height": size[1]})
    name, password = server.operator
    login(page, name, password, next_path="/review")
    page.get_by_test_id(f"session-{sid}").click()
    expect(page.get_by_test_id("timeline-canvas")).to_have_attribute("data-drawn", "true")


def test_the_session_list_says_a_failed_session_failed(page, server, login, failed_session):
    sid = failed_session["id"]
    _open(page, login, server, sid, SIZES[0])
    outcome = page.get_by_test_id(f"session-outcome-{sid}")
    expect(outcome).to_have_text("failed")
    expect(outcome).to_have_attribute("data-tone", "bad")
    assert "task success: left no, right no" in outcome.get_attribute("title")
    when = page.get_by_test_id(f"session-when-{sid}").text_content()
    assert WALL.search(when) and when.endswith("6.0 s"), when
    expect(page.get_by_test_id("session-outcome")).to_have_text("failed")
    texts = page.locator('[data-testid^="session-outcome-"]').all_text_contents()
    assert texts and "success" not in texts, texts
    # no raw epoch seconds anywhere on the page
    assert not re.search(r"\b1[6-9]\d{8}(\.\d+)?\b", page.locator("body").inner_text())


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_review_at_a_glance(page, server, login, shot, failed_session, size):
    sid = failed_session["id"]
    _open(page, login, server, sid, size)
    w, h = size

    # one name per layer, the precise term on hover; no emoji on the page
    for layer, name in LAYER_NAMES.items():
        label = page.get_by_test_id(f"layer-label-{layer}")
        expect(label).to_have_text(name)
        assert label.get_attribute("title") == LAYER_HINTS[layer]
    text = page.locator("body").inner_text()
    assert not [c for c in text if ord(c) >= 0x1F000 or 0x2600 <= ord(c) <= 0x27BF], text

    # both lanes on one rho scale that holds every rho and both thresholds
    tl = page.request.get(f"/api/sessions/{sid}/timeline").json()
    canvas = page.get_by_test_id("timeline-canvas")
    top = float(canvas.get_attribute("data-rho-max"))
    rhos = [r for arm in ("left", "right") for _, r in tl["rho"][arm] if r is not None]
    assert max(rhos) <= top and 2 * max(tl["threshold"].values()) <= top
    assert json.loads(canvas.get_attribute("data-thresholds")) == tl["threshold"]

    # the frame just after the trigger: its evidence box over it, all in the viewport
    t = round((failed_session["trigger_t"] + 0.3) * RATE_HZ) / RATE_HZ
    page.get_by_test_id("scrub").fill(f"{t:.4f}")
    frame = page.get_by_test_id("frame")
    expect(frame).to_have_attribute("data-t", f"{t:.3f}")
    ev = page.get_by_test_id("evidence-box-right")
    expect(ev).to_have_attribute("data-triggered", "true")
    fbox = _in_viewport(page, "frame")
    ebox = _in_viewport(page, "evidence-box-right")
    assert fbox["x"] <= ebox["x"] and ebox["x"] + ebox["width"] <= fbox["x"] + fbox["width"] + 1
    assert fbox["y"] <= ebox["y"] and ebox["y"] + ebox["height"] <= fbox["y"] + fbox["height"] + 1
    assert frame.evaluate("img => img.naturalWidth") > 0
    for testid in ("overlay-legend", "heat-legend", "label-form", "keys-hint", "timeline-canvas"):
        _in_viewport(page, testid)
    assert WALL.fullmatch(page.get_by_test_id("frame-wall").text_content().strip())
    expect(page.get_by_test_id("frame-time")).to_have_text(f"{t:.2f} s")

    # keys: Space plays and pauses, the arrows step one recorded frame
    page.evaluate("document.activeElement && document.activeElement.blur()")
    play = page.get_by_test_id("play")
    page.keyboard.press("Space")
    expect(play).to_have_attribute("data-playing", "true")
    page.keyboard.press("Space")
    expect(play).to_have_attribute("data-playing", "false")
    scrub = page.get_by_test_id("scrub")
    now = float(scrub.get_attribute("data-t"))
    page.keyboard.press("ArrowRight")
    expect(scrub).not_to_have_attribute("data-t", f"{now:.3f}")
    after = float(scrub.get_attribute("data-t"))
    # one recorded frame on from the frame shown at the pause, the one nearest `now` (paused
    # halfway between two frames, `now` rounded to 1 ms may lie on either side of the half)
    shown = round(after * RATE_HZ) - 1
    assert abs(after * RATE_HZ - (shown + 1)) < 0.03, (now, after)
    assert abs(shown - now * RATE_HZ) <= 0.5 + 0.03, (now, after)
    page.keyboard.press("ArrowLeft")
    expect(scrub).to_have_attribute("data-t", f"{shown / RATE_HZ:.3f}")

    # the label form starts empty and refuses to save without a class and an arm
    cls, arm = page.get_by_test_id("label-cls"), page.get_by_test_id("label-arm")
    for field in ("label-t0", "label-t1", "label-cls", "label-arm", "label-note"):
        expect(page.get_by_test_id(field)).to_have_value("")
    stored = len(page.request.get(f"/api/labels?session_id={sid}").json())
    expect(page.get_by_test_id("labels-count")).to_have_text(str(stored))
    page.get_by_test_id("label-submit").click()
    problem = page.get_by_test_id("label-problem")
    expect(problem).to_contain_text("Choose a class")
    expect(problem).to_contain_text("Choose the arm")
    expect(problem).to_contain_text("Set t0 and t1")
    _in_viewport(page, "label-problem")
    assert len(page.request.get(f"/api/labels?session_id={sid}").json()) == stored

    # a window dragged in the right arm's lane (the lower half), class and arm by keys
    box = canvas.bounding_box()
    y = box["y"] + box["height"] * 0.62
    page.mouse.move(box["x"] + box["width"] * 0.55, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.85, y, steps=8)
    page.mouse.up()
    lo = float(page.get_by_test_id("label-t0").input_value())
    hi = float(page.get_by_test_id("label-t1").input_value())
    assert 0 <= lo < hi <= failed_session["seconds"]
    expect(arm).to_have_value("right")
    page.keyboard.press("l")
    expect(arm).to_have_value("left")
    page.keyboard.press("r")
    expect(arm).to_have_value("right")
    page.keyboard.press("4")
    expect(cls).to_have_value("C4")
    expect(problem).to_be_hidden()
    note_text = f"box on the right arm's path, 1 s left ({w}x{h})"
    page.get_by_test_id("label-note").press_sequentially(note_text)  # keys typed stay text
    expect(cls).to_have_value("C4")
    expect(arm).to_have_value("right")
    page.get_by_test_id("label-submit").click()

    label = page.locator('[data-testid^="label-"][data-cls="C4"]').filter(has_text=note_text)
    expect(label).to_have_count(1)
    label_id = int(label.get_attribute("data-testid").removeprefix("label-"))
    name = server.operator[0]
    author = page.get_by_test_id(f"label-author-{label_id}")
    expect(author).to_contain_text(f"by {name}")
    assert WALL.search(author.text_content())
    expect(page.get_by_test_id(f"label-arm-{label_id}")).to_have_text("right arm")
    expect(cls).to_have_value("")  # the next label is chosen afresh
    expect(arm).to_have_value("")
    _in_viewport(page, "label-form")

    # export this session: the result in view, labels.json holds the label
    page.get_by_test_id("export-submit").click()
    path_el = page.get_by_test_id("export-path")
    expect(path_el).to_be_visible()
    _in_viewport(page, "export-result")
    _in_viewport(page, "frame")
    _in_viewport(page, "evidence-box-right")
    page.mouse.move(0, 0)
    shot(page, f"review_{w}x{h}", figure=f"dashboard_review_{w}x{h}.png")
    out = Path(path_el.text_content().strip())
    if not out.is_absolute():
        out = server.data_dir / out
    labels = json.loads((out / "labels.json").read_text())
    exported = _find_label(labels, note_text)
    assert exported is not None, json.dumps(labels)[:2000]
    assert (exported["cls"], exported["arm"]) == ("C4", "right")
    assert abs(float(exported["t0"]) - lo) < 0.02 and abs(float(exported["t1"]) - hi) < 0.02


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
