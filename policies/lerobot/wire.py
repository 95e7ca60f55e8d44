"""What travels inside LeRobot's async-inference messages, read and written safely.

LeRobot's ``AsyncInference`` service carries pickled Python objects in its ``bytes`` fields:
a ``RemotePolicyConfig`` in ``PolicySetup``, a ``TimedObservation`` in (pieces of)
``Observation``, a ``list[TimedAction]`` in ``Actions``. The classes live in LeRobot's
``lerobot.async_inference.helpers`` (:data:`HELPERS_MODULE`, pinned at huggingface/lerobot
commit :data:`LEROBOT_COMMIT`). patchmon does not install LeRobot; it has its own dataclasses
with the same fields and

- writes them with :class:`WirePickler`, which names them by LeRobot's module path, so a real
  LeRobot server unpickles them as its own classes;
- reads with :func:`loads`, a restricted :class:`pickle.Unpickler` whose ``find_class`` allows
  only :data:`ALLOWED` (LeRobot's three helper classes → ours, torch's tensor rebuild with the
  storage loaded by ``torch.load(weights_only=True)``, numpy array reconstruction, a few builtin
  containers). Anything else — ``os.system``, ``builtins.eval``, a persistent id — raises
  :class:`UnsafePayloadError` and the caller holds the arm.

Even a configured server's payload goes through :func:`loads`: a compromised or confused server
cannot run code in patchmon.
"""

from __future__ import annotations

import collections
import copyreg
import io
import logging
import pickle
from collections.abc import Callable, Iterable, Iterator
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

import numpy as np
import torch

from patchmon.policy import PolicyError
from policies.lerobot import services_pb2 as pb

log = logging.getLogger(__name__)

LEROBOT_COMMIT = "0116756287f33d2f9860e3e24f714b4c48c0f76b"
"""huggingface/lerobot commit whose ``async_inference/helpers.py``, ``policy_server.py`` and
``robot_client.py`` this module follows (``transport/services.proto``: a0b6dc57ccde)."""
HELPERS_MODULE = "lerobot.async_inference.helpers"
"""Where LeRobot keeps TimedObservation, TimedAction and RemotePolicyConfig."""
LEGACY_HELPERS_MODULE = "lerobot.scripts.server.helpers"
"""The same classes' module in LeRobot 0.3.x (read, never written)."""
CHUNK_SIZE = 2 * 1024 * 1024
"""Bytes per ``Observation`` piece (LeRobot's ``DEFAULT_CHUNK_SIZE``)."""
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""gRPC message limit both ends use (LeRobot's ``MAX_MESSAGE_SIZE``)."""
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
"""Largest reassembled observation a server accepts (bigger: refused, nothing unpickled)."""

OBS_STATE = "observation.state"
OBS_IMAGES = "observation.images"


class RemotePolicyError(PolicyError):
    """The remote policy could not give a chunk: the server is unreachable, too slow, or its
    reply is not one patchmon can use. The message says which and what to check."""


class UnsafePayloadError(RemotePolicyError):
    """A pickle referenced something outside :data:`ALLOWED` (never loaded)."""


# ----------------------------------------------------------------------------- the messages
class _Wire:
    """Base of the three LeRobot helper classes: pickled under LeRobot's name with their fields
    as state; unpickled keeping the known fields (defaults for missing ones) and putting the
    fields of newer LeRobot versions into ``extra``."""

    WIRE_NAME = ""

    def __setstate__(self, state: object) -> None:
        if not isinstance(state, dict):
            raise UnsafePayloadError(
                f"a pickled {self.WIRE_NAME} carries {type(state).__name__} state, not a dict"
            )
        known = [f for f in fields(self) if f.name != "extra"]  # type: ignore[arg-type]
        for f in known:
            if f.name in state:
                value = state[f.name]
            elif f.default is not MISSING:
                value = f.default
            elif f.default_factory is not MISSING:
                value = f.default_factory()
            else:
                raise RemotePolicyError(f"a pickled {self.WIRE_NAME} has no field {f.name!r}")
            object.__setattr__(self, f.name, value)
        names = {f.name for f in known}
        self.extra = {k: v for k, v in state.items() if isinstance(k, str) and k not in names}

    def __reduce_ex__(self, protocol: int):
        state = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}  # type: ignore[arg-type]
        state.update(getattr(self, "extra", None) or {})
        return (copyreg.__newobj__, (type(self),), state)


