"""``--policy scripted|learned``: the learned ACT-style policies (the shipped checkpoints, the
real frozen encoder) run through every path that runs the simulated cell — the autopilot
episode and its recording, the dataset builder, the executor's hold and resume, a closed-loop
session, the live service — and a recording or dataset always says which policy acted."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from backend.runtime.executor import ExecutorConfig
from backend.runtime.live import LiveConfig, LiveService
from backend.runtime.policy_kinds import LearnedPolicies, policy_factory
from backend.runtime.session import run_sim_session
from backend.serve import live_source
from drivers.sim.dataset import DatasetSizes, build_dataset, record_episode
from drivers.sim.episode import (
    EpisodeConfig,
    episode_policies,
    make_policies,
    run_episode,
    tasks_done,
)
from drivers.sim.sim_cell import SimCell
from monitor import make_monitor
from patchmon.dataset import Dataset
from patchmon.errors import CheckpointError, ConfigError, DatasetError, PatchmonError
from patchmon.policy import HoldPolicy
from patchmon.recording import RecordingReader
from policies.act.policy import ACE_DRAWS, ACTPolicy
from tests.backend.cli.test_cli_errors import assert_one_error, cli
from tests.backend.runtime.test_executor import ScriptedMonitor, _executor


@pytest.fixture(scope="module")
def learned() -> LearnedPolicies:
    return policy_factory("learned")


def test_policy_kind_and_factory_must_agree(learned, tmp_path):
    with pytest.raises(ConfigError, match="policy must be one of"):
        EpisodeConfig(policy="ppo")
    with SimCell(EpisodeConfig(policy="learned", seconds=0.2, render=False)) as cell:
        with pytest.raises(ConfigError, match="give its factory"):
            episode_policies(cell, EpisodeConfig(policy="learned"))
        with pytest.raises(ConfigError, match="factory of 'learned' policies"):
            episode_policies(cell, EpisodeConfig(policy="scripted"), learned)
    with pytest.raises(ConfigError, match="for --policy learned"):
        policy_factory("scripted", checkpoints=tmp_path)
    with pytest.raises(ConfigError, match="--policy must be one of"):
        policy_factory("ppo")
    with pytest.raises(CheckpointError, match="not found"):
        policy_factory("learned", checkpoints=tmp_path)  # checked now, before any episode


def test_a_learned_episode_is_disturbed_on_its_experts_path_and_says_who_acted(learned, tmp_path):
    kw = dict(task="both", scenario="C4", target_arm="right", seed=5, seconds=1.0)
    with SimCell(EpisodeConfig(**kw)) as cell:  # the scripted episode of the same seed
        pols = make_policies(cell)
        for arm, p in pols.items():
            p.step(cell.arm_states()[arm])
        cell.prepare_scenario(pols)
        scripted_plan = cell.scenario.plan.describe()
    out = tmp_path / "learned.mcap"
    cfg = EpisodeConfig(**kw, policy="learned")
    res = record_episode(cfg, out, policies=learned)
    # the same hand at the same point: planned on the task's expert (the learned arm has no plan)
    assert res.scenario["hit_point"] == scripted_plan["hit_point"]
    assert res.scenario["t_onset"] == scripted_plan["t_onset"]
    assert res.scenario["planned_on"]["right"] == "scripted expert (shadow)"
    assert res.policy["kind"] == "learned"
    assert res.policy["ids"] == {"left": "act_learned_cup_rack_v1", "right": "act_learned_towel_v1"}
    meta = RecordingReader(out).meta
    assert meta["episode"]["policy"] == "learned" and meta["policy"]["kind"] == "learned"
    towel = meta["policy"]["checkpoints"]["towel"]
    assert len(towel["sha256"]) == 64 and towel["policy_id"] == "act_learned_towel_v1"
    assert meta["policy"]["samples"] == "mc_dropout"
    # the chunks in the recording are the learned policy's, with its sampled alternatives
    frames = [rf.frame for rf in RecordingReader(out).frames()]
    assert {f.policy["right"].policy_id for f in frames} == {"act_learned_towel_v1"}
    assert frames[0].policy["right"].samples.shape == (4, 100, 7)
    # 256 MC-dropout draws' endpoints (FIPER's count) for the action-chunk entropy, the 4 kept
    # samples among them
    ends = frames[0].policy["right"].sample_ends
    assert ends.shape == (ACE_DRAWS, 7) == (256, 7)
    assert np.allclose(ends[:4], frames[0].policy["right"].samples[:, -1])
    # and its own observation embedding, kept from one re-plan to the next
    embs = [f.policy["right"].embedding for f in frames]
    assert embs[0].shape == (768,) and np.array_equal(embs[3], embs[0])
    assert not np.array_equal(embs[12], embs[0])  # re-planned at tick 10 from a new view
    scripted = run_episode(EpisodeConfig(**kw))
    assert scripted.policy["kind"] == "scripted" and "checkpoints" not in scripted.policy
    assert scripted.policy["ids"]["right"] == "act_towel_fold_v1"  # the expert's id
    assert "planned_on" not in scripted.scenario


def test_fiper_reads_the_learned_policys_own_embedding(learned, tmp_path):
    """FIPER-style's observation RND runs on the policy's embedding where the policy gives one
    (its features carry ``policy_emb``), on the shared embedding for the scripted experts."""
    from monitor.baselines import FIPERStyle

    sizes = DatasetSizes(
        train=1, clean=1, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0,
        seconds=0.7,
    )  # fmt: skip
    for kind, fac, source, c_in in (
        ("learned", learned, "policy", 768),
        ("scripted", None, "encoder", 2560),
    ):
        root = tmp_path / kind
        build_dataset(root, sizes, seed=4, workers=1, policy=kind, policies=fac)
        mon = FIPERStyle(window=3)
        mon.cfg = replace(mon.cfg, epochs=1)
        info = mon.fit(Dataset.open(root))
        assert info["obs_source"] == source and mon.c_in == c_in, (kind, info)
        # ACE reads the chunk and the learned policy's 256 draws, the scripted policy's 4
        assert info["ace_chunks_per_tick"] == (1 + ACE_DRAWS if kind == "learned" else 5), info
        if kind == "learned":  # live ticks where a recovery skill (no embedding) drives an arm
            mon.freeze()
            frame = next(iter(RecordingReader(next(iter(Dataset.open(root).paths("clean"))))
                              .frames())).frame  # fmt: skip
            skill = {a: replace(c, embedding=None) for a, c in frame.policy.items()}
            for policy in ({**frame.policy, "right": skill["right"]}, skill):
                sig = mon.step(replace(frame, policy=policy))
                assert not any(s.failsafe for s in sig.values()), sig


def test_a_learned_arm_is_done_when_the_world_says_its_task_succeeded():
    hold = HoldPolicy("left", np.zeros(7))
    act = SimpleNamespace(done=False)  # a learned policy never says it is done
    truth = SimpleNamespace(
        arms={
            "left": SimpleNamespace(task_success=False),
            "right": SimpleNamespace(task_success=True),
        }
    )
    assert tasks_done({"left": hold, "right": act}, truth)
    truth.arms["right"].task_success = False
    assert not tasks_done({"left": hold, "right": act}, truth)
    assert not tasks_done({"right": act}, None)


def test_the_executor_holds_and_resumes_a_learned_policy_mid_chunk_without_reset(learned):
    cfg = EpisodeConfig(task="towel", scenario="C1", seed=2, seconds=4.0, policy="learned")
    cell = SimCell(cfg)
    cell.connect()
    try:
        pols = episode_policies(cell, cfg, learned)
        pol = pols["right"]
        assert isinstance(pol, ACTPolicy)
        ex = _executor(cell, pols, ScriptedMonitor("right", 1.0, 2.0), router=None)
        res = ex.run(int(3.5 * 30))
        modes = [r.decisions["right"].mode for r in res]
        first_hold = modes.index("hold")
        back = first_hold + modes[first_hold:].index("run")
        held = res[first_hold + 2 : back]
        assert len({r.frame.policy["right"].chunk_step for r in held}) == 1
        assert all(r.frame.policy["right"].paused for r in held)
        q = np.stack([r.frame.arms["right"].q[:6] for r in held])
        # the arm stays where it was held, once it has slowed down: measured 0.022 rad (joint 2;
        # 0.019 with the last targets sent as they were, without HOLD_LAG_RAD)
        assert np.ptp(q, axis=0).max() < 0.03
        d = res[back].decisions["right"]
        assert d.extras.get("resume") is True and d.extras.get("reset") is False
        assert d.resume_policy_id == "act_learned_towel_v1" and pol is pols["right"]
        # resumed: the resume tick's step re-plans from the arm's state then (its frame still
        # shows the held context), and the new chunk plays on from row 0
        nxt = [r.frame.policy["right"] for r in res[back + 1 : back + 3]]
        assert [c.chunk_step for c in nxt] == [1, 2]
        assert not np.allclose(nxt[0].chunk, held[-1].frame.policy["right"].chunk)
    finally:
        cell.disconnect()


def test_a_closed_loop_session_runs_the_learned_policies(learned, tmp_path):
    cfg = EpisodeConfig(task="both", scenario="C1", seed=3, seconds=1.0, policy="learned")
    rec = tmp_path / "session.mcap"
    res = run_sim_session(
        cfg, make_monitor("none"), executor=ExecutorConfig(), record=rec, policies=learned
    )
    assert res.n_ticks == 30 and not res.faults
    meta = RecordingReader(rec).meta
    assert meta["policy"]["kind"] == "learned" and meta["episode"]["policy"] == "learned"
    with pytest.raises(ConfigError, match="give its factory"):
        run_sim_session(cfg, make_monitor("none"))


def test_the_live_service_serves_the_learned_policies(learned, empty_store, tmp_path):
    source = live_source("sim", policy="learned", policies=learned)
    svc = LiveService(empty_store, tmp_path, LiveConfig(source=source, monitor="none"))
    with svc.source.open() as session:
        assert isinstance(session.policies["right"], ACTPolicy)
        assert isinstance(session.policies["left"], ACTPolicy)
        assert session.meta["policy"]["kind"] == "learned"
        assert session.config.seed == 7 and session.config.seconds == 30.0


def test_datasets_of_two_policy_kinds_never_mix(learned, tmp_path, capsys):
    sizes = DatasetSizes(
        train=1, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0,
        seconds=0.3,
    )  # fmt: skip
    root = tmp_path / "ds"
    m = build_dataset(root, sizes, seed=3, workers=1)
    assert m["policy"] == {"kind": "scripted"} and Dataset.open(root).policy == "scripted"
    with pytest.raises(ConfigError, match="holds a dataset of the scripted policy"):
        build_dataset(root, sizes, seed=3, workers=1, policy="learned", policies=learned)
    with pytest.raises(DatasetError, match="--policy learned --out DIR"):
        Dataset.open(root).require_policy("learned")
    lroot = tmp_path / "dsl"
    m = build_dataset(lroot, sizes, seed=3, workers=1, policy="learned", policies=learned)
    assert m["policy"]["kind"] == "learned" and m["episodes"][0]["config"]["policy"] == "learned"
    assert m["episodes"][0]["path"].endswith("_learned_s130000.mcap")
    # a benchmark of one kind refuses a dataset of the other, before any work
    code, _, err = cli(
        capsys, "bench", "offline", "--data", root, "--out", tmp_path / "b",
        "--policy", "learned", "--splits", "train",
    )  # fmt: skip
    assert_one_error(code, err, "scripted policy, not of the learned", "--policy learned")
    code, _, err = cli(capsys, "bench", "closed-loop", "--data", lroot, "--out", tmp_path / "c")
    assert_one_error(code, err, "learned policy, not of the scripted")
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_the_policy_server_serves_the_learned_policies_like_local_ones(learned):
    """``patchmon policy serve --policy learned``: a RemotePolicy client sending its images gets
    the same chunks as the same learned policy run locally (same joint trajectory)."""
    from backend.runtime.executor import Executor
    from policies.lerobot import RemotePolicy, RemotePolicyOptions
    from policies.lerobot.client import SIM_POLICY_TYPE
    from policies.lerobot.sim_server import serve, sim_policy_uri
    from tests.policies.test_remote_policy import _Clear

    cfg = EpisodeConfig(task="both", scenario="C1", seed=2, seconds=2.0, policy="learned")
    server, port, servicer = serve("127.0.0.1", 0, policies=learned)
    try:
        runs = []
        for remote in (False, True):
            cell = SimCell(cfg)
            cell.connect()
            try:
                pols = episode_policies(cell, cfg, learned)
                if remote:
                    for arm in ("left", "right"):
                        opts = RemotePolicyOptions(
                            policy_type=SIM_POLICY_TYPE,
                            pretrained_name_or_path=sim_policy_uri(cfg, arm),
                            timeout_s=20.0,
                            policy_id=pols[arm].policy_id,
                        )
                        pols[arm] = RemotePolicy(arm, f"127.0.0.1:{port}", opts)
                        pols[arm].reset(cell.arm_states()[arm])
                ex = Executor(cell, pols, _Clear(cell.cell))
                runs.append(ex.run(25))
                assert not ex.faults, ex.faults
            finally:
                cell.disconnect()
        local, served = (np.stack([[r.frame.arms[a].q for a in ("left", "right")] for r in rs])
                         for rs in runs)  # fmt: skip
        assert np.abs(local[-1] - local[0]).max() > 0.05  # the arms moved
        assert np.abs(served - local).max() < 1e-5
        # a server without the learned factory refuses a learned client with the fix
        plain, port2, plain_servicer = serve("127.0.0.1", 0)
        try:
            cell = SimCell(cfg)
            cell.connect()
            try:
                opts = RemotePolicyOptions(
                    policy_type=SIM_POLICY_TYPE,
                    pretrained_name_or_path=sim_policy_uri(cfg, "left"),
                    timeout_s=5.0,
                )
                pol = RemotePolicy("left", f"127.0.0.1:{port2}", opts)
                pol.reset(cell.arm_states()["left"])
                obs = cell.read()
                pol.observe({"top": obs.top, "wrist": obs.wrist["left"]})
                with pytest.raises(PatchmonError, match="--policy learned"):
                    pol.step(obs.arms["left"])
            finally:
                cell.disconnect()
        finally:
            plain.stop(0)
            plain_servicer.close()
    finally:
        server.stop(0)
        servicer.close()
