"""The Monitors page and Review's false alarms at 1280×800, on the real server: an admin sees
the shipped version the live cell registered and runs (active), promotes a second version (the
shipped checkpoint saved again with a note, so its SHA-256 differs) through the page's confirm,
sees it active, rolls back and sees the shipped one active again; the audit log has both. On
Review an operator marks a recorded trigger as a false alarm: the label form is pre-filled
around the trigger with the box ticked (and the box is off for C4), and the saved label shows
"false alarm"."""

from __future__ import annotations

import os
import re
import time

import httpx
import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.slow

SIZE = {"width": 1280, "height": 800}
_OPEN_STORES: list = []
"""Kept open until the process ends (see tests/browser/test_review.py: closing the last
connection of a second process to the server's SQLite file removes its -wal / -shm)."""


def _store(server):
    from backend.data.store import Store

    if not _OPEN_STORES:
        _OPEN_STORES.append(Store(f"sqlite:///{server.data_dir / 'patchmon.db'}"))
    return _OPEN_STORES[0]


def _admin_password(server) -> str:
    m = re.search(r"'admin'\s+with\s+(?:the\s+)?password\s+(\S+)", server.log_path.read_text())
    assert m, "the first start printed no admin password"
    return m.group(1).rstrip(").,;")


@pytest.fixture(scope="module")
def shipped(server) -> dict:
    """The shipped version, as the live cell registers and promotes it at its first session."""
    store = _store(server)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        active = store.active_version()
        if active is not None:
            assert active["kind"] == "shipped", active
            return active
        time.sleep(0.5)
    pytest.fail(f"the live cell registered no monitor version:\n{server.log_tail()}")


@pytest.fixture(scope="module")
def candidate(server, shipped) -> dict:
    """The shipped checkpoint saved again with a note in its extra: a loadable version whose
    SHA-256 differs."""
    from monitor import DEFAULT_CHECKPOINT
    from monitor.base import read_blob, save_blob

    blob = read_blob(DEFAULT_CHECKPOINT)
    blob["extra"] = {**blob.get("extra", {}), "note": "a copy for the monitors page test"}
    path = server.data_dir / "monitors" / "copy_of_shipped.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_blob(blob, path)
    version = _store(server).register_version(
        path=path, kind="imported", parent_id=shipped["id"], note="a copy with a note"
    )
    assert version["sha256"] != shipped["sha256"]
    return version


def _problems(page) -> list[str]:
    """The page's errors, less the login page's own 401 (``/api/auth/me`` before a login)."""
    return [p for p in page.problems if "status of 401" not in p]


def _confirm(page, expected: str) -> None:
    dialog = page.get_by_test_id("confirm")
    expect(dialog).to_be_visible()
    expect(page.get_by_test_id("confirm-text")).to_contain_text(expected)
    page.get_by_test_id("confirm-ok").click()
    expect(dialog).to_be_hidden()


def _inside(page, testid: str) -> None:
    el = page.get_by_test_id(testid)
    expect(el).to_be_visible()
    box = el.bounding_box()
    vp = page.viewport_size
    assert box is not None and box["x"] >= 0 and box["y"] >= 0, (testid, box)
    assert box["x"] + box["width"] <= vp["width"] + 0.5, (testid, box)
    assert box["y"] + box["height"] <= vp["height"] + 0.5, (testid, box)


