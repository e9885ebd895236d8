"""Print the headline numbers of ``benchmarks/results.json`` as a Markdown table.

    python benchmarks/summarize.py [benchmarks/results.json]
    python benchmarks/summarize.py --readme     # also rewrite the table in README.md

Every label is built from its record (model, input, precision, clients, failures, load
average, CPU), never written by hand. The table is refused (exit status 1, the reasons on
stderr) when a headline record was measured at another commit than the one the others
share (``env.commit``, written by ``benchmarks/common.py``), or when its model config no
longer builds what it recorded (its parameter count differs from what the current code
builds for that backbone, compression and stage).
"""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path
from typing import Any

# name -> (label template, value format); {fields} come from the record (see _context)
HEADLINES = [
    ("forward_b1_s/resnet50-hcm-512x1024", "{model} (HorizonNet-style) forward, batch 1, {input}, {precision}",
     "{:.2f} s"),
    ("forward_b1_s/resnet50-cphc-512x1024", "{model} forward, batch 1, {input}, {precision}", "{:.2f} s"),
    ("forward_backward_b2_s/resnet50-cphc-512x1024", "{model} forward+backward, batch 2, {input}, {precision}",
     "{:.2f} s"),
    ("two_stage_vs_hcm_forward_ratio", "two-stage inference ({stages}) / one {baseline} forward, {input}, fp32 "
     "(target ≤ 1.5)", "{:.2f}×"),
    ("two_stage_bf16_vs_hcm_fp32_ratio", "two-stage ({stages}) in bf16 + channels-last / one {baseline} forward in "
     "fp32 (target < 0.5)", "{:.2f}×"),
    ("bf16_floor_diff_px_median", "bf16 vs fp32 floor boundary, median difference at 512 px height", "{:.3f} px"),
    ("train_peak_rss_gb", "training peak memory, {model}, batch {batch}, {input} (target ≤ 4.3 GB)", "{:.2f} GB"),
    ("train_peak_rss_gb/hcm", "training peak memory, {model}, same setting", "{:.2f} GB"),
    ("train_replicas_speedup/2", "data-parallel training, {replicas} replicas / 1 ({backend}), {model} {input}, "
     "global batch {global_batch}, one thread each (target ≥ 1.6)", "{:.2f}×"),
    ("machine_concurrent_scaling/2", "machine ceiling for that: {procs} one-thread processes at once / one alone, "
     "summed fp32 matmul GMAC/s, same run", "{:.2f}×"),
    ("train_replicas_speedup_vs_machine/2", "data-parallel speedup as a fraction of that ceiling", "{:.2f}"),
    ("matmul_peak_gmac_per_s/fp32", "machine peak: 1024² fp32 matmul, same run and threads", "{:.1f} GMAC/s"),
    ("matmul_peak_gmac_per_s/bf16", "machine peak: 1024² bf16 matmul, same run and threads", "{:.1f} GMAC/s"),
    ("predict_efficiency_vs_matmul_peak", "predict ({predict}, {model} {input}, {precision}): MAC/s over the "
     "fp32 matmul peak (target ≥ 0.5)", "{:.2f}"),
    ("train_step_efficiency_vs_matmul_peak", "training step ({train_step}, {model} {input}, {precision}): MAC/s "
     "over the fp32 matmul peak", "{:.2f}"),
    ("synthetic_render_panos_per_s", "synthetic panoramas rendered per second, 512×1024, one core (target 50)",
     "{:.0f} /s"),
    ("synthetic_render_real_appearance_panos_per_s", "the same with real appearance and home clutter (target 50)",
     "{:.0f} /s"),
    ("loader_vs_step_ratio/ablation", "data loader rate / training consumption rate ({input}, {model}, batch "
     "{batch})", "{:.1f}×"),
    ("merge_search_policies_per_s",
     "merge policies scored per second, depth objective, 1000 panoramas (target ≥ 1000)", "{:,.0f} /s"),
    ("merge_search_iou_policies_per_s", "merge policies scored per second, 2D IoU objective, 1000 panoramas",
     "{:,.0f} /s"),
    ("sweep_overhead_s_per_trial",
     "sweep overhead per trial, 4-trial sweep (Ray Tune + MLflow + model registration, trials' own work removed; "
     "target ≤ 2)", "{:.1f} s"),
    ("sweep_overhead_fixed_s", "fixed overhead per sweep, same run (Ray start/stop, MLflow store, first trial process, "
     "registering the champion)", "{:.1f} s"),
    ("sweep_overhead_marginal_s_per_trial", "marginal overhead per extra trial (12- vs 4-trial sweep, same run)",
     "{:.2f} s"),
    ("register_model_http_s", "registering a trial's model against an MLflow HTTP server", "{:.2f} s"),
    ("ablation_stage_cache_saving", "stage trainings saved by the stage cache on the ablation grid", "{:.0%}"),
    ("predict_folder_panos_per_s", "`u2rle predict` over {panoramas} real panoramas, both stages + merge + JSON, "
     "{u2rle_model}, {u2rle_precision}", "{:.3g} /s"),
    ("horizonnet_folder_panos_per_s", "HorizonNet's inference.py on the same panoramas, same run ({hn_model}, "
     "{hn_precision}, with its post-processing)", "{:.3g} /s"),
    ("horizonnet_folder_panos_per_s/network_only", "HorizonNet, network pass only, same run", "{:.3g} /s"),
    ("predict_vs_horizonnet_ratio", "`u2rle predict` ({u2rle_precision}) / HorizonNet inference.py "
     "({hn_precision}) panoramas per second, same run (target ≥ 2)", "{:.2f}×"),
    ("predict_vs_horizonnet_ratio/fp32", "the same, both fp32 ({u2rle_model}; HorizonNet with {hn_torchvision}; "
     "target ≥ 1.0)", "{:.2f}×"),
    ("predict_vs_horizonnet_ratio/bf16", "the same, both bf16 (target ≥ 2.0){reason}", "{:.2f}×"),
    ("predict_vs_horizonnet_ratio/efficientnet-lite0/fp32", "`u2rle predict` with {u2rle_model} / HorizonNet, both "
     "fp32, same run (target ≥ 2.0)", "{:.2f}×"),
    ("predict_vs_horizonnet_ratio/efficientnet-lite0/bf16", "the same, both bf16{reason}", "{:.2f}×"),
    ("predict_fusion_speedup/resnet50", "fp32 forward of one stage ({model}), reference arithmetic / batch norms "
     "folded + ReLU and adds fused (the default; outputs within {max_abs_diff:.0e})", "{:.2f}×"),
    ("predict_fusion_speedup/efficientnet-lite0", "the same, {model}", "{:.2f}×"),
    ("predict_padding_speedup/efficientnet-lite0", "forward of one stage ({model}), fp32: its \"SAME\" wrap "
     "convolutions padding a copy of their input / edge windows without the copy (the default; outputs within "
     "{max_abs_diff:.0e})", "{:.2f}×"),
    ("predict_padding_speedup/efficientnet-lite0/bf16", "the same in bf16, channels-last (outputs within "
     "{max_abs_diff:.0e})", "{:.2f}×"),
    ("model_cost/gmac/resnet50-cphc-initial", "{model}, one stage at {input}", "{:.1f} GMAC"),
    ("serve_p95_latency_s", "served model (`mlflow models serve`), {clients} clients × {requests_per_client} real "
     "panoramas, p95 latency ({served_model}, load average {load})", "{:.2f} s"),
    ("serve_requests_per_s", "served model, same run, requests answered correctly per second ({failures})",
     "{:.1f} /s"),
    ("gpu_train_samples_per_s", "GPU: training samples/s, paper recipe (ResNet-50 + CPHC, 512×1024, batch 40, bf16, "
     "channels-last; target ≥ 300)", "{:.0f} /s"),
    ("gpu_loader_samples_per_s", "GPU: data loader samples/s (configured workers)", "{:.0f} /s"),
    ("gpu_peak_memory_gb", "GPU: peak memory in training", "{:.1f} GB"),
    ("gpu_two_stage_infer_panos_per_s", "GPU: two-stage inference panoramas/s (target ≥ 200)", "{:.0f} /s"),
    ("gpu_train_replicas_speedup/2", "GPU: data-parallel training, 2 NCCL replicas / 1, same global batch",
     "{:.2f}×"),
]

