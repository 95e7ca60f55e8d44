"""A LeRobot-style robot over the simulated cell: what a stock LeRobot ``RobotClient`` drives.

:class:`SimLeRobot` has the surface of LeRobot's ``lerobot.robots.Robot`` (``name``,
``observation_features``, ``action_features``, ``connect()``, ``disconnect()``,
``is_connected``, ``is_calibrated``, ``calibrate()``, ``get_observation()``,
``send_action(dict)``, a context manager) without importing LeRobot (duck-typed), over one
episode of :class:`~drivers.sim.sim_cell.SimCell` (an :class:`~drivers.sim.episode.EpisodeConfig`:
scenario, seed, …). Two shapes, named as LeRobot names them (:mod:`patchmon.joint`):

- **bimanual** (``bi_*``): 14 values ``left_joint_1.pos`` … ``right_gripper.pos``, cameras
  ``top``, ``wrist_left``, ``wrist_right``;
- **one arm** (``arm="left"``): 7 values ``joint_1.pos`` … ``gripper.pos``, cameras ``top`` and
  ``wrist`` (that arm's); the other arm of the cell holds where it started.

Values are joints in rad and the gripper opening in m (patchmon's units, the layout's
``joint_unit`` / ``gripper_unit`` otherwise). Images are ``(H, W, 3)`` uint8 RGB at the cell
file's resolution. The world advances only in :meth:`SimLeRobot.send_action`: each call is one
control period (1/30 s of sim time), so a client that sends an action per tick drives the sim in
lockstep; :meth:`get_observation` without a send in between reports the same instant.

The episode's disturbance happens as in any simulated episode: the world plans it once, before
the first action moves it (where :func:`drivers.sim.episode.run_episode` plans it, after the
first observation), on the nominal paths of the arms' scripted experts — the client's policy is
remote, so its plans cannot be read — and plays it out in sim time from then on.

The world lives on one thread of its own (MuJoCo's EGL contexts belong to the thread that made
them current), so the robot may be called from any thread — LeRobot's ``RobotClient`` connects
it in one thread and reads and commands it from its control-loop thread.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np

from drivers.sim.episode import EpisodeConfig
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError, NotConnectedError
from patchmon.joint import JointLayout

T = TypeVar("T")


class SimLeRobot:
    """A simulated cell as a LeRobot robot (see the module docstring).

    ``episode``: the world (rendering is forced on: a LeRobot robot reports its cameras);
    ``arm``: None for the bimanual robot, else the one arm it exposes; ``layout``: override the
    value names, units or camera keys (default :meth:`JointLayout.bimanual` /
    :meth:`JointLayout.single`)."""

    name = "patchmon_sim"

    def __init__(
        self,
        episode: EpisodeConfig | None = None,
        *,
        arm: str | None = None,
        layout: JointLayout | None = None,
        id: str | None = None,  # noqa: A002 (LeRobot's name for it)
    ) -> None:
        episode = episode or EpisodeConfig()
        if not episode.render:
            episode = replace(episode, render=True)
        if arm is not None and arm not in ARMS:
            raise ConfigError(f"arm must be one of {ARMS} or None (bimanual), got {arm!r}")
        if layout is None:
            layout = JointLayout.bimanual() if arm is None else JointLayout.single(arm)
        self.episode = episode
        self.layout = layout
        self.robot_type = self.name
        self.id = id or ("bimanual" if arm is None else arm)
        self.cell = SimCell(episode)
        self._hold: dict[str, np.ndarray] = {}
        self._worker: ThreadPoolExecutor | None = None
        self.actions_sent = 0
        """Actions applied since :meth:`connect` (one control period each)."""
        unknown = [c for c in layout.cameras if self._camera(c) is None]
        if unknown:
            raise ConfigError(
                f"the layout maps camera(s) {unknown} that the cell has not; its cameras are "
                f"top, {', '.join(f'wrist_{a}' for a in ARMS)}"
            )

    def _camera(self, ours: str):
        if ours == "top":
            return self.cell.cell.top
        for arm in ARMS:
            if ours == f"wrist_{arm}":
                return self.cell.cell.wrist(arm)
        return None

    # ------------------------------------------------------------------ features
    @property
    def observation_features(self) -> dict[str, Any]:
        """``{value name: float, camera key: (H, W, 3)}`` (LeRobot's convention)."""
        out: dict[str, Any] = {n: float for n in self.layout.names}
        for ours, key in self.layout.cameras.items():
            intr = self._camera(ours).intrinsics
            out[key] = (intr.height, intr.width, 3)
        return out

    @property
    def action_features(self) -> dict[str, type]:
        """``{value name: float}``, in the same order as the state values."""
        return {n: float for n in self.layout.names}

    # ------------------------------------------------------------------ connection
    @property
    def is_connected(self) -> bool:
        return self.cell.is_connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate in the simulator."""

    def configure(self) -> None:
        """Nothing to configure in the simulator."""

    def _on_worker(self, fn: Callable[[], T]) -> T:
        assert self._worker is not None
        return self._worker.submit(fn).result()

    def connect(self, calibrate: bool = True) -> None:
        """Build the episode's world (same seed, same world); a second call starts over."""
        self.disconnect()
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="sim-lerobot")
        self._on_worker(self.cell.connect)
        self._hold = {a: s.q.copy() for a, s in self._on_worker(self.cell.arm_states).items()}
        self.actions_sent = 0

    def disconnect(self) -> None:
        """Release the world (its renderers on the thread that made them); safe to repeat."""
        worker, self._worker = self._worker, None
        if worker is None:
            return
        try:
            worker.submit(self.cell.disconnect).result()
        finally:
            worker.shutdown(wait=True)

    def __enter__(self) -> SimLeRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def _require(self, what: str) -> None:
        if self._worker is None or not self.cell.is_connected:
            raise NotConnectedError(f"{self} is not connected: call connect() before {what}")

    def __str__(self) -> str:
        return f"{self.id} {type(self).__name__}"

    # ------------------------------------------------------------------ I/O
    def get_observation(self) -> dict[str, Any]:
        """The raw observation now: ``{value name: float, camera key: (H, W, 3) uint8}``."""
        self._require("get_observation()")
        obs = self._on_worker(self.cell.read)
        out: dict[str, Any] = self.layout.raw_state({a: obs.arms[a].q for a in self.layout.arms})
        for ours, key in self.layout.cameras.items():
            img = obs.top if ours == "top" else obs.wrist[ours.removeprefix("wrist_")]
            out[key] = np.ascontiguousarray(img)
        return out

    def joint_positions(self) -> dict[str, np.ndarray]:
        """Both arms' q now (7 each, rad and m), the held arm of a one-arm robot too."""
        self._require("joint_positions()")
        return {a: st.q.copy() for a, st in self._on_worker(self.cell.arm_states).items()}

    def _step(self, targets: dict[str, np.ndarray]) -> None:
        """One control period on the world's thread; the first one plans the disturbance."""
        if not self.cell.scenario_ready:
            self.cell.prepare_scenario(dict.fromkeys(ARMS))
        self.cell.send(targets)

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Command the joint targets ``{value name: float}`` (every name of
        :attr:`action_features`) and let one control period pass; returns the action sent.
        Missing or non-numeric values are a :class:`ConfigError` naming them (nothing moves)."""
        self._require("send_action()")
        if not isinstance(action, dict):
            raise ConfigError(f"send_action takes {{name: float}}, got {type(action).__name__}")
        extra = sorted(set(action) - set(self.layout.names))
        if extra:
            raise ConfigError(
                f"the action names {extra[:4]} that this robot has not; its action names are "
                f"{', '.join(self.layout.names[:3])} …"
            )
        try:
            qs = self.layout.state_from_raw(action)
        except ConfigError as exc:
            raise ConfigError(f"send_action: {exc}".replace("observation", "action")) from None
        targets = {a: qs.get(a, self._hold.get(a)) for a in ARMS}
        self._on_worker(lambda: self._step(targets))
        self.actions_sent += 1
        return {n: float(action[n]) for n in self.layout.names}


__all__ = ["SimLeRobot"]
