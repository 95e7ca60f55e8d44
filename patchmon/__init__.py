"""patchmon's core: what every other package imports (DESIGN.md, "Folders").

The light, always-needed names are re-exported here: the data contracts
(:mod:`patchmon.contracts`), the error model (:mod:`patchmon.errors`) and the shared settings
(:mod:`patchmon.settings`). The heavier core modules are imported by name where needed:
``patchmon.cell`` (the cell config), ``patchmon.kinematics`` (Pinocchio Piper model),
``patchmon.camera`` (camera models), ``patchmon.policy`` (the chunked-policy interface),
``patchmon.recording`` (MCAP sessions), ``patchmon.dataset`` (manifests and splits),
``patchmon.outputs`` (atomic, never-replaced-unasked outputs).
"""

from patchmon.contracts import (
    ARMS,
    CHUNK_HORIZON,
    JOINT_DIM,
    ArmState,
    ArmTruth,
    Decision,
    Frame,
    FrameTruth,
    InterventionSignal,
    LatchStatus,
    PolicyContext,
    peer_of,
)
from patchmon.errors import (
    CheckpointError,
    ConfigError,
    DatasetError,
    DriverError,
    FrozenError,
    NotConnectedError,
    OutputExistsError,
    PatchmonError,
)
from patchmon.settings import Settings, get_settings

__all__ = [
    "ARMS",
    "CHUNK_HORIZON",
    "JOINT_DIM",
    "ArmState",
    "ArmTruth",
    "CheckpointError",
    "ConfigError",
    "DatasetError",
    "Decision",
    "DriverError",
    "Frame",
    "FrameTruth",
    "FrozenError",
    "InterventionSignal",
    "LatchStatus",
    "NotConnectedError",
    "OutputExistsError",
    "PatchmonError",
    "PolicyContext",
    "Settings",
    "get_settings",
    "peer_of",
]
