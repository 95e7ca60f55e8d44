"""A rig's remote policies from its cell TOML: one ``[policy.<arm>]`` table per arm, or one
``[policy.both]`` table for one policy that drives both arms (a LeRobot ``bi_*`` policy).

::

    [policy.left]
    server = "127.0.0.1:8080"          # the LeRobot policy_server of this arm (host:port)
    policy_type = "act"
    pretrained_name_or_path = "/models/towel_act"
    replan_every = 10
    timeout_s = 0.5
    cameras = { top = "top", wrist = "wrist" }

    [policy.both]                      # instead of [policy.left] / [policy.right]
    server = "gpu-box.lab:8080"
    pretrained_name_or_path = "/models/bi_piper_act"
    state_names = ["left_joint_1.pos", ..., "right_gripper.pos"]   # default: LeRobot's bi_* names
    joint_unit = "rad"                 # or "deg"; gripper_unit = "m" or "mm"
    cameras = { top = "top", wrist_left = "wrist_left", wrist_right = "wrist_right" }

Every key but ``server`` is a :class:`~policies.lerobot.client.RemotePolicyOptions` field; each
table's layout (names, arms, units, cameras) is checked when the file is read. An arm without a
policy is held where it stands by the executor (monitored, never moved).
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
from patchmon.joint import JointLayout
from patchmon.policy import ChunkPolicy, HoldPolicy
from policies.lerobot.client import RemotePolicy, RemotePolicyOptions, remote_joint_policy

_OPTION_KEYS = tuple(f.name for f in dataclasses.fields(RemotePolicyOptions))
POLICY_KEYS = ("server", *_OPTION_KEYS)
"""The keys a ``[policy.<arm>]`` or ``[policy.both]`` table may hold."""
BOTH = "both"
"""The table of one policy driving both arms."""


@dataclasses.dataclass(frozen=True)
class RemotePolicySpec:
    """Where a policy's chunks come from: the server's ``host:port``, the options and the
    layout. ``arm``: the arm of a ``[policy.<arm>]`` table, or ``both`` (``layout.arms`` says
    which arms it drives)."""

    arm: str
    server: str
    options: RemotePolicyOptions
    layout: JointLayout


def remote_policies_from_mapping(
    raw: Mapping[str, Any], *, where: str = "the cell TOML"
) -> dict[str, RemotePolicySpec]:
    """The ``policy`` table of a parsed cell TOML → one spec per arm that has a table."""
    tables = raw.get("policy", {})
    if not isinstance(tables, Mapping):
        raise ConfigError(f"{where}: [policy] must hold one table per arm ([policy.left] ...)")
    unknown_arms = sorted(set(tables) - {*ARMS, BOTH})
    if unknown_arms:
        raise ConfigError(
            f"{where}: [policy.{unknown_arms[0]}] names no arm of the cell; "
            f"the arms are {', '.join(ARMS)} ([policy.{BOTH}] for one policy driving both)"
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
        try:
            options = RemotePolicyOptions(**opts)
            layout = options.layout(None if arm == BOTH else arm)
        except TypeError as exc:
            raise ConfigError(f"{here}: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{here}: {exc}") from None
        out[arm] = RemotePolicySpec(arm, server, options, layout)
    if BOTH in out:
        twice = [a for a in out[BOTH].layout.arms if a in out]
        if twice:
            raise ConfigError(
                f"{where}: the {twice[0]} arm has both a [policy.{twice[0]}] table and "
                f"[policy.{BOTH}]; give each arm one policy"
            )
    return out


def remote_policies_from_cell_toml(path: Path | str) -> dict[str, RemotePolicySpec]:
    """:func:`remote_policies_from_mapping` of the cell TOML at ``path``."""
    path = Path(path)
    raw = read_cell_toml(path, error=ConfigError)
    return remote_policies_from_mapping(raw, where=str(path))


@dataclasses.dataclass
class RigPolicies:
    """A rig's policies from its cell TOML (the piper session source's ``policies``): called
    with the arms' start states, one chunk policy per arm that has one, reset — a
    :class:`~policies.lerobot.RemotePolicy` per ``[policy.<arm>]`` table, and the per-arm
    views of one joint policy (:func:`~policies.lerobot.client.remote_joint_policy`) for
    ``[policy.both]``. The tables are checked when this is made."""

    cell_file: Path

    def __post_init__(self) -> None:
        self.cell_file = Path(self.cell_file)
        self.specs = remote_policies_from_cell_toml(self.cell_file)

    def __call__(self, states: Mapping[str, ArmState]) -> dict[str, ChunkPolicy]:
        return build_policies(self.specs, states)


def build_policies(
    specs: Mapping[str, RemotePolicySpec], states: Mapping[str, ArmState]
) -> dict[str, ChunkPolicy]:
    """The chunk policies of ``specs`` (one per driven arm), reset at ``states``; on any
    failure (a feature mismatch is a ConfigError) the ones made so far are closed."""
    out: dict[str, ChunkPolicy] = {}
    hubs = []
    try:
        for arm, spec in specs.items():
            if arm == BOTH:
                hub = remote_joint_policy(spec.server, spec.options, spec.layout)
                hubs.append(hub)
                hub.reset({a: states[a] for a in hub.views})
                out.update(hub.views)
            else:
                pol = RemotePolicy(arm, spec.server, spec.options)
                out[arm] = pol
                pol.reset(states[arm])
    except BaseException:
        for hub in hubs:
            hub.close()
        for pol in out.values():
            pol.close()
        raise
    return out


@dataclasses.dataclass(frozen=True)
class RemoteCellPolicies:
    """A simulated episode's policies served remotely: a
    :class:`~drivers.sim.episode.PolicyFactory` whose policies come from the cell-file-like
    ``table`` (``{"both": {...}}`` or ``{"left": {...}, "right": {...}}``, the keys of
    ``[policy.*]``), reset at the cell's start states; an arm without a policy holds at home.
    ``kind``: what the server runs (``learned`` for ``patchmon policy serve``'s ACT-style
    policies), so the episode's config and recording say who acted."""

    table: Mapping[str, Any]
    kind: str = "learned"

    def specs(self) -> dict[str, RemotePolicySpec]:
        return remote_policies_from_mapping({"policy": dict(self.table)}, where="the policies")

    def __call__(self, cell, *, replan_every: int = 10, n_samples: int = 4) -> dict:
        states = cell.arm_states()
        out = build_policies(self.specs(), states)
        for arm in ARMS:
            if arm not in out:
                out[arm] = HoldPolicy(arm, cell.cell.arms[arm].home_q)
                out[arm].reset(states[arm])
        return out

    def describe(self) -> dict:
        return {
            "remote": {
                arm: {"server": s.server, "policy_type": s.options.policy_type,
                      "pretrained_name_or_path": s.options.pretrained_name_or_path,
                      "arms": list(s.layout.arms)}
                for arm, s in self.specs().items()
            }
        }  # fmt: skip


__all__ = [
    "BOTH",
    "POLICY_KEYS",
    "RemoteCellPolicies",
    "RemotePolicySpec",
    "RigPolicies",
    "build_policies",
    "remote_policies_from_cell_toml",
    "remote_policies_from_mapping",
]
