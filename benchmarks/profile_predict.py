"""Where `u2rle predict`'s time goes: per layer group and per stage, for each model.

    python benchmarks/profile_predict.py [--models resnet50,efficientnet-lite0] [--width 1024]
        [--precisions fp32,bf16] [--repeats 5] [--doc docs/speed.md] [--out FILE]

One panorama (batch 1) through both stages at ``--width`` (512x1024 by default), in each
precision of ``--precisions`` as ``u2rle predict`` runs it (fp32; bf16 with channels-last,
fused, under autocast: only where the CPU runs bf16 in hardware, the default then), the
threads torch is given, random weights. Each stage's forward is split into its layer groups
(encoder stem and stages, the compression, the LSTM, the heads) by timing forward hooks:
the median of ``--repeats`` passes after a warm-up. The same pass under ``torch.profiler``
gives the operators that take the time. Beside it, ``predict_files`` on one real panorama
times what is not the networks (decode, resize, merge, polygon, JSON). The tables go into
``--doc`` between ``<!-- profile:start -->`` and ``<!-- profile:end -->``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from contextlib import nullcontext
from pathlib import Path

from bench_predict import MODELS, _checkpoints
from common import ROOT, emit, environment, record, zind_sample


def _groups(model) -> list[tuple[str, object]]:
    """(label, module) of one stage's forward, in order."""
    enc = model.encoder
    out: list[tuple[str, object]] = []
    if hasattr(enc, "layer1"):
        out.append(("encoder stem (conv 7x7, pool)", None))
        out += [(f"encoder layer{i}", getattr(enc, f"layer{i}")) for i in range(1, 5)]
    else:
        out.append(("encoder stem (conv 3x3)", None))
        start = 0
        for k, tap in enumerate(enc.taps):
            out.append((f"encoder blocks {start}-{tap} (to stride {4 * 2 ** k})", list(enc._blocks[start:tap + 1])))
            start = tap + 1
        if start < len(enc._blocks):
            out.append((f"encoder blocks {start}-{len(enc._blocks) - 1}", list(enc._blocks[start:])))
    out += [("compression (CPHC)", model.compression), ("LSTM", model.rnn), ("heads", model.heads)]
    return out


def profile_stage(model, x, repeats: int) -> dict[str, float]:
    """Median milliseconds per layer group of one forward (hooks), and the whole forward."""
    import torch

    spans: dict[str, list[float]] = defaultdict(list)
    marks: dict[str, float] = {}
    hooks = []
    for label, mods in _groups(model):
        if mods is None:
            continue
        mods = mods if isinstance(mods, list) else [mods]

        def pre(_m, _i, label=label):
            marks.setdefault(label, time.perf_counter())

        hooks.append(mods[0].register_forward_pre_hook(pre))

        def end(_m, _i, _o, label=label):
            spans[label].append(time.perf_counter() - marks.pop(label))

        hooks.append(mods[-1].register_forward_hook(end))
    totals = []
    with torch.inference_mode():
        model(x)  # warm-up
        spans.clear()
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            totals.append(time.perf_counter() - t0)
    for h in hooks:
        h.remove()
    total = statistics.median(totals) * 1e3
    out = {label: statistics.median(v) * 1e3 for label, v in spans.items()}
    labels = [g for g, _ in _groups(model)]
    out = {labels[0]: max(0.0, total - sum(out.values())), **out}  # the stem: what the groups leave
    out["forward"] = total
    return out


def fusion_gain(reference, fused, x, repeats: int) -> dict[str, float]:
    """One stage's forward unfused against fused, alternated (median ms), and how far apart
    their outputs are."""
    import torch

    times: dict[str, list[float]] = {"reference": [], "fused": []}
    with torch.inference_mode():
        a, b = reference(x), fused(x)  # warm-up, and the outputs compared
        for _ in range(repeats):
            for name, model in (("reference", reference), ("fused", fused)):
                t0 = time.perf_counter()
                model(x)
                times[name].append(time.perf_counter() - t0)
    diff = max(float((a[k] - b[k]).abs().max()) for k in a if torch.is_tensor(a[k]))
    ref_ms, fused_ms = (statistics.median(times[k]) * 1e3 for k in ("reference", "fused"))
    return {"reference_ms": ref_ms, "fused_ms": fused_ms, "speedup": ref_ms / fused_ms, "max_abs_diff": diff}


