"""What every cell driver provides (the simulated cell, the real Pipers, a replayed recording).

A driver is a sensor/actuator boundary: :meth:`Cell.read` returns what the cameras and arms
report now; :meth:`Cell.send` commands each arm's next 7-D joint-position target and lets one
control period pass. Policies, monitor and router live above it (the executor combines a
driver's :class:`Observation` with the policies' contexts into a
:class:`~patchmon.contracts.Frame`).

Drivers register by name so the CLI and the backend pick one from configuration instead of an
if/elif chain (``DRIVERS["sim"]``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from patchmon.cell import CellConfig
from patchmon.contracts import ArmState, ImageArray


@dataclass(frozen=True)
class Observation:
    seq: int
    t: float
    top: ImageArray | None
    wrist: Mapping[str, ImageArray | None]
    arms: Mapping[str, ArmState]


class Cell(ABC):
    """A two-arm cell. Use as a context manager: ``with make_driver(...) as cell: ...``."""

    cell: CellConfig

    def connect(self) -> None:  # noqa: B027 - optional hook
        """Open buses/cameras. Drivers that need nothing may keep the default."""

    @abstractmethod
    def read(self) -> Observation: ...

    @abstractmethod
    def send(self, actions: Mapping[str, np.ndarray]) -> None: ...

    def disconnect(self) -> None:  # noqa: B027 - optional hook
        """Release hardware; safe to call twice."""

    def __enter__(self) -> Cell:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


DRIVERS: dict[str, Callable[..., Cell]] = {}


def register_driver(name: str):
    def deco(factory):
        DRIVERS[name] = factory
        return factory

    return deco
