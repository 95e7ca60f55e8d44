"""Training across processes: the process group that ``torchrun`` describes, and the shard of a
batch that each process trains on.

``torchrun`` (``python -m torch.distributed.run``) starts one process per rank and tells each
its place through the environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
``MASTER_PORT``); :func:`process_group` joins the group from there (``env://``) for a block of
code. The backend is NCCL where every local rank has a GPU of its own, else gloo (CPU).

Without that environment (a plain ``python`` or ``patchmon train``) nothing is joined and
:func:`current_world` is one process of rank 0: the single-process path runs unchanged.
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.distributed as dist

from patchmon.errors import ConfigError

TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
"""What ``torchrun`` sets in each process it starts (env://)."""

GROUP_TIMEOUT = datetime.timedelta(hours=4)
"""How long a rank waits at a collective: the others may be encoding a large D_train (rank 0
fills the latent cache while the others wait)."""


@dataclass(frozen=True)
class World:
    """This process's place among ``size`` training processes; ``device`` is where its model
    and batches live (``cpu`` with gloo, ``cuda:<local_rank>`` with NCCL)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and progress."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def env_world(environ: dict[str, str] | None = None) -> World | None:
    """The :class:`World` that torchrun's variables in ``environ`` (default ``os.environ``)
    describe, or None when none is set. A half-set environment or a bad value is a
    :class:`~patchmon.errors.ConfigError` naming what is missing."""
    env = os.environ if environ is None else environ
    have = [k for k in TORCHRUN_ENV if env.get(k)]
    if not have:
        return None
    missing = [k for k in TORCHRUN_ENV if k not in have]
    if missing:
        raise ConfigError(
            f"the torchrun environment is half set: {', '.join(have)} present but "
            f"{', '.join(missing)} missing; start with `python -m torch.distributed.run` (or "
            "`patchmon train --nproc N`), or unset them for one process"
        )
    try:
        rank, size, local = (int(env[k]) for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"))
    except ValueError:
        raise ConfigError(
            f"RANK, WORLD_SIZE and LOCAL_RANK must be integers; got {env['RANK']!r}, "
            f"{env['WORLD_SIZE']!r}, {env['LOCAL_RANK']!r}"
        ) from None
    if not (size >= 1 and 0 <= rank < size and 0 <= local <= rank):
        raise ConfigError(
            f"RANK {rank}, LOCAL_RANK {local} and WORLD_SIZE {size} do not fit together "
            "(0 ≤ LOCAL_RANK ≤ RANK < WORLD_SIZE)"
        )
    return World(rank, size, local)


def backend_for(world: World) -> str:
    """``"nccl"`` where CUDA has a GPU for every local rank, else ``"gloo"``."""
    local_size = int(os.environ.get("LOCAL_WORLD_SIZE", world.size))
    if torch.cuda.is_available() and torch.cuda.device_count() >= local_size:
        return "nccl"
    return "gloo"


def current_world() -> World:
    """The group this process has joined (:func:`process_group`), else one process (also for
    a group of one: the single-process path, on CPU)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return World()
    rank, size = dist.get_rank(), dist.get_world_size()
    local = int(os.environ.get("LOCAL_RANK", rank))
    device = f"cuda:{local}" if dist.get_backend() == "nccl" else "cpu"
    return World(rank, size, local, device)


@contextlib.contextmanager
def process_group(environ: dict[str, str] | None = None) -> Iterator[World]:
    """Join the process group torchrun's environment describes for the block and leave it
    after; yields this process's :class:`World`. Without torchrun's environment, or with one
    process, nothing is joined (the single-process path); inside a group already joined it
    yields that group's world and leaves it joined."""
    if dist.is_available() and dist.is_initialized():
        yield current_world()
        return
    world = env_world(environ)
    if world is None or not world.distributed:
        yield World()
        return
    backend = backend_for(world)
    if backend == "nccl":
        torch.cuda.set_device(world.local_rank)
    dist.init_process_group(backend, init_method="env://", timeout=GROUP_TIMEOUT)
    try:
        yield current_world()
    finally:
        dist.destroy_process_group()


def rank_shard(rows: npt.NDArray[np.int64], world: World) -> npt.NDArray[np.int64]:
    """This rank's disjoint, contiguous part of one global batch ``rows`` (sizes differ by at
    most one; a rank may get none when the batch has fewer rows than processes)."""
    if not world.distributed:
        return rows
    return np.array_split(rows, world.size)[world.rank]


def all_sum(values: list[float], world: World) -> list[float]:
    """The element-wise sum of ``values`` over every rank (each rank gets it)."""
    if not world.distributed:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=world.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def any_rank(flag: bool, world: World) -> bool:
    """True on every rank when ``flag`` is True on any (so all stop at the same step)."""
    if not world.distributed:
        return flag
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=world.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def from_main(obj: Any, world: World) -> Any:
    """Rank 0's ``obj`` on every rank (the others' ``obj`` is ignored)."""
    if not world.distributed:
        return obj
    box = [obj if world.main else None]
    dist.broadcast_object_list(box, src=0, device=torch.device(world.device))
    return box[0]


def barrier(world: World) -> None:
    if world.distributed:
        dist.barrier()


__all__ = [
    "GROUP_TIMEOUT",
    "TORCHRUN_ENV",
    "World",
    "all_sum",
    "any_rank",
    "backend_for",
    "barrier",
    "current_world",
    "env_world",
    "from_main",
    "process_group",
    "rank_shard",
]
