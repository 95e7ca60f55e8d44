"""A rig's remote policies from its cell TOML: one ``[policy.<arm>]`` table per arm.

::

    [policy.left]
    server = "127.0.0.1:8080"          # the LeRobot policy_server of this arm (host:port)
    policy_type = "act"
    pretrained_name_or_path = "/models/towel_act"
    replan_every = 10
    timeout_s = 0.5
    cameras = { top = "top", wrist = "wrist" }

Every key but ``server`` is a :class:`~policies.lerobot.client.RemotePolicyOptions` field. An arm
without a table has no policy: the executor holds it where it stands (monitored, never moved).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from patchmon.cell import read_cell_toml
from patchmon.contracts import ARMS, ArmState
from patchmon.errors import ConfigError
from policies.lerobot.client import RemotePolicy, RemotePolicyOptions

_OPTION_KEYS = tuple(f.name for f in dataclasses.fields(RemotePolicyOptions))
POLICY_KEYS = ("server", *_OPTION_KEYS)
"""The keys a ``[policy.<arm>]`` table may hold."""


@dataclasses.dataclass(frozen=True)
class RemotePolicySpec:
    """Where one arm's chunks come from: the server's ``host:port`` and the options."""

    arm: str
    server: str
    options: RemotePolicyOptions


def remote_policies_from_mapping(
    raw: Mapping[str, Any], *, where: str = "the cell TOML"
) -> dict[str, RemotePolicySpec]:
    """The ``policy`` table of a parsed cell TOML → one spec per arm that has a table."""
    tables = raw.get("policy", {})
    if not isinstance(tables, Mapping):
        raise ConfigError(f"{where}: [policy] must hold one table per arm ([policy.left] ...)")
    unknown_arms = sorted(set(tables) - set(ARMS))
    if unknown_arms:
        raise ConfigError(
            f"{where}: [policy.{unknown_arms[0]}] names no arm of the cell; "
            f"the arms are {', '.join(ARMS)}"
        )
    out: dict[str, RemotePolicySpec] = {}
    for arm, table in tables.items():
        here = f"{where}: [policy.{arm}]"
        if not isinstance(table, Mapping):
            raise ConfigError(f"{here} must be a table")
        bad = sorted(set(table) - set(POLICY_KEYS))
        if bad:
            hint = difflib.get_close_matches(bad[0], POLICY_KEYS, n=1)
            raise ConfigError(
                f"{here} has unknown key(s) {', '.join(bad)}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; valid keys: {', '.join(POLICY_KEYS)}"
            )
        server = table.get("server")
        if not isinstance(server, str) or ":" not in server:
            raise ConfigError(f"{here}: server must be 'host:port' of the policy server")
        opts = {k: v for k, v in table.items() if k != "server"}
        if "state_names" in opts:
            opts["state_names"] = tuple(opts["state_names"])
        try:
            options = RemotePolicyOptions(**opts)
        except TypeError as exc:
            raise ConfigError(f"{here}: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{here}: {exc}") from None
        out[arm] = RemotePolicySpec(arm, server, options)
    return out


def remote_policies_from_cell_toml(path: Path | str) -> dict[str, RemotePolicySpec]:
    """:func:`remote_policies_from_mapping` of the cell TOML at ``path``."""
    path = Path(path)
    raw = read_cell_toml(path, error=ConfigError)
    return remote_policies_from_mapping(raw, where=str(path))


@dataclasses.dataclass
class RigPolicies:
    """A rig's policies from its cell TOML (the piper session source's ``policies``): called
    with the arms' start states, one :class:`~policies.lerobot.RemotePolicy` per arm with a
    ``[policy.<arm>]`` table, reset. The tables are checked when this is made."""

    cell_file: Path

    def __post_init__(self) -> None:
        self.cell_file = Path(self.cell_file)
        self.specs = remote_policies_from_cell_toml(self.cell_file)

    def __call__(self, states: Mapping[str, ArmState]) -> dict[str, RemotePolicy]:
        out: dict[str, RemotePolicy] = {}
        try:
            for arm, spec in self.specs.items():
                pol = RemotePolicy(arm, spec.server, spec.options)
                out[arm] = pol
                pol.reset(states[arm])
        except BaseException:
            for pol in out.values():
                pol.close()
            raise
        return out


__all__ = [
    "POLICY_KEYS",
    "RemotePolicySpec",
    "RigPolicies",
    "remote_policies_from_cell_toml",
    "remote_policies_from_mapping",
]
