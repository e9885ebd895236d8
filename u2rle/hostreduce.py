"""Sum all-reduce between the CPU replicas of one host, through shared memory.

gloo reduces over TCP, even between processes of one machine: every collective is a few
loopback round trips (about 2 ms for a batch norm's 129 values on a small virtual machine)
and the gradients cross the kernel twice. Data-parallel training on the CPU makes about
two collectives a batch-norm layer a step, each a point where the replicas wait for each
other, so on a host that is what their speedup goes to (``docs/speed.md``). Replicas that
:func:`u2rle.distributed.launch` spawns on one host reduce through a shared buffer instead:

* each replica copies its tensor into its own slot of a shared buffer, the replicas meet at
  a barrier (one semaphore per ordered pair of replicas: a post by each, an acquire from
  each, microseconds), and every replica sums the slots in rank order ``((s0 + s1) + s2)
  ...``, so all of them hold the same bits, as after gloo's all-reduce;
* two sets of slots alternate, so one barrier an operation suffices: a replica can only
  write a set again after every replica has passed the next barrier, and so has read it;
* a tensor larger than a slot goes through in slot-sized chunks, one barrier each.

The semaphores are created before the replicas are spawned and travel with them, so
processes started by anything else (``torchrun``) keep gloo. A peer that died is noticed
within a second at the next barrier (``alive``), not after the collective timeout.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["HostReducer"]

# 1 M float32 values a chunk; 2 sets x N slots of it in shared memory (16 MiB for two replicas,
# well inside a container's default 64 MiB /dev/shm)
SLOT_BYTES = 4 << 20


class HostReducer:
    """Shared-memory sum all-reduce among ``world`` processes of one host.

    Build it in the launching process with a ``multiprocessing`` context (the one that
    spawns the replicas), pass it to each replica, and call :meth:`bind` there with the
    replica's rank before the first :meth:`all_reduce_`.
    """

    def __init__(self, world: int, ctx: Any, slot_bytes: int = SLOT_BYTES, timeout_s: float = 3600.0) -> None:
        if world < 2:
            raise ValueError(f"a host reducer needs at least 2 processes, got {world}")
        if slot_bytes <= 0 or slot_bytes % 8:
            raise ValueError(f"slot_bytes must be a positive multiple of 8, got {slot_bytes}")
        self.world, self.slot_bytes, self.timeout_s = world, slot_bytes, timeout_s
        self.buf = torch.zeros(2, world, slot_bytes, dtype=torch.uint8).share_memory_()
        # sems[i][j]: posted by i for j at each barrier (a FIFO per ordered pair, so any N works)
        self.sems = [[ctx.Semaphore(0) if i != j else None for j in range(world)] for i in range(world)]
        self.rank: int | None = None
        self.alive: Callable[[], bool] = lambda: True
        self._ops = 0

    def bind(self, rank: int, alive: Callable[[], bool] | None = None) -> HostReducer:
        """This process is replica ``rank``; ``alive()`` (optional) says whether its peers
        still run, asked while a barrier waits."""
        if not 0 <= rank < self.world:
            raise ValueError(f"rank {rank} outside 0..{self.world - 1}")
        self.rank, self._ops = rank, 0
        if alive is not None:
            self.alive = alive
        return self

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["alive"] = None  # the launcher's closure stays with it
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.alive = lambda: True

    def all_reduce_(self, t: torch.Tensor) -> torch.Tensor:
        """Sum ``t`` over the replicas, in place (every replica gets the same values); returns ``t``."""
        if self.rank is None:
            raise RuntimeError("HostReducer.bind(rank) was not called in this process")
        if t.device.type != "cpu":
            raise ValueError(f"a host reducer sums CPU tensors, got one on {t.device}")
        flat = t.view(-1) if t.is_contiguous() else t.contiguous().view(-1)
        chunk = self.slot_bytes // flat.element_size()
        for start in range(0, flat.numel(), chunk):
            part = flat[start:start + chunk]
            k = part.numel()
            slots = [self.buf[self._ops % 2, r].view(flat.dtype)[:k] for r in range(self.world)]
            self._ops += 1
            slots[self.rank].copy_(part)
            self._barrier()
            torch.add(slots[0], slots[1], out=part)
            for s in slots[2:]:
                part.add_(s)
        if flat.data_ptr() != t.data_ptr():
            t.copy_(flat.view_as(t))
        return t

    def _barrier(self) -> None:
        me = self.rank
        for j in range(self.world):
            if j != me:
                self.sems[me][j].release()
        deadline = time.monotonic() + self.timeout_s
        for i in range(self.world):
            if i == me:
                continue
            while not self.sems[i][me].acquire(timeout=1.0):
                if not self.alive():
                    raise RuntimeError(f"replica {me}: a peer replica stopped during an all-reduce")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"replica {me}: replica {i} did not reach the all-reduce in "
                                       f"{self.timeout_s:.0f} s")
