"""The real rig's session source: two Pipers over CAN and their cameras, from a cell file.

One session runs until an operator stops it; nothing is simulated (no ground truth, no scripted
skills: the router's only recovery is an approved human, :class:`~patchmon.skills.OperatorClears`
— approving is the operator's word that the region is (being) cleared; the arm holds until the
monitor reports it clear, then resumes). Each arm's policy comes from
``policies`` (the backend passes the cell file's remote policies,
``policies.lerobot.RigPolicies``); an arm without one is held where it stands.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from drivers.piper.config_piper import PiperConfig
from drivers.piper.piper import PiperCell
from drivers.session import Session, SessionSource, close_policies, register_source
from patchmon.cell import DEFAULT_CELL, CellConfig, load_cell
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, ArmState
from patchmon.errors import ConfigError
from patchmon.policy import ChunkPolicy, HoldPolicy
from patchmon.skills import OperatorClears, SkillLibrary

log = logging.getLogger(__name__)

RigPolicyFactory = Callable[[Mapping[str, ArmState]], dict[str, ChunkPolicy]]
"""Builds the rig's policies from the arms' start states: one per arm that has one, reset."""

FOREVER = 10**12
"""A rig session's tick limit: until the operator stops it."""


def _server(policy: Any) -> str | None:
    """The policy server an arm's policy talks to (one arm's, or a joint policy's view's)."""
    planner = getattr(getattr(policy, "hub", None), "planner", None)
    return getattr(policy, "address", None) or getattr(planner, "address", None)


@register_source("piper")
@dataclass
class PiperSource(SessionSource):
    """Sessions of the rig described by ``cell_file`` (default: the shipped cell file)."""

    cell_file: Path | None = None
    policies: RigPolicyFactory | None = None
    clock: Clock = SYSTEM_CLOCK
    """The rig's clock: its arms' watchdogs, its cameras and the session's pacing."""

    waits_for_monitor: ClassVar[bool] = False
    arms_reconnect: ClassVar[bool] = True

    def __post_init__(self) -> None:
        self.cell_file = Path(self.cell_file or DEFAULT_CELL)
        if not self.cell_file.is_file():
            raise ConfigError(f"the rig's cell file {self.cell_file} does not exist")

    def cell_config(self) -> CellConfig:
        return load_cell(self.cell_file)

    def preflight(self) -> None:
        """The cell file parses and every arm's CAN interface exists and is up."""
        load_cell(self.cell_file)
        PiperCell(PiperConfig.from_cell_toml(self.cell_file)).preflight()

    def open(self) -> Session:
        path = Path(self.cell_file)
        cell = PiperCell(PiperConfig.from_cell_toml(path), clock=self.clock)
        cell.connect()
        policies: dict[str, Any] = {}
        try:
            obs = cell.read()
            for arm in ARMS:
                st = obs.arms[arm]
                if not st.finite():
                    raise ConfigError(
                        f"the {arm} arm reports a non-finite joint state at start "
                        f"({st.q.tolist()}); check its feedback before serving"
                    )
            policies = dict(self.policies(obs.arms)) if self.policies is not None else {}
            for arm in ARMS:
                if arm not in policies:
                    log.warning(
                        "%s arm: no [policy.%s] or [policy.both] in %s; held still", arm, arm, path
                    )
                    hold = HoldPolicy(arm, obs.arms[arm].q, policy_id="hold")
                    hold.reset(obs.arms[arm])
                    policies[arm] = hold
        except BaseException:
            close_policies(policies)
            cell.disconnect()
            raise
        return Session(
            cell=cell,
            policies=policies,
            name=f"rig-{cell.cell.name}",
            max_ticks=FOREVER,
            ends_when_done=False,
            library=SkillLibrary([OperatorClears()]),
            episode={
                "rig": str(path),
                "scenario": None,
                "channels": dict(cell.channels),
                "policies": {a: _server(p) for a, p in policies.items()},
            },
            meta={"source": "piper", "cell_file": str(path)},
            clock=cell.clock,
        )


__all__ = ["FOREVER", "PiperSource", "RigPolicyFactory"]