def test_an_admin_promotes_a_version_and_rolls_back(page, server, login, shot, candidate, shipped):
    page.set_viewport_size(SIZE)
    login(page, "admin", _admin_password(server), next_path="/monitors")
    s, c = shipped["id"], candidate["id"]

    row = page.get_by_test_id(f"version-{s}")
    expect(row).to_have_attribute("data-active", "true")
    expect(page.get_by_test_id(f"version-active-{s}")).to_have_text("active")
    expect(page.get_by_test_id(f"version-kind-{s}")).to_have_text("shipped")
    expect(page.get_by_test_id(f"version-{c}")).to_have_attribute("data-active", "false")
    expect(page.get_by_test_id(f"version-note-{c}")).to_have_text("a copy with a note")
    expect(page.get_by_test_id("active-summary")).to_contain_text(f"#{s}")
    for testid in ("versions", "calib-form", "calib-alpha-means", "train-form", "jobs"):
        _inside(page, testid)
    expect(page.get_by_test_id("calib-alpha-means")).to_contain_text(
        "At most 5.0% of clean windows raise a false alarm, in expectation"
    )
    # the retrain form offers Start only after its estimate
    expect(page.get_by_test_id("train-start")).to_be_disabled()
    text = page.locator("body").inner_text()
    assert not [ch for ch in text if ord(ch) >= 0x1F000 or 0x2600 <= ord(ch) <= 0x27BF], text
    shot(page, "monitors_before_promote")

    # promote: the confirm says when the cell switches; Cancel changes nothing
    page.get_by_test_id(f"promote-{c}").click()
    expect(page.get_by_test_id("confirm-text")).to_contain_text("at its next episode")
    page.get_by_test_id("confirm-cancel").click()
    expect(page.get_by_test_id("confirm")).to_be_hidden()
    expect(page.get_by_test_id(f"version-{s}")).to_have_attribute("data-active", "true")
    assert _store(server).active_version()["id"] == s

    page.get_by_test_id(f"promote-{c}").click()
    _confirm(page, f"The cell switches to #{c}")
    expect(page.get_by_test_id(f"version-{c}")).to_have_attribute("data-active", "true")
    expect(page.get_by_test_id(f"version-{s}")).to_have_attribute("data-active", "false")
    expect(page.get_by_test_id(f"promote-{s}")).to_be_visible()
    assert _store(server).active_version()["id"] == c

    # roll back: the shipped version again
    expect(page.get_by_test_id("rollback")).to_be_enabled()
    page.get_by_test_id("rollback").click()
    _confirm(page, f"back to #{s}")
    expect(page.get_by_test_id(f"version-{s}")).to_have_attribute("data-active", "true")
    expect(page.get_by_test_id(f"version-{c}")).to_have_attribute("data-active", "false")
    assert _store(server).active_version()["id"] == s
    actions = [a["action"] for a in _store(server).list_audit(limit=20)]
    assert actions.index("monitor.rollback") < actions.index("monitor.promote"), actions
    assert not _problems(page), page.problems


def test_an_operator_sees_monitors_but_cannot_change_them(page, server, login, shipped):
    page.set_viewport_size(SIZE)
    name, password = server.operator
    login(page, name, password, next_path="/review")
    page.get_by_test_id("nav-monitors").click()
    page.wait_for_url("**/monitors")
    expect(page.get_by_test_id(f"version-{shipped['id']}")).to_be_visible()
    expect(page.get_by_test_id("rollback")).to_be_hidden()
    expect(page.get_by_test_id("calib-form")).to_be_hidden()
    assert page.locator('[data-testid^="promote-"]').count() == 0
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        r = c.post("/api/auth/login", json={"username": name, "password": password})
        csrf = r.json()["csrf_token"]
        r = c.post("/api/monitors/rollback", headers={"X-CSRF-Token": csrf})
        assert r.status_code == 403, r.text


@pytest.fixture(scope="module")
def triggered_session(server) -> dict:
    """A recorded C4 session (the right arm blocked, seed 7) with the real monitor's trigger,
    stored with the real store (as tests/browser/test_review.py makes one)."""
    from backend.runtime.session import run_sim_session
    from drivers.sim.episode import EpisodeConfig
    from monitor import make_monitor

    rec = server.data_dir / "sessions" / "monitors-c4-right-box.mcap"
    rec.parent.mkdir(parents=True, exist_ok=True)
    episode = {"task": "both", "scenario": "C4", "seed": 7, "target_arm": "right", "variant": "box"}
    cfg = EpisodeConfig(**episode, seconds=6.0)
    res = run_sim_session(cfg, make_monitor("patch"), record=rec, stop_when_done=False)
    (trigger,) = [e for e in res.events if e.arm == "right" and e.from_mode == "run"]
    store = _store(server)
    sid = store.begin_session(
        cell="sim",
        driver="sim",
        monitor=res.monitor,
        checkpoint=None,
        recording=str(rec),
        episode=episode,
        pid=os.getpid(),
    )
    store.end_session(sid, status="ended", outcome={"end": res.end, "ticks": res.n_ticks})
    return {"id": sid, "trigger_t": float(trigger.t)}


