"""One session path: every session is opened by a registered source and run by
``backend.runtime.session.run_session`` — the live service, ``patchmon sim session`` and the
closed-loop study alike (the real simulated cell, the shipped PATCH checkpoint, real MCAP files).
"""

from __future__ import annotations

import ast
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from backend.bench import closed_loop as cl
from backend.runtime.live import LiveConfig, LiveService
from drivers.session import (
    ReportsSuccess,
    Session,
    SessionSource,
    known_sources,
    make_source,
    source_class,
)
from drivers.sim.session import SimSource
from monitor import DEFAULT_CHECKPOINT
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader
from tests.backend.cli.test_cli_errors import cli

ROOT = Path(__file__).resolve().parents[3]
EPISODE = cl.Episode("disturbed", "C4", "box", "right", "both", 4)
SECONDS = 2.0


def test_every_driver_has_a_registered_source():
    assert known_sources() == ["lerobot-proxy", "piper", "replay", "sim"]
    for kind in known_sources():
        cls = source_class(kind)
        assert issubclass(cls, SessionSource) and cls.kind == kind
    with pytest.raises(ConfigError, match="choose one of: lerobot-proxy, piper, replay, sim"):
        source_class("ros")
    with pytest.raises(ConfigError, match="no setting"):
        make_source("replay", path="x.mcap")


def test_a_sim_session_carries_what_runs_around_the_cell():
    src = SimSource.of(scenario="C4", target_arm="right", variant="box", seed=4, render=False)
    with src.open() as s:
        assert isinstance(s, Session) and s.cell.is_connected
        assert s.config.seed == 4 and s.name == "s4-C4"
        assert {sk.mode for sk in s.library} >= {"self_recovery", "peer_robot_int", "human_int"}
        assert s.truth is not None and s.success is not None and s.scene is not None
        assert s.arm_faults is None and s.reconnects is None  # a simulated arm never faults
        assert isinstance(s.cell, ReportsSuccess)
        cell = s.cell
    assert not cell.is_connected  # closing the session disconnects its cell
    with src.open() as s:  # the next session takes the next seed
        assert s.config.seed == 5
    src.plan_next("rack", seed=40)
    with src.open() as s:
        assert (s.config.scenario, s.config.seed, s.config.target_arm) == ("rack", 40, None)
    with pytest.raises(ConfigError, match="variant"):
        src.plan_next("C4", "right", "pillow")


def _router_stream(path: Path) -> list[tuple]:
    """Every tick's decisions and monitor outputs, and the arms' commands' inputs."""
    out = []
    for rf in RecordingReader(path).frames(images=False):
        f = rf.frame
        row = [f.seq, round(f.t, 6)]
        for arm in sorted(f.policy):
            ctx = f.policy[arm]
            row += [arm, ctx.chunk_step, bool(ctx.paused), np.round(ctx.chunk, 9).tobytes()]
            row += [np.round(f.arms[arm].q, 9).tobytes()]
        for topic in sorted(rf.extras):
            msg = dict(rf.extras[topic])
            if topic.startswith("/router/"):
                row.append((topic, msg["decision"]["mode"], msg["decision"]["reason"]))
            elif topic.startswith("/monitor/"):
                row.append((topic, msg["y"], msg["rho"], msg["box"]))
        out.append(tuple(row))
    return out


def test_live_sim_session_and_the_study_run_the_same_session(tmp_path, empty_store, capsys):
    """The same episode through the three users of the one path records the same session."""
    cfg = EPISODE.config(SECONDS)
    # the closed-loop study's job, in this process
    cl._worker_init({"patch": str(DEFAULT_CHECKPOINT)}, "memory", None, 1)
    study = tmp_path / "study.mcap"
    cd = {"seconds": SECONDS, "approve_after_s": 1.0, "policy": "scripted"}
    outcome = cl._job(("patch", asdict(EPISODE), cd, str(study)))
    assert outcome["monitor"] == "patch" and study.is_file()
    # `patchmon sim session`
    cmd = tmp_path / "cli.mcap"
    code, _, err = cli(
        capsys, "sim", "session", "--out", str(cmd), "--scenario", "C4", "--target-arm", "right",
        "--variant", "box", "--seed", "4", "--seconds", str(SECONDS), "--threads", "1",
    )  # fmt: skip
    assert code == 0, err
    # the live service (batch pacing, the study's auto-approval)
    src = SimSource(cfg)
    svc = LiveService(
        empty_store,
        tmp_path / "live",
        LiveConfig(source=src, realtime=False, approve_after_s=1.0, max_episodes=1, pause_s=0),
    )
    svc.start()
    assert svc.join(300) and svc.status()["error"] == ""
    (session,) = empty_store.list_sessions()
    live = Path(session["recording"])
    assert RecordingReader(live).meta["session_id"] == session["id"]

    ref = _router_stream(study)
    assert len(ref) == int(SECONDS * 30)
    assert _router_stream(cmd) == ref
    assert _router_stream(live) == ref


def _calls(path: Path, names: set[str]) -> list[str]:
    tree = ast.parse(path.read_text())
    return [
        f"{path.relative_to(ROOT)}:{n.lineno} {n.func.id if isinstance(n.func, ast.Name) else ''}"
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in names
    ]


def test_sessions_are_assembled_in_one_place():
    """Outside the runtime's session module nothing in the backend builds an executor, a
    recorder or a router configuration of its own (the executor's default is
    ``router_config``, defined beside it)."""
    allowed = {"backend/runtime/session.py", "backend/runtime/executor.py:RouterConfig"}
    found = []
    for path in sorted((ROOT / "backend").rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        for call in _calls(path, {"Executor", "RouterConfig", "RecordingWriter"}):
            if rel not in allowed and f"{rel}:{call.rsplit(' ', 1)[1]}" not in allowed:
                found.append(call)
    assert not found, found
