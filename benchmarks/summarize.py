"""Print the headline numbers of ``benchmarks/results.json`` as a Markdown table.

    python benchmarks/summarize.py [benchmarks/results.json]
    python benchmarks/summarize.py --readme     # also rewrite the table in README.md
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HEADLINES = [
    ("forward_b1_s/resnet50-hcm-512x1024", "ResNet-50 + HCM (HorizonNet-style) forward, batch 1, 512×1024", "{:.2f} s"),
    ("forward_b1_s/resnet50-cphc-512x1024",
     "ResNet-50 + CPHC-attn forward, batch 1, 512×1024 (measured before the paper CPHC)",
     "{:.2f} s"),
    ("forward_backward_b2_s/resnet50-cphc-512x1024", "ResNet-50 + CPHC-attn forward+backward, batch 2, 512×1024",
     "{:.2f} s"),
    ("two_stage_vs_hcm_forward_ratio",
     "two-stage inference (2 × CPHC-attn + merge) / one HCM forward, fp32 (target ≤ 1.5)",
     "{:.2f}×"),
    ("two_stage_bf16_vs_hcm_fp32_ratio",
     "two-stage (CPHC-attn) in bf16 + channels-last / one HCM forward in fp32 (target < 0.5)",
     "{:.2f}×"),
    ("bf16_floor_diff_px_median", "bf16 vs fp32 floor boundary, median difference at 512 px height", "{:.3f} px"),
    ("train_peak_rss_gb",
     "training peak memory, ResNet-50 + CPHC-attn, batch 2, 512×1024 (target ≤ 4.3 GB)",
     "{:.2f} GB"),
    ("train_peak_rss_gb/hcm", "training peak memory, ResNet-50 + HCM, same setting", "{:.2f} GB"),
    ("synthetic_render_panos_per_s", "synthetic panoramas rendered per second, 512×1024, one core (target 50)",
     "{:.0f} /s"),
    ("synthetic_render_real_appearance_panos_per_s", "the same with real appearance and home clutter (target 50; "
     "same session as the row above)", "{:.0f} /s"),
    ("loader_vs_step_ratio/ablation", "data loader rate / training consumption rate (128×256, ResNet-18, batch 8)",
     "{:.1f}×"),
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
    ("register_model_http_s", "registering a trial's model against an MLflow HTTP server (package, log, serving-input "
     "check, register; 169 metric keys in the trial's run)", "{:.2f} s"),
    ("ablation_stage_cache_saving", "stage trainings saved by the stage cache on the ablation grid", "{:.0%}"),
    ("predict_folder_panos_per_s", "`u2rle predict` over 23 real 2048×1024 panoramas, both stages + merge + JSON, "
     "ResNet-50 + CPHC, bf16 auto", "{:.3g} /s"),
    ("horizonnet_folder_panos_per_s", "HorizonNet's inference.py on the same panoramas, same run (ResNet-50 + LSTM, "
     "fp32, with its post-processing)", "{:.3g} /s"),
    ("horizonnet_folder_panos_per_s/network_only", "HorizonNet, network pass only, same run", "{:.3g} /s"),
    ("predict_vs_horizonnet_ratio", "`u2rle predict` / HorizonNet inference.py panoramas per second, same run "
     "(target ≥ 2)", "{:.2f}×"),
    ("model_cost/gmac/resnet50-cphc-initial",
     "ResNet-50 + paper CPHC, one stage at 512×1024 (HCM: 71.5)",
     "{:.1f} GMAC"),
    ("serve_p95_latency_s", "served model (`mlflow models serve`), 8 clients × 50 real panoramas, p95 latency "
     "(ResNet-18 + CPHC 256×512, load average 24)", "{:.2f} s"),
    ("serve_requests_per_s", "served model, same run, requests answered correctly per second (none failed)",
     "{:.1f} /s"),
    ("gpu_train_samples_per_s", "GPU: training samples/s, paper recipe (ResNet-50 + CPHC, 512×1024, batch 40, bf16, "
     "channels-last; target ≥ 300)", "{:.0f} /s"),
    ("gpu_loader_samples_per_s", "GPU: data loader samples/s (configured workers)", "{:.0f} /s"),
    ("gpu_peak_memory_gb", "GPU: peak memory in training", "{:.1f} GB"),
    ("gpu_two_stage_infer_panos_per_s", "GPU: two-stage inference panoramas/s (target ≥ 200)", "{:.0f} /s"),
]


def table(path: Path) -> str:
    recs = {r["name"]: r for r in json.loads(path.read_text())}
    env = next(iter(recs.values()))["env"]
    lines = [f"| measure ({env['cpu']}, {env['cores']} cores, torch {env['torch']}) | value |", "|---|---:|"]
    for name, label, fmt in HEADLINES:
        if name in recs:
            value = recs[name]["value"]
            device = recs[name].get("config", {}).get("device")
            text = "not measured" if value is None else fmt.format(value)
            if value is not None and device and name.startswith("gpu_"):
                text += f" ({device})"
            lines.append(f"| {label} | {text} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if a != "--readme"]
    here = Path(__file__).resolve().parent
    text = table(Path(args[0]) if args else here / "results.json")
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
