"""A live session survives ``kill -9``: a real LiveService in its own process on a real SQLite
file and the simulated cell, a C4 disturbance injected through the service, killed once its
status shows the trigger and the pending human intervention. Afterwards the database holds the
session's trigger and decision events and the open intervention, the start-up path
(``Store.mark_abandoned``, what the app runs at start) recovers its recording, and the recording
holds frames up to within :data:`~patchmon.recording.FLUSH_EVERY_S` and one tick of the last
tick the process reported."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from backend.data.store import Store
from patchmon.recording import FLUSH_EVERY_S, RecordingReader

ROOT = Path(__file__).resolve().parents[3]
TICK = 1 / 30

CHILD = """
import json, sys, threading, time
sys.path.insert(0, {root!r})
from backend.data.store import Store
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from tests.backend.runtime.test_executor import TruthMonitor

store = Store({url!r})
source = SimSource.of(task="both", scenario="C1", seed=4, seconds=60.0, render=False)
source.modes = ("human_int",)  # the operator's approval: an open intervention
cfg = LiveConfig(source=source, pause_s=0)  # the dashboard's pacing (real time, lockstep)
svc = LiveService(store, {data!r}, cfg, monitor_factory=TruthMonitor)
svc.start()
while svc.status()["session_id"] is None:
    time.sleep(0.02)
svc.inject("C4", "right", "box", seed=4)
while True:  # the status the API serves, a line at a time
    st = svc.status()
    print(json.dumps({{k: st[k] for k in ("session_id", "t", "seq", "last_trigger", "pending",
                                          "episode", "error")}}), flush=True)
    time.sleep(0.05)
"""


@pytest.mark.xdist_group("kill")
def test_a_killed_live_session_keeps_its_events_and_recording(db_url, tmp_path):
    data = tmp_path / "data"
    code = textwrap.dedent(CHILD).format(root=str(ROOT), url=db_url, data=str(data))
    env = {**os.environ, "MUJOCO_GL": "egl", "PATCHMON_THREADS": "1"}
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "child.log").open("w"),
        text=True,
        cwd=ROOT,
        env=env,
    )
    last: dict = {}
    try:
        deadline = time.monotonic() + 120
        for line in p.stdout:
            last = json.loads(line)
            assert not last["error"], last
            trig = last["last_trigger"]
            if (
                last["episode"].get("scenario") == "C4"
                and trig is not None
                and trig["session_id"] == last["session_id"]
                and last["pending"]
            ):
                break
            assert time.monotonic() < deadline, f"no trigger in time; last status {last}"
        else:
            raise AssertionError((tmp_path / "child.log").read_text()[-3000:])
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)
    sid, t_reported = last["session_id"], float(last["t"])

    store = Store(db_url)
    try:
        assert store.get_session(sid)["status"] == "running"  # nobody closed it
        kinds = [(e["kind"], e["arm"]) for e in store.list_events(sid)]
        assert ("trigger", "right") in kinds and ("decision", "right") in kinds, kinds
        open_ = [i for i in store.list_interventions(status="pending") if i["session_id"] == sid]
        assert [i["arm"] for i in open_] == ["right"]
        assert open_[0]["id"] == last["pending"][0]["id"]

        assert store.mark_abandoned() == 1  # what the app runs at start
        row = store.get_session(sid)
        assert row["status"] == "ended_abnormally"
        kept = row["outcome"]["recovered"]
    finally:
        store.close()
    assert kept["recovered"] and kept["frames"] > 0 and "error" not in kept, kept
    loss = t_reported - kept["t_end"]
    print(f"reported t={t_reported:.3f} s, recovered t={kept['t_end']:.3f} s, loss {loss:.3f} s")
    assert loss <= FLUSH_EVERY_S + TICK + 1e-9, kept
    reader = RecordingReader(row["recording"])
    frames = list(reader.frames(strict=True, images=False))
    assert reader.error is None and len(frames) == reader.n_frames == kept["frames"]
    assert frames[-1].frame.t == kept["t_end"]
    assert reader.meta["session_id"] == sid
    # every router transition up to the recording's end is in it, as in the database
    store = Store(db_url)
    try:
        in_db = [
            (e["t"], e["arm"], e["data"]["to"])
            for e in store.list_events(sid)
            if e["kind"] in ("trigger", "failsafe", "decision", "resume")
            and e["t"] <= kept["t_end"]
        ]
    finally:
        store.close()
    recorded = [
        (e["t"], e["arm"], e["to_mode"])
        for f in frames
        for arm in ("left", "right")
        for e in f.extras[f"/router/{arm}"]["events"]
    ]
    assert recorded == sorted(in_db, key=lambda e: (e[0], e[1])), (recorded, in_db)
