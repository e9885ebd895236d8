"""The paper's training recipe measured on a GPU: training and loader throughput, memory,
two-stage inference, with and without ``torch.compile``.

    python benchmarks/gpu_check.py [--steps 30] [--workers 12] [--compile auto|on|off]
    python benchmarks/gpu_check.py --tiny          # CPU smoke run (seconds; the test suite)

Training: ResNet-50 + CPHC, 512x1024, batch 40, bf16 autocast, channels-last, Adam, the
initial stage's loss, synthetic panoramas rendered by the project's ``DataLoader`` with
``--workers`` processes (u2rle's own training helpers, so this is the code the sweep
runs). Measured after ``--warmup`` steps: training samples/s (steps x batch / time, the
device synchronised), the loader alone (samples/s), the fraction of the training time
spent waiting for data, the peak device memory, and inference panoramas/s of both stages
(two forward passes, bf16, channels-last, batch ``--infer-batch``). ``--compile auto``
tries ``torch.compile`` on CUDA and keeps it (``compile_kept``) where it trains faster.

Without CUDA (and without ``--tiny``) every GPU record is written with value ``null`` and
``"status": "not measured (no CUDA device)"``: nothing is estimated.

Several GPUs (``--replicas N``, default every visible GPU): the same recipe trained by
``u2rle.train.train`` with ``replicas: 1`` and ``replicas: N`` (DDP, NCCL, one GPU a
replica, SyncBatchNorm), the same global batch, two epochs of ``--replica-steps`` steps; the
last epoch's training loop is timed. Records ``gpu_train_replicas_samples_per_s/{1,N}`` and
``gpu_train_replicas_speedup/N``; "not measured" with fewer than two GPUs.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import sys
import time
from pathlib import Path
from typing import Any

from common import emit, peak_rss_gb, record

NAMES = ("gpu_train_samples_per_s", "gpu_loader_samples_per_s", "gpu_loader_wait_frac", "gpu_peak_memory_gb",
         "gpu_two_stage_infer_panos_per_s")
UNITS = ("samples/s", "samples/s", "fraction", "GB", "panos/s")


def _config(args):
    from u2rle.model import ModelConfig
    from u2rle.train import OptimConfig, TrainConfig

    if args.tiny:
        model = ModelConfig(stage="initial", backbone="resnet18", compression="cphc", rnn_hidden=32, rnn_layers=1)
        width, batch = 128, 2
    else:
        model = ModelConfig(stage="initial", backbone="resnet50", compression="cphc")
        width, batch = args.width, args.batch_size
    n = batch * (args.warmup + args.steps + 2)
    return TrainConfig(stage="initial", data=f"synthetic:n={n},seed=0,val_size=1,test_size=1", width=width,
                       model=model, optim=dataclasses.replace(OptimConfig(), batch_size=batch),
                       precision="bf16", channels_last=True, device=args.device, workers=args.workers)


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _loader_rate(cfg, ds, device, batches: int) -> float:
    """Samples/s of the DataLoader alone (after its first batch: worker start-up excluded)."""
    from u2rle.distributed import Replica
    from u2rle.train import _loader

    it = iter(_loader(ds, cfg, epoch=0, replica=Replica(device=device)))  # one process: the training loader
    next(it)
    t0, n = time.perf_counter(), 0
    for batch in itertools.islice(it, batches):
        n += len(batch["image"])
    return n / (time.perf_counter() - t0)


def _train_rate(cfg, ds, device, model, steps: int, warmup: int) -> dict[str, float]:
    """Training samples/s over ``steps`` steps after ``warmup``; the share spent waiting for data."""
    import torch

    from u2rle.distributed import Replica
    from u2rle.runtime import autocast_context
    from u2rle.train import _loader, _loss, _to_device

    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    model.train()

    def batches():
        for epoch in itertools.count():
            yield from _loader(ds, cfg, epoch=epoch, replica=Replica(device=device))

    it = batches()
    wait, t0, n = 0.0, 0.0, 0
    for i in range(warmup + steps):
        if i == warmup:
            _sync(device)
            t0, wait, n = time.perf_counter(), 0.0, 0
        tw = time.perf_counter()
        batch = next(it)
        wait += time.perf_counter() - tw
        batch.pop("skipped", None)
        batch = _to_device(batch, device, cfg.channels_last)
        with autocast_context(device, cfg.precision):
            pred = model(batch["image"])
        loss, _ = _loss(cfg, pred, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        n += len(batch["image"])
    _sync(device)
    dt = time.perf_counter() - t0
    return {"samples_per_s": n / dt, "wait_frac": wait / dt, "seconds": dt}


def _infer_rate(cfg, device, batch: int, iters: int, compile_model: bool) -> float:
    """Panoramas/s of both stages' forward passes (bf16, channels-last), random weights."""
    import torch

    from u2rle.model import build_model
    from u2rle.runtime import autocast_context

    models = []
    for stage in ("initial", "refine"):
        m = build_model(dataclasses.replace(cfg.model, stage=stage)).to(device).eval()
        m = m.to(memory_format=torch.channels_last)
        models.append(torch.compile(m) if compile_model else m)
    x = torch.rand(batch, 3, cfg.width // 2, cfg.width, device=device).contiguous(memory_format=torch.channels_last)
    with torch.no_grad(), autocast_context(device, cfg.precision):
        for m in models:
            m(x)
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(iters):
            for m in models:
                m(x)
        _sync(device)
    return batch * iters / (time.perf_counter() - t0)


def measure(args) -> list[dict[str, Any]]:
    import torch

    from u2rle.data import open_spec
    from u2rle.data.targets import LayoutTargets
    from u2rle.model import build_model
    from u2rle.runtime import resolve_device, seed_everything

    device = resolve_device("cpu" if args.tiny else args.device)
    if args.tiny:
        torch.set_num_threads(1)  # a smoke run on a shared CPU: no thread oversubscription
    if device.type != "cuda" and not args.tiny:
        cfg_note = {"status": "not measured (no CUDA device)", "recipe": "ResNet-50 + CPHC, 512x1024, batch 40, "
                    "bf16 autocast, channels-last"}
        return [record(n, None, u, cfg_note, status="not measured") for n, u in zip(NAMES, UNITS, strict=True)]
    cfg = _config(args)
    seed_everything(0)
    ds = LayoutTargets(open_spec(cfg.data, split="train"), cfg.width, cfg.augment.build(cfg.stage), seed=0)
    loader = _loader_rate(cfg, ds, device, args.steps)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    tries = {"eager": False}
    if args.compile == "on" or (args.compile == "auto" and device.type == "cuda"):
        tries["compiled"] = True
    train: dict[str, dict[str, float]] = {}
    for label, compiled in tries.items():
        seed_everything(0)
        model = build_model(cfg.model).to(device).to(memory_format=torch.channels_last)
        if compiled:
            model = torch.compile(model)
        train[label] = _train_rate(cfg, ds, device, model, args.steps, args.warmup)
        del model
    best = max(train, key=lambda k: train[k]["samples_per_s"])
    peak = torch.cuda.max_memory_allocated(device) / 1024**3 if device.type == "cuda" else peak_rss_gb()
    infer_batch = 2 if args.tiny else args.infer_batch
    infer = _infer_rate(cfg, device, infer_batch, args.infer_iters, compile_model=best == "compiled")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({os.cpu_count()} cores)"
    conf = {"device": name, "tiny": args.tiny, "backbone": cfg.model.backbone, "compression": cfg.model.compression,
            "input": f"{cfg.width // 2}x{cfg.width}", "batch": cfg.optim.batch_size, "precision": cfg.precision,
            "channels_last": cfg.channels_last, "workers": cfg.workers, "steps": args.steps, "warmup": args.warmup,
            "compile_tried": list(tries), "compile_kept": best == "compiled",
            "train_samples_per_s_by_mode": {k: v["samples_per_s"] for k, v in train.items()},
            "infer_batch": infer_batch, "peak_memory": "torch.cuda.max_memory_allocated (training)"
            if device.type == "cuda" else "peak RSS of this process"}
    values = (train[best]["samples_per_s"], loader, train[best]["wait_frac"], peak, infer)
    suffix = "/tiny-cpu" if args.tiny else ""
    return [record(n + suffix, v, u, conf, status="measured") for n, v, u in zip(NAMES, values, UNITS, strict=True)]


def measure_replicas(args) -> list[dict[str, Any]]:
    """Several GPUs: one stage trained with 1 and N replicas, same global batch (see the docstring)."""
    import tempfile

    import torch

    from u2rle.train import train

    n_gpu = torch.cuda.device_count() if torch.cuda.is_available() else 0
    n = args.replicas or n_gpu
    names = ("gpu_train_replicas_samples_per_s/1", f"gpu_train_replicas_samples_per_s/{max(n, 2)}",
             f"gpu_train_replicas_speedup/{max(n, 2)}")
    if args.tiny or n < 2 or n_gpu < n:
        why = f"not measured ({n_gpu} CUDA device{'s' if n_gpu != 1 else ''}; needs {max(n, 2)})"
        return [record(x, None, u, {"status": why}, status="not measured")
                for x, u in zip(names, ("samples/s", "samples/s", "x"), strict=True)]
    base = _config(args)
    batch = base.optim.batch_size - base.optim.batch_size % n  # a multiple of N: the global batch
    n_train = batch * args.replica_steps
    base = dataclasses.replace(base, data=f"synthetic:n={n_train},seed=0,val_size=1,test_size=1", device="cuda",
                               max_val_samples=1, optim=dataclasses.replace(base.optim, batch_size=batch, epochs=2))
    rates = {}
    with tempfile.TemporaryDirectory(prefix="u2rle-gpu-replicas-") as tmp:
        for k in (1, n):
            res = train(dataclasses.replace(base, replicas=k), Path(tmp) / f"r{k}", progress=False)
            rates[k] = n_train / res.history[-1]["time/train_s"]
    conf = {"devices": [torch.cuda.get_device_name(i) for i in range(n)], "backbone": base.model.backbone,
            "compression": base.model.compression, "input": f"{base.width // 2}x{base.width}", "global_batch": batch,
            "precision": base.precision, "channels_last": base.channels_last, "backend": "nccl",
            "batch_norm": "SyncBatchNorm", "timed": "last epoch's training loop", "train_samples": n_train}
    return [record(names[0], rates[1], "samples/s", {**conf, "replicas": 1}, status="measured"),
            record(names[1], rates[n], "samples/s", {**conf, "replicas": n}, status="measured"),
            record(names[2], rates[n] / rates[1], "x", {**conf, "replicas": n}, status="measured")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="ResNet-18 at 64x128, batch 2, on the CPU (a smoke run)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=40)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--workers", type=int, default=min(12, os.cpu_count() or 1))
    ap.add_argument("--compile", choices=["auto", "on", "off"], default="auto",
                    help="auto: try torch.compile on CUDA and keep it where it trains faster")
    ap.add_argument("--infer-batch", type=int, default=32)
    ap.add_argument("--infer-iters", type=int, default=10)
    ap.add_argument("--replicas", type=int, default=0, help="data-parallel GPUs for the multi-GPU case "
                    "(default: every visible GPU; fewer than 2: not measured)")
    ap.add_argument("--replica-steps", type=int, default=20, help="training steps an epoch in the multi-GPU case")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    emit(measure(args) + measure_replicas(args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
