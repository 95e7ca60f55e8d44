"""``SIGTERM`` (what systemd, docker or a soak harness sends to stop a service) stops a real
``patchmon serve`` as cleanly as Ctrl-C: exit 0, the running session ``ended`` (not left
``running``), its recording finished with a summary and readable to the last frame."""

from __future__ import annotations

import time

import pytest

from backend.bench.served import Served
from patchmon.recording import RecordingReader

pytestmark = pytest.mark.slow


def test_sigterm_ends_the_session_and_finishes_its_recording(tmp_path):
    served = Served(tmp_path / "data", tmp_path / "serve.log", monitor="none")
    try:
        served.start(timeout_s=240)
        api = served.login()
        t0 = time.monotonic()
        while True:
            running = [s for s in api.get("/api/sessions").json() if s["status"] == "running"]
            st = api.get("/api/live").json()
            if running and (st.get("t") or 0) > 1.0:
                break
            assert time.monotonic() - t0 < 120, "no running session with frames"
            time.sleep(0.3)
        sid = running[0]["id"]
    finally:
        code = served.stop(timeout_s=90)
    assert code == 0, (tmp_path / "serve.log").read_text()[-3000:]
    served.start(timeout_s=240)  # the same data folder, to read what the first process left
    try:
        s = served.login().get(f"/api/sessions/{sid}").json()
    finally:
        served.stop(timeout_s=90)
    assert s["status"] == "ended", s
    reader = RecordingReader(s["recording"])
    frames = list(reader.frames(images=False, strict=True))
    assert len(frames) > 10 and reader.error is None
    assert reader.n_frames == len(frames)  # from an intact summary
