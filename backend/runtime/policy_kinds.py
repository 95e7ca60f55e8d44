"""Who acts in a simulated episode: ``--policy scripted|learned`` for every command that runs
the cell (``sim record``, ``sim dataset``, ``sim session``, ``bench closed-loop``, ``serve``).

The scripted experts are built by the simulator layer itself
(:func:`drivers.sim.episode.make_policies`). The learned ACT-style policies need the frozen image
encoder (``monitor.encoders``) and their checkpoints (``policies.act``), which the simulator layer
may not import, so this module — above both — builds them: :class:`LearnedPolicies` is the
:class:`~drivers.sim.episode.PolicyFactory` of the ``learned`` kind. It is a small picklable
description (checkpoint folder, ensembling, threads); the encoder and checkpoints are loaded
once per process on first use, so dataset workers build their own.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.sim.episode import POLICY_KINDS, PolicyFactory
from patchmon.errors import ConfigError
from patchmon.policy import ChunkPolicy

_LOADED: dict[tuple, tuple[Any, dict]] = {}
"""Per process: (folder, tasks) → (encoder, checkpoints)."""
_ENCODERS: dict[str, Any] = {}
"""Per process: encoder kind → the frozen encoder (one per process, whichever tasks load)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class LearnedPolicies:
    """The ``learned`` kind's factory: each arm with a task runs its task's ACT-style policy
    (``<folder>/act_<task>.pt``, default the shipped checkpoints), the other arm holds."""

    folder: str | None = None
    """Checkpoint folder (``act_<task>.pt`` per task); None: ``policies/act/checkpoints``."""
    ensemble: float | None = None
    """Temporal-ensembling weight decay; None: the cell's default (ACT's 0.01)."""
    no_ensemble: bool = False
    threads: int = 1
    """Torch threads of the process that runs the policies (set when they are built)."""
    kind: str = "learned"

    def __post_init__(self) -> None:
        if self.no_ensemble and self.ensemble is not None:
            raise ConfigError("give --ensemble M or --no-ensemble, not both")

    @property
    def ensemble_m(self) -> float | None:
        from policies.act.sim import ENSEMBLE

        if self.no_ensemble:
            return None
        return ENSEMBLE if self.ensemble is None else float(self.ensemble)

    def checkpoints(self, tasks: tuple[str, ...] | None = None) -> tuple[Any, dict]:
        """The encoder and the checkpoints of ``tasks`` (default every task), loaded and checked
        once per process (a missing or damaged file raises ``CheckpointError`` now)."""
        from monitor.encoders import make_encoder
        from policies.act.sim import load_task_checkpoints

        key = (self.folder, tasks)
        if key not in _LOADED:
            cks = load_task_checkpoints(tasks=tasks, folder=self.folder)
            kind = cks[next(iter(cks))].encoder.get("kind", "effnet")
            if kind not in _ENCODERS:
                _ENCODERS[kind] = make_encoder(kind)
            _LOADED[key] = (_ENCODERS[kind], cks)
        return _LOADED[key]

    def __call__(
        self, cell, *, replan_every: int = 10, n_samples: int = 4
    ) -> dict[str, ChunkPolicy]:
        import torch

        from drivers.sim.tasks import TASK_ARM
        from policies.act.sim import make_learned_policies

        torch.set_num_threads(self.threads)
        arm_task = {arm: task for task, arm in TASK_ARM.items()}
        tasks = tuple(sorted(arm_task[a] for a in cell.tasks))
        encoder, cks = self.checkpoints(tasks)
        return make_learned_policies(
            cell,
            encoder,
            cks,
            replan_every=replan_every,
            n_samples=n_samples,
            ensemble=self.ensemble_m,
        )

    def describe(self) -> dict:
        """What a recording keeps of who acted: per task the checkpoint, its sha256, policy id
        and training steps; the ensembling weight; that samples use MC dropout."""
        from policies.act.sim import default_checkpoint

        _, cks = self.checkpoints()
        out = {}
        for task, ck in sorted(cks.items()):
            path = default_checkpoint(task, self.folder)
            out[task] = {
                "checkpoint": path.name,
                "sha256": _sha256(path),
                "policy_id": ck.policy_id,
                "steps": ck.meta.get("step"),
            }
        return {"checkpoints": out, "ensemble": self.ensemble_m, "samples": "mc_dropout"}


def policy_factory(
    kind: str,
    *,
    checkpoints: Path | None = None,
    ensemble: float | None = None,
    no_ensemble: bool = False,
    threads: int = 1,
) -> PolicyFactory | None:
    """The factory of ``kind`` (None for ``scripted``: the simulator builds its experts); the
    learned checkpoints are loaded and checked now, so a bad one fails before any episode."""
    if kind not in POLICY_KINDS:
        raise ConfigError(f"--policy must be one of {', '.join(POLICY_KINDS)}, got {kind!r}")
    if kind == "scripted":
        if checkpoints is not None or ensemble is not None or no_ensemble:
            raise ConfigError(
                "--checkpoints / --ensemble / --no-ensemble are for --policy learned (the "
                "scripted experts have none)"
            )
        return None
    fac = LearnedPolicies(
        folder=None if checkpoints is None else str(checkpoints),
        ensemble=ensemble,
        no_ensemble=no_ensemble,
        threads=threads,
    )
    fac.checkpoints()
    return fac


__all__ = ["LearnedPolicies", "policy_factory"]
