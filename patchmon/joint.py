"""One policy for several arms: the layout of its vector, and one chunk policy per arm from it.

A LeRobot policy of a bimanual robot (``bi_*``) reads one state vector and writes one action
vector for both arms: 14 values named ``left_joint_1.pos`` … ``right_gripper.pos`` in the
robot's order and units. patchmon's monitor and router need one chunk per arm (the corridor is
drawn per arm; an arm is held alone). This module holds both sides:

- :class:`JointLayout` — which of the policy's values belong to which arm and in which order
  (our order: joints 1–6, then the gripper), the policy's units (joints ``rad`` | ``deg``, the
  gripper opening ``m`` | ``mm``), and which of the policy's camera keys is which of the cell's
  cameras. It converts both ways (our units ↔ the policy's) and reads and writes LeRobot's raw
  observation form (``{name: float}``). A one-arm policy is the layout with one part.
- :class:`JointPolicy` — a hub that plays the chunks of one :class:`JointPlanner` and hands out
  one :class:`~patchmon.policy.ChunkPolicy` per arm (:attr:`JointPolicy.views`), so the
  executor steps, holds and resumes each arm as it does any policy.

**Holding one arm of a joint chunk** (what an arm view does when the executor pauses it):

- the held arm stays where the executor holds it; its view reports its preserved context
  (paused) and its rows of every new chunk are not executed;
- the other arm keeps playing its rows of the joint chunk, and the planner keeps re-planning on
  schedule — every plan sees both arms' *current* states, the held one where it is held;
- on resume the arm's next step re-plans at once from both arms' states (the running arm takes
  the new plan too), so the resumed arm never plays rows planned before it was held;
- with every arm held the planner is not asked for anything.

A plan that fails raises :class:`~patchmon.policy.PolicyError` from every view stepped in that
tick (the planner is asked once), so the executor holds every running arm of the policy.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from patchmon.contracts import ARMS, JOINT_DIM, ArmState, ImageArray, PolicyContext
from patchmon.errors import ConfigError
from patchmon.policy import ObservesCell, PolicyError, current_context

JOINT_UNITS = ("rad", "deg")
GRIPPER_UNITS = ("m", "mm")
MOTORS = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper")
"""Our 7 values in order: 6 joints (rad) and the gripper opening (m)."""
DEFAULT_STATE_NAMES = tuple(f"{m}.pos" for m in MOTORS)
"""A one-arm robot's state names (LeRobot's ``<motor>.pos`` style)."""
_SCALE = {"rad": 1.0, "deg": 180.0 / math.pi, "m": 1.0, "mm": 1000.0}
LAYOUT_KEYS = ("state_names", "arms", "joint_unit", "gripper_unit", "cameras")
"""The layout keys of a cell file's policy table (:meth:`JointLayout.from_mapping`)."""


def bimanual_names(arms: Sequence[str] = ARMS) -> tuple[str, ...]:
    """A LeRobot ``bi_*`` robot's state names: ``<arm>_<motor>.pos`` per arm, arm by arm."""
    return tuple(f"{arm}_{m}.pos" for arm in arms for m in MOTORS)


@dataclass(frozen=True)
class ArmPart:
    """The positions of one arm's 7 values in the policy's vector (our order: joint_1 …
    joint_6, gripper)."""

    arm: str
    indices: tuple[int, ...]


