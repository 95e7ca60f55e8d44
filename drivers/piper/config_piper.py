"""The Piper driver's settings (registered as driver ``piper`` with :class:`PiperCell`).

One config for the two arms of a real cell. The arms' CAN channels and URDFs come from the cell
TOML (``arms.<arm>.can_channel``, ``arms.<arm>.urdf``); an optional ``[piper]`` table in the
same file sets the fields below (:meth:`PiperConfig.from_cell_toml`), and keyword overrides
(the CLI) win over both.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.base import DriverConfig
from drivers.cameras import CamerasConfig
from patchmon.cell import DEFAULT_CELL, read_cell_toml
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError

INTERFACES_CHECKED = ("socketcan",)
"""python-can interfaces whose channel is a Linux network interface (checked in /sys first)."""


@dataclass
class PiperConfig(DriverConfig):
    """Two AgileX Pipers, one per CAN channel. Times in seconds, angles in radians, gripper
    opening in metres (see ``drivers.piper.units`` for the SDK's integer units)."""

    cell: str | Path = DEFAULT_CELL
    """The cell TOML (arms, their CAN channels and URDFs, cameras)."""
    interface: str = "socketcan"
    """python-can interface: ``socketcan`` on a rig (AgileX's USB-CAN adapters), ``virtual``
    for the tests' emulated arms; any other python-can interface is passed through unchecked."""
    channels: dict[str, str] | None = None
    """Arm → CAN channel, overriding the cell TOML's ``arms.<arm>.can_channel``."""
    bitrate: int = 1_000_000
    """The bitrate the channel must be configured with (the Piper's CAN runs at 1 Mbit/s)."""
    connect_timeout_s: float = 3.0
    """How long connect() waits for the first feedback and for the motors to report enabled."""
    watchdog_s: float = 0.25
    """No joint or gripper feedback frame for this long → the arm is faulted (latched until an
    explicit reconnect())."""
    effort_factor: float = 1.0
    """Multiplies the SDK's joint efforts (its motor current × fixed per-joint coefficient,
    0.001 N·m) into N·m; firmware-dependent, calibrate on the rig."""
    gripper_effort_factor: float = 1.0
    """Multiplies the SDK's gripper effort (0.001 units) into newtons; calibrate on the rig."""
    gripper_effort_nm: float = 1.0
    """The effort the gripper is commanded with (the SDK's 0–5 range, ``GripperCtrl``)."""
    max_joint_step_rad: float = 0.05
    """Largest change of a joint target between two control ticks (0.05 rad at 30 Hz is
    1.5 rad/s); a larger jump is cut to this step, toward the asked target."""
    max_gripper_step_m: float = 0.005
    """Largest change of the gripper target between two control ticks (m)."""
    speed_percent: int = 50
    """The firmware's joint-move speed (``MotionCtrl_2`` move_spd_rate_ctrl, 1–100 %)."""
    disable_on_disconnect: bool = False
    """False (default): disconnect() leaves the motors enabled, holding the last position
    target. True: it also disables the motors — the arm then falls unless it rests on a
    support; only for an arm parked in its rest pose."""
    cameras: object | None = None
    """A ``drivers.cameras.CamerasConfig`` (the cell's cameras) or None (no cameras: the
    observation has no images and the monitor fails safe, "no camera configured")."""

    def __post_init__(self) -> None:
        self.cell = Path(self.cell)
        if not isinstance(self.interface, str) or not self.interface:
            raise ConfigError("piper: interface must name a python-can interface (socketcan)")
        if self.channels is not None:
            if not isinstance(self.channels, dict):
                raise ConfigError("piper: channels must be a table arm -> CAN channel")
            extra = sorted(set(self.channels) - set(ARMS))
            if extra:
                raise ConfigError(
                    f"piper: channels names unknown arm(s) {', '.join(extra)}; "
                    f"the arms are {', '.join(ARMS)}"
                )
            self.channels = {str(k): str(v) for k, v in self.channels.items()}
        for name in (
            "connect_timeout_s",
            "watchdog_s",
            "max_joint_step_rad",
            "max_gripper_step_m",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not value > 0:
                raise ConfigError(f"piper: {name} must be a number > 0, got {value!r}")
        for name in ("effort_factor", "gripper_effort_factor"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or value != value:
                raise ConfigError(f"piper: {name} must be a number, got {value!r}")
        if not isinstance(self.bitrate, int) or self.bitrate <= 0:
            raise ConfigError(f"piper: bitrate must be a positive integer, got {self.bitrate!r}")
        if not 0 <= float(self.gripper_effort_nm) <= 5:
            raise ConfigError(
                f"piper: gripper_effort_nm must be within 0..5 (the SDK's range), "
                f"got {self.gripper_effort_nm!r}"
            )
        if not isinstance(self.speed_percent, int) or not 1 <= self.speed_percent <= 100:
            raise ConfigError(
                f"piper: speed_percent must be an integer 1..100, got {self.speed_percent!r}"
            )

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The keys a ``[piper]`` table may hold (every field but ``cell`` and ``cameras``)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name not in ("cell", "cameras"))

    @classmethod
    def from_cell_toml(cls, path: str | Path, **overrides: Any) -> PiperConfig:
        """The config for the cell file ``path``: its optional ``[piper]`` table, then
        ``overrides``. Unknown keys in either are a :class:`ConfigError` listing the valid ones.
        The cameras come from the same file (``drivers.cameras.CamerasConfig.from_cell_toml``)
        unless ``cameras`` is overridden."""
        path = Path(path)
        raw = read_cell_toml(path, error=ConfigError, prefix="piper: ")
        table = raw.get("piper", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [piper] must be a table of settings")
        valid = cls.keys()
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise ConfigError(
                f"{path}: [piper] has unknown key(s) {', '.join(unknown)}; "
                f"valid keys: {', '.join(valid)}"
            )
        fields = [f.name for f in dataclasses.fields(cls)]
        bad = sorted(set(overrides) - set(fields))
        if bad:
            raise ConfigError(
                f"piper: no setting(s) {', '.join(bad)}; its settings are: {', '.join(fields)}"
            )
        settings: dict[str, Any] = {**table, "cell": path, **overrides}
        if "cameras" not in overrides:
            settings["cameras"] = CamerasConfig.from_cell_toml(path)
        return cls(**settings)


__all__ = ["INTERFACES_CHECKED", "PiperConfig"]
