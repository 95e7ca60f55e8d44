"""A bridge to LeRobot's async-inference policy server (gRPC, ``transport.AsyncInference``).

Public surface: :class:`RemotePolicy` (a :class:`patchmon.policy.ChunkPolicy` whose chunks come
from a LeRobot ``policy_server``), :func:`remote_joint_policy` (one policy for both arms: a
:class:`patchmon.joint.JointPolicy` over a :class:`RemotePlanner`), their
:class:`RemotePolicyOptions`, and the errors they raise.
The wire format (pickles read through an allowlist) is in :mod:`policies.lerobot.wire`; the
server that answers with the simulated cell's scripted policies (``patchmon policy serve``) is
:mod:`policies.lerobot.sim_server` — import it explicitly (it loads the simulator).
"""

from policies.lerobot.client import (
    DEFAULT_STATE_NAMES,
    SIM_POLICY_TYPE,
    RemotePlanner,
    RemotePolicy,
    RemotePolicyOptions,
    remote_joint_policy,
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
    "RemotePlanner",
    "RemotePolicy",
    "RemotePolicyError",
    "RemotePolicyOptions",
    "UnsafePayloadError",
    "remote_joint_policy",
]
