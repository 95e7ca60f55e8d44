"""Piper driver: two AgileX Piper arms over CAN through ``piper_sdk`` (registered as ``piper``).

::

    from drivers import make_driver
    with make_driver("piper", cell="cells/my_rig.toml") as cell:
        obs = cell.read()

See ``drivers.piper.arm`` for one arm (units, limits, watchdog, enable sequence) and
``drivers.piper.piper`` for the cell.
"""

from drivers.piper.arm import (
    ArmCounters,
    ArmFaultError,
    CanInterfaceError,
    JointLimits,
    PiperArm,
    check_can_interface,
    step_limited,
)
from drivers.piper.config_piper import PiperConfig
from drivers.piper.piper import PiperCell

__all__ = [
    "ArmCounters",
    "ArmFaultError",
    "CanInterfaceError",
    "JointLimits",
    "PiperArm",
    "PiperCell",
    "PiperConfig",
    "check_can_interface",
    "step_limited",
]
