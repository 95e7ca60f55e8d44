"""The learned policies on the simulated cell: built beside a connected SimCell, stepped by the
bench's rendered loop (images reach them through observe), the shipped checkpoints."""

from __future__ import annotations

import pytest

from backend.bench.sim import policy_success
from drivers.sim.episode import EpisodeConfig
from drivers.sim.sim_cell import SimCell
from patchmon.errors import CheckpointError
from patchmon.policy import HoldPolicy
from policies.act.policy import ACTPolicy
from policies.act.sim import (
    default_checkpoint,
    load_task_checkpoints,
    make_learned_policies,
)
from policies.act.train import TrainConfig, train_policy
from tests.policies.act.conftest import TINY


@pytest.fixture(scope="module")
def tiny_pair(tiny_ckpt, tiny_data, encoder, tmp_path_factory):
    """Tiny policies for both tasks (the towel one of conftest, a cup_rack one here)."""
    from policies.act.demos import load_demos

    demos = load_demos(tiny_data, "left", encoder, every=3, successful_only=False)
    out = tmp_path_factory.mktemp("act_left") / "cup_rack.pt"
    cup = train_policy(
        demos, task="cup_rack", arm="left", encoder=encoder, out=out, model_cfg=TINY,
        cfg=TrainConfig(steps=4, batch_size=4, eval_every=4, warmup=1),
    )  # fmt: skip
    return {"towel": tiny_ckpt[0], "cup_rack": cup}, {"towel": tiny_ckpt[1], "cup_rack": out}


def test_learned_policies_are_built_per_arm_with_their_own_ids(tiny_pair, encoder):
    cks, _ = tiny_pair
    with SimCell(EpisodeConfig(task="towel", seconds=0.2)) as sim:
        pols = make_learned_policies(sim, encoder, cks)
        assert isinstance(pols["right"], ACTPolicy) and isinstance(pols["left"], HoldPolicy)
        assert pols["right"].policy_id == "act_learned_towel_v1"
    with SimCell(EpisodeConfig(task="both", seconds=0.2)) as sim:
        pols = make_learned_policies(sim, encoder, cks)
        assert pols["left"].policy_id == "act_learned_cup_rack_v1"
        with pytest.raises(CheckpointError, match="no learned policy for the left arm"):
            make_learned_policies(sim, encoder, {"towel": cks["towel"]})


def test_the_bench_loop_feeds_images_to_the_learned_policies(tiny_pair, encoder):
    cks, _ = tiny_pair
    built = []

    def factory(cell):
        pols = make_learned_policies(cell, encoder, cks, replan_every=10)
        built.append(pols)
        return pols

    rep = policy_success(1, seed0=3, seconds=0.5, policies=factory)
    assert rep.n == 1 and set(rep.successes) == {"left", "right"}
    # 15 ticks, a re-plan every 10: two chunks per arm, each planned from rendered images
    assert [built[0][a].replans for a in ("left", "right")] == [2, 2]


def test_task_checkpoints_are_checked_against_their_task(tiny_pair):
    _, paths = tiny_pair
    with pytest.raises(CheckpointError, match="not of 'cup_rack'"):
        load_task_checkpoints({"towel": paths["towel"], "cup_rack": paths["towel"]})
    got = load_task_checkpoints(paths)
    assert {t: c.arm for t, c in got.items()} == {"towel": "right", "cup_rack": "left"}
    assert default_checkpoint("towel").name == "act_towel.pt"


def test_the_shipped_checkpoints_load_for_their_tasks(encoder):
    """The files in policies/act/checkpoints: intact (weights digest), one per task and arm,
    on the encoder the cell's backend builds, with their training record."""
    cks = load_task_checkpoints()
    assert {t: (c.arm, c.policy_id) for t, c in cks.items()} == {
        "towel": ("right", "act_learned_towel_v1"),
        "cup_rack": ("left", "act_learned_cup_rack_v1"),
    }
    for ck in cks.values():
        ACTPolicy(ck, encoder)  # refuses another encoder
        assert ck.meta["step"] >= 6000 and 0 < ck.meta["wall_s"] <= 60 * 60
        assert ck.meta["history"][-1]["val"] < 0.05