@dataclass
class TimedObservation(_Wire):
    """LeRobot's ``TimedObservation``: a raw robot observation (``{joint name: float,
    camera name: (H, W, 3) uint8, "task": str}``), its wall-clock ``timestamp`` (s), its
    ``timestep`` (index of the action it is taken at) and ``must_go`` (infer on it for sure)."""

    WIRE_NAME = "TimedObservation"
    timestamp: float
    timestep: int
    observation: dict
    must_go: bool = False
    extra: dict = field(default_factory=dict, repr=False)

    def get_timestep(self) -> int:
        return int(self.timestep)


@dataclass
class TimedAction(_Wire):
    """LeRobot's ``TimedAction``: one action (a tensor (A,)) for ``timestep``."""

    WIRE_NAME = "TimedAction"
    timestamp: float
    timestep: int
    action: Any
    extra: dict = field(default_factory=dict, repr=False)


@dataclass
class RemotePolicyConfig(_Wire):
    """LeRobot's ``RemotePolicyConfig``: which policy the server loads and what the robot sends
    (``lerobot_features``: LeRobot dataset-feature dicts, see :func:`lerobot_features`)."""

    WIRE_NAME = "RemotePolicyConfig"
    policy_type: str | None
    pretrained_name_or_path: str | None
    lerobot_features: dict
    actions_per_chunk: int | None
    device: str | None = "cpu"
    rename_map: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict, repr=False)


WIRE_CLASSES: dict[str, type] = {
    c.WIRE_NAME: c for c in (TimedObservation, TimedAction, RemotePolicyConfig)
}


# ----------------------------------------------------------------------------- writing
class WirePickler(pickle._Pickler):  # the pure-Python pickler: it lets us name classes
    """Pickles our wire dataclasses under LeRobot's names (``lerobot.async_inference.helpers``),
    everything else as usual (numpy arrays, torch tensors, builtins). LeRobot needs not be
    installed: the class reference is written as a plain (module, name) global."""

    def save_global(self, obj: Any, name: str | None = None) -> None:
        if isinstance(obj, type) and obj in WIRE_CLASSES.values():
            self.save(HELPERS_MODULE)
            self.save(obj.WIRE_NAME)
            self.write(pickle.STACK_GLOBAL)
            self.memoize(obj)
            return
        super().save_global(obj, name)


def dumps(obj: object) -> bytes:
    """Pickle ``obj`` for a LeRobot peer (protocol 4; see :class:`WirePickler`)."""
    buf = io.BytesIO()
    WirePickler(buf, protocol=4).dump(obj)
    return buf.getvalue()


# ----------------------------------------------------------------------------- reading
def _load_storage(b: bytes) -> Any:
    """torch's ``_load_from_bytes`` made safe: the storage bytes are a ``torch.save`` file,
    loaded with ``weights_only=True`` (torch's own restricted unpickler)."""
    if not isinstance(b, bytes | bytearray):
        raise UnsafePayloadError("a tensor storage was not given as bytes")
    try:
        return torch.load(io.BytesIO(bytes(b)), weights_only=True)
    except Exception as exc:
        raise UnsafePayloadError(f"a tensor storage could not be loaded safely: {exc}") from exc


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, hooks=None, *meta):
    if not isinstance(storage, torch.TypedStorage | torch.UntypedStorage):
        raise UnsafePayloadError("a tensor was rebuilt from something that is not a storage")
    return torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)


def _np_reconstruct(subtype, shape, dtype):
    if subtype is not np.ndarray:
        raise UnsafePayloadError("a numpy array of a subclass was refused")
    return np.ndarray.__new__(np.ndarray, shape, dtype)


