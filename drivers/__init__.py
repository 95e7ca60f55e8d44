"""Cell drivers: device layers that read cameras and arms and send joint targets.

Each driver is a folder with a config dataclass and an implementation, registered by name
(``sim``: the MuJoCo two-Piper world; ``replay``: an MCAP recording). Pick one by name::

    from drivers import make_driver
    with make_driver("sim", scenario="C4", seed=7) as cell:
        obs = cell.read()

Policies, the monitor and the router live above a driver; a driver never owns a policy and
ground truth (simulator only) comes through its own call beside the observation.
"""

from drivers.base import (
    DRIVERS,
    ActionError,
    Cell,
    DriverConfig,
    DriverSpec,
    Observation,
    driver_spec,
    known_drivers,
    make_config,
    make_driver,
    register_driver,
    validate_actions,
)

__all__ = [
    "DRIVERS",
    "ActionError",
    "Cell",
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
