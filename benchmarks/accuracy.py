"""Regenerate ``docs/results.md``: the accuracy study (synthetic ablations, ZInD sample).

    python benchmarks/accuracy.py                        # runs the ablation (~1 h on 2 cores) then the rest
    python benchmarks/accuracy.py --ablation-dir runs/results/ablation-synthetic   # reuse a finished ablation

1. The synthetic benchmark: ``u2rle ablate --space search_spaces/ablation.yaml --seeds 0,1,2``
   (fixed seeds and splits), its paper-format tables with mean ± std over seeds, the plot.
2. The real ZInD sample (``U2RLE_ZIND_SAMPLE``): the synthetic-trained stages of seed 0 with
   their validation-searched merge policy, scored on every usable pano (sim-to-real), and
   after a short fine-tune on the sample's training rooms, scored on its held-out rooms.
3. How the pipeline scales: trials per hour measured here, and the paper-sized sweep on paper.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import ZIND_OPTIONS, zind_sample  # noqa: E402

from u2rle.config import from_dict, load_yaml, to_dict  # noqa: E402
from u2rle.evaluate import cached_predictions  # noqa: E402
from u2rle.merge import MergePolicy  # noqa: E402
from u2rle.metrics import evaluate_predictions  # noqa: E402
from u2rle.plots import plot_depth_error  # noqa: E402
from u2rle.tables import load_paper_tables, metrics_table, paper_table  # noqa: E402
from u2rle.train import TrainConfig, train  # noqa: E402

# the sample's by-room split used here (common.ZIND_OPTIONS): train rooms 01, 02, 05, 07 (6 panos),
# validation room 08 (1 pano), held-out room 06 (12 panos: kitchen, dining, hallway, living room)


def _run_ablation(storage: Path, name: str) -> Path:
    netns = []
    if os.geteuid() == 0 and shutil.which("ip"):
        ns = f"u2rle-acc-{os.getpid()}"
        if subprocess.run(["ip", "netns", "add", ns], capture_output=True).returncode == 0:
            subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"], check=True)
            netns = ["ip", "netns", "exec", ns]
    cmd = [*netns, sys.executable, "-m", "u2rle.cli", "ablate", "--space", str(ROOT / "search_spaces/ablation.yaml"),
           "--seeds", "0,1,2", "--storage", str(storage), "--name", name, "--out", str(storage / f"{name}-report")]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    (storage / name / "ablation_wall_s.txt").write_text(f"{time.perf_counter() - t0:.0f}\n")
    if netns:
        subprocess.run(["ip", "netns", "del", netns[-1]], capture_output=True)
    return storage / name


def _trial_dirs(sweep_dir: Path) -> dict[tuple[str, int], Path]:
    out = {}
    for d in (sweep_dir / "trials").iterdir():
        if (d / "params.json").is_file() and (d / "result.json").is_file():
            p = json.loads((d / "params.json").read_text())
            out[(p["_variant"], int(p["_seed"]))] = d
    return out


NOTES_START, NOTES_END = "<!-- notes:start", "<!-- notes:end -->"
NOTES_PLACEHOLDER = (f"{NOTES_START} (hand-written; kept when this page is regenerated) -->\n"
                     f"## Reading the numbers\n\n(to be written after reading the tables)\n{NOTES_END}")


def _demote(md: str) -> str:
    """Push Markdown headings one level down (the ablation report nests under a section)."""
    return "\n".join("#" + line if line.startswith("#") else line for line in md.splitlines())


def _rows_table(rows: dict[str, dict[str, Any]], paper_key: str | None = None) -> str:
    paper = load_paper_tables()
    return paper_table(rows, (paper or {}).get(paper_key) if paper_key else None)


def _finetune(stage: str, ckpt: str, spec: str, out: Path, epochs: int, base_cfg: TrainConfig) -> str:
    cfg = from_dict(TrainConfig, {
        "stage": stage, "data": spec, "width": base_cfg.width,
        "model": to_dict(base_cfg.model),
        "optim": {"epochs": epochs, "batch_size": 2, "lr": 1e-4}, "workers": 0, "init_checkpoint": ckpt,
        "seed": 0,
    }, f"fine-tune {stage}")
    return str(train(cfg, out / stage, progress=False).best_checkpoint)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ablation-dir", type=Path, help="a finished `u2rle ablate` sweep folder to reuse")
    ap.add_argument("--storage", type=Path, default=ROOT / "runs" / "results")
    ap.add_argument("--zind", type=Path, default=zind_sample())
    ap.add_argument("--finetune-epochs", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args(argv)
    figs = args.out.parent / "figures"
    figs.mkdir(parents=True, exist_ok=True)

    sweep_dir = args.ablation_dir or _run_ablation(args.storage, "ablation-synthetic")
    report_dir = next(p for p in (sweep_dir / "report", sweep_dir.parent / f"{sweep_dir.name}-report")
                      if (p / "report.md").is_file())
    shutil.copy(report_dir / "ablation.png", figs / "ablation_synthetic.png")
    ablation_md = (report_dir / "report.md").read_text()
    ablation = json.loads((report_dir / "ablation.json").read_text())
    trials = _trial_dirs(sweep_dir)
    base = trials[("base", 0)]
    res = json.loads((base / "result.json").read_text())
    policy = MergePolicy.from_dict(res["policy"])
    init_ckpt, ref_ckpt = res["stages"]["initial"], res["stages"]["refine"]
    base_cfg = from_dict(TrainConfig, load_yaml(base / "initial.yaml"))
    cache = args.storage / "zind-cache"

    # -- sim to real ---------------------------------------------------------------------
    lines_zind = []
    if args.zind.is_dir():
        spec = f"zind:{args.zind},{ZIND_OPTIONS}"
        every = cached_predictions(init_ckpt, ref_ckpt, spec, None, cache, width=base_cfg.width)
        held = cached_predictions(init_ckpt, ref_ckpt, spec, "test", cache, width=base_cfg.width)
        rows_all = evaluate_predictions(every, policy)
        rows_held = evaluate_predictions(held, policy)
        plot_depth_error({f"synthetic-trained {k}": v for k, v in rows_all.items()}, figs / "zind_sim_to_real.png",
                         title="ZInD sample: synthetic-trained stages (all usable panos)")
        # -- short fine-tune on the training rooms ------------------------------------------
        ft_dir = args.storage / "zind-finetune"
        t0 = time.perf_counter()
        ft_init = _finetune("initial", init_ckpt, spec, ft_dir, args.finetune_epochs, base_cfg)
        ft_ref = _finetune("refine", ref_ckpt, spec, ft_dir, args.finetune_epochs, base_cfg)
        ft_s = time.perf_counter() - t0
        held_ft = cached_predictions(ft_init, ft_ref, spec, "test", cache, width=base_cfg.width)
        rows_ft = evaluate_predictions(held_ft, policy)
        plot_depth_error({**{f"sim-to-real {k}": v for k, v in rows_held.items()},
                          **{f"fine-tuned {k}": v for k, v in rows_ft.items()}}, figs / "zind_finetune.png",
                         title="ZInD held-out rooms: before and after fine-tuning")
        scal = ["iou2d", "iou3d", "depth_err_mean", "far_depth_err", "area_err_m2", "area_err_pct",
                "floor_px_err", "sigma_coverage", "merged_frac"]
        lines_zind = [
            "## The real ZInD sample", "",
            f"Data: the public ZInD sample tour at {base_cfg.width // 2}x{base_cfg.width} — every pano taken "
            f"inside its room ({len(every)} panos; `{ZIND_OPTIONS.split(',')[0]}`, non-flat ceilings kept), "
            "with the human-annotated visible layouts and the true camera heights (metres from ZInD's scale). "
            "The held-out split is "
            f"complete room 06 ({len(held)} panos: kitchen, dining room, hallway, living room); the fine-tune uses "
            "the other rooms' 6 panos for training and 1 for validation. Merge policy: the one searched on the "
            f"synthetic validation split for seed 0 (`{policy.to_dict()}`).", "",
            "### Synthetic-trained stages on every usable pano (sim-to-real)", "",
            _rows_table(rows_all, "zind_main"), "", metrics_table(rows_all, scal), "",
            "![sim to real](figures/zind_sim_to_real.png)", "",
            "### Held-out rooms before and after a short fine-tune", "",
            f"Fine-tune: both stages from their synthetic weights, {args.finetune_epochs} epochs on the 6 training "
            f"panos, batch 2, lr 1e-4, the stages' own augmentation ({ft_s / 60:.0f} min on this machine).", "",
            "Before (synthetic only):", "", _rows_table(rows_held), "", metrics_table(rows_held, scal), "",
            "After fine-tuning:", "", _rows_table(rows_ft), "", metrics_table(rows_ft, scal), "",
            "![fine-tune](figures/zind_finetune.png)", "",
        ]

    # -- scaling -------------------------------------------------------------------------
    wall = None
    wall_file = sweep_dir / "ablation_wall_s.txt"
    if wall_file.is_file():
        wall = float(wall_file.read_text())
    else:
        times = [json.loads((d / "result.json").read_text())["metrics"]["time/trial_s"] for d in trials.values()]
        wall = sum(times) / 2
    n_trials = len(trials)
    text = [
        "# Results", "",
        "Regenerate with `python benchmarks/accuracy.py` (the synthetic ablation takes about an hour on 2 CPU "
        "cores; `--ablation-dir` reuses a finished one). Speed and memory figures are in "
        "[`benchmarks/results.json`](../benchmarks/results.json) (`python benchmarks/run_all.py`).", "",
        "Depth bins: bin k holds ground-truth depths k-1 <= d < k m, bin 10 holds d >= 9 m. Errors in metres; "
        "2D IoU in %. Rows marked *(paper)* are the paper's ZInD numbers (ResNet-50, 512x1024, 20k panoramas, "
        "60 epochs on 4 V100s), printed for scale: our runs are far smaller, see the last section.", "",
        "## Synthetic benchmark: the paper's ablations", "",
        _demote(ablation_md.split("\n", 1)[1]), "",
        "![ablations](figures/ablation_synthetic.png)", "",
        *lines_zind,
        "## How the pipeline scales", "",
        f"Measured here: the ablation grid ran {n_trials} trials ({ablation['stage_trainings']} distinct stage "
        f"trainings) in {wall / 60:.0f} min on 2 cores, {n_trials / (wall / 3600):.1f} trials/hour at 128x256 "
        "with ResNet-18; the debug sweep runs about 4 trials a minute; the sweep machinery adds the "
        "`sweep_overhead_s_per_trial` of `benchmarks/results.json` per trial.", "",
    ]
    notes = NOTES_PLACEHOLDER
    if args.out.is_file() and NOTES_START in args.out.read_text():  # keep the hand-written reading
        old = args.out.read_text()
        notes = old[old.index(NOTES_START):old.index(NOTES_END) + len(NOTES_END)]
    at = text.index("## Synthetic benchmark: the paper's ablations")
    text[at:at] = [notes, ""]
    args.out.write_text("\n".join(text) + SCALING_ON_PAPER)
    print(f"wrote {args.out}")
    return 0


SCALING_ON_PAPER = """
On paper, a sweep of the paper's size (512x1024, ResNet-50 + CPHC, 60 epochs on ZInD's 20k
training panoramas, both stages): one stage's epoch is 20k forward+backward passes. This
CPU needs 4.9 s for a batch of 2 (about 2.4 s per panorama, `forward_backward_b2_s`), so a
stage would take about 800 hours here: CPU is for debugging only. On a GPU the cost follows
the arithmetic: about 3 x 47 GMAC = 140 GMAC (280 GFLOP) per panorama for forward and
backward; at an effective 100 TFLOP/s in bf16 (a third of an A100's peak) that is about
3 ms per panorama, 60 s per epoch and one hour per stage, two hours per trial, plus about
a minute of validation and the merge search, which is free (cached predictions,
thousands of policies per second). With one GPU per trial, N GPUs run N trials at once:
a 32-trial sweep takes about 64 GPU-hours, 8 hours on 8 GPUs or 2 hours on 32. The stage
cache cuts this further wherever trials share a stage: merge thresholds never retrain, a
search over the refinement stage's nu or stretch reuses one initial stage per
configuration (half the trainings), and the four ablations train 6 stages per seed
instead of 8. Ray's own overhead (seconds per trial) is negligible at that scale. These
GPU figures are estimates from operation counts, not measurements: no GPU was available
for this study.
"""


if __name__ == "__main__":
    sys.exit(main())