@dataclass(frozen=True)
class JointLayout:
    """What one policy's state/action vector holds (see the module docstring).

    ``names``: the policy's value names in its order (state and action alike; ``D`` =
    ``len(names)``). ``parts``: each arm the policy drives → its indices. ``cameras``: the
    cell's camera name (``top``, ``wrist_left`` …) → the policy's camera key (LeRobot's
    ``observation.images.<key>``); cameras not named are not sent."""

    names: tuple[str, ...]
    parts: dict[str, ArmPart]
    joint_unit: str = "rad"
    gripper_unit: str = "m"
    cameras: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = _check_names(self.names)
        object.__setattr__(self, "names", names)
        if self.joint_unit not in JOINT_UNITS:
            raise ConfigError(f"joint_unit must be one of {JOINT_UNITS}, got {self.joint_unit!r}")
        if self.gripper_unit not in GRIPPER_UNITS:
            raise ConfigError(
                f"gripper_unit must be one of {GRIPPER_UNITS}, got {self.gripper_unit!r}"
            )
        if not self.parts:
            raise ConfigError("the policy drives no arm: give at least one arm's values")
        used: dict[int, str] = {}
        for arm, part in self.parts.items():
            if arm not in ARMS:
                raise ConfigError(f"{arm!r} is no arm of the cell; the arms are {', '.join(ARMS)}")
            if len(part.indices) != JOINT_DIM:
                raise ConfigError(
                    f"the {arm} arm needs {JOINT_DIM} values (6 joints + gripper), "
                    f"got {len(part.indices)}"
                )
            for i in part.indices:
                if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(names):
                    raise ConfigError(
                        f"the {arm} arm's index {i!r} is outside the policy's {len(names)} values"
                    )
                if i in used:
                    raise ConfigError(
                        f"value {i} ({names[i]}) is given to both the {used[i]} and the {arm} arm"
                    )
                used[i] = arm
        for ours, key in self.cameras.items():
            if not isinstance(key, str) or not key:
                raise ConfigError(f"camera {ours!r} maps to {key!r}, not a camera key")
        keys = list(self.cameras.values())
        if len(set(keys)) != len(keys):
            raise ConfigError(f"two cameras map to the same policy camera key: {keys}")

    # ------------------------------------------------------------------ makers
    @classmethod
    def single(
        cls,
        arm: str,
        names: Sequence[str] = DEFAULT_STATE_NAMES,
        *,
        cameras: Mapping[str, str] | None = None,
        joint_unit: str = "rad",
        gripper_unit: str = "m",
    ) -> JointLayout:
        """A one-arm policy: 7 values in our order, cameras ``top`` and the arm's wrist."""
        if len(names) != JOINT_DIM:
            raise ConfigError(
                f"a one-arm policy has {JOINT_DIM} state values (6 joints + gripper), "
                f"got {len(names)}: {list(names)}"
            )
        cams = dict(cameras) if cameras is not None else {"top": "top", f"wrist_{arm}": "wrist"}
        return cls(
            tuple(names), {arm: ArmPart(arm, tuple(range(JOINT_DIM)))}, joint_unit,
            gripper_unit, cams,
        )  # fmt: skip

    @classmethod
    def bimanual(
        cls,
        names: Sequence[str] | None = None,
        *,
        arms: Sequence[str] = ARMS,
        cameras: Mapping[str, str] | None = None,
        joint_unit: str = "rad",
        gripper_unit: str = "m",
    ) -> JointLayout:
        """A ``bi_*`` policy: each arm's values found by name (``<arm>_<motor>.pos``, any
        order in ``names``; default :func:`bimanual_names`). Cameras default to the cell's own
        names (``top``, ``wrist_left``, ``wrist_right``)."""
        names = _check_names(names) if names is not None else bimanual_names(arms)
        parts = {arm: ArmPart(arm, find_arm(names, arm)) for arm in arms}
        cams = (
            dict(cameras)
            if cameras is not None
            else {"top": "top", **{f"wrist_{a}": f"wrist_{a}" for a in arms}}
        )
        return cls(names, parts, joint_unit, gripper_unit, cams)

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], *, where: str = "the policy") -> JointLayout:
        """A layout from a cell-file policy table (docs/hardware.md)::

        state_names = [...]            # the policy's names in order (default: bi_* names)
        arms = { left = [0, 1, 2, 3, 4, 5, 6], right = [7, ...] }   # default: by prefix
        joint_unit = "rad"             # or "deg"
        gripper_unit = "m"             # or "mm"
        cameras = { top = "top", wrist_left = "wrist_left", wrist_right = "wrist_right" }
        """
        try:
            names = table.get("state_names")
            names = tuple(names) if names is not None else None
            units = {
                "joint_unit": table.get("joint_unit", "rad"),
                "gripper_unit": table.get("gripper_unit", "m"),
            }
            cams = table.get("cameras")
            arms = table.get("arms")
            if arms is None:
                driven = tuple(
                    a for a in ARMS if names is None or any(n.startswith(f"{a}_") for n in names)
                )
                return cls.bimanual(names, arms=driven or ARMS, cameras=cams, **units)
            if not isinstance(arms, Mapping):
                raise ConfigError("arms must map each arm to its 7 indices or names")
            if names is None:
                raise ConfigError("give state_names with arms (the indices point into them)")
            parts = {}
            for arm, idx in arms.items():
                idx = list(idx)
                if all(isinstance(i, str) for i in idx):
                    missing = [i for i in idx if i not in names]
                    if missing:
                        raise ConfigError(f"arms.{arm} names {missing}, not in state_names")
                    idx = [names.index(i) for i in idx]
                parts[arm] = ArmPart(arm, tuple(idx))
            if cams is None:
                cams = {"top": "top", **{f"wrist_{a}": f"wrist_{a}" for a in parts}}
            return cls(names, parts, cameras=dict(cams), **units)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None

    # ------------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def arms(self) -> tuple[str, ...]:
        return tuple(self.parts)

    def _scale(self) -> npt.NDArray[np.float64]:
        return np.array([_SCALE[self.joint_unit]] * 6 + [_SCALE[self.gripper_unit]])

    # ------------------------------------------------------------------ conversion
    def to_policy(self, qs: Mapping[str, npt.ArrayLike]) -> npt.NDArray[np.float64]:
        """Our per-arm 7-vectors (rad, m; ``(..., 7)`` each) → the policy's vectors
        ``(..., D)`` in its units. Every arm of the layout must be given; values no arm owns
        are 0."""
        missing = [a for a in self.parts if a not in qs]
        if missing:
            raise ConfigError(f"no values for the {', '.join(missing)} arm(s) of the policy")
        scale = self._scale()
        first = np.asarray(qs[self.arms[0]], dtype=np.float64)
        out = np.zeros((*first.shape[:-1], self.dim))
        for arm, part in self.parts.items():
            q = np.asarray(qs[arm], dtype=np.float64)
            if q.shape[-1] != JOINT_DIM:
                raise ConfigError(f"the {arm} arm's values have {q.shape[-1]} entries, not 7")
            out[..., list(part.indices)] = q * scale
        return out

    def from_policy(self, v: npt.ArrayLike) -> dict[str, npt.NDArray[np.float64]]:
        """The policy's vectors ``(..., D)`` (its units) → each arm's ``(..., 7)`` in ours."""
        v = np.asarray(v, dtype=np.float64)
        if v.shape[-1] != self.dim:
            raise ConfigError(
                f"the policy's vector has {v.shape[-1]} values; its layout has {self.dim} "
                f"({', '.join(self.names[:3])}…)"
            )
        scale = self._scale()
        return {arm: v[..., list(p.indices)] / scale for arm, p in self.parts.items()}

    def raw_state(self, qs: Mapping[str, npt.ArrayLike]) -> dict[str, float]:
        """LeRobot's raw observation form of the arms' states: ``{name: value}``."""
        v = self.to_policy(qs)
        return {n: float(x) for n, x in zip(self.names, v, strict=True)}

    def state_from_raw(self, raw: Mapping[str, Any]) -> dict[str, npt.NDArray[np.float64]]:
        """The arms' 7-vectors (our units) from a raw observation; missing or non-numeric
        names are a :class:`ConfigError` naming them."""
        missing = [n for n in self.names if n not in raw]
        if missing:
            raise ConfigError(
                f"the observation lacks {len(missing)} of the policy's {self.dim} state values: "
                f"{', '.join(missing[:8])}{' …' if len(missing) > 8 else ''}"
            )
        try:
            v = np.array([float(raw[n]) for n in self.names])
        except (TypeError, ValueError):
            bad = [n for n in self.names if not isinstance(raw[n], int | float | np.number)]
            raise ConfigError(f"state value(s) {', '.join(bad[:4])} are not numbers") from None
        return self.from_policy(v)

    def describe(self) -> dict[str, Any]:
        """JSON-friendly (recordings, dataset exports)."""
        return {
            "names": list(self.names),
            "arms": {a: list(p.indices) for a, p in self.parts.items()},
            "joint_unit": self.joint_unit,
            "gripper_unit": self.gripper_unit,
            "cameras": dict(self.cameras),
        }


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    if not names or len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(
            "the policy's state names must be non-empty and unique"
            + (f"; repeated: {', '.join(dup)}" if dup else "")
        )
    return names