ALLOWED: dict[tuple[str, str], Any] = {
    **{(HELPERS_MODULE, n): c for n, c in WIRE_CLASSES.items()},
    **{(LEGACY_HELPERS_MODULE, n): c for n, c in WIRE_CLASSES.items()},
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _load_storage,
    ("numpy._core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy.core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "complex"): complex,
}
"""Every (module, name) a payload may reference, and what it stands for here."""


class RestrictedUnpickler(pickle.Unpickler):
    """Loads only what :data:`ALLOWED` names (see the module docstring)."""

    def find_class(self, module: str, name: str) -> Any:
        target = ALLOWED.get((module, name))
        if target is None:
            raise UnsafePayloadError(
                f"the payload references {module}.{name}, which patchmon never loads "
                "(only LeRobot's TimedAction/TimedObservation/RemotePolicyConfig, tensors, "
                "numpy arrays and builtin containers are allowed)"
            )
        return target

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePayloadError("the payload uses a pickle persistent id, which is refused")


def loads(data: bytes, *, what: str = "payload") -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`; any failure is a
    :class:`RemotePolicyError` naming ``what`` (an unsafe reference:
    :class:`UnsafePayloadError`)."""
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except UnsafePayloadError as exc:
        raise UnsafePayloadError(f"{what}: {exc}") from None
    except Exception as exc:
        raise RemotePolicyError(
            f"{what} is not a readable LeRobot pickle ({type(exc).__name__}: {exc})"
        ) from None


# ----------------------------------------------------------------------------- helpers
def action_rows(actions: object, *, dim: int) -> tuple[int, np.ndarray]:
    """A decoded ``list[TimedAction]`` as (first timestep, rows (n, dim) float64).

    Raises :class:`RemotePolicyError` for anything else: not a list, empty, an element that is
    not a TimedAction, timesteps that are not consecutive, an action of the wrong size or with
    non-finite values."""
    if not isinstance(actions, list) or not actions:
        raise RemotePolicyError(
            f"the server's reply is {type(actions).__name__}"
            + (" (empty)" if isinstance(actions, list) else "")
            + ", not a non-empty list of TimedAction"
        )
    rows = []
    t0 = None
    for i, a in enumerate(actions):
        if not isinstance(a, TimedAction):
            raise RemotePolicyError(f"element {i} of the reply is {type(a).__name__}")
        try:
            step = int(a.timestep)
        except (TypeError, ValueError):
            raise RemotePolicyError(f"action {i} has timestep {a.timestep!r}") from None
        t0 = step if t0 is None else t0
        if step != t0 + i:
            raise RemotePolicyError(
                f"the reply's timesteps are not consecutive ({t0} … {step} at {i})"
            )
        v = a.action
        v = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v
        try:
            row = np.asarray(v, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise RemotePolicyError(f"action {i} is {type(a.action).__name__}") from None
        if row.shape != (dim,):
            raise RemotePolicyError(
                f"action {i} has {row.size} values; this arm takes {dim} "
                "(6 joints in rad + the gripper opening in m)"
            )
        rows.append(row)
    out = np.stack(rows)
    if not np.all(np.isfinite(out)):
        raise RemotePolicyError("the reply holds non-finite actions (NaN or inf)")
    assert t0 is not None
    return t0, out


def split(data: bytes, make: Callable[..., Any], chunk: int = CHUNK_SIZE) -> Iterator[Any]:
    """``data`` as a stream of messages ``make(transfer_state=…, data=…)`` the way LeRobot's
    ``send_bytes_in_chunks`` cuts it (BEGIN, MIDDLE…, END; one piece alone is END)."""
    n = len(data)
    sent = 0
    while sent < n or (n == 0 and sent == 0):
        if sent + chunk >= n:
            state = pb.TRANSFER_END
        elif sent == 0:
            state = pb.TRANSFER_BEGIN
        else:
            state = pb.TRANSFER_MIDDLE
        yield make(transfer_state=state, data=data[sent : sent + chunk])
        sent += chunk
        if n == 0:
            break


def join(pieces: Iterable[Any], limit: int = MAX_PAYLOAD_BYTES) -> bytes | None:
    """Reassemble the first complete payload of a piece stream (LeRobot's
    ``receive_bytes_in_chunks``); None when the stream ends before an END piece."""
    buf = bytearray()
    for item in pieces:
        st = item.transfer_state
        if st == pb.TRANSFER_BEGIN:
            buf = bytearray(item.data)
        elif st in (pb.TRANSFER_MIDDLE, pb.TRANSFER_END):
            buf += item.data
        else:
            raise RemotePolicyError(f"an observation piece has transfer state {st}")
        if len(buf) > limit:
            raise RemotePolicyError(f"an observation exceeds {limit} bytes; refused")
        if st == pb.TRANSFER_END:
            return bytes(buf)
    return None


__all__ = [
    "ALLOWED",
    "HELPERS_MODULE",
    "LEROBOT_COMMIT",
    "RemotePolicyConfig",
    "RemotePolicyError",
    "RestrictedUnpickler",
    "TimedAction",
    "TimedObservation",
    "UnsafePayloadError",
    "WirePickler",
    "action_rows",
    "dumps",
    "join",
    "loads",
    "split",
]