def padding_gain(model, x, repeats: int) -> dict[str, float]:
    """One EfficientNet-Lite stage's forward with its "SAME" wrap convolutions run through a
    padded copy of their input (``same_wrap_conv2d_padded``, the definition) against the
    default (narrow windows for the edges, no copy), alternated (median ms), and how far
    apart their outputs are."""
    from unittest import mock

    import torch

    from u2rle.model import efficientnet as effnet

    def padded(conv, inp):
        return effnet.same_wrap_conv2d_padded(inp, conv.weight, conv.bias, conv.stride[0], conv.groups)

    times: dict[str, list[float]] = {"copy": [], "windows": []}
    with torch.inference_mode():
        with mock.patch.object(effnet.SameWrapConv2d, "forward", padded):
            a = model(x)
        b = model(x)
        for _ in range(repeats):
            for name in ("copy", "windows"):
                with mock.patch.object(effnet.SameWrapConv2d, "forward", padded) if name == "copy" else nullcontext():
                    t0 = time.perf_counter()
                    model(x)
                    times[name].append(time.perf_counter() - t0)
    diff = max(float((a[k].float() - b[k].float()).abs().max()) for k in a if torch.is_tensor(a[k]))
    copy_ms, win_ms = (statistics.median(times[k]) * 1e3 for k in ("copy", "windows"))
    return {"copy_ms": copy_ms, "windows_ms": win_ms, "speedup": copy_ms / win_ms, "max_abs_diff": diff}


