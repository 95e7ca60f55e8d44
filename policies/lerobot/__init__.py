"""A bridge to LeRobot's async-inference policy server (gRPC, ``transport.AsyncInference``).

Public surface: :class:`RemotePolicy` (a :class:`patchmon.policy.ChunkPolicy` whose chunks come
from a LeRobot ``policy_server``), its :class:`RemotePolicyOptions`, and the errors it raises.
The wire format (pickles read through an allowlist) is in :mod:`policies.lerobot.wire`; the
server that answers with the simulated cell's scripted policies (``patchmon policy serve``) is
:mod:`policies.lerobot.sim_server` — import it explicitly (it loads the simulator).
"""

from policies.lerobot.client import (
    DEFAULT_STATE_NAMES,
    SIM_POLICY_TYPE,
    RemotePolicy,
    RemotePolicyOptions,
)
from policies.lerobot.wire import (
    LEROBOT_COMMIT,
    RemotePolicyError,
    UnsafePayloadError,
)

__all__ = [
    "DEFAULT_STATE_NAMES",
    "LEROBOT_COMMIT",
    "SIM_POLICY_TYPE",
    "RemotePolicy",
    "RemotePolicyError",
    "RemotePolicyOptions",
    "UnsafePayloadError",
]