BACKBONES = {"resnet18": "ResNet-18", "resnet34": "ResNet-34", "resnet50": "ResNet-50"}
BACKBONES.update({f"efficientnet-lite{i}": f"EfficientNet-Lite{i}" for i in range(3)})
COMPRESSIONS = {"hcm": "HCM", "cphc": "CPHC", "cphc-attn": "CPHC-attn"}


class _Missing(dict):
    def __missing__(self, key: str) -> str:
        return f"?{key}"


def _model_name(cfg: dict[str, Any]) -> str | None:
    if "backbone" not in cfg or "compression" not in cfg:
        return None
    backbone, comp = cfg["backbone"], cfg["compression"]
    return f"{BACKBONES.get(backbone, backbone)} + {COMPRESSIONS.get(comp, comp)}"


def _context(rec: dict[str, Any], recs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The fields a label may name, all read from ``rec`` (and, for failures, its own run's
    failure count record)."""
    cfg = rec.get("config") or {}
    env = rec.get("env") or {}
    ctx: dict[str, Any] = {k: v for k, v in cfg.items() if isinstance(v, (str, int, float))}
    ctx["input"] = str(cfg.get("input", "?input")).replace("x", "×")
    ctx["model"] = _model_name(cfg) or cfg.get("model") or BACKBONES.get(cfg.get("backbone"), "?model")
    ctx["precision"] = cfg.get("precision", "?precision")
    load = cfg.get("load_avg_1m", env.get("loadavg_1m"))
    ctx["load"] = f"{load:.1f}" if isinstance(load, (int, float)) else "?"
    ctx["served_model"] = cfg.get("model", "?model") + (f", {cfg['precision']}" if cfg.get("precision") else "")
    for side in ("u2rle", "horizonnet"):
        sub = cfg.get(side) or {}
        key = "hn" if side == "horizonnet" else side
        ctx[f"{key}_model"] = sub.get("model", f"?{key}_model")
        ctx[f"{key}_precision"] = sub.get("precision", f"?{key}_precision")
    ctx["hn_torchvision"] = (cfg.get("horizonnet") or {}).get("torchvision") or "torchvision"
    ctx["reason"] = f": not measured, {cfg['reason']}" if cfg.get("reason") else ""
    if isinstance(rec.get("max_abs_diff"), float):
        ctx["max_abs_diff"] = rec["max_abs_diff"]
    failed = recs.get("serve_failed_requests")
    if rec["name"].startswith("serve_") and failed is not None and failed.get("env", {}).get("commit") == \
            env.get("commit"):
        n = failed.get("value")
        ctx["failures"] = "none failed" if n == 0 else f"{n:.0f} of {failed.get('total', '?')} failed"
    else:
        ctx["failures"] = "failures not recorded"
    return ctx


def label(rec: dict[str, Any], template: str, recs: dict[str, dict[str, Any]]) -> str:
    return template.format_map(_Missing(_context(rec, recs)))


def _built_params_m(cfg: dict[str, Any]) -> float:
    from u2rle.model import build_model, count_parameters

    extra = {k: cfg[k] for k in ("rnn_hidden", "rnn_layers") if k in cfg}
    model = build_model(stage=cfg.get("stage", "initial"), backbone=cfg["backbone"], compression=cfg["compression"],
                        **extra)
    return count_parameters(model) / 1e6


def problems(recs: dict[str, dict[str, Any]], names: list[str],
             params_of=_built_params_m) -> list[str]:
    """Why the headline records ``names`` cannot be printed together (empty: they can).

    A record's commit must be the one most headline records share; a record that names a
    model (backbone and compression) with a parameter count (``config.params_m``, or the
    value of a ``model_cost/params_m/...`` record) must match what ``params_of(config)``
    builds now, to the recorded precision.
    """
    out = []
    present = [n for n in names if n in recs and recs[n].get("value") is not None]
    commits = collections.Counter((recs[n].get("env") or {}).get("commit") for n in present)
    shared = commits.most_common(1)[0][0] if commits else None
    if shared is None and present:
        out.append("the headline records carry no env.commit (re-run benchmarks/run_all.py)")
    for n in present:
        commit = (recs[n].get("env") or {}).get("commit")
        if commit != shared:
            out.append(f"{n}: measured at commit {commit}, the others at {shared}")
    for n in present:
        cfg = recs[n].get("config") or {}
        recorded = cfg.get("params_m")
        if recorded is None and n.startswith("model_cost/params_m/"):
            recorded = recs[n]["value"]
        if recorded is None or _model_name(cfg) is None:
            continue
        built = params_of(cfg)
        if abs(built - float(recorded)) > 0.006:
            out.append(f"{n}: records {float(recorded):.2f} M parameters for {_model_name(cfg)} "
                       f"({cfg.get('stage', 'initial')}), the current code builds {built:.2f} M")
    return out


def table(path: Path, params_of=_built_params_m) -> str:
    """The Markdown table; raises ``ValueError`` with every reason it is refused."""
    recs = {r["name"]: r for r in json.loads(path.read_text())}
    names = [n for n, _, _ in HEADLINES]
    bad = problems(recs, names, params_of)
    if bad:
        raise ValueError("refusing to print the benchmark table:\n  - " + "\n  - ".join(bad))
    first = next((recs[n] for n in names if n in recs), next(iter(recs.values())))
    env = first["env"]
    flags = ", ".join(env.get("cpu_flags") or []) or "flags not recorded"
    lines = [f"| measure ({env['cpu']} [{flags}], {env['cores']} cores, torch {env['torch']}, commit "
             f"{str(env.get('commit', '?'))[:10]}) | value |", "|---|---:|"]
    for name, template, fmt in HEADLINES:
        if name in recs:
            value = recs[name]["value"]
            device = recs[name].get("config", {}).get("device")
            text = "not measured" if value is None else fmt.format(value)
            if value is not None and device and name.startswith("gpu_"):
                text += f" ({device})"
            lines.append(f"| {label(recs[name], template, recs)} | {text} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if a != "--readme"]
    here = Path(__file__).resolve().parent
    if str(here.parent) not in sys.path:
        sys.path.insert(0, str(here.parent))
    try:
        text = table(Path(args[0]) if args else here / "results.json")
    except ValueError as exc:
        print(f"summarize: {exc}", file=sys.stderr)
        return 1
    print(text)
    if "--readme" in argv:
        readme = here.parent / "README.md"
        s = readme.read_text()
        start = s.index("\n", s.index("<!-- benchmarks:start")) + 1
        end = s.index("<!-- benchmarks:end -->")
        readme.write_text(s[:start] + text + "\n" + s[end:])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