def top_ops(model, x, k: int = 8) -> list[tuple[str, float]]:
    """The ``k`` operators with the most self CPU time in one forward (ms)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode():
        model(x)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model(x)
    ev = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:k]
    return [(e.key, e.self_cpu_time_total / 1e3) for e in ev]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="resnet50,efficientnet-lite0")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--precisions", help="comma-separated, of fp32, bf16 (default: fp32, and bf16 where the CPU "
                    "runs it in hardware)")
    ap.add_argument("--doc", type=Path, help="write the tables into this Markdown file (between its markers)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    import torch

    from u2rle.predict import Predictor, collect_images, predict_files
    from u2rle.runtime import autocast_context, bf16_support

    cpu = torch.device("cpu")
    precisions = (args.precisions.split(",") if args.precisions else
                  ["fp32", *(["bf16"] if bf16_support(cpu) else [])])
    if "bf16" in precisions and not bf16_support(cpu):
        ap.error("bf16 runs only where the CPU has bf16 in hardware (u2rle.runtime.bf16_support)")
    env = environment()
    panos = collect_images([zind_sample() / "000" / "panos"])[:1]
    recs, lines = [], []
    with tempfile.TemporaryDirectory(prefix="u2rle-profile-") as tmp_s:
        tmp = Path(tmp_s)
        models = args.models.split(",")
        checkpoints = {m: _checkpoints(tmp, args.width, m) for m in models}  # one pair a model, every precision
        for m, prec in ((m, p) for m in models for p in precisions):
            ck = checkpoints[m]
            pred = Predictor(ck["initial"], ck["refine"], precision=prec, channels_last=None, always_refine=True)
            x = torch.rand(1, 3, args.width // 2, args.width)
            if pred.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with autocast_context(cpu, prec):
                stages = {"initial": profile_stage(pred.initial, x, args.repeats),
                          "refine": profile_stage(pred.refine, x, args.repeats)}
                ops = top_ops(pred.initial, x)
                padding = (padding_gain(pred.initial, x, args.repeats)
                           if MODELS[m][1]["backbone"].startswith("efficientnet") else None)
            fusion = None
            if prec == "fp32":
                ref = Predictor(ck["initial"], ck["refine"], precision="fp32", always_refine=True, fuse=False)
                fusion = fusion_gain(ref.initial, pred.initial, x, args.repeats)
            end_to_end = None
            if panos:
                predict_files(pred, panos, tmp / "warm", overlays=False, progress=False)
                runs = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    predict_files(pred, panos, tmp / "out", overlays=False, progress=False)
                    runs.append(time.perf_counter() - t0)
                end_to_end = statistics.median(runs) * 1e3
            cfg = {**MODELS[m][1], "input": f"{args.width // 2}x{args.width}", "precision": prec, "batch": 1,
                   "channels_last": pred.channels_last}
            suffix = "" if prec == "fp32" else f"/{prec}"
            for stage, parts in stages.items():
                recs.append(record(f"profile_forward_ms/{m}/{stage}{suffix}", parts["forward"], "ms", cfg,
                                   parts=parts))
            if end_to_end is not None:
                recs.append(record(f"profile_predict_ms/{m}{suffix}", end_to_end, "ms", cfg,
                                   note="predict_files on one real panorama, both stages, overlays off"))
            if fusion is not None:
                recs.append(record(f"predict_fusion_speedup/{m}", fusion["speedup"], "x", cfg, **fusion,
                                   note="one stage's forward, --no-fuse (reference arithmetic) over the default "
                                        "(batch norms folded, ReLU / residual adds fused), alternated in one run"))
            if padding is not None:
                recs.append(record(f"predict_padding_speedup/{m}{suffix}", padding["speedup"], "x", cfg, **padding,
                                   note="one stage's forward, every SAME wrap convolution through a padded copy of "
                                        "its input over the default (edge windows, no copy), alternated in one run"))
            fwd = stages["initial"]["forward"] + stages["refine"]["forward"]
            how = "fp32" if prec == "fp32" else f"{prec}, channels-last, fused, autocast"
            lines += [f"#### {MODELS[m][0]}, {args.width // 2}x{args.width}, {how}, batch 1", "",
                      "| layer group | initial stage (ms) | refinement stage (ms) | share of both forwards |",
                      "|---|---:|---:|---:|"]
            for label in stages["initial"]:
                if label == "forward":
                    continue
                a, b = stages["initial"][label], stages["refine"].get(label, 0.0)
                lines.append(f"| {label} | {a:.0f} | {b:.0f} | {100 * (a + b) / fwd:.1f} % |")
            lines.append(f"| **forward** | **{stages['initial']['forward']:.0f}** | "
                         f"**{stages['refine']['forward']:.0f}** | 100 % |")
            if end_to_end is not None:
                lines += ["", f"`u2rle predict` on one 2048x1024 JPEG, end to end: {end_to_end:.0f} ms, of which "
                          f"the two forwards {fwd:.0f} ms ({100 * fwd / end_to_end:.0f} %); the rest is decode, "
                          "resize, merge, polygon and JSON."]
            if fusion is not None:
                lines += ["", f"Folding and fusion (the default; `--no-fuse` keeps the reference arithmetic): one "
                          f"stage's forward {fusion['reference_ms']:.0f} ms unfused against {fusion['fused_ms']:.0f} "
                          f"ms fused, **{fusion['speedup']:.2f}×**; largest output difference "
                          f"{fusion['max_abs_diff']:.1e}."]
            if padding is not None:
                lines += ["", f"Its \"SAME\" wrap convolutions without the padded copy (the default; edge columns "
                          f"from narrow windows): one stage's forward {padding['copy_ms']:.0f} ms with the copy "
                          f"against {padding['windows_ms']:.0f} ms, **{padding['speedup']:.2f}×**; largest output "
                          f"difference {padding['max_abs_diff']:.1e}."]
            lines += ["", "Operators with the most self time, initial stage (torch.profiler, one forward):", "",
                      "| operator | ms |", "|---|---:|", *[f"| `{k}` | {v:.0f} |" for k, v in ops], ""]
    head = (f"<!-- generated by `python benchmarks/profile_predict.py --doc docs/speed.md`; do not edit by hand -->\n\n"
            f"Measured on {env['cpu']} ({', '.join(env['cpu_flags']) or 'no vector flags recorded'}), "
            f"{env['threads']} threads, torch {env['torch']}, commit {env['commit'][:10]}, load average "
            f"{env['loadavg_1m']}; median of {args.repeats} passes.\n")
    if args.doc:
        doc = args.doc.read_text() if args.doc.is_file() else "# Speed\n"
        start, end = "<!-- profile:start -->", "<!-- profile:end -->"
        text = head + "\n" + "\n".join(lines)
        if start in doc and end in doc:
            doc = doc[: doc.index(start) + len(start)] + "\n" + text + "\n" + doc[doc.index(end):]
        else:
            doc += f"\n{start}\n{text}\n{end}\n"
        args.doc.write_text(doc)
        print(f"wrote {args.doc.relative_to(ROOT) if args.doc.is_relative_to(ROOT) else args.doc}", file=sys.stderr)
    emit(recs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