def test_a_trigger_marked_as_a_false_alarm(page, server, login, shot, triggered_session):
    page.set_viewport_size(SIZE)
    sid, t_trig = triggered_session["id"], triggered_session["trigger_t"]
    name, password = server.operator
    login(page, name, password, next_path="/review")
    page.get_by_test_id(f"session-{sid}").click()
    expect(page.get_by_test_id("timeline-canvas")).to_have_attribute("data-drawn", "true")

    box = page.get_by_test_id("label-false-alarm")
    expect(box).not_to_be_checked()
    page.get_by_test_id("label-cls").select_option("C4")
    expect(box).to_be_disabled()
    page.get_by_test_id("label-cls").select_option("")

    action = page.locator('[data-testid^="event-fa-"]').first
    action.scroll_into_view_if_needed()
    action.click()
    expect(box).to_be_checked()
    expect(box).to_be_enabled()
    expect(page.get_by_test_id("label-arm")).to_have_value("right")
    expect(page.get_by_test_id("label-cls")).to_have_value("C1")
    t0 = float(page.get_by_test_id("label-t0").input_value())
    t1 = float(page.get_by_test_id("label-t1").input_value())
    assert t0 <= t_trig <= t1 and t1 > t0, (t0, t_trig, t1)
    expect(page.get_by_test_id("label-false-alarm-hint")).to_have_text(
        "the monitor triggered and nothing needed a person"
    )

    page.get_by_test_id("label-submit").click()
    badge = page.locator('[data-testid^="label-fa-"]').filter(has_text="false alarm")
    expect(badge).to_have_count(1)
    label_id = int(badge.get_attribute("data-testid").removeprefix("label-fa-"))
    item = page.get_by_test_id(f"label-{label_id}")
    expect(item).to_have_attribute("data-false-alarm", "true")
    expect(box).not_to_be_checked()  # the form is ready for the next label
    shot(page, "review_false_alarm")
    (stored,) = [x for x in _store(server).list_labels(session_id=sid) if x["id"] == label_id]
    assert (stored["false_alarm"], stored["cls"], stored["arm"]) == (True, "C1", "right")
    assert not _problems(page), page.problems


def test_an_admin_compares_a_version_with_the_active_one(
    page, server, login, shot, candidate, shipped, triggered_session
):
    """A compare job run from the page on the labelled session (the false alarm marked
    above, or a label made here): its progress in the jobs list, then both tables with their
    window counts and the four groups of changed windows (none: the candidate is the shipped
    checkpoint with a note, so it scores the same)."""
    store = _store(server)
    sid = triggered_session["id"]
    if not store.list_labels(session_id=sid):
        store.create_label(by=None, session_id=sid, arm="right", t0=0.5, t1=2.0, cls="C1")
    page.set_viewport_size(SIZE)
    login(page, "admin", _admin_password(server), next_path="/monitors")
    c = candidate["id"]
    page.get_by_test_id(f"compare-{c}").click()
    expect(page.get_by_test_id("compare-title")).to_have_text(
        f"Compare #{c} with the active #{shipped['id']}"
    )
    page.get_by_test_id("compare-start").click()
    job = page.locator('[data-testid^="job-"][data-kind="compare"]').first
    expect(job).to_be_visible()
    expect(job).to_have_attribute("data-status", "done", timeout=600_000)
    expect(page.get_by_test_id("compare-current")).to_be_visible()
    for side in ("current", "candidate"):
        table = page.get_by_test_id(f"compare-{side}")
        expect(table).to_contain_text("windows: C1")
        expect(table).to_contain_text("from: label")
        assert re.fullmatch(r"\d+\.\d%", page.get_by_test_id(f"compare-{side}-FPR_C1").inner_text())
    for group in ("false_alarm_removed", "false_alarm_added", "detection_lost", "detection_gained"):
        expect(page.get_by_test_id(f"compare-count-{group}")).to_have_text("0")
    shot(page, "monitors_compare", "dashboard_monitors_1280x800.png")
    page.set_viewport_size({"width": 1920, "height": 1080})  # the desktop: all of it in view
    for testid in ("versions", "compare-current", "compare-candidate", "calib-form", "jobs"):
        _inside(page, testid)
    shot(page, "monitors_compare_1920x1080")
    assert not _problems(page), page.problems


