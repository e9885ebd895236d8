"""Model speed and memory cases (one process per case; ``run_all.py`` runs them all).

    python benchmarks/bench_models.py speed --backbone resnet50 --compression hcm --width 1024
    python benchmarks/bench_models.py two_stage [--checkpoint-dir DIR]
    python benchmarks/bench_models.py train_memory --compression cphc
    python benchmarks/bench_models.py loader
    python benchmarks/bench_models.py model_cost
    python benchmarks/bench_models.py replicas --replicas 2     # data-parallel training, 1 thread a replica
    python benchmarks/bench_models.py efficiency --width 512    # MAC/s of predict and a training step vs matmul peak

Each prints JSON records (name, value, unit, config, env, peak RSS) and writes them to --out.
Times are medians of ``--repeats`` runs after a warm-up; every ratio is taken between
medians measured in the same process, interleaved run by run. ``model_cost`` counts
parameters and multiply-accumulates instead (no timing).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import emit, median, peak_rss_gb, record, timed

from u2rle.losses import initial_loss
from u2rle.model import build_model, count_parameters


def _targets(b: int, w: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "floor": -0.2 - 0.5 * torch.rand(b, w, generator=g),
        "ceil": 0.2 + 0.5 * torch.rand(b, w, generator=g),
        "depth": 1.0 + 4.0 * torch.rand(b, w, generator=g),
        "corner": torch.rand(b, w, generator=g),
        "valid": torch.ones(b, w, dtype=torch.bool),
    }


def case_speed(args) -> list[dict]:
    w, h = args.width, args.width // 2
    model = build_model(stage="initial", backbone=args.backbone, compression=args.compression)
    cfg = {"backbone": args.backbone, "compression": args.compression, "input": f"{h}x{w}", "precision": "fp32",
           "params_m": round(count_parameters(model) / 1e6, 2)}
    x1 = torch.rand(1, 3, h, w)
    x2 = torch.rand(2, 3, h, w)
    tgt = _targets(2, w)

    def fwd():
        model.eval()
        with torch.no_grad():
            model(x1)

    def fwd_bwd():
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _ = initial_loss(model(x2), tgt)
        loss.backward()

    tag = f"{args.backbone}-{args.compression}-{h}x{w}"
    f = timed(fwd, args.repeats)
    fb = timed(fwd_bwd, args.repeats)
    rss = peak_rss_gb()
    return [
        record(f"forward_b1_s/{tag}", median(f), "s", {**cfg, "batch": 1}, runs=f, peak_rss_gb=rss),
        record(f"forward_backward_b2_s/{tag}", median(fb), "s", {**cfg, "batch": 2}, runs=fb, peak_rss_gb=rss),
    ]


def _load_or_build(stage: str, ckpt_dir: Path | None, **kw):
    if ckpt_dir is not None and (ckpt_dir / f"{stage}.pt").is_file():
        from u2rle.train import model_from_checkpoint

        return model_from_checkpoint(ckpt_dir / f"{stage}.pt")[0], "trained"
    torch.manual_seed(0 if stage == "initial" else 1)
    return build_model(stage=stage, **kw).eval(), "random init"


def case_two_stage(args) -> list[dict]:
    """Both CPHC stages + merge vs one HorizonNet-style (ResNet-50 + HCM) forward, 512x1024."""
    from u2rle.merge import MergePolicy
    from u2rle.runtime import autocast_context

    w, h = 1024, 512
    kw = {"backbone": "resnet50", "compression": "cphc"}
    init, source = _load_or_build("initial", args.checkpoint_dir, **kw)
    ref, _ = _load_or_build("refine", args.checkpoint_dir, **kw)
    torch.manual_seed(2)
    hcm = build_model(stage="initial", backbone="resnet50", compression="hcm").eval()
    policy = MergePolicy()
    img, image_source = _panorama(w)
    x = img[None]
    cpu = torch.device("cpu")

    def prep(channels_last):
        y = x.float() / 255.0
        return y.contiguous(memory_format=torch.channels_last) if channels_last else y

    import copy

    layouts = {False: (init, ref, hcm)}
    layouts[True] = tuple(copy.deepcopy(m).to(memory_format=torch.channels_last) for m in layouts[False])

    def two_stage(precision, channels_last):
        m_init, m_ref, _ = layouts[channels_last]

        def run():
            y = prep(channels_last)
            with torch.no_grad(), autocast_context(cpu, precision):
                a = m_init(y)
                b = m_ref(y)
            fl, mask = policy.apply(a["floor"].float().numpy(), b["floor"].float().numpy(),
                                    a["sigma"].float().numpy(), 1.6)
            return fl
        return run

    def single(which, precision, channels_last):
        model = layouts[channels_last][which]

        def run():
            with torch.no_grad(), autocast_context(cpu, precision):
                return model(prep(channels_last))["floor"].float().numpy()
        return run

    cases = {
        "hcm_fp32": single(2, "fp32", False),
        "hcm_fp32_cl": single(2, "fp32", True),
        "two_stage_fp32": two_stage("fp32", False),
        "two_stage_fp32_cl": two_stage("fp32", True),
        "two_stage_bf16_cl": two_stage("bf16", True),
        "hcm_bf16_cl": single(2, "bf16", True),
        "one_stage_cphc_fp32": single(0, "fp32", False),
    }
    for fn in cases.values():  # warm-up
        fn()
    times = {k: [] for k in cases}
    for _ in range(args.repeats):  # interleaved: every case sees the same machine state
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    med = {k: median(v) for k, v in times.items()}
    # how far bf16 predictions move from fp32 (floor boundary, pixels at H = 512)
    fp32 = two_stage("fp32", False)()
    bf16 = two_stage("bf16", True)()
    diff_px = np.abs(bf16 - fp32) * h / np.pi
    cfg = {"input": f"{h}x{w}", "batch": 1, "stages": "resnet50+cphc x2 + merge", "baseline": "resnet50+hcm",
           "weights": source, "image": image_source}
    rss = peak_rss_gb()
    recs = [record(f"latency_s/{k}", v, "s", {**cfg, "case": k}, runs=times[k], peak_rss_gb=rss)
            for k, v in med.items()]
    # each side in its faster fp32 memory layout (NCHW or channels_last): what a user would deploy
    best_two = min(med["two_stage_fp32"], med["two_stage_fp32_cl"])
    best_hcm = min(med["hcm_fp32"], med["hcm_fp32_cl"])
    recs += [
        record("two_stage_vs_hcm_forward_ratio", best_two / best_hcm, "ratio",
               {**cfg, "numerator": "two_stage fp32, faster layout", "denominator": "hcm fp32, faster layout",
                "target": "<= 1.5"}),
        record("two_stage_vs_hcm_forward_ratio_nchw", med["two_stage_fp32"] / med["hcm_fp32"], "ratio",
               {**cfg, "numerator": "two_stage_fp32 (NCHW)", "denominator": "hcm_fp32 (NCHW)"}),
        record("two_stage_vs_hcm_forward_ratio_channels_last", med["two_stage_fp32_cl"] / med["hcm_fp32_cl"],
               "ratio", {**cfg, "numerator": "two_stage_fp32 (channels_last)",
                         "denominator": "hcm_fp32 (channels_last)"}),
        record("two_stage_bf16_vs_hcm_fp32_ratio", med["two_stage_bf16_cl"] / med["hcm_fp32"], "ratio",
               {**cfg, "numerator": "two_stage_bf16 (channels_last)", "denominator": "hcm_fp32", "target": "< 0.5"}),
        record("hcm_bf16_speedup", med["hcm_fp32"] / med["hcm_bf16_cl"], "x",
               {**cfg, "what": "resnet50+hcm fp32 / bf16+channels_last"}),
        record("bf16_floor_diff_px_median", float(np.median(diff_px)), "px",
               {**cfg, "what": "median |floor_bf16 - floor_fp32| (merged two-stage), pixels at H=512",
                "max_px": float(diff_px.max()), "p95_px": float(np.percentile(diff_px, 95))}),
    ]
    return recs


def _panorama(width: int) -> torch.Tensor:
    """A real ZInD panorama when U2RLE_ZIND_SAMPLE is set, else a synthetic room: ((3, H, W) uint8, name)."""
    import os

    from u2rle.data import open_dataset

    root = os.environ.get("U2RLE_ZIND_SAMPLE")
    if root and Path(root).is_dir():
        s, source = open_dataset("zind", root)[0], "zind"
    else:
        s, source = open_dataset("synthetic", n=1, seed=0)[0], "synthetic"
    return torch.from_numpy(np.ascontiguousarray(s.load_image(width).transpose(2, 0, 1))), f"{source}:{s.name}"


def case_train_memory(args) -> list[dict]:
    """Peak RSS of training steps (forward, backward, Adam) at batch 2, 512x1024, ResNet-50."""
    w, h = 1024, 512
    model = build_model(stage="initial", backbone="resnet50", compression=args.compression)
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x = torch.rand(2, 3, h, w)
    tgt = _targets(2, w)

    def step():
        model.train()
        opt.zero_grad(set_to_none=True)
        loss, _ = initial_loss(model(x), tgt)
        loss.backward()
        opt.step()

    t = timed(step, args.repeats)
    name = "train_peak_rss_gb" if args.compression == "cphc" else f"train_peak_rss_gb/{args.compression}"
    cfg = {"backbone": "resnet50", "compression": args.compression, "input": f"{h}x{w}", "batch": 2,
           "optimizer": "adam", "precision": "fp32", "target": "<= 4.3 GB" if args.compression == "cphc" else None,
           "params_m": round(count_parameters(model) / 1e6, 2)}
    return [record(name, peak_rss_gb(), "GB", cfg, step_s=median(t), runs=t)]


def case_loader(args) -> list[dict]:
    """Training data loader rate vs the training step's consumption rate (synthetic data)."""
    import time

    from torch.utils.data import DataLoader

    from u2rle.data import open_dataset
    from u2rle.data.augment import AugmentConfig
    from u2rle.data.targets import LayoutTargets

    recs = []
    for label, width, backbone, batch in (("ablation", 256, "resnet18", 8), ("paper", 1024, "resnet50", 2)):
        ds = LayoutTargets(open_dataset("synthetic", n=400, seed=123), width, AugmentConfig.for_stage("refine"))
        loader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=args.workers,
                            generator=torch.Generator().manual_seed(0))
        it = iter(loader)
        next(it)  # worker start-up
        n_batches = 40 if width == 256 else 10
        t0 = time.perf_counter()
        for _ in range(n_batches):
            next(it)
        load_rate = n_batches * batch / (time.perf_counter() - t0)
        del it, loader
        model = build_model(stage="refine", backbone=backbone, compression="cphc")
        opt = torch.optim.Adam(model.parameters(), 1e-4)
        x = torch.rand(batch, 3, width // 2, width)
        tgt = _targets(batch, width)
        from u2rle.losses import refine_loss

        def step(opt=opt, model=model, x=x, tgt=tgt):
            opt.zero_grad(set_to_none=True)
            loss, _ = refine_loss(model(x), tgt)
            loss.backward()
            opt.step()

        step_s = median(timed(step, 3 if width == 256 else 2))
        step_rate = batch / step_s
        cfg = {"config": label, "input": f"{width // 2}x{width}", "backbone": backbone, "batch": batch,
               "loader_workers": args.workers, "augmentation": "flip, roll, gamma, outward stretch U(1, 2.5)"}
        recs += [
            record(f"loader_samples_per_s/{label}", load_rate, "samples/s", cfg),
            record(f"train_step_samples_per_s/{label}", step_rate, "samples/s", cfg),
            record(f"loader_vs_step_ratio/{label}", load_rate / step_rate, "x",
                   {**cfg, "meaning": "> 1: the loader outpaces training (not the bottleneck)"}),
        ]
    return recs


def count_macs(model: torch.nn.Module, x: torch.Tensor) -> dict[str, int]:
    """Multiply-accumulates of one forward of ``model(x)``, per part (``u2rle.model.PARTS``).

    Convolutions, linear layers and matrix products are counted by
    ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOPs per MAC, from the operator
    shapes). It does not count ``nn.LSTM`` on the CPU, so the LSTM is added by a forward
    hook: per layer and direction, ``steps x 4 hidden x (input + hidden)`` (the gate
    products; element-wise gate arithmetic, BN, ReLU and pooling are not MACs).
    """
    from torch.utils.flop_counter import FlopCounterMode

    from u2rle.model import PARTS

    lstm_macs = [0]

    def lstm_hook(mod: torch.nn.LSTM, inp: tuple[torch.Tensor, ...], _out: object) -> None:
        steps = inp[0].shape[1] if mod.batch_first else inp[0].shape[0]
        batch = inp[0].shape[0] if mod.batch_first else inp[0].shape[1]
        dirs = 2 if mod.bidirectional else 1
        for layer in range(mod.num_layers):
            i = mod.input_size if layer == 0 else mod.hidden_size * dirs
            lstm_macs[0] += batch * steps * dirs * 4 * mod.hidden_size * (i + mod.hidden_size)

    hooks = [m.register_forward_hook(lstm_hook) for m in model.modules() if isinstance(m, torch.nn.LSTM)]
    try:
        with torch.no_grad(), FlopCounterMode(display=False, depth=2) as counter:
            model(x)
    finally:
        for h in hooks:
            h.remove()
    flops = counter.get_flop_counts()
    root = type(model).__name__
    out = {p: sum(flops.get(f"{root}.{p}", {}).values()) // 2 for p in PARTS}
    out["rnn"] += lstm_macs[0]
    total = sum(flops.get("Global", {}).values()) // 2 + lstm_macs[0]
    if total != sum(out.values()):
        raise RuntimeError(f"MACs outside the model's parts: total {total}, parts {out}")
    return out


def case_model_cost(args) -> list[dict]:
    """Parameters and MACs of hcm / cphc / cphc-attn, ResNet-50, 512x1024, batch 1, per stage and part."""
    from u2rle.model import PARTS

    w, h = 1024, 512
    x = torch.rand(1, 3, h, w)
    recs = []
    for comp in ("hcm", "cphc", "cphc-attn"):
        for stage in ("initial", "refine"):
            model = build_model(stage=stage, backbone="resnet50", compression=comp).eval()
            params = {p: count_parameters(model, p) for p in PARTS}
            macs = count_macs(model, x)
            cfg = {"backbone": "resnet50", "compression": comp, "stage": stage, "input": f"{h}x{w}", "batch": 1,
                   "rnn": "lstm 2x512 bidirectional", "counter": "FlopCounterMode (conv, linear, matmul) + "
                   "LSTM forward hook (gate products)"}
            tag = f"resnet50-{comp}-{stage}"
            recs += [
                record(f"model_cost/params_m/{tag}", sum(params.values()) / 1e6, "M params", cfg,
                       parts_m={p: v / 1e6 for p, v in params.items()}),
                record(f"model_cost/gmac/{tag}", sum(macs.values()) / 1e9, "GMAC", cfg,
                       parts_gmac={p: v / 1e9 for p, v in macs.items()}),
            ]
    return recs


def _matmul_worker(barrier, out, n: int, repeats: int) -> None:
    """One process, one thread: ``repeats`` ``n x n`` fp32 matmuls started at a barrier; GMAC/s to ``out``."""
    torch.set_num_threads(1)
    a = torch.rand(n, n)
    for _ in range(2):
        torch.mm(a, a)
    barrier.wait()
    t0 = time.perf_counter()
    for _ in range(repeats):
        torch.mm(a, a)
    out.put(repeats * n ** 3 / (time.perf_counter() - t0) / 1e9)


def concurrent_matmul_scaling(n_procs: int, n: int = 1024, repeats: int = 30) -> dict[str, float]:
    """What ``n_procs`` one-thread processes get from this machine together: the summed fp32
    matmul GMAC/s of ``n_procs`` processes started at once over one such process alone.

    The ceiling of data-parallel training with one thread a replica: on virtual CPUs that
    share a physical core's arithmetic, or a host that is busy, it is well below ``n_procs``.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    rates = {}
    for k in (1, n_procs):
        barrier, out = ctx.Barrier(k), ctx.Queue()
        procs = [ctx.Process(target=_matmul_worker, args=(barrier, out, n, repeats)) for _ in range(k)]
        for pr in procs:
            pr.start()
        got = [out.get(timeout=600) for _ in procs]
        for pr in procs:
            pr.join()
        rates[k] = sum(got)
    return {"alone_gmac_per_s": rates[1], "together_gmac_per_s": rates[n_procs],
            "scaling": rates[n_procs] / rates[1]}


def case_replicas(args) -> list[dict]:
    """Training samples/s of one stage with 1 and ``--replicas`` N replicas, the same global
    batch, one thread per replica (``u2rle.train.train``: a gloo group on the CPU, whose sums
    go through shared memory, :mod:`u2rle.hostreduce`); the time is the
    last epoch's training loop (no spawn, start-up or validation). Two rounds, 1 and N
    replicas alternated, medians; the machine's own ceiling for N one-thread processes
    (:func:`concurrent_matmul_scaling`) is measured before each round, and the speedup is
    also given as a fraction of it."""
    import dataclasses
    import tempfile

    from u2rle.model import ModelConfig
    from u2rle.train import OptimConfig, TrainConfig, train

    n_train, batch, width = 32, 8, 256
    base = TrainConfig(stage="initial", data=f"synthetic:n={n_train},seed=0,val_size=1,test_size=1", width=width,
                       model=ModelConfig(backbone="resnet18", compression="cphc"), workers=0, max_val_samples=1,
                       optim=OptimConfig(epochs=2, batch_size=batch, lr=1e-4))
    cfg = {"backbone": "resnet18", "compression": "cphc", "stage": "initial", "input": f"{width // 2}x{width}",
           "global_batch": batch, "train_samples": n_train, "threads_per_replica": 1, "precision": "fp32",
           "backend": "gloo group, sums through shared memory",
           "timed": "last epoch's training loop, median of 2 rounds (1 and N alternated)"}
    n = args.replicas
    rates: dict[int, list[float]] = {1: [], n: []}
    ceilings = []
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-replicas-") as tmp:
        for rnd in range(2):
            ceilings.append(concurrent_matmul_scaling(n))
            for k in (1, n):
                torch.set_num_threads(k)  # the replicas split the caller's threads: one each
                res = train(dataclasses.replace(base, replicas=k), Path(tmp) / f"r{k}-{rnd}", progress=False)
                rates[k].append(n_train / res.history[-1]["time/train_s"])
    torch.set_num_threads(1)
    r1, rn = median(rates[1]), median(rates[n])
    ceiling = median([c["scaling"] for c in ceilings])
    ccfg = {"procs": n, "threads_per_proc": 1, "what": "1024x1024 fp32 torch.mm, summed GMAC/s of N processes at "
            "once over one alone, measured before each training round"}
    return [
        record("train_replicas_samples_per_s/1", r1, "samples/s", {**cfg, "replicas": 1}, rounds=rates[1]),
        record(f"train_replicas_samples_per_s/{n}", rn, "samples/s", {**cfg, "replicas": n}, rounds=rates[n]),
        record(f"train_replicas_speedup/{n}", rn / r1, "x", {**cfg, "replicas": n,
               "meaning": f"{n} replicas / 1 replica training samples/s, same global batch, same run"}),
        record(f"machine_concurrent_scaling/{n}", ceiling, "x", ccfg, rounds=ceilings),
        record(f"train_replicas_speedup_vs_machine/{n}", (rn / r1) / ceiling, "fraction",
               {**cfg, "replicas": n, "meaning": f"train_replicas_speedup/{n} over machine_concurrent_scaling/{n}"}),
    ]


def matmul_peak_macs_per_s(dtype: torch.dtype, n: int = 1024, repeats: int = 3) -> float:
    """The machine's measured peak: multiply-accumulates per second of an ``n x n`` matmul
    in ``dtype`` at this process's threads (median of ``repeats`` after a warm-up)."""
    a = torch.rand(n, n).to(dtype)
    b = torch.rand(n, n).to(dtype)
    t = timed(lambda: torch.mm(a, b), repeats)
    return n ** 3 / median(t)


def case_efficiency(args) -> list[dict]:
    """Predict (both stages, batch 1, eval) and a training step (initial stage, batch 2,
    forward + backward + Adam) as multiply-accumulates per second over the fp32 matmul
    peak, same run, same threads. MACs: FlopCounterMode (conv, linear, matmul, their
    backward) + the LSTM's gate products by hook (x 3 for forward + backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    w, h = args.width, args.width // 2
    peak = {"fp32": matmul_peak_macs_per_s(torch.float32), "bf16": matmul_peak_macs_per_s(torch.bfloat16)}
    kw = {"backbone": args.backbone, "compression": args.compression}
    torch.manual_seed(0)
    stages = [build_model(stage=s, **kw).eval() for s in ("initial", "refine")]
    x1 = torch.rand(1, 3, h, w)
    pred_macs = sum(sum(count_macs(m, x1).values()) for m in stages)

    def predict():
        with torch.no_grad():
            for m in stages:
                m(x1)

    t_pred = median(timed(predict, args.repeats))
    model = build_model(stage="initial", **kw)
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x2 = torch.rand(2, 3, h, w)
    tgt = _targets(2, w)

    def step():
        model.train()
        opt.zero_grad(set_to_none=True)
        loss, _ = initial_loss(model(x2), tgt)
        loss.backward()
        opt.step()

    with FlopCounterMode(display=False) as counter:
        step()
    lstm = count_macs(model.eval(), x2)["rnn"]  # the LSTM's forward gate products (not counted on the CPU)
    train_macs = counter.get_total_flops() // 2 + 3 * lstm
    t_step = median(timed(step, args.repeats))
    cfg = {"backbone": args.backbone, "compression": args.compression, "input": f"{h}x{w}", "precision": "fp32",
           "params_m": round(count_parameters(model) / 1e6, 2), "peak": "1024x1024 torch.mm, same run and threads",
           "predict": "both stages, batch 1, eval, no merge", "train_step": "initial stage, batch 2, Adam"}
    pred_rate, train_rate = pred_macs / t_pred, train_macs / t_step
    return [
        record("matmul_peak_gmac_per_s/fp32", peak["fp32"] / 1e9, "GMAC/s", cfg),
        record("matmul_peak_gmac_per_s/bf16", peak["bf16"] / 1e9, "GMAC/s", cfg),
        record("predict_efficiency_vs_matmul_peak", pred_rate / peak["fp32"], "fraction", cfg,
               gmac=pred_macs / 1e9, seconds=t_pred),
        record("train_step_efficiency_vs_matmul_peak", train_rate / peak["fp32"], "fraction", cfg,
               gmac=train_macs / 1e9, seconds=t_step),
    ]


def case_train_precision(args) -> list[dict]:
    """Training steps in fp32 against bf16 autocast, alternated in one run: the initial
    stage (CPHC, LSTM 128) of the encoders the real-room recipes train, at 256x512, batch 4,
    forward + backward + Adam, the threads this process has. bf16 as ``--precision bf16``
    trains it (autocast on the CPU, fp32 weights, loss in fp32)."""
    from u2rle.runtime import autocast_context, bf16_support

    w, h, batch = args.width, args.width // 2, 4
    cpu = torch.device("cpu")
    recs = []
    for backbone in ("efficientnet-lite0", "resnet18"):
        steps = {}
        for prec in ("fp32", "bf16"):
            torch.manual_seed(0)
            model = build_model(stage="initial", backbone=backbone, compression="cphc", rnn_hidden=128, rnn_layers=1)
            opt = torch.optim.Adam(model.parameters(), 1e-4)
            x, tgt = torch.rand(batch, 3, h, w), _targets(batch, w)

            def step(model=model, opt=opt, x=x, tgt=tgt, prec=prec):
                model.train()
                opt.zero_grad(set_to_none=True)
                with autocast_context(cpu, prec):
                    out = model(x)
                loss, _ = initial_loss({k: v.float() for k, v in out.items()}, tgt)
                loss.backward()
                opt.step()

            step()  # warm-up (oneDNN primitives)
            steps[prec] = step
        runs = {p: [] for p in steps}
        for _ in range(args.repeats):  # alternated, so drifts of a shared host hit both alike
            for p, step in steps.items():
                runs[p] += timed(step, 1)
        cfg = {"backbone": backbone, "compression": "cphc", "input": f"{h}x{w}", "batch": batch, "optimizer": "adam",
               "threads": torch.get_num_threads(), "bf16_in_hardware": bf16_support(cpu)}
        rate = {p: batch / median(t) for p, t in runs.items()}
        recs += [record(f"train_step_samples_per_s/{backbone}/{p}", rate[p], "samples/s", {**cfg, "precision": p},
                        runs=runs[p]) for p in runs]
        recs.append(record(f"train_bf16_speedup/{backbone}", rate["bf16"] / rate["fp32"], "x", cfg))
    return recs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", choices=["speed", "two_stage", "train_memory", "loader", "model_cost", "replicas",
                                         "efficiency", "train_precision"])
    ap.add_argument("--backbone", default="resnet50", choices=["resnet18", "resnet34", "resnet50"])
    ap.add_argument("--compression", default="cphc", choices=["hcm", "cphc", "cphc-attn"])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--replicas", type=int, default=2)
    ap.add_argument("--checkpoint-dir", type=Path, help="initial.pt / refine.pt to time trained weights")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    recs = {"speed": case_speed, "two_stage": case_two_stage, "train_memory": case_train_memory,
            "loader": case_loader, "model_cost": case_model_cost, "replicas": case_replicas,
            "efficiency": case_efficiency, "train_precision": case_train_precision}[args.case](args)
    emit(recs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
