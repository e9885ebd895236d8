"""The paper's ablations on whatever data is given (synthetic by default), over seeds.

    u2rle ablate --space search_spaces/ablation.yaml --seeds 0,1,2 --out runs/ablation-report

The space file's ``ablation`` section names the seeds and the variants, each a set of
dotted overrides of the trial. The paper's: ``base: {}``, ``hcm: {shared.model.compression:
hcm}``, ``l1: {initial.loss.floor_loss: l1}``, ``plain: {refine.loss.distance_aware:
false}`` (plain L1 floor loss and no L_depth: the paper's distance-aware loss is both its
Eq. 7 and Eq. 8). Ours, printed beside them when present: ``cphc_attn`` (the attention
height compression) and ``floor_only`` (``refine.loss.nu: 0``: the depth-weighted floor
loss without L_depth).
Every (variant, seed) pair is one trial on Ray Tune, all under one MLflow parent run
(tag ``u2rle.role = ablation``). Stages that variants share (the refinement stage of
``l1``, the initial stage of ``plain``) come from the stage cache, so the grid trains
only the distinct stages. Each trial scores its stages and its merge (thresholds
searched on validation) on the test split. ``report.md`` holds the paper's four
ablation tables (rows = variants, columns = 1..10 m bins and 2D IoU, mean ± std over
seeds) beside the paper's own numbers when available, and ``ablation.png`` the curves.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.space import load_space
from pipelines.tracking import Tracker, default_tracking_uri
from u2rle.metrics import N_DEPTH_BINS, depth_err_key
from u2rle.plots import plot_depth_error
from u2rle.tables import load_paper_tables, paper_table

__all__ = ["AblationResult", "run_ablation", "TABLES", "aggregate"]

log = logging.getLogger(__name__)

# (table title, paper_tables.json key, [(row label, variant, stage row)]). The paper's rows
# come first with the paper's labels; rows marked "(ours)" are extra variants beside them
# and appear only when the space defines their variant. Stage rows: ``initial``,
# ``refine``, ``merged`` (thresholds searched on validation), ``merged_paper`` (the
# paper's fixed 0.2 m / 5 m policy).
TABLES: list[tuple[str, str, list[tuple[str, str, str]]]] = [
    ("Two-stage vs single-stage", "ablation_two_stage_zind", [
        ("Initial stage", "base", "initial"),
        ("Refinement stage", "base", "refine"),
        ("Two-stage (U2RLE), paper policy 0.2 m / 5 m", "base", "merged_paper"),
        ("Two-stage (U2RLE), thresholds searched on val (ours)", "base", "merged"),
    ]),
    ("CPHC vs HCM", "ablation_cphc_zind", [
        ("Initial stage", "base", "initial"),
        ("Initial stage without CPHC", "hcm", "initial"),
        ("Initial stage, attention CPHC (ours)", "cphc_attn", "initial"),
        ("Refinement stage", "base", "refine"),
        ("Refinement stage without CPHC", "hcm", "refine"),
        ("Refinement stage, attention CPHC (ours)", "cphc_attn", "refine"),
    ]),
    ("Uncertainty (NLL) vs plain L1 in the initial stage", "ablation_uncertainty_zind", [
        ("Initial stage", "base", "initial"),
        ("Without uncertainty", "l1", "initial"),
    ]),
    ("Distance-aware vs plain loss in the refinement stage", "ablation_distance_aware_zind", [
        ("Refinement stage", "base", "refine"),
        ("Without distance-aware loss", "plain", "refine"),
        ("Depth-weighted floor loss only, no L_depth (ours)", "floor_only", "refine"),
    ]),
]
# the paper's rows: a space must define these variants
PAPER_VARIANTS = ("base", "hcm", "l1", "plain")
# the paper's own row names, where ours are labelled more precisely
PAPER_ROW_NAMES = {"Two-stage (U2RLE), paper policy 0.2 m / 5 m": "Two-stage (U2RLE)"}

SCALARS = ("iou2d", "iou3d", "depth_err_mean", "far_depth_err", "area_err_m2")


@dataclass
class AblationResult:
    name: str
    report_path: Path
    tables: dict[str, str]
    runs: dict[str, dict[int, dict[str, dict[str, Any]]]]  # variant -> seed -> stage row -> metrics
    stage_trainings: int
    trials: int
    parent_run_id: str


def aggregate(per_seed: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Mean and sample std (ddof=1; 0 for one seed) of every bin and scalar over seeds."""
    keys = [depth_err_key(k) for k in range(1, N_DEPTH_BINS + 1)] + list(SCALARS)
    mean, std = {}, {}
    for key in keys:
        vals = np.array([float(r.get(key, np.nan)) for r in per_seed], dtype=float)
        ok = vals[np.isfinite(vals)]
        mean[key] = float(ok.mean()) if len(ok) else float("nan")
        std[key] = float(ok.std(ddof=1)) if len(ok) > 1 else 0.0
    mean["n_seeds"] = len(per_seed)
    return mean, std


