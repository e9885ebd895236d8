"""Data-parallel training of one stage on several replicas (torch.distributed DDP).

    u2rle train --stage initial --data synthetic:n=16,seed=0 --width 128 --replicas 2 --epochs 1 --out runs/dp
    torchrun --nproc-per-node 2 -m u2rle.cli train ... --replicas 2 --out runs/dp   # the same, launched by torchrun

``replicas: N`` (:class:`u2rle.train.TrainConfig`) trains one stage on ``N`` processes
that follow one worker's recipe:

* **Batch and learning rate.** ``optim.batch_size`` is the *global* batch: each replica
  takes ``batch_size / N`` panoramas a step (``batch_size`` must be a multiple of ``N``)
  and DDP averages the gradients, so a step takes the gradient of the same global batch
  and ``optim.lr``, warm-up and schedule stay as written (same steps per epoch).
* **Shards.** Every replica draws one worker's batches of the epoch (a loader over the
  indices with the one-worker loader's generator, ``seed * 1_000_003 + epoch``) and takes
  its part of each (:meth:`Replica.shard`), so global batch ``k`` holds exactly the
  panoramas of one worker's batch ``k``. (``DistributedSampler`` would not: it draws its
  own permutation and deals the panoramas out by stride.) A last batch that splits
  unevenly is weighted by each part's size, so its gradient is the global batch's too; one
  smaller than ``N`` repeats the epoch's first panoramas. Augmentation is a function of
  ``(seed, epoch, index)`` (:mod:`u2rle.data.targets`), so it is unchanged.
* **Batch norm** normalises with the statistics of the global batch: ``SyncBatchNorm``
  on CUDA (NCCL). On the CPU (gloo) torch 2.13's ``SyncBatchNorm`` refuses CPU tensors
  (its kernels ``batch_norm_stats`` and the rest exist for CUDA only), so
  :class:`ReplicaBatchNorm` computes the same mean and variance with
  autograd-aware all-reduces. Running statistics use the global count (unbiased
  variance), as one worker's BatchNorm does. It all-reduces once a layer each way (sums
  and sums of squares in one message), since each collective makes the replicas wait.
* **Sums on one host** (CPU replicas this module spawns): the batch-norm messages, DDP's
  gradient buckets (a DDP communication hook) and :meth:`Replica.sum` go through shared
  memory (:class:`u2rle.hostreduce.HostReducer`), not gloo's loopback TCP; gloo still joins
  the group, broadcasts the initial weights and runs the barriers and gathers.
* **Dropout** draws per replica: each replica reseeds torch at the start of an epoch from
  ``(seed, epoch, rank)``, so a resumed run repeats an uninterrupted one.
* **Rank 0 writes**: ``config.yaml``, checkpoints, ``metrics.json``, the ``report`` calls
  (and so the stage cache entries of a sweep) and validation; the others wait for it in
  their next collective. Resume reads ``last.pt`` on every replica.

Launch: rank 0 is the calling process (the ``report`` callable, the selector and the
progress bar stay where they are); ranks ``1..N-1`` are spawned processes
(``torch.multiprocessing``, ``spawn``) that join through a ``TCPStore`` rank 0 opens on a
free port of 127.0.0.1. gloo on the CPU, NCCL on CUDA with replica ``r`` on ``cuda:r``.
On the CPU each replica runs ``torch.get_num_threads() // N`` threads of the caller (at
least one). A replica stops with its parent (it polls the parent's pid), and a failing
replica's traceback is raised in the caller. When ``torchrun`` started the processes
(``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` in the environment, ``WORLD_SIZE == N``)
every process is a replica and nothing is spawned.
"""

from __future__ import annotations

import datetime
import os
import threading
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from u2rle.hostreduce import HostReducer
from u2rle.runtime import resolve_device

__all__ = ["Replica", "ReplicaBatchNorm", "ReplicaFailed", "all_reduce_sum_", "convert_batchnorm", "launch",
           "one_worker_batches", "set_host_reducer"]

LOOPBACK = "127.0.0.1"
# a collective waits this long for a slow peer (rank 0 validating an epoch) before failing
TIMEOUT = datetime.timedelta(hours=1)
PARENT_POLL_S = 1.0
# the shared-memory reducer of this process's group (CPU replicas spawned on one host), else None
_host: HostReducer | None = None


class ReplicaFailed(RuntimeError):
    """A spawned replica raised; the message holds its traceback."""


def set_host_reducer(host: HostReducer | None) -> None:
    """Route this process's replica sums (batch norm, DDP's gradients, :meth:`Replica.sum`)
    through ``host``, already bound to this process's rank; ``None``: through the process group."""
    global _host
    _host = host


