"""The learned policies on the simulated cell: the counterpart of
:func:`drivers.sim.episode.make_policies` for ``--policy learned``.

Each arm with a task gets an :class:`~policies.act.policy.ACTPolicy` from its task's checkpoint
(the shipped ones in ``policies/act/checkpoints/`` unless told otherwise), the other arm a
:class:`~patchmon.policy.HoldPolicy` at home. All of them share one
:class:`~policies.act.policy.FeatureCache`, so the top view is encoded once per re-plan tick.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from drivers.sim.sim_cell import SimCell
from drivers.sim.tasks import TASK_ARM
from patchmon.contracts import ARMS
from patchmon.errors import CheckpointError
from patchmon.policy import ChunkPolicy, HoldPolicy
from policies.act.demos import FeatureEncoder
from policies.act.policy import ACTCheckpoint, ACTPolicy, FeatureCache, load_checkpoint

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
ENSEMBLE = 0.01
"""The temporal-ensembling weight decay the learned policies run with on the cell (ACT's
``m``); without ensembling the towel pinch closed ≈ 2 cm above the corner (docs/act_policy.md)."""


def default_checkpoint(task: str, folder: Path | str | None = None) -> Path:
    """A task's checkpoint in ``folder`` (``<folder>/act_<task>.pt``; default the shipped
    ``policies/act/checkpoints/``)."""
    return Path(folder or CHECKPOINT_DIR) / f"act_{task}.pt"


def load_task_checkpoints(
    checkpoints: Mapping[str, Path | str] | None = None,
    *,
    tasks: Sequence[str] | None = None,
    folder: Path | str | None = None,
) -> dict[str, ACTCheckpoint]:
    """The checkpoints of ``tasks`` (default: every task), checked against the task each is
    given for: ``checkpoints[task]`` where given, else ``<folder>/act_<task>.pt``."""
    for task in tasks or ():
        if task not in TASK_ARM:
            raise CheckpointError(f"unknown task {task!r}; the cell's tasks are {sorted(TASK_ARM)}")
    paths = {t: default_checkpoint(t, folder) for t in (tasks or TASK_ARM)}
    paths.update({t: Path(p) for t, p in (checkpoints or {}).items()})
    out = {}
    for task, path in paths.items():
        if task not in TASK_ARM:
            raise CheckpointError(f"unknown task {task!r}; the cell's tasks are {sorted(TASK_ARM)}")
        ck = load_checkpoint(path)
        if ck.task != task or ck.arm != TASK_ARM[task]:
            raise CheckpointError(
                f"{path} is the policy of task {ck.task!r} on the {ck.arm} arm, not of "
                f"{task!r} ({TASK_ARM[task]} arm)"
            )
        out[task] = ck
    return out


def make_learned_policies(
    cell: SimCell,
    encoder: FeatureEncoder,
    checkpoints: Mapping[str, ACTCheckpoint],
    *,
    replan_every: int = 10,
    n_samples: int = 4,
    ensemble: float | None = ENSEMBLE,
) -> dict[str, ChunkPolicy]:
    """The episode's policies, one per arm, reset at the arms' current state (call right after
    ``cell.connect()``); ``checkpoints`` from :func:`load_task_checkpoints`; ``ensemble``: the
    temporal-ensembling weight decay (:class:`~policies.act.policy.ACTPolicy`), None for off."""
    states = cell.arm_states()
    seeds = cell.policy_seeds
    grids = {ck.grid for ck in checkpoints.values()}
    cache = FeatureCache(encoder, grids.pop()) if len(grids) == 1 else None
    by_arm = {ck.arm: ck for ck in checkpoints.values()}
    policies: dict[str, ChunkPolicy] = {}
    for arm in ARMS:
        ck = by_arm.get(arm)
        if arm not in cell.tasks:
            pol: ChunkPolicy = HoldPolicy(arm, cell.cell.arms[arm].home_q)
        elif ck is None:
            raise CheckpointError(
                f"no learned policy for the {arm} arm's task {cell.tasks[arm].name!r}: give its "
                "checkpoint (policies.act.sim.load_task_checkpoints)"
            )
        else:
            pol = ACTPolicy(
                ck,
                cache or encoder,
                arm=arm,
                replan_every=replan_every,
                n_samples=n_samples,
                seed=seeds[arm],
                ensemble=ensemble,
            )
        pol.reset(states[arm])
        policies[arm] = pol
    return policies


__all__ = [
    "CHECKPOINT_DIR",
    "ENSEMBLE",
    "default_checkpoint",
    "load_task_checkpoints",
    "make_learned_policies",
]