def _collect(sweep_dir: Path) -> dict[str, dict[int, dict[str, dict[str, Any]]]]:
    runs: dict[str, dict[int, dict[str, dict[str, Any]]]] = {}
    for trial_dir in sorted((sweep_dir / "trials").iterdir()):
        params_path, test_path = trial_dir / "params.json", trial_dir / "test_metrics.json"
        if not (params_path.is_file() and test_path.is_file()):
            continue
        params = json.loads(params_path.read_text())
        runs.setdefault(params["_variant"], {})[int(params["_seed"])] = json.loads(test_path.read_text())
    return runs


def run_ablation(space_path: str | Path, seeds: list[int] | None = None, tracking_uri: str | None = None,
                 storage: str | Path = "runs/sweeps", experiment: str | None = None, name: str | None = None,
                 out: str | Path | None = None, address: str | None = None, overrides: list[str] = (),
                 num_cpus: int | None = None, register: bool = False,
                 model_name: str | None = None) -> AblationResult:
    """Run the ablation grid as one Tune run and write the report (see the module docstring).

    ``register``: each variant's best seed (validation objective) becomes a version of the
    registered model ``model_name`` (default ``u2rle-<experiment>``) with the variant's name
    as its alias (:func:`pipelines.model_registry.register_variants`)."""
    from ray import tune

    from pipelines.sweep import run_sweep

    space = load_space(space_path)
    ab = space.ablation or {}
    variants: dict[str, dict[str, Any]] = ab.get("variants") or {}
    missing = sorted(set(PAPER_VARIANTS) - set(variants))
    if missing:
        raise ValueError(f"{space_path}: ablation.variants lacks {missing} (the paper's tables need "
                         f"{list(PAPER_VARIANTS)})")
    seeds = list(seeds or ab.get("seeds") or [0])
    for ov in variants.values():  # fail early on a bad variant
        space.trial_config({}, [*overrides, *(f"{k}={json.dumps(x)}" for k, x in ov.items())])
    storage = Path(storage).expanduser().resolve()
    tracking_uri = tracking_uri or default_tracking_uri(storage)
    param_space = {"_variant": tune.grid_search(list(variants)), "_seed": tune.grid_search(seeds)}
    sweep = run_sweep(space_path, tracking_uri=tracking_uri, storage=storage, experiment=experiment, name=name,
                      address=address, overrides=[*overrides, "test=true"], num_cpus=num_cpus, evaluate_test=False,
                      role="ablation", param_space=param_space, variants=variants,
                      num_samples=1,  # the grid is the whole experiment: each (variant, seed) once
                      register_model=False)
    sweep_dir = storage / sweep.name
    runs = _collect(sweep_dir)
    paper = load_paper_tables()
    out_dir = Path(out) if out else sweep_dir / "report"
    out_dir.mkdir(parents=True, exist_ok=True)

    lines = [f"# Ablations: {space.description.strip() or space.name}", "",
             f"Test split; mean ± std over seeds {seeds}. The two-stage model is shown with the paper's fixed "
             "merge policy (0.2 m / 5 m) and with thresholds searched on validation per trial; rows marked "
             "(ours) are variants beside the paper's. "
             "Mean depth error (m) by ground-truth depth bin (bin k: k-1 <= d < k m; bin 10: d >= 9 m) and "
             "2D IoU (%).", ""]
    tables: dict[str, str] = {}
    curves: dict[str, dict[str, Any]] = {}
    for title, paper_key, rows in TABLES:
        means, spreads = {}, {}
        for label, variant, stage in rows:
            per_seed = [runs[variant][s][stage] for s in seeds if s in runs.get(variant, {})]
            if not per_seed:
                continue
            means[label], spreads[label] = aggregate(per_seed)
            curves.setdefault(f"{label} [{variant}]", means[label])
        paper_rows = (paper or {}).get(paper_key)
        table = paper_table(means, paper_rows, spreads)
        for theirs in PAPER_ROW_NAMES.values():  # the paper's merged row used the fixed policy
            table = table.replace(f"| {theirs} (paper) |", f"| {theirs} (paper, fixed 0.2 m / 5 m) |")
        tables[title] = table
        lines += [f"## {title}", "", table, ""]
    stage_trainings = len(list((sweep_dir / "cache" / "stages").glob("*/DONE")))
    n_trials = sum(len(v) for v in runs.values())
    lines += ["## Cost", "", f"{n_trials} trials ({len(variants)} variants x {len(seeds)} seeds) needed "
              f"{2 * n_trials} stage slots; the stage cache trained {stage_trainings} distinct stages.", ""]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    plot_depth_error(curves, out_dir / "ablation.png", title="Ablations: mean depth error by GT depth (test)")
    (out_dir / "ablation.json").write_text(json.dumps({"seeds": seeds, "variants": variants, "runs": runs,
                                                        "stage_trainings": stage_trainings}, indent=2, default=float))
    tracker = Tracker(tracking_uri, sweep.experiment)
    tracker.log_artifacts(sweep.parent_run_id, [report, out_dir / "ablation.png", out_dir / "ablation.json"],
                          "report")
    tracker.log_metrics(sweep.parent_run_id, {"cache/stage_trainings": stage_trainings, "cache/trials": n_trials})
    if register:
        from pipelines.model_registry import register_variants

        register_variants(tracking_uri, sweep.experiment, sweep.parent_run_id, sweep_dir,
                          space.mode(list(overrides)), model_name)  # the direction of merge.objective
    return AblationResult(sweep.name, report, tables, runs, stage_trainings, n_trials, sweep.parent_run_id)