def all_reduce_sum_(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over the process group in place: through shared memory between CPU
    replicas spawned on one host (:mod:`u2rle.hostreduce`), else ``dist.all_reduce``."""
    if _host is not None:
        return _host.all_reduce_(t)
    dist.all_reduce(t)
    return t


def _host_gradient_hook(reducer, bucket):  # DDP checks the annotations: none, or evaluated ones
    """DDP's gradient average (sum, then divide by the group size) through the host reducer
    ``reducer``, for the ``dist.GradBucket`` ``bucket``."""
    buf = reducer.all_reduce_(bucket.buffer()).div_(reducer.world)
    fut: torch.futures.Future = torch.futures.Future()
    fut.set_result(buf)
    return fut


# --------------------------------------------------------------------------------------
# Batch norm over the global batch on the CPU
# --------------------------------------------------------------------------------------
class _AllReduceSum(torch.autograd.Function):
    """Sum over the process group; the gradient of each replica's input is the sum of
    every replica's output gradient (the output is shared, so each one depends on all)."""

    @staticmethod
    def forward(ctx, t: torch.Tensor) -> torch.Tensor:
        return all_reduce_sum_(t.clone())

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return all_reduce_sum_(grad.clone())


class ReplicaBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm (any ``(B, C, ...)`` input) whose training statistics are those of the
    global batch across the process group: the CPU/gloo counterpart of ``SyncBatchNorm``.

    One all-reduce a layer forward and one backward: each replica's per-channel ``sum(x)``,
    ``sum(x^2)`` (accumulated in float64, so ``var = E[x^2] - mean^2`` loses nothing to
    cancellation at these sizes) and count are summed over the group in one message, whose
    backward all-reduces their gradients, so the gradient is that of the global batch too.
    Every collective is a point where the replicas wait for each other, so there is one per
    direction, not one per statistic. The normalisation is one fused pass,
    ``x * scale + shift`` with ``scale = weight / sqrt(var + eps)``.
    Eval mode (or no process group) is plain BatchNorm with the running statistics.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(x)
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        c = x.shape[1]
        dims = [0, *range(2, x.dim())]
        shape = [1, c] + [1] * (x.dim() - 2)
        xf = x.float()
        s1 = xf.sum(dims, dtype=torch.float64)
        s2 = (xf * xf).sum(dims, dtype=torch.float64)
        local = torch.cat([s1, s2, s1.new_tensor([x.numel() // c])])
        total = _AllReduceSum.apply(local)  # (2 C + 1,) sums over every replica
        n = float(total[-1].detach())
        mean64 = total[:c] / n
        var64 = (total[c:2 * c] / n - mean64 * mean64).clamp_min(0.0)  # biased, as normalisation uses
        mean, var = mean64.float(), var64.float()
        scale = torch.rsqrt(var + self.eps)
        if self.affine:
            scale = scale * self.weight
        shift = -mean * scale
        if self.affine:
            shift = shift + self.bias
        y = torch.addcmul(shift.view(shape), xf, scale.view(shape))
        if self.track_running_stats:
            self._update_running(mean.detach(), var.detach(), n)
        return y.to(x.dtype)

    @torch.no_grad()
    def _update_running(self, mean: torch.Tensor, var: torch.Tensor, n: float) -> None:
        self.num_batches_tracked.add_(1)
        factor = (1.0 / float(self.num_batches_tracked)) if self.momentum is None else self.momentum
        self.running_mean.mul_(1 - factor).add_(mean, alpha=factor)
        self.running_var.mul_(1 - factor).add_(var * (n / max(n - 1.0, 1.0)), alpha=factor)


def convert_batchnorm(module: nn.Module, cuda: bool) -> nn.Module:
    """Every BatchNorm of ``module`` made global-batch: ``SyncBatchNorm`` on CUDA, else
    :class:`ReplicaBatchNorm`. In place below the root (the same parameters and buffers,
    the same ``state_dict`` keys); returns the root (a new one only if it is a BatchNorm)."""
    if cuda:
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, ReplicaBatchNorm):
        new = ReplicaBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                               module.track_running_stats)
        if module.affine:
            new.weight, new.bias = module.weight, module.bias
        if module.track_running_stats:
            new.running_mean, new.running_var = module.running_mean, module.running_var
            new.num_batches_tracked = module.num_batches_tracked
        new.train(module.training)
        return new
    for name, child in module.named_children():
        module.add_module(name, convert_batchnorm(child, cuda))
    return module


# --------------------------------------------------------------------------------------
# One replica's view of the group
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Replica:
    """Rank, group size and device of one training process (``world_size == 1``: no group)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def wrap(self, model: nn.Module) -> nn.Module:
        """The module to train: ``model`` itself for one replica, else global-batch BatchNorm
        (converted in place) under DDP. Save, validate and load through ``model``."""
        if self.world_size == 1:
            return model
        cuda = self.device.type == "cuda"
        model = convert_batchnorm(model, cuda)
        # the statistics are global, so every replica holds the same buffers: synced once at
        # construction (rank 0's), never again each forward
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[self.device.index] if cuda else None,
                                                  forward_sync_buffers=False)
        if _host is not None and not cuda:  # the gradients go through shared memory too
            ddp.register_comm_hook(_host, _host_gradient_hook)
        return ddp

    def shard(self, batches: list[list[int]]) -> list[list[int]]:
        """This replica's part of each global batch (one worker's batches, in order).

        Batch ``k`` is split in ``world_size`` consecutive parts (sizes differing by at most
        one); a last batch smaller than ``world_size`` is padded with the epoch's first
        panoramas, so that every replica has a part.
        """
        first = [i for b in batches for i in b][: self.world_size]
        out = []
        for b in batches:
            b = b + first[: max(0, self.world_size - len(b))]
            k, extra = divmod(len(b), self.world_size)
            start = self.rank * k + min(self.rank, extra)
            out.append(b[start:start + k + (self.rank < extra)])
        return out

    def global_mean(self, values: torch.Tensor, n: int) -> tuple[torch.Tensor, float]:
        """The global batch's mean of per-replica means ``values`` over ``n`` panoramas, and
        the factor that makes this replica's loss count by its panoramas under DDP's
        gradient average (``n * world_size / N``; 1 when the parts are equal). One
        all-reduce; ``(values, 1.0)`` for one replica."""
        if self.world_size == 1:
            return values, 1.0
        total = self.sum(torch.cat([values.detach().double() * n, values.new_tensor([n], dtype=torch.float64)]))
        count = float(total[-1])
        return (total[:-1] / count).to(values.dtype), n * self.world_size / count

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.world_size == 1:
            return t
        return all_reduce_sum_(t.detach().clone())

    def seed_epoch(self, seed: int, epoch: int) -> None:
        """Per-replica torch draws (dropout) for an epoch; one replica keeps its stream."""
        if self.world_size > 1:
            torch.manual_seed((seed * 1_000_003 + epoch) * 1009 + self.rank)


def one_worker_batches(n: int, batch_size: int, generator: torch.Generator) -> list[list[int]]:
    """The index batches a shuffling one-worker loader with ``generator`` yields over ``n``
    panoramas: the same loader over ``range(n)``, so the same draws, whatever its internals."""
    from torch.utils.data import DataLoader

    return [b.tolist() for b in DataLoader(range(n), batch_size=batch_size, shuffle=True, generator=generator)]


# --------------------------------------------------------------------------------------
# Launch
# --------------------------------------------------------------------------------------
def launch(fn: Callable[..., Any], replicas: int, device: str, args: tuple = (),
           main_only: dict[str, Any] | None = None) -> Any:
    """Run ``fn(replica, *args, **main_only)`` on rank 0 (this process) and
    ``fn(replica, *args)`` on ranks ``1..replicas-1``; returns rank 0's result.

    ``fn`` and ``args`` must pickle (a module-level function, plain data): the spawned
    replicas get them; ``main_only`` (callables, open objects) stays in this process.
    """
    main_only = main_only or {}
    if replicas < 1:
        raise ValueError(f"replicas must be >= 1, got {replicas}")
    if replicas == 1:
        return fn(Replica(0, 1, resolve_device(device)), *args, **main_only)
    backend, devices = _plan(replicas, device)
    if _under_torchrun(replicas):
        return _run_torchrun(fn, backend, devices, args, main_only)
    return _run_spawned(fn, replicas, backend, devices, args, main_only)


def _plan(replicas: int, device: str) -> tuple[str, list[str]]:
    dev = resolve_device(device)
    if dev.type == "cpu":
        return "gloo", ["cpu"] * replicas
    if dev.type != "cuda":
        raise ValueError(f"replicas > 1 run on the CPU (gloo) or CUDA (NCCL), not on {dev.type}")
    if dev.index not in (None, 0):
        raise ValueError(f"with replicas > 1 give device 'cuda' or 'auto' (replica r runs on cuda:r), not {device!r}")
    if torch.cuda.device_count() < replicas:
        raise ValueError(f"replicas {replicas} need {replicas} GPUs, {torch.cuda.device_count()} visible")
    return "nccl", [f"cuda:{r}" for r in range(replicas)]


def _under_torchrun(replicas: int) -> bool:
    if not all(k in os.environ for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")):
        return False
    world = int(os.environ["WORLD_SIZE"])
    if world != replicas:
        raise ValueError(f"torchrun started {world} processes but the config asks for replicas {replicas}")
    return True


def _join(rank: int, world: int, backend: str, device: str, store: Any | None,
          host: HostReducer | None = None) -> Replica:
    set_host_reducer(host)
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if store is None:  # torchrun's environment
        dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world, timeout=TIMEOUT)
    else:
        dist.init_process_group(backend, store=store, rank=rank, world_size=world, timeout=TIMEOUT)
    return Replica(rank, world, dev)


def _run_torchrun(fn, backend: str, devices: list[str], args: tuple, main_only: dict[str, Any]) -> Any:
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    replica = _join(rank, len(devices), backend, devices[local], None)
    try:
        return fn(replica, *args, **(main_only if rank == 0 else {}))
    finally:
        dist.destroy_process_group()


def _run_spawned(fn, replicas: int, backend: str, devices: list[str], args: tuple,
                 main_only: dict[str, Any]) -> Any:
    import torch.multiprocessing as mp

    threads = max(1, torch.get_num_threads() // replicas) if backend == "gloo" else torch.get_num_threads()
    store = dist.TCPStore(LOOPBACK, 0, replicas, is_master=True, timeout=TIMEOUT, wait_for_workers=False)
    ctx = mp.get_context("spawn")
    errors = ctx.SimpleQueue()
    host = _host_reducer(replicas, ctx) if backend == "gloo" else None
    procs = [ctx.Process(target=_replica_main, name=f"u2rle-replica-{rank}",
                         args=(fn, args, rank, replicas, backend, devices[rank], store.port, threads, errors,
                               os.getpid(), host))
             for rank in range(1, replicas)]
    for p in procs:
        p.start()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if host is not None:
            host.bind(0, alive=lambda: all(p.is_alive() for p in procs))
        replica = _join(0, replicas, backend, devices[0], store, host)
        try:
            result = fn(replica, *args, **main_only)
        except Exception as exc:
            failed = _child_error(errors, procs, wait_s=5.0)
            if failed is not None and type(exc).__name__ != failed[1]:
                raise ReplicaFailed(f"replica {failed[0]} failed:\n{failed[2]}") from exc
            raise
        for p in procs:
            p.join()
        failed = _child_error(errors, procs, wait_s=0.0)
        if failed is not None or any(p.exitcode for p in procs):
            raise ReplicaFailed(f"replica {failed[0]} failed:\n{failed[2]}" if failed else
                                f"replica exit codes {[p.exitcode for p in procs]}")
        return result
    finally:
        torch.set_num_threads(before)
        _leave()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)


def _host_reducer(replicas: int, ctx) -> HostReducer | None:
    """Shared memory for the CPU replicas' sums (gloo still joins them and broadcasts); where
    none can be had (a full or missing ``/dev/shm``), every sum goes over gloo instead."""
    try:
        return HostReducer(replicas, ctx, timeout_s=TIMEOUT.total_seconds())
    except (OSError, RuntimeError) as exc:
        warnings.warn(f"replicas: no shared memory for the sums ({exc}); they go over gloo", stacklevel=3)
        return None


def _child_error(errors, procs, wait_s: float) -> tuple[int, str, str] | None:
    """The first (rank, exception name, traceback) a replica reported, waiting up to ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        if not errors.empty():
            return errors.get()
        if time.monotonic() >= deadline or all(not p.is_alive() for p in procs):
            return errors.get() if not errors.empty() else None
        time.sleep(0.05)


def _exit_with_parent(parent: int) -> None:
    """Stop this replica when the process that spawned it is gone (a killed trial)."""

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(PARENT_POLL_S)

    threading.Thread(target=watch, name="u2rle-parent-watch", daemon=True).start()


def _replica_main(fn, args: tuple, rank: int, world: int, backend: str, device: str, port: int, threads: int,
                  errors, parent: int, host: HostReducer | None = None) -> None:
    _exit_with_parent(parent)
    torch.set_num_threads(threads)
    try:
        store = dist.TCPStore(LOOPBACK, port, world, is_master=False, timeout=TIMEOUT)
        replica = _join(rank, world, backend, device, store, host.bind(rank) if host is not None else None)
        fn(replica, *args)
    except BaseException as exc:
        errors.put((rank, type(exc).__name__, traceback.format_exc()))
        raise SystemExit(1) from None
    finally:
        _leave()


def _leave() -> None:
    set_host_reducer(None)
    if dist.is_initialized():
        dist.destroy_process_group()
