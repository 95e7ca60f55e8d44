"""What every cell driver provides (the simulated world, the real Pipers, a replayed recording).

A driver is a device layer and nothing more (as LeRobot's robots are): :meth:`Cell.read`
returns what the cameras and arms report now (:class:`Observation`); :meth:`Cell.send` commands
each arm's next 7-D joint-position target and lets one control period pass. Whoever runs the
loop (``drivers.sim.episode.run_episode``, the backend's executor) steps the policies and
builds the :class:`~patchmon.contracts.Frame`. Each driver is a folder with a config
(:class:`DriverConfig`) beside its :class:`Cell`, registered by name (:func:`register_driver`)
and built by :func:`make_driver`::

    with make_driver("sim", scenario="C4", seed=3) as cell:
        obs = cell.read()

The base keeps the connection state, so every driver raises
:class:`~patchmon.errors.NotConnectedError` for ``read``/``send`` outside ``connect`` …
``disconnect`` (which may be called any number of times), and checks every action (every arm,
shape ``(7,)``, finite) before a driver's ``_send`` sees it: a NaN never reaches an actuator.
A driver implements ``_connect``, ``_read``, ``_send`` and ``_disconnect``.
"""

from __future__ import annotations

import dataclasses
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

from patchmon.contracts import ARMS, JOINT_DIM, ArmState, FloatArray, ImageArray
from patchmon.errors import ConfigError, DriverError, NotConnectedError


class ActionError(DriverError, ValueError):
    """An action sent to a driver is malformed (missing arm, wrong shape, not finite); it was
    not sent to any arm."""


@dataclass(frozen=True)
class Observation:
    """What a cell reports at one instant: ``top`` ``(H, W, 3)`` uint8 or None (no frame this
    tick), ``wrist[arm]`` likewise, ``arms[arm]`` the arm's proprioception. ``problems``: per
    sensor (a camera name) why its data is missing this tick, in the driver's words (e.g.
    ``camera 'top' delivered nothing for 0.52 s``); empty when nothing is missing or the driver
    cannot tell."""

    seq: int
    t: float
    top: ImageArray | None
    wrist: Mapping[str, ImageArray | None]
    arms: Mapping[str, ArmState]
    problems: Mapping[str, str] = field(default_factory=dict)


@dataclass
class DriverConfig:
    """Base of every driver's configuration (one dataclass per driver, beside its code).

    ``type`` is the name the driver is registered under (set by :func:`register_driver`); it
    is a class attribute, not a field, so ``dataclasses.asdict`` of a config holds only the
    driver's own settings.
    """

    type: ClassVar[str] = ""


@dataclass(frozen=True)
class DriverSpec:
    """One registry entry: a driver's name, its config class and its implementation."""

    name: str
    config: type[DriverConfig]
    driver: type[Cell]


DRIVERS: dict[str, DriverSpec] = {}
"""Registered drivers by name (filled as driver modules are imported; see :func:`make_driver`)."""

BUILTIN_DRIVERS: dict[str, str] = {
    "sim": "drivers.sim.sim_cell",
    "replay": "drivers.replay.replay",
    "piper": "drivers.piper.piper",
}
"""The module that registers each built-in driver. :func:`make_driver` imports it on first use,
so naming a driver loads only that driver's dependencies (``replay`` never loads MuJoCo)."""

C = TypeVar("C", bound="Cell")


def register_driver(name: str, config: type[DriverConfig]) -> Callable[[type[C]], type[C]]:
    """Class decorator: register a :class:`Cell` subclass and its config class under ``name``."""

    def deco(driver: type[C]) -> type[C]:
        old = DRIVERS.get(name)
        if old is not None and (old.driver is not driver or old.config is not config):
            raise ConfigError(
                f"driver name {name!r} is already registered by "
                f"{old.driver.__module__}.{old.driver.__qualname__}; pick another name"
            )
        config.type = name
        driver.config_class = config
        DRIVERS[name] = DriverSpec(name, config, driver)
        return driver

    return deco


def known_drivers() -> list[str]:
    """Every driver name :func:`make_driver` accepts."""
    return sorted(set(DRIVERS) | set(BUILTIN_DRIVERS))


def driver_spec(name: str) -> DriverSpec:
    """The registry entry for ``name`` (importing a built-in driver's module on first use)."""
    if name not in DRIVERS and name in BUILTIN_DRIVERS:
        importlib.import_module(BUILTIN_DRIVERS[name])
    spec = DRIVERS.get(name)
    if spec is None:
        raise ConfigError(f"unknown driver {name!r}; known drivers: {', '.join(known_drivers())}")
    return spec


def make_config(name: str, **settings: Any) -> DriverConfig:
    """The config of driver ``name`` with ``settings`` (a clear error for an unknown one)."""
    spec = driver_spec(name)
    _check_settings(spec.config, settings)
    return spec.config(**settings)


def make_driver(name_or_config: str | DriverConfig, **settings: Any) -> Cell:
    """Build a driver (not yet connected) from a registered name and settings, or from a config
    (``settings`` then override its fields)."""
    if isinstance(name_or_config, str):
        config = make_config(name_or_config, **settings)
    elif isinstance(name_or_config, DriverConfig):
        config = name_or_config
        if settings:
            _check_settings(type(config), settings)
            config = dataclasses.replace(config, **settings)
    else:
        raise ConfigError(
            f"make_driver takes a driver name ({', '.join(known_drivers())}) or a DriverConfig, "
            f"got {type(name_or_config).__name__}"
        )
    return _spec_for(type(config)).driver(config)