def test_an_admin_recalibrates_from_labels_and_reads_the_report(
    page, server, login, shot, shipped, triggered_session
):
    """A recalibration job started from the page on the labelled session runs to its end in
    the jobs list, links to the new version (recalibrated from labels, made from the shipped
    one), and that version's report shows η and s_η before and after and the guarantee; the
    retrain form shows its estimate before it offers Start."""
    store = _store(server)
    sid = triggered_session["id"]
    if not store.list_labels(session_id=sid):
        store.create_label(by=None, session_id=sid, arm="right", t0=0.5, t1=2.0, cls="C1")
    page.set_viewport_size(SIZE)
    login(page, "admin", _admin_password(server), next_path="/monitors")
    expect(page.get_by_test_id("calib-version")).to_have_value(str(shipped["id"]))
    page.get_by_test_id("calib-alpha").fill("0.1")
    expect(page.get_by_test_id("calib-alpha-means")).to_contain_text("At most 10.0% of clean")
    page.get_by_test_id("calib-sessions").fill(str(sid))
    page.get_by_test_id("calib-submit").click()
    job = page.locator('[data-testid^="job-"][data-kind="calibrate"]').first
    expect(job).to_be_visible()
    job_id = int(job.get_attribute("data-testid").removeprefix("job-"))
    expect(job).to_have_attribute("data-status", re.compile("done|failed"), timeout=600_000)
    row = store.get_job(job_id)
    assert row["status"] == "done", row["error"]
    assert row["params"]["alpha"] == 0.1 and row["params"]["session_ids"] == [sid]
    vid = row["result"]["version_id"]
    page.get_by_test_id(f"job-version-{job_id}").click()
    expect(page.get_by_test_id(f"version-kind-{vid}")).to_have_text("recalibrated from labels")
    expect(page.get_by_test_id(f"version-{vid}")).to_contain_text(f"#{shipped['id']}")
    expect(page.get_by_test_id(f"version-{vid}")).to_have_attribute("data-active", "false")
    page.get_by_test_id(f"report-{vid}").click()
    table = page.get_by_test_id("calibration-table")
    expect(table).to_contain_text("η (right)")
    expect(table).to_contain_text("s_η (left)")
    expect(table).to_contain_text("ρ_on")
    expect(page.get_by_test_id("calibration-conformal")).to_contain_text("clean windows")
    guarantee = page.get_by_test_id("calibration-guarantee").inner_text()
    assert "α = 0.1" in guarantee, guarantee
    shot(page, "monitors_recalibration_report")

    # retraining: the estimate first (measured on the labelled clean session), then Start;
    # a change of the form asks for a new estimate
    page.get_by_test_id("train-epochs").fill("2")
    start = page.get_by_test_id("train-start")
    expect(start).to_be_disabled()
    page.get_by_test_id("train-estimate").click()
    text = page.get_by_test_id("train-estimate-text")
    expect(text).to_contain_text("frames", timeout=300_000)
    assert re.search(
        r"1 session, \d+ frames, \d+ windows per arm; about .+ on this server", text.inner_text()
    )
    expect(start).to_be_enabled()
    page.get_by_test_id("train-mode").select_option("scratch")
    expect(start).to_be_disabled()
    expect(page.get_by_test_id("train-estimate-result")).to_be_hidden()
    assert not store.list_jobs(kind="train")  # an estimate starts nothing
    assert not _problems(page), page.problems


def test_a_comparison_lists_the_windows_that_change_with_their_frames(
    page, server, login, shipped, triggered_session
):
    """A candidate that triggers far less (the shipped checkpoint with ρ_on at 0.95) compared
    with the active one: the false alarms that go away are listed, each with its recorded
    frame (loaded) and a link that opens Review on that session at that time."""
    from monitor import DEFAULT_CHECKPOINT
    from monitor.base import read_blob, save_blob

    store = _store(server)
    sid = triggered_session["id"]
    if not store.list_labels(session_id=sid):
        store.create_label(by=None, session_id=sid, arm="right", t0=0.5, t1=2.0, cls="C1")
    blob = read_blob(DEFAULT_CHECKPOINT)
    blob["config"]["latch"]["rho_on"] = 0.95
    path = server.data_dir / "monitors" / "deaf.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_blob(blob, path)
    deaf = store.register_version(path=path, kind="imported", note="rho_on 0.95")
    page.set_viewport_size(SIZE)
    login(page, "admin", _admin_password(server), next_path="/monitors")
    page.get_by_test_id(f"compare-{deaf['id']}").click()
    page.get_by_test_id("compare-start").click()
    expect(page.get_by_test_id("compare-current")).to_be_visible(timeout=600_000)
    removed = page.get_by_test_id("compare-group-false_alarm_removed")
    n = int(removed.get_attribute("data-n"))
    assert n > 0, page.get_by_test_id("compare-groups").inner_text()
    expect(page.get_by_test_id("compare-count-false_alarm_removed")).to_have_text(str(n))
    expect(page.get_by_test_id("compare-count-detection_gained")).to_have_text("0")
    first = page.get_by_test_id("diff-false_alarm_removed-0")
    first.scroll_into_view_if_needed()
    expect(first).to_have_attribute("data-session", str(sid))
    img = first.locator("img")
    page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=img.element_handle())
    src = img.get_attribute("src")
    assert re.fullmatch(rf"/api/sessions/{sid}/frame\?t=\d+\.\d{{3}}&layers=P%2CX%2CK", src), src
    href = first.get_attribute("href")
    m = re.fullmatch(rf"/review#session={sid}&t=(\d+\.\d+)", href)
    assert m, href
    first.click()
    page.wait_for_url(f"**/review#session={sid}*")
    expect(page.get_by_test_id("scrub")).to_have_attribute("data-t", f"{float(m.group(1)):.3f}")
    assert not _problems(page), page.problems