def find_arm(names: Sequence[str], arm: str) -> tuple[int, ...]:
    """The indices of ``arm``'s 7 values among ``names`` by LeRobot's naming
    (``<arm>_<motor>.pos``, a few spellings of the gripper and joints accepted)."""
    found = []
    for m in MOTORS:
        num = m.split("_")[-1]
        pats = (
            [rf"{arm}_gripper(\.pos)?$", rf"{arm}_joint_?7(\.pos)?$"]
            if m == "gripper"
            else [rf"{arm}_joint_?{num}(\.pos)?$"]
        )
        hits = [i for i, n in enumerate(names) if any(re.fullmatch(p, n) for p in pats)]
        if len(hits) != 1:
            raise ConfigError(
                f"cannot find the {arm} arm's {m} among the policy's names "
                f"({'none' if not hits else 'several'} match {arm}_{m}.pos); name the indices "
                f"with arms = {{ {arm} = [...] }}"
            )
        found.append(hits[0])
    return tuple(found)


def layout_from_cell(
    cell: Path | str | Mapping[str, Any],
    *,
    names: Sequence[str] | None = None,
    where: str | None = None,
) -> JointLayout | None:
    """The layout of the policy that drives both arms, from the cell file's ``[policy.both]``
    table — the table a remote-policy client reads (docs/hardware.md) — or None when the file
    has none.

    ``cell``: the cell TOML's path, or its parsed tables. Only the table's :data:`LAYOUT_KEYS`
    are read (its server and client options are the client's business). ``state_names``
    default to ``names`` (a dataset's or a client's own), else LeRobot's ``bi_*`` names.
    ``where`` names the file in errors (default: its path)."""
    if isinstance(cell, Mapping):
        raw, src = cell, where or "the cell file"
    else:
        path = Path(cell)
        src = where or str(path)
        try:
            raw = tomllib.loads(path.read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read the cell file {path}: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    tables = raw.get("policy")
    if tables is None:
        return None
    if not isinstance(tables, Mapping):
        raise ConfigError(f"{src}: [policy] must hold one table per policy ([policy.both] ...)")
    unknown = sorted(set(tables) - {*ARMS, "both"})
    if unknown:
        raise ConfigError(
            f"{src}: [policy.{unknown[0]}] names no arm of the cell; the arms are "
            f"{', '.join(ARMS)} ([policy.both] for one policy driving both)"
        )
    table = tables.get("both")
    if table is None:
        return None
    if not isinstance(table, Mapping):
        raise ConfigError(f"{src}: [policy.both] must be a table")
    here = f"{src}: [policy.both]"
    lay = {k: table[k] for k in LAYOUT_KEYS if k in table}
    given = lay.get("state_names")
    if given is not None and (
        isinstance(given, str)
        or not isinstance(given, Sequence)
        or not all(isinstance(n, str) for n in given)
    ):
        raise ConfigError(f"{here}: state_names must be a list of names, got {given!r}")
    if given is None and names is not None:
        lay["state_names"] = list(names)
    return JointLayout.from_mapping(lay, where=here)


# ----------------------------------------------------------------------------- the hub


@runtime_checkable
class JointPlanner(Protocol):
    """What plans one policy's chunks for the arms it drives (a remote policy server, a
    learned policy): given every arm's current state and the cell's images, the rows from now
    on, per arm, in our units (``{arm: (n, 7)}``). Raises PolicyError when it cannot."""

    policy_id: str
    arms: tuple[str, ...]

    def plan(
        self,
        states: Mapping[str, ArmState],
        images: Mapping[str, ImageArray | None],
        timestep: int,
    ) -> dict[str, npt.NDArray[np.float64]]: ...

    def reset(self) -> None: ...


class JointPolicy:
    """Plays one :class:`JointPlanner` 's chunks; :attr:`views` are its arms' chunk policies
    (see the module docstring for what holding one of them means).

    The hub advances once per tick: at the first running view stepped after a new observation
    (:meth:`observe_cell`), or — outside an executor, without observations — when a view steps
    again after it played the newest row. A resumed view's first step re-plans."""

    def __init__(self, planner: JointPlanner, *, replan_every: int = 10) -> None:
        if isinstance(replan_every, bool) or not isinstance(replan_every, int) or replan_every < 1:
            raise ConfigError(f"replan_every must be a whole number ≥ 1, got {replan_every!r}")
        self.planner = planner
        self.policy_id = planner.policy_id
        self.replan_every = replan_every
        self.views: dict[str, ArmView] = {arm: ArmView(self, arm) for arm in planner.arms}
        self._states: dict[str, ArmState] = {}
        self._images: dict[str, ImageArray | None] = {}
        self._obs_key: object = None
        self._obs_tick = 0
        """Observations handed in so far (:meth:`observe_cell`)."""
        self._advanced_at = 0
        """``_obs_tick`` when the hub last advanced."""
        self._failed: tuple[int, PolicyError] | None = None
        """(``_obs_tick``, error) of the last failed plan."""
        self._rows: dict[str, npt.NDArray[np.float64]] | None = None
        self._row = 0
        self._since = replan_every
        self.tick = 0
        """Ticks played since the reset (the timestep of the next plan)."""
        self.replans = 0

    # ------------------------------------------------------------------ inputs
    def observe_cell(self, obs: Any) -> None:
        """The tick's observation (``arms``, ``top``, ``wrist``): every arm's state and image,
        before any view steps. Each view forwards it; the hub takes it once."""
        key = (id(obs), getattr(obs, "seq", None))
        if key == self._obs_key:
            return
        self._obs_key = key
        self._obs_tick += 1
        arms = getattr(obs, "arms", None) or {}
        for arm in self.views:
            if arms.get(arm) is not None:
                self._states[arm] = arms[arm]
        self._images = {"top": getattr(obs, "top", None)}
        for arm, img in (getattr(obs, "wrist", None) or {}).items():
            self._images[f"wrist_{arm}"] = img

    def observe_images(self, images: Mapping[str, ImageArray | None]) -> None:
        """Images by the cell's camera names (``top``, ``wrist_left`` …), outside an executor."""
        self._images.update(images)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, states: Mapping[str, ArmState]) -> None:
        self.planner.reset()
        self._states = dict(states)
        self._rows = None
        self._row = 0
        self._since = self.replan_every
        self.tick = 0
        self._failed = None
        self._advanced_at = self._obs_tick
        for v in self.views.values():
            v._reset(states.get(v.arm))

    def close(self) -> None:
        close = getattr(self.planner, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------------------ stepping
    def _step(self, view: ArmView, state: ArmState) -> PolicyContext:
        self._states[view.arm] = state
        failed = self._failed
        if failed is not None and self._obs_tick > 0 and failed[0] == self._obs_tick:
            raise failed[1]  # this tick's plan failed already (for the other arm)
        new_tick = self._obs_tick > self._advanced_at or (
            self._obs_tick == 0 and view._seen == self.tick
        )
        if new_tick or view.replan or self._rows is None:
            self._advance(force=view.replan, new_tick=new_tick or self._rows is None)
        view._seen = self.tick
        return self._context(view.arm, False)

    def _advance(self, *, force: bool, new_tick: bool) -> None:
        if new_tick and self._rows is not None and not force and self._since < self.replan_every:
            self._row += 1
            self._since += 1
            self.tick += 1
            self._advanced_at = self._obs_tick
            return
        timestep = self.tick if new_tick else max(self.tick - 1, 0)
        try:
            rows = self.planner.plan(dict(self._states), dict(self._images), timestep)
            bad = [a for a in self.views if a not in rows or len(rows[a]) == 0]
            if bad:
                raise PolicyError(f"policy {self.policy_id!r} planned no rows for {bad}")
        except PolicyError as exc:
            self._failed = (self._obs_tick, exc)
            self._since = self.replan_every  # nothing advanced: the next step plans again
            raise
        self._failed = None
        self._rows = {a: np.asarray(rows[a], dtype=np.float64) for a in self.views}
        self._row = 0
        self._since = 1
        self.replans += 1
        if new_tick:
            self.tick += 1
            self._advanced_at = self._obs_tick
        for v in self.views.values():
            v.replan = False

    def _context(self, arm: str, paused: bool) -> PolicyContext:
        assert self._rows is not None
        rows = self._rows[arm]
        return PolicyContext(self.policy_id, rows, min(self._row, len(rows) - 1), paused=paused)


class ArmView:
    """One arm's :class:`~patchmon.policy.ChunkPolicy` of a :class:`JointPolicy`."""

    def __init__(self, hub: JointPolicy, arm: str) -> None:
        self.hub = hub
        self.arm = arm
        self.policy_id = hub.policy_id
        self._paused = False
        self._ctx: PolicyContext | None = None
        self._q0: npt.NDArray[np.float64] | None = None
        self._seen = -1
        """The hub tick this view last played."""
        self.replan = False
        """Resumed: the next step re-plans."""

    def _reset(self, state: ArmState | None) -> None:
        self._paused = False
        self._ctx = None
        self._seen = -1
        self.replan = False
        if state is not None:
            self._q0 = np.asarray(state.q, dtype=np.float64).copy()

    # the ChunkPolicy interface -------------------------------------------------------
    def reset(self, state: ArmState) -> None:
        """Start over: the whole joint policy resets (every arm's view with it)."""
        self.hub.reset({**self.hub._states, self.arm: state})

    def observe_cell(self, obs: Any) -> None:
        self.hub.observe_cell(obs)

    def step(self, state: ArmState) -> PolicyContext:
        if self._paused:
            return self.context()
        self._ctx = self.hub._step(self, state)
        return self._ctx

    def pause(self) -> None:
        self._paused = True

    def resume(self, state: ArmState) -> None:
        """Continue from the arm's current state: its next step re-plans (both arms)."""
        if not self._paused:
            return
        self._paused = False
        self.hub._states[self.arm] = state
        self.replan = True

    def context(self) -> PolicyContext:
        c = current_context(
            self._ctx, policy_id=self.policy_id, arm=self.arm, q0=self._q0,
            paused=self._paused, rows=self.hub.replan_every,
        )  # fmt: skip
        if self._ctx is not None:
            self._ctx = c
        return c

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        """A learned or remote policy does not say when its task is over."""
        return False

    def close(self) -> None:
        self.hub.close()


__all__ = [
    "DEFAULT_STATE_NAMES",
    "GRIPPER_UNITS",
    "JOINT_UNITS",
    "LAYOUT_KEYS",
    "MOTORS",
    "ArmPart",
    "ArmView",
    "JointLayout",
    "JointPlanner",
    "JointPolicy",
    "ObservesCell",
    "bimanual_names",
    "find_arm",
    "layout_from_cell",
]
