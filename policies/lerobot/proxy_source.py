"""The ``lerobot-proxy`` session source: a LeRobot client's run through the monitoring proxy
(:mod:`policies.lerobot.proxy`) as a patchmon session.

The source owns the proxy's gRPC server (started at the first :meth:`ProxySource.open`, kept
for the sessions after it). Each session starts with the client's first chunk and runs until
it is stopped; every chunk is one executor tick (:class:`~policies.lerobot.proxy.ProxyCell`),
the arms' policies are the views of one :class:`~patchmon.joint.JointPolicy` over the proxied
chunks, and the recovery-skill library holds only the human: a triggered arm holds, then asks
for one.

**Approval.** There is no simulated human behind a proxy: an operator's approval means "the
region is cleared (or a person is clearing it), resume when the monitor agrees". The
approved intervention is done at once (:class:`~patchmon.skills.OperatorClears`, as on a rig); the
arm keeps holding (its hold position in every chunk) until the monitor reports the region
clear for the router's release window, then resumes from its current state (the next chunk's
values pass unchanged). The monitor still decides: an approval while the evidence stays holds
the arm. A denial holds until the region is clear, without asking again.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.session import Session, SessionSource, SourceClosed, register_source
from patchmon.cell import DEFAULT_CELL, CellConfig, load_cell
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, JOINT_DIM, ArmState
from patchmon.errors import DriverError
from patchmon.joint import JointPolicy, layout_from_cell
from patchmon.skills import OperatorClears, SkillLibrary
from policies.lerobot.proxy import (
    Exchange,
    ProxyCell,
    ProxyCellConfig,
    ProxyPlanner,
    ProxyServer,
    ProxySettings,
)

FOREVER = 10**12
"""A proxy session runs until it is stopped."""
KIND = "lerobot-proxy"


@register_source(KIND)
@dataclass
class ProxySource(SessionSource):
    """Sessions of LeRobot clients passing through the proxy (see the module docstring).
    ``settings``: where it listens and forwards to; ``cell_file``: the client's robot (its
    cameras and arms, and the policy's layout from its ``[policy.both]`` table if it has one;
    the shipped simulated cell by default); ``clock``: what the proxy's deadlines are
    measured on."""

    settings: ProxySettings = field(default_factory=ProxySettings)
    cell_file: Path | None = None
    clock: Clock = SYSTEM_CLOCK
    waits_for_monitor = True
    """The proxy makes the client wait for the monitor's decision (bounded)."""

    def __post_init__(self) -> None:
        self._cell: CellConfig | None = None
        self.exchange: Exchange | None = None
        self.server: ProxyServer | None = None
        self.stop = threading.Event()
        self._sessions = 0

    def cell_config(self) -> CellConfig:
        if self._cell is None:
            path = Path(self.cell_file) if self.cell_file is not None else DEFAULT_CELL
            self._cell = load_cell(path)
        return self._cell

    def preflight(self) -> None:
        self.cell_config()
        if self.cell_file is not None and self.settings.layout is None:
            lay = layout_from_cell(self.cell_file)
            if lay is not None:
                self.settings = replace(self.settings, layout=lay)

    def start(self) -> ProxyServer:
        """Start the proxy's server (once)."""
        if self.server is None:
            self.preflight()
            self.exchange = Exchange(self.settings, clock=self.clock)
            self.server = ProxyServer(self.exchange).start()
        return self.server

    @property
    def address(self) -> str:
        return self.start().address

    def open(self) -> Session:
        server = self.start()
        exchange = server.exchange
        cell = ProxyCell(ProxyCellConfig(cell=self.cell_config()), exchange)
        cell.connect()
        try:
            first = cell.wait_first(self.stop)
        except DriverError as exc:
            cell.disconnect()
            if self.stop.is_set() or exchange.closed:
                raise SourceClosed(str(exc)) from None
            raise
        cfg = exchange.instructions
        policy_id = str(getattr(cfg, "policy_type", None) or "lerobot")
        hub = JointPolicy(ProxyPlanner(cell, policy_id), replan_every=1)
        hub.reset(
            {a: ArmState(np.asarray(first.states[a]), np.zeros(JOINT_DIM), 0.0) for a in ARMS}
        )
        cell.arm_paused = hub.views
        self._sessions += 1
        layout = exchange.layout
        return Session(
            cell=cell,
            policies=dict(hub.views),
            name=f"proxy-{self._sessions}",
            max_ticks=FOREVER,
            ends_when_done=False,
            library=SkillLibrary([OperatorClears()]),
            episode={
                "driver": KIND,
                "scenario": None,
                "upstream": self.settings.upstream,
                "listen": server.address,
                "policy_type": getattr(cfg, "policy_type", None),
                "pretrained_name_or_path": getattr(cfg, "pretrained_name_or_path", None),
                "layout": layout.describe() if layout is not None else None,
            },
            meta={"source": KIND, "upstream": self.settings.upstream},
            clock=self.clock,
        )

    def close(self) -> None:
        self.stop.set()
        if self.server is not None:
            self.server.stop()
            self.server = None


def proxy_source(
    *,
    listen: str,
    upstream: str,
    cell_file: Path | None = None,
    **settings: Any,
) -> ProxySource:
    """A :class:`ProxySource` from the command line's options."""
    return ProxySource(
        ProxySettings(listen=listen, upstream=upstream, **settings), cell_file=cell_file
    )


__all__ = [
    "FOREVER",
    "KIND",
    "ProxySource",
    "proxy_source",
]