def _check_settings(config_class: type[DriverConfig], settings: Mapping[str, Any]) -> None:
    fields = [f.name for f in dataclasses.fields(config_class)]
    unknown = sorted(set(settings) - set(fields))
    if unknown:
        raise ConfigError(
            f"driver {config_class.type!r} has no setting(s) {', '.join(unknown)}; "
            f"its settings are: {', '.join(fields)}"
        )


def _spec_for(config_class: type[DriverConfig]) -> DriverSpec:
    for klass in config_class.__mro__:
        for spec in DRIVERS.values():
            if spec.config is klass:
                return spec
    raise ConfigError(
        f"{config_class.__name__} is not the config of a registered driver; "
        f"known drivers: {', '.join(known_drivers())}"
    )


def validate_actions(
    actions: Mapping[str, object], arms: tuple[str, ...] = ARMS, *, driver: str = "cell"
) -> dict[str, FloatArray]:
    """Every arm's action as a ``(7,)`` float64 array, or :class:`ActionError` saying what is
    wrong. Checked before anything is sent, so a bad command reaches no arm."""
    if not isinstance(actions, Mapping):
        raise ActionError(
            f"{driver}: send() takes a mapping arm -> 7-D action, got {type(actions).__name__}"
        )
    missing = [a for a in arms if a not in actions]
    extra = sorted(str(a) for a in actions if a not in arms)
    if missing or extra:
        what = []
        if missing:
            what.append(f"no action for {', '.join(missing)}")
        if extra:
            what.append(f"unknown arm(s) {', '.join(extra)}")
        raise ActionError(
            f"{driver}: {'; '.join(what)}: send one action per arm ({', '.join(arms)}); "
            "to keep an arm still, send its current q (hold)"
        )
    out: dict[str, FloatArray] = {}
    for arm in arms:
        try:
            a = np.asarray(actions[arm], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ActionError(f"{driver}: the action for {arm} is not numeric: {exc}") from None
        if a.shape != (JOINT_DIM,):
            raise ActionError(
                f"{driver}: the action for {arm} must have shape ({JOINT_DIM},) "
                f"(6 joints + gripper), got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ActionError(
                f"{driver}: the action for {arm} is not finite ({a.tolist()}); nothing was sent"
            )
        out[arm] = a
    return out


class Cell(ABC):
    """A two-arm cell driver. Use as a context manager::

        with make_driver("sim", seed=3) as cell:
            obs = cell.read()
            cell.send({arm: obs.arms[arm].q for arm in cell.arms})

    Subclasses implement ``_connect``, ``_read``, ``_send`` (actions already validated) and
    ``_disconnect``; this base keeps the connection state.
    """

    config_class: ClassVar[type[DriverConfig]] = DriverConfig
    arms: tuple[str, ...] = ARMS

    def __init__(self, config: DriverConfig) -> None:
        self.config = config
        self._connected = False
        self._ever_connected = False

    # ------------------------------------------------------------------ identity
    @property
    def name(self) -> str:
        """The registered driver name (``sim``, ``replay``...)."""
        return self.config.type or type(self).__name__

    # ------------------------------------------------------------------ connection
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Open the device (buses, cameras, the simulated world, the recording)."""
        if self._connected:
            raise DriverError(
                f"the {self.name} driver is already connected; disconnect() it first to start over"
            )
        self._connect()
        self._connected = True
        self._ever_connected = True

    def disconnect(self) -> None:
        """Release the device. Safe to call any number of times, connected or not."""
        if not self._connected:
            return
        try:
            self._disconnect()
        finally:
            self._connected = False

    def require_connected(self, what: str) -> None:
        """Raise :class:`NotConnectedError` naming this driver and ``what`` was attempted."""
        if self._connected:
            return
        if self._ever_connected:
            raise NotConnectedError(
                f"{what} on the {self.name} driver after disconnect(); connect() it again "
                "(or use a fresh `with make_driver(...)` block)"
            )
        raise NotConnectedError(
            f"{what} on the {self.name} driver before connect(); call connect() first or use "
            f"it as a context manager: `with make_driver({self.name!r}, ...) as cell:`"
        )

    # ------------------------------------------------------------------ I/O
    def read(self) -> Observation:
        """What the cameras and arms report now."""
        self.require_connected("read()")
        return self._read()

    def send(self, actions: Mapping[str, np.ndarray]) -> None:
        """Command every arm's next 7-D target and let one control period pass.

        Raises :class:`ActionError` (nothing is sent) unless every arm has a finite ``(7,)``
        action.
        """
        self.require_connected("send()")
        self._send(validate_actions(actions, self.arms, driver=f"{self.name} driver"))

    # ------------------------------------------------------------------ context manager
    def __enter__(self: C) -> C:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ------------------------------------------------------------------ to implement
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _read(self) -> Observation: ...

    @abstractmethod
    def _send(self, actions: dict[str, FloatArray]) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...


__all__ = [
    "ActionError",
    "BUILTIN_DRIVERS",
    "Cell",
    "DRIVERS",
    "DriverConfig",
    "DriverSpec",
    "Observation",
    "driver_spec",
    "known_drivers",
    "make_config",
    "make_driver",
    "register_driver",
    "validate_actions",
]
