"""Where data-parallel training on the CPU loses its speedup: one training step of the
initial stage (ResNet-18 + CPHC, 128x256, global batch 8, one thread a process), timed
in separate configurations of the same step:

    python benchmarks/diagnose_replicas.py [--rounds 2] [--out FILE]

- ``1 process``: one worker, batch 8 (the reference);
- ``2 processes, no collective``: two independent workers of batch 4 (the machine's own
  ceiling for this step: no communication at all);
- ``+ global batch norm``: the same two workers with every BatchNorm made global-batch
  (:class:`u2rle.distributed.ReplicaBatchNorm`: one all-reduce a layer each way);
- ``+ DDP gradients, local batch norm``: gradient averaging (DDP over gloo) with each
  worker's own batch-norm statistics;
- ``+ both, over gloo``: global batch norm and DDP, every sum over gloo's loopback TCP;
- ``+ both, sums through shared memory``: what ``replicas: 2`` runs
  (:class:`u2rle.hostreduce.HostReducer` for the batch-norm sums and DDP's gradients).

Prints the median step time of each (rounds alternate the configurations) and the
samples/s ratio to the reference; ``--out`` writes the rows as JSON. A diagnosis, not a
headline record: ``bench_models.py replicas`` measures ``train_replicas_speedup/2``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from pipelines.mlflow_server import free_port
from u2rle.distributed import Replica, convert_batchnorm, set_host_reducer
from u2rle.hostreduce import HostReducer
from u2rle.model import build_model

GLOBAL_BATCH = 8
CONFIGS = [  # (label, processes, global batch norm, DDP, sums through shared memory)
    ("1 process", 1, False, False, False),
    ("2 processes, no collective", 2, False, False, False),
    ("+ global batch norm", 2, True, False, False),
    ("+ DDP gradients, local batch norm", 2, False, True, False),
    ("+ both, over gloo", 2, True, True, False),
    ("+ both, sums through shared memory (replicas: 2)", 2, True, True, True),
]


def _step_time(model: torch.nn.Module, x: torch.Tensor, steps: int) -> float:
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    times = []
    for _ in range(steps + 1):  # the first step warms up the allocator and oneDNN
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        out = model(x)
        sum(v.float().mean() for v in out.values() if torch.is_tensor(v)).backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    rest = sorted(times[1:])
    return rest[len(rest) // 2]


def _worker(rank: int, world: int, global_bn: bool, ddp: bool, host: HostReducer | None, port: int, steps: int,
            out) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = build_model(stage="initial", backbone="resnet18", compression="cphc").train()
    x = torch.rand(GLOBAL_BATCH // world, 3, 128, 256)
    if global_bn or ddp:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
        dist.init_process_group("gloo", rank=rank, world_size=world)
        set_host_reducer(host.bind(rank) if host is not None else None)
        if global_bn and ddp:  # what replicas: N trains (Replica.wrap: the shared-memory hook when a reducer is set)
            model = Replica(rank, world).wrap(model)
        elif global_bn:
            model = convert_batchnorm(model, cuda=False)
        elif ddp:
            model = torch.nn.parallel.DistributedDataParallel(model, forward_sync_buffers=False)
        dist.barrier()
    out.put(_step_time(model, x, steps))
    if dist.is_initialized():
        dist.destroy_process_group()


def measure(world: int, global_bn: bool, ddp: bool, shared: bool, steps: int) -> float:
    """The slowest process's median step time (s): the step is as slow as its slowest replica."""
    ctx = mp.get_context("spawn")
    out, port = ctx.Queue(), free_port()
    host = HostReducer(world, ctx) if shared else None
    procs = [ctx.Process(target=_worker, args=(r, world, global_bn, ddp, host, port, steps, out))
             for r in range(world)]
    for p in procs:
        p.start()
    times = [out.get(timeout=900) for _ in procs]
    for p in procs:
        p.join()
    return max(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    times: dict[str, list[float]] = {label: [] for label, *_ in CONFIGS}
    for _ in range(args.rounds):
        for label, world, global_bn, ddp, shared in CONFIGS:
            times[label].append(measure(world, global_bn, ddp, shared, args.steps))
    ref = sorted(times[CONFIGS[0][0]])[len(times[CONFIGS[0][0]]) // 2]
    rows = []
    print("| configuration | step (s), median | samples/s over 1 process |\n|---|---:|---:|")
    for label, *_ in CONFIGS:
        t = sorted(times[label])[len(times[label]) // 2]
        rows.append({"configuration": label, "step_s": t, "rounds_s": times[label], "speedup": ref / t})
        print(f"| {label} | {t:.2f} | {ref / t:.2f}× |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
