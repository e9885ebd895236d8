"""The far-wall study: why the refinement stage is (not) better than the initial stage beyond 5 m.

    OMP_NUM_THREADS=1 python benchmarks/farwall.py                 # train + evaluate every variant
    OMP_NUM_THREADS=1 python benchmarks/farwall.py --only baseline,metric
    python benchmarks/farwall.py --report                          # tables -> docs/farwall.md
    OMP_NUM_THREADS=1 python benchmarks/farwall.py --seed 0,1,2 --only combo_real   # the real-appearance recipe

One initial stage is trained once and shared; each refinement variant is trained at the same
budget (same rooms, epochs, batch, resolution) with the library's :func:`u2rle.train.train`,
then scored on two test sets, the ``far`` profile's and the default profile's, per
ground-truth depth bin: the initial stage, the refinement stage, the merge with the paper's
policy (0.2 m / 5 m), the merge with thresholds searched on the matching validation split
(objective depth_err_mean) and the merge chosen by the safe selection (``far_depth_err_safe``:
the best far-wall error with no 0-4 m bin more than 1 % worse than the initial stage's, on
that validation split; :mod:`u2rle.objectives`). Both far profiles are scored: the
procedural one and the same rooms wearing real appearance (home clutter, the real camera
model, textures cut from the training rooms of the ZInD sample only).
Resumable: a run's result is ``runs/farwall/results/<name>.json`` and is skipped when present;
an interrupted training resumes from its ``last.pt``.

Also measured, for the cause: per-epoch validation error per far bin on the far validation
set (learning curves), the training-set error per bin (train vs test gap) and how many
far columns the training data has after each variant's augmentation.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import ZIND_OPTIONS, zind_sample  # noqa: E402

from u2rle.config import load_config, to_dict  # noqa: E402
from u2rle.data import open_spec  # noqa: E402
from u2rle.evaluate import cached_predictions  # noqa: E402
from u2rle.inference import evaluate_model  # noqa: E402
from u2rle.merge import DEFAULT_W_GRID, MergePolicy, search_policy  # noqa: E402
from u2rle.metrics import N_DEPTH_BINS, depth_bin_labels, evaluate_predictions, floor_depth_m  # noqa: E402
from u2rle.objectives import OBJECTIVES  # noqa: E402
from u2rle.selection import search_merge_policy  # noqa: E402
from u2rle.tables import load_paper_tables, paper_table  # noqa: E402
from u2rle.train import TrainConfig, model_from_checkpoint, train  # noqa: E402

log = logging.getLogger("farwall")

BASE = ROOT / "runs" / "farwall"
RENDER = "cache_dir=runs/farwall/render"  # relative to the repository root (the script runs there)
TRAIN_N = 300
TRAIN_DATA = f"synthetic:n={TRAIN_N},seed=0,val_size=40,test_size=10,{RENDER}"
DEFAULT_VAL = f"{TRAIN_DATA},split=val"
FAR_VAL = f"synthetic:n=40,seed=0,profile=far,val_size=40,split=val,{RENDER}"
# real appearance: textures from the ZInD sample's training rooms only, split as in
# docs/results.md (appearance_split train; holdout refuses a bank holding any of its test
# rooms, the held-out real rooms scored below), home clutter, the real camera
ZIND = str(zind_sample())
ZIND_SOURCE = f"zind:{ZIND};{ZIND_OPTIONS.replace(',', ';')}"
REAL = f"clutter=home,camera=real,appearance={ZIND_SOURCE},appearance_split=train,holdout={ZIND_SOURCE}"
# test sets (and the validation split of the same spec, for the threshold search); far_real
# is the far profile's rooms of the same seed wearing real appearance (same geometry)
EVAL_SETS = {
    "far": f"synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100,{RENDER}",
    "default": f"synthetic:n=100,seed=12,val_size=40,test_size=100,{RENDER}",
    "far_real": f"synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100,{REAL},{RENDER}",
}
# the held-out real rooms of docs/results.md (the appearance bank holds none of them), scored
# with the paper's policy, the far_real set's safe selection and a policy searched on the
# sample's training rooms' panoramas (never the held-out ones)
ZIND_SET = f"zind:{ZIND},{ZIND_OPTIONS}"
SAFE_OBJECTIVE = "far_depth_err_safe"  # the safe selection of the merge (u2rle.objectives)
INITIAL_EPOCHS = 10
EPOCHS = 6  # every refinement variant
FAR40 = TRAIN_DATA.replace(",val_size", ",far_frac=0.4,val_size")
FAR_VAL_SELECT = ("select_metric=far_depth_err",)
# 120 validation rooms of the far-rich training distribution (its own val stream: disjoint
# from the training rooms and from both test sets), for choosing the refinement checkpoint
FAR40_VAL = f"synthetic:n={TRAIN_N},seed=0,far_frac=0.4,val_size=120,split=val,{RENDER}"
# the same rooms wearing real appearance: the real-appearance recipe trains and validates on them
FAR40_REAL = FAR40.replace(f",{RENDER}", f",{REAL},{RENDER}")
FAR40_REAL_VAL = FAR40_VAL.replace(f",{RENDER}", f",{REAL},{RENDER}")
TRAIN_REAL = TRAIN_DATA.replace(f",{RENDER}", f",{REAL},{RENDER}")
# the encoder and the initial stage's rooms of a recipe: "procedural" is the landed study
# (ResNet-18 from random weights, procedural appearance); "real" is farwall_real.yaml's
# (EfficientNet-Lite0 from its ImageNet weights, the initial stage on real-appearance rooms)
RECIPES = {
    "procedural": (["model.backbone=resnet18"], TRAIN_DATA),
    "real": (["model.backbone=efficientnet-lite0", "model.pretrained=imagenet"], TRAIN_REAL),
}
# the variants run for every seed of the seed study (--seed 1, 2, ...)
SEED_VARIANTS = ("baseline", "combo", "combo_val", "combo_long", "combo_real")
# the seed variants docs/results.md prints in full (docs/farwall.md prints every one)
RESULTS_VARIANTS = ("baseline", "combo_long")

# Set by configure(seed): the training seed changes the initialisation, the batch order and
# the augmentation draws of both stages; the rooms (data seeds) and the test sets stay fixed.
SEED = 0
OUT = BASE / "seed0"
SHARED: list[str] = []
INITIAL: list[str] = []
INITIAL_CKPT = OUT / "stages" / "initial" / "best.pt"
INITIAL_DATA = TRAIN_DATA
RECIPE = "procedural"
VARIANTS: dict[str, tuple[list[str], str]] = {}


WIDTH = 256
INITIAL_RUN_EPOCHS = INITIAL_EPOCHS
REFINE_EPOCHS = EPOCHS


def _refine(*extra: str, data: str = TRAIN_DATA, epochs: int | None = None, val: str = DEFAULT_VAL) -> list[str]:
    """Refinement overrides; validation is the default profile's val rooms unless ``val``."""
    return [*SHARED, "stage=refine", f'data="{data}"', f'val_data="{val}"',
            f"optim.epochs={REFINE_EPOCHS if epochs is None else epochs}", *extra]


def configure(seed: int, width: int = 256, initial_epochs: int = INITIAL_EPOCHS, epochs: int = EPOCHS,
              recipe: str = "procedural") -> None:
    """Point the study at one training seed (and resolution, epochs, recipe): its folder,
    stage configs and variants. The default setting lives in ``seed<S>``, others in
    ``w<W>-i<E1>-r<E2>-seed<S>``; the real recipe's folders start with ``real-``."""
    global SEED, OUT, SHARED, INITIAL, INITIAL_CKPT, INITIAL_DATA, RECIPE, VARIANTS, WIDTH, INITIAL_RUN_EPOCHS
    global REFINE_EPOCHS
    SEED, WIDTH, INITIAL_RUN_EPOCHS, REFINE_EPOCHS, RECIPE = seed, width, initial_epochs, epochs, recipe
    encoder, INITIAL_DATA = RECIPES[recipe]
    default = (width, initial_epochs, epochs) == (256, INITIAL_EPOCHS, EPOCHS)
    OUT = BASE / (("" if recipe == "procedural" else f"{recipe}-")
                  + (f"seed{seed}" if default else f"w{width}-i{initial_epochs}-r{epochs}-seed{seed}"))
    SHARED = [f"width={width}", *encoder, "model.compression=cphc", "model.rnn_hidden=64",
              "model.rnn_layers=1", "optim.batch_size=8", "optim.lr=0.0005", "workers=0", f"seed={seed}"]
    INITIAL = [*SHARED, "stage=initial", f'data="{INITIAL_DATA}"', f"optim.epochs={initial_epochs}",
               "optim.schedule=cosine"]
    INITIAL_CKPT = OUT / "stages" / "initial" / "best.pt"
    warm = (f'init_checkpoint="{INITIAL_CKPT}"', "init_scope=shared")
    # name -> (refinement overrides, what it tests, ours or the paper's)
    VARIANTS = {
        "baseline": (_refine(), "paper: |y^-y| d + 5 L1 depth, stretch U(1, 2.5), from scratch, constant lr"),
        "warm": (_refine(*warm), "ours: warm start from the initial stage (init_scope: shared)"),
        "metric": (_refine("loss.floor_weight=metric"), "ours: floor term in metres (Huber 0.5 m, clip 20 m)"),
        "far40": (_refine(data=FAR40), "ours: 40 % of the training rooms from the far profile (far_frac=0.4)"),
        "combo": (_refine(*warm, "loss.floor_weight=metric", "optim.schedule=cosine", data=FAR40),
                  "ours: warm + metric + far_frac 0.4 + cosine"),
        "combo_val": (_refine(*warm, "loss.floor_weight=metric", "optim.schedule=cosine", *FAR_VAL_SELECT,
                               data=FAR40, val=FAR40_VAL),
                      "ours: combo, checkpoint on far_depth_err of 120 far-rich validation rooms"),
        "combo_long": (_refine(*warm, "loss.floor_weight=metric", "optim.schedule=cosine", *FAR_VAL_SELECT,
                                data=FAR40, val=FAR40_VAL, epochs=2 * epochs),
                       "ours: combo_val with twice the epochs (cosine over 12)"),
        "combo_real": (_refine(*warm, "loss.floor_weight=metric", "optim.schedule=cosine", *FAR_VAL_SELECT,
                                "select_fallback=depth_err_mean", data=FAR40_REAL, val=FAR40_REAL_VAL),
                       "ours: combo_val trained and validated on the same rooms wearing real appearance "
                       "(home clutter, real camera)"),
        "combo_real_long": (_refine(*warm, "loss.floor_weight=metric", "optim.schedule=cosine", *FAR_VAL_SELECT,
                                     "select_fallback=depth_err_mean", data=FAR40_REAL, val=FAR40_REAL_VAL,
                                     epochs=2 * epochs),
                            "ours: combo_real with twice the epochs (cosine over 12)"),
        "combo_cold": (_refine("loss.floor_weight=metric", "optim.schedule=cosine", data=FAR40),
                       "ours: combo without the warm start (metric + far_frac 0.4 + cosine)"),
        "depth2": (_refine("loss.floor_weight=depth2"), "ours: |y^-y| (d^2+h^2)/h"),
        "cosine": (_refine("optim.schedule=cosine"), "cosine learning-rate schedule"),
        "select_far": (_refine(*FAR_VAL_SELECT, val=FAR_VAL),
                       "checkpoint chosen on far-wall validation error (far val set)"),
        "plain": (_refine("loss.distance_aware=false"), "paper ablation: plain L1 floor, no depth term"),
        "stretch1": (_refine("augment.stretch_max=1.0"), "no outward stretch (k = 1)"),
        "long_cosine": (_refine("optim.schedule=cosine", epochs=2 * epochs), "twice the epochs, cosine"),
    }


configure(0)
FAR_BINS = list(range(5, N_DEPTH_BINS + 1))
NEAR_BINS = [1, 2, 3, 4]


def _setup_logging(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s",
                        handlers=[logging.FileHandler(path), logging.StreamHandler()], force=True)


def _short(metrics: dict[str, Any]) -> dict[str, Any]:
    """The scalar metrics worth keeping (bins, counts, IoU, means)."""
    keep = {}
    for k, v in metrics.items():
        if isinstance(v, (int, float)) and (k.startswith(("depth_err", "depth_count")) or k in (
                "far_depth_err", "iou2d", "iou3d", "merged_frac", "n_columns", "depth_head_err_mean",
                "sigma_coverage", "floor_px_err")):
            keep[k] = float(v)
    return keep


def _side_curve(cfg: TrainConfig) -> tuple[str, Any]:
    """The validation set evaluated per epoch besides the run's own (learning curves)."""
    if cfg.val_data == FAR_VAL:
        return "default_val", open_spec(TRAIN_DATA, split="val")
    return "far_val", open_spec(FAR_VAL)


def train_stage(name: str, overrides: list[str], out_dir: Path) -> Path:
    cfg = load_config(TrainConfig, None, overrides)
    side_name, side = _side_curve(cfg)
    curve_path = out_dir / "curve.json"
    curve: list[dict[str, Any]] = json.loads(curve_path.read_text()) if curve_path.is_file() else []

    def report(record: dict[str, Any], _ckpt: Path) -> None:
        model, _ = model_from_checkpoint(out_dir / "last.pt")
        m = evaluate_model(model, side, cfg.width, batch_size=cfg.optim.batch_size)
        curve[:] = [c for c in curve if c["epoch"] != record["epoch"]]
        curve.append({"epoch": record["epoch"], "set": side_name, **_short(m)})
        curve_path.write_text(json.dumps(curve, indent=1))
        log.info("%s epoch %d %s: far_depth_err=%.3f bins5-10=%s", name, record["epoch"], side_name,
                 m["far_depth_err"], [round(m[f"depth_err_{k}m"], 3) for k in FAR_BINS])

    t0 = time.perf_counter()
    train(cfg, out_dir, resume=True, report=report if cfg.stage == "refine" else None, progress=False)
    log.info("%s trained in %.0f s", name, time.perf_counter() - t0)
    return out_dir / "best.pt"


def training_distribution(overrides: list[str], epochs: tuple[int, ...] = (0, 1)) -> dict[str, Any]:
    """Per-bin valid-column counts of the training targets as the stage's augmentation draws them.

    The targets depend on the layout only, so the draws of :func:`u2rle.data.augment.augment`
    (same seeds as :class:`~u2rle.data.targets.LayoutTargets`: ``[seed, epoch, index]``) are
    applied to the polygon with a tiny stand-in image; the stretch factors are exactly the
    training ones, the roll is the same fraction of a turn.
    """
    from u2rle.data.augment import augment
    from u2rle.data.targets import sample_targets

    cfg = load_config(TrainConfig, None, overrides)
    samples = open_spec(cfg.data, split="train")
    aug = cfg.augment.build(cfg.stage)
    dummy = np.zeros((2, 4, 3), np.uint8)
    raw = np.zeros(N_DEPTH_BINS + 1, np.int64)
    seen = np.zeros(N_DEPTH_BINS + 1, np.int64)
    for i in range(len(samples)):
        s = samples[i]
        for e in (None, *epochs):
            poly = s.polygon_m
            if e is not None:
                rng = np.random.default_rng([cfg.seed, e, i])
                _, poly, _, _ = augment(dummy, poly, (), aug, rng)
            t = sample_targets(poly, (), cfg.width, s.camera_height_m, s.ceiling_height_m)
            lab = np.bincount(depth_bin_labels(t["depth"][t["valid"]]), minlength=N_DEPTH_BINS + 1)
            if e is None:
                raw += lab
            else:
                seen += lab
    return {"raw": raw[1:].tolist(), "augmented_per_epoch": (seen[1:] / len(epochs)).tolist()}


def evaluate_run(refine_ckpt: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for set_name, spec in EVAL_SETS.items():
        cache = OUT / "cache"
        test = cached_predictions(INITIAL_CKPT, refine_ckpt, spec, "test", cache, batch_size=16, device="cpu")
        val = cached_predictions(INITIAL_CKPT, refine_ckpt, spec, "val", cache, batch_size=16, device="cpu")
        paper = MergePolicy()
        search = search_policy(val, objective="depth_err_mean")
        safe = search_merge_policy(val, SAFE_OBJECTIVE)  # the safe selection, on the same validation split
        # the same selection with the blend weight searched too (MergePolicy.refine_weight)
        blend = search_merge_policy(val, SAFE_OBJECTIVE, refine_weights=DEFAULT_W_GRID)
        rows = evaluate_predictions(test, paper)
        searched = evaluate_predictions(test, search.policy)["merged"]
        val_rows = evaluate_predictions(val, paper)
        out[set_name] = {
            "initial": _short(rows["initial"]), "refine": _short(rows["refine"]),
            "merged_paper": _short(rows["merged"]), "merged_searched": _short(searched),
            "merged_safe": _short(evaluate_predictions(test, safe.policy)["merged"]),
            "searched_policy": search.policy.to_dict(), "searched_on": "val",
            "safe_policy": safe.policy.to_dict(), "safe_fallback": safe.info.get("fallback"),
            "merged_blend": _short(evaluate_predictions(test, blend.policy)["merged"]),
            "blend_policy": blend.policy.to_dict(), "blend_fallback": blend.info.get("fallback"),
            "val": {"initial": _short(val_rows["initial"]), "refine": _short(val_rows["refine"])},
        }
    out["zind"] = evaluate_real_rooms(refine_ckpt, MergePolicy.from_dict(out["far_real"]["safe_policy"]),
                                      MergePolicy.from_dict(out["far_real"]["blend_policy"]))
    return out


def evaluate_real_rooms(refine_ckpt: Path, far_real_safe: MergePolicy,
                        far_real_blend: MergePolicy | None = None) -> dict[str, Any]:
    """Both stages and three merges on the held-out real rooms (the ZInD sample's test split)."""
    cache = OUT / "cache"
    test = cached_predictions(INITIAL_CKPT, refine_ckpt, ZIND_SET, "test", cache, batch_size=16, device="cpu")
    train_rooms = cached_predictions(INITIAL_CKPT, refine_ckpt, ZIND_SET, "train", cache, batch_size=16,
                                     device="cpu")
    on_train = search_policy(train_rooms, objective="iou2d").policy
    rows = evaluate_predictions(test, MergePolicy())
    return {"initial": _short(rows["initial"]), "refine": _short(rows["refine"]),
            "merged_paper": _short(rows["merged"]),
            "merged_safe": _short(evaluate_predictions(test, far_real_safe)["merged"]),
            "merged_train_rooms": _short(evaluate_predictions(test, on_train)["merged"]),
            **({} if far_real_blend is None else {
                "merged_blend": _short(evaluate_predictions(test, far_real_blend)["merged"]),
                "blend_policy": far_real_blend.to_dict()}),
            "safe_policy": far_real_safe.to_dict(), "train_rooms_policy": on_train.to_dict(),
            "n_panoramas": int(test.valid.shape[0])}


def train_set_error(refine_ckpt: Path, n: int = 60) -> dict[str, Any]:
    """Both stages on the first ``n`` training rooms, un-augmented (the train side of the gap)."""
    samples = open_spec(INITIAL_DATA, split="train")
    samples = [samples[i] for i in range(n)]
    out = {}
    for stage, ckpt in (("initial", INITIAL_CKPT), ("refine", refine_ckpt)):
        model, c = model_from_checkpoint(ckpt)
        out[stage] = _short(evaluate_model(model, samples, int(c["config"]["width"]), batch_size=16))
    return out


def signed_bias(refine_ckpt: Path) -> dict[str, Any]:
    """Mean signed floor-depth error ``d_pred - d_gt`` (m) per GT bin, both stages, both test sets.

    Read from the prediction cache (no forward pass when :func:`evaluate_run` ran). Positive:
    the stage puts the wall too far.
    """
    out: dict[str, Any] = {}
    for set_name, spec in EVAL_SETS.items():
        ps = cached_predictions(INITIAL_CKPT, refine_ckpt, spec, "test", OUT / "cache", batch_size=16, device="cpu")
        ok = ps.valid & np.isfinite(ps.gt_depth_m)
        lab = depth_bin_labels(ps.gt_depth_m)
        out[set_name] = {}
        for stage, lat in (("initial", ps.init_floor_lat), ("refine", ps.ref_floor_lat)):
            err = floor_depth_m(lat, ps.camera_height_m) - ps.gt_depth_m
            out[set_name][stage] = [float(err[ok & (lab == k)].mean()) if np.any(ok & (lab == k)) else math.nan
                                    for k in range(1, N_DEPTH_BINS + 1)]
    return out


def run_variant(name: str) -> dict[str, Any]:
    result_path = OUT / "results" / f"{name}.json"
    if result_path.is_file():
        log.info("%s: done (%s)", name, result_path)
        return json.loads(result_path.read_text())
    overrides, what = VARIANTS[name]
    t0 = time.perf_counter()
    ckpt = train_stage(name, overrides, OUT / "refine" / name)
    train_s = time.perf_counter() - t0
    cfg = load_config(TrainConfig, None, overrides)
    hist = json.loads((OUT / "refine" / name / "metrics.json").read_text())
    curve_path = OUT / "refine" / name / "curve.json"
    res = {
        "name": name, "what": what, "overrides": overrides, "config": to_dict(cfg), "train_s": train_s,
        "best": hist["best"], "history": hist["epochs"],
        "curve": json.loads(curve_path.read_text()) if curve_path.is_file() else [],
        "test": evaluate_run(ckpt), "train_set": train_set_error(ckpt), "bias": signed_bias(ckpt),
        "seed": SEED, "width": WIDTH, "recipe": RECIPE, "command": "OMP_NUM_THREADS=1 python benchmarks/farwall.py "
        + ("" if RECIPE == "procedural" else f"--recipe {RECIPE} ")
        + ("" if (WIDTH, INITIAL_RUN_EPOCHS, REFINE_EPOCHS) == (256, INITIAL_EPOCHS, EPOCHS) else
           f"--width {WIDTH} --initial-epochs {INITIAL_RUN_EPOCHS} --epochs {REFINE_EPOCHS} ")
        + f"--seed {SEED} --only {name}",
    }
    result_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = result_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, result_path)
    log.info("%s: written %s", name, result_path)
    return res


def reevaluate(name: str) -> None:
    """Score a finished variant again (its checkpoint, the prediction caches): the merge rows
    as the code now builds them, everything else of the result kept."""
    path = OUT / "results" / f"{name}.json"
    if not path.is_file():
        log.info("%s: no result to score again (%s)", name, path)
        return
    res = json.loads(path.read_text())
    res["test"] = evaluate_run(OUT / "refine" / name / "best.pt")
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, path)
    log.info("%s: scored again, %s", name, path)


def ensure_initial() -> None:
    if not (OUT / "stages" / "initial" / "DONE").is_file():
        train_stage("initial", INITIAL, OUT / "stages" / "initial")
        (OUT / "stages" / "initial" / "DONE").write_text("done\n")


def distributions() -> dict[str, Any]:
    path = OUT / "results" / "_distribution.json"
    if path.is_file():
        return json.loads(path.read_text())
    res = {
        "initial (two-way U(1,2))": training_distribution(INITIAL),
        "refine (outward U(1,2.5))": training_distribution(VARIANTS["baseline"][0]),
        "refine, far_frac 0.4": training_distribution(VARIANTS["far40"][0]),
        "refine, no stretch": training_distribution(VARIANTS["stretch1"][0]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    return res


# --------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------
def _mean_bins(row: dict[str, Any], bins: list[int]) -> float:
    """Column-weighted mean error over ``bins`` (pooled, as the metrics pool a bin)."""
    s = sum(row[f"depth_err_{k}m"] * row[f"depth_count_{k}m"] for k in bins if row[f"depth_count_{k}m"])
    n = sum(row[f"depth_count_{k}m"] for k in bins)
    return s / n if n else math.nan


def _summary_line(name: str, res: dict[str, Any], set_name: str) -> str:
    t = res["test"][set_name]
    ini = t["initial"]
    cells = [name]
    for row in ("refine", "merged_paper", "merged_searched", "merged_safe"):
        r = t.get(row)
        cells.append(f"{_mean_bins(r, FAR_BINS) / _mean_bins(ini, FAR_BINS):.2f}" if r else "–")
    for row in ("merged_paper", "merged_searched", "merged_safe"):
        r = t.get(row)
        cells.append(f"{_mean_bins(r, NEAR_BINS) / _mean_bins(ini, NEAR_BINS):.3f}" if r else "–")
    wins = sum(t["refine"][f"depth_err_{k}m"] < ini[f"depth_err_{k}m"] for k in FAR_BINS)
    cells.append(f"{wins}/6")
    cells += [f"{100 * t[r]['iou2d']:.1f}" for r in ("initial", "refine", "merged_paper", "merged_searched")]
    p = t["searched_policy"]
    cells.append(f"{p['u_threshold']:g} / {p['distance_threshold']:g}")
    cells.append(_policy_text(t["safe_policy"], t.get("safe_fallback")) if "safe_policy" in t else "–")
    return "| " + " | ".join(cells) + " |"


def _policy_text(policy: dict[str, Any], fallback: str | None = None) -> str:
    """``u / d`` in metres, or what a fallback policy is."""
    if policy.get("mode") == "initial":
        return "merge nothing" + (" (fallback)" if fallback else "")
    w = float(policy.get("refine_weight", 1.0))
    return (f"{policy['u_threshold']:g} / {policy['distance_threshold']:g}" + (f", w {w:g}" if w < 1 else "")
            + (f" ({fallback} fallback)" if fallback else ""))


def selection_rule() -> str:
    """The safe selection rule in words, from the objective registry."""
    return f"`{SAFE_OBJECTIVE}`: {OBJECTIVES[SAFE_OBJECTIVE].rule()}"


def report(results: dict[str, dict[str, Any]], dist: dict[str, Any] | None) -> str:
    lines = ["<!-- generated by `python benchmarks/farwall.py --report`; do not edit by hand -->", ""]
    lines += ["### Settings", "", f"Initial stage (trained once, shared): `{' '.join(INITIAL)}`.", "",
              f"Training rooms: `{TRAIN_DATA}`. Test sets: " + ", ".join(
                  f"{k} `{v}` (split test; thresholds searched on its split val, objective depth_err_mean)"
                  for k, v in EVAL_SETS.items()) + ".", "",
              f"Safe selection (rows 'merged safe'): {selection_rule()}; searched on the test set's own "
              "validation split.", ""]
    for set_name in EVAL_SETS:
        have = {n: r for n, r in results.items() if set_name in r["test"]}
        if not have:
            continue
        lines += [f"### Summary, {set_name} test set", "",
                  "Ratios to the initial stage of the column-pooled mean depth error over 5–10 m (far) and "
                  "1–4 m (near); 'refine wins' = far bins (5..10) where the refinement stage beats the "
                  "initial one; 2D IoU in %; the searched policy and the safe selection's (u / d, metres).", "",
                  "| variant | far: refine | far: merged paper | far: merged searched | far: merged safe "
                  "| near: merged paper | near: merged searched | near: merged safe | refine wins | IoU initial "
                  "| IoU refine | IoU merged paper | IoU merged searched | searched u / d | safe u / d |",
                  "|---|" + "---:|" * 14]
        lines += [_summary_line(n, r, set_name) for n, r in have.items()]
        lines.append("")
    for name, res in results.items():
        own = " ".join(res["overrides"][len(SHARED):])
        lines += [f"### {name}: {res['what']}", "", f"`{res['command']}`; overrides: `{own}`; "
                  f"best epoch {res['best'].get('epoch')} on {res['best'].get('metric')}; trained in "
                  f"{res['train_s']:.0f} s.", ""]
        for set_name in EVAL_SETS:
            if set_name not in res["test"]:
                continue
            t = res["test"][set_name]
            rows = {"Initial stage": t["initial"], "Refinement stage": t["refine"],
                    "Merged, paper 0.2 m / 5 m": t["merged_paper"],
                    f"Merged, searched {t['searched_policy']['u_threshold']:g} m / "
                    f"{t['searched_policy']['distance_threshold']:g} m": t["merged_searched"]}
            if "merged_safe" in t:
                rows[f"Merged, safe selection {_policy_text(t['safe_policy'], t.get('safe_fallback'))}"] = \
                    t["merged_safe"]
            lines += [f"{set_name} test set:", "", paper_table(rows), ""]
        if res.get("curve"):
            lines += ["Learning curve (per epoch, " + res["curve"][0]["set"] + "): mean depth error by far bin, m",
                      "", "| epoch | " + " | ".join(str(k) for k in FAR_BINS) + " | far (>= 5 m) | own val "
                      + res["best"].get("metric", "") + " |", "|---:|" + "---:|" * (len(FAR_BINS) + 2)]
            own = {h["epoch"]: h.get(f"val/{res['best'].get('metric')}", math.nan) for h in res["history"]}
            for c in res["curve"]:
                lines.append(f"| {c['epoch']} | " + " | ".join(f"{c[f'depth_err_{k}m']:.3f}" for k in FAR_BINS)
                             + f" | {c['far_depth_err']:.3f} | {own.get(c['epoch'], math.nan):.3f} |")
            lines.append("")
        if res.get("bias"):
            lines += ["Mean signed depth error (m, prediction - ground truth; > 0: wall put too far) by bin:", "",
                      "| test set, stage | " + " | ".join(str(k) for k in range(1, N_DEPTH_BINS + 1)) + " |",
                      "|---|" + "---:|" * N_DEPTH_BINS]
            for set_name, by_stage in res["bias"].items():
                for stage, v in by_stage.items():
                    lines.append(f"| {set_name}, {stage} | " + " | ".join(f"{x:+.3f}" for x in v) + " |")
            lines.append("")
        ts = res.get("train_set")
        if ts:
            lines += ["Training rooms (first 60, no augmentation), the train side of the gap:", "",
                      paper_table({"Initial stage (train)": ts["initial"], "Refinement stage (train)": ts["refine"]}),
                      ""]
    if dist:
        lines += ["### Training columns per depth bin", "",
                  "Valid columns per epoch of the training targets (300 rooms x 256 columns), "
                  "raw and as each stage's augmentation draws them (mean of epochs 0 and 1).", "",
                  "| data | " + " | ".join(str(k) for k in range(1, N_DEPTH_BINS + 1))
                  + " | bins 5..10 share (d >= 4 m) |",
                  "|---|" + "---:|" * (N_DEPTH_BINS + 1)]
        seen_raw = set()
        for name, d in dist.items():
            for which in ("raw", "augmented_per_epoch"):
                v = d[which]
                if which == "raw":
                    key = json.dumps(v)
                    if key in seen_raw:
                        continue
                    seen_raw.add(key)
                label = f"{name}, {'raw' if which == 'raw' else 'augmented'}"
                far = sum(v[4:]) / max(1, sum(v))
                lines.append(f"| {label} | " + " | ".join(f"{x:.0f}" for x in v) + f" | {100 * far:.1f} % |")
        lines.append("")
    return "\n".join(lines)


def seed_results(prefix: str = "") -> dict[str, dict[int, dict[str, Any]]]:
    """``variant -> seed -> result`` over every seed folder of the study (``prefix``: a
    recipe's folders, e.g. ``real-``)."""
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for d in sorted(BASE.glob(f"{prefix}seed*/results")):
        seed = int(d.parent.name[len(prefix) + len("seed"):])
        for p in sorted(d.glob("*.json")):
            if not p.name.startswith("_"):
                out.setdefault(p.stem, {})[seed] = json.loads(p.read_text())
    return out


def _stats(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value)."""
    a = np.asarray(values, float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def _pm(values: list[float], fmt: str = ".3f", scale: float = 1.0) -> str:
    m, sd = _stats([scale * v for v in values])
    return f"{m:{fmt}} ± {sd:{fmt}}"


ROWS = (("initial", "Initial stage"), ("refine", "Refinement stage"),
        ("merged_paper", "Merged, paper 0.2 m / 5 m"), ("merged_searched", "Merged, searched on val"),
        ("merged_safe", "Merged, safe selection on val"),
        ("merged_blend", "Merged, safe selection on val, blend weight searched"))
MERGED = ("merged_paper", "merged_searched", "merged_safe", "merged_blend")


def seed_summary(by_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Per test set: per-row bin errors and IoU over seeds, the ratios and the target checks.

    Only the test sets and rows every seed has (older results lack ``far_real`` and
    ``merged_safe``)."""
    out: dict[str, Any] = {"seeds": sorted(by_seed)}
    for set_name in EVAL_SETS:
        if not all(set_name in by_seed[s]["test"] for s in by_seed):
            continue
        tests = [by_seed[s]["test"][set_name] for s in sorted(by_seed)]
        names = [r for r, _ in ROWS if all(r in t for t in tests)]
        rows = {r: {"bins": [[t[r][f"depth_err_{k}m"] for t in tests] for k in range(1, N_DEPTH_BINS + 1)],
                    "iou2d": [t[r]["iou2d"] for t in tests]} for r in names}
        ratios = {}
        for r in [n for n in names if n != "initial"]:
            ratios[r] = {"far": [_mean_bins(t[r], FAR_BINS) / _mean_bins(t["initial"], FAR_BINS) for t in tests],
                         "near": [_mean_bins(t[r], NEAR_BINS) / _mean_bins(t["initial"], NEAR_BINS) for t in tests]}
        mean = {r: [float(np.mean(v)) for v in rows[r]["bins"]] for r in names}
        sd_init = [_stats(v)[1] for v in rows["initial"]["bins"]]
        refine_wins = [k for k in FAR_BINS if mean["refine"][k - 1] < mean["initial"][k - 1]]
        checks: dict[str, Any] = {"refine_better_every_far_bin": len(refine_wins) == len(FAR_BINS),
                                  "refine_wins": refine_wins}
        for r in [n for n in MERGED if n in names]:
            worse = [k for k in range(1, N_DEPTH_BINS + 1)
                     if mean[r][k - 1] - mean["initial"][k - 1] > sd_init[k - 1]]
            # every seed on its own: bins where the merge is worse than the initial stage at all
            per_seed = [[k for k in range(1, N_DEPTH_BINS + 1)
                         if t[r][f"depth_err_{k}m"] > t["initial"][f"depth_err_{k}m"]] for t in tests]
            checks[r] = {"bins_worse_by_seed": per_seed,
                         "far_ratio": _stats(ratios[r]["far"]), "near_ratio": _stats(ratios[r]["near"]),
                         "far_ok": _stats(ratios[r]["far"])[0] <= 0.75,
                         "near_ok": _stats(ratios[r]["near"])[0] <= 1.02,
                         "bins_worse_than_one_sd": worse,
                         "iou_better": float(np.mean(rows[r]["iou2d"])) > float(np.mean(rows["initial"]["iou2d"]))}
        out[set_name] = {"rows": rows, "ratios": ratios, "checks": checks}
    return out


def paper_zind_rows() -> list[str]:
    """The paper's ZInD depth-error rows (italic, no IoU), to append to a bin table for scale."""
    paper = (load_paper_tables() or {}).get("ablation_two_stage_zind") or {}
    return [f"| *paper, ZInD: {label}* | " + " | ".join(f"*{v:.2f}*" for v in row["bins"]) + " | |"
            for label, row in paper.items()]


def seed_overview(summary: dict[str, Any]) -> list[str]:
    """One line per variant of the seed study: the target checks side by side."""
    lines = ["| variant (seeds) | far test: merged / initial, 5–10 m | 1–4 m | refinement better than initial "
             "(far bins of 5..10) | default test: bins worse than initial by > 1 seed-std | default 2D IoU, "
             "merged / initial % |", "|---|---:|---:|---|---|---|"]
    for name, sm in summary.items():
        far, dflt = sm["far"]["checks"], sm["default"]["checks"]
        mp = far["merged_paper"]
        iou = sm["default"]["rows"]
        lines.append(f"| {name} ({', '.join(map(str, sm['seeds']))}) | {mp['far_ratio'][0]:.2f} ± "
                     f"{mp['far_ratio'][1]:.2f} | {mp['near_ratio'][0]:.3f} ± {mp['near_ratio'][1]:.3f} | "
                     f"{', '.join(map(str, far['refine_wins'])) or 'none'} "
                     f"({len(far['refine_wins'])}/{len(FAR_BINS)}) | "
                     f"{', '.join(map(str, dflt['merged_paper']['bins_worse_than_one_sd'])) or 'none'} | "
                     f"{100 * np.mean(iou['merged_paper']['iou2d']):.1f} / "
                     f"{100 * np.mean(iou['initial']['iou2d']):.1f} |")
    return lines


def profiles_overview(summary: dict[str, Any]) -> list[str]:
    """Per variant, far profile and merge (paper, safe): ratios to the initial stage and, per
    seed, the bins of 1..10 where the merge is worse than the initial stage."""
    lines = ["| variant (seeds) | test set | merge | merged / initial, 5–10 m | 1–4 m | bins worse than initial, "
             "per seed | 2D IoU merged / initial % |", "|---|---|---|---:|---:|---|---|"]
    for name, sm in summary.items():
        for set_name in ("far", "far_real"):
            if set_name not in sm:
                continue
            c, rows = sm[set_name]["checks"], sm[set_name]["rows"]
            for r in ("merged_paper", "merged_safe"):
                if r not in c:
                    continue
                cr = c[r]
                worse = "; ".join(f"s{s}: {', '.join(map(str, b)) or 'none'}"
                                  for s, b in zip(sm["seeds"], cr["bins_worse_by_seed"], strict=True))
                lines.append(f"| {name} ({', '.join(map(str, sm['seeds']))}) | {set_name} | {dict(ROWS)[r]} | "
                             f"{cr['far_ratio'][0]:.2f} ± {cr['far_ratio'][1]:.2f} | "
                             f"{cr['near_ratio'][0]:.3f} ± {cr['near_ratio'][1]:.3f} | {worse} | "
                             f"{100 * np.mean(rows[r]['iou2d']):.1f} / {100 * np.mean(rows['initial']['iou2d']):.1f} |")
    return lines


def _bin_table(set_name: str, rows: dict[str, Any]) -> list[str]:
    """One test set's rows over seeds: mean ± std of every depth bin and the 2D IoU."""
    lines = [f"{set_name} test set (mean depth error, m, by ground-truth depth bin; 2D IoU %):", "",
             "| Model | " + " | ".join(str(k) for k in range(1, N_DEPTH_BINS + 1)) + " | 2D IoU (%) |",
             "|---|" + "---:|" * (N_DEPTH_BINS + 1)]
    for r, label in [(r, label) for r, label in ROWS if r in rows]:
        lines.append(f"| {label} | " + " | ".join(_pm(v, ".2f") for v in rows[r]["bins"])
                     + f" | {_pm(rows[r]['iou2d'], '.1f', 100)} |")
    return lines


def seed_report(by_variant: dict[str, dict[int, dict[str, Any]]],
                names: tuple[str, ...] = SEED_VARIANTS) -> tuple[str, dict[str, Any]]:
    """The seed study's tables (Markdown: an overview of ``SEED_VARIANTS``, then the full
    tables of ``names``) and its summary of every seed variant (for JSON)."""
    summary: dict[str, Any] = {name: seed_summary(by_variant[name]) for name in SEED_VARIANTS
                               if by_variant.get(name)}
    lines = ["<!-- generated by `python benchmarks/farwall.py --report`; do not edit by hand -->", "",
             "Merged rows use the paper's fixed policy (0.2 m / 5 m); mean ± sample std over training seeds.", "",
             *seed_overview({n: sm for n, sm in summary.items() if "far" in sm and "default" in sm}), "",
             "Both far profiles (procedural, and the same rooms wearing real appearance), the paper's "
             f"policy and the safe selection ({selection_rule()}):", "", *profiles_overview(summary), ""]
    for name in names:
        by_seed = by_variant.get(name, {})
        if not by_seed:
            continue
        sm = summary[name]
        what = next(iter(by_seed.values()))["what"]
        lines += [f"#### {name}: {what}", "",
                  f"Training seeds {', '.join(map(str, sm['seeds']))}; mean ± sample std over seeds; "
                  f"`OMP_NUM_THREADS=1 python benchmarks/farwall.py --seed {','.join(map(str, sm['seeds']))} "
                  f"--only {name}`.", ""]
        for set_name in [s for s in EVAL_SETS if s in sm]:
            rows = sm[set_name]["rows"]
            lines += _bin_table(set_name, rows)
            if set_name == "far":
                lines += paper_zind_rows()
            c = sm[set_name]["checks"]
            lines += ["", "| ratio to the initial stage | far (5–10 m) | near (1–4 m) | bins worse than initial "
                      "by > 1 seed-std | IoU better |", "|---|---:|---:|---|---|"]
            for r in [r for r in MERGED if r in c]:
                cr = c[r]
                lines.append(f"| {dict(ROWS)[r]} | {cr['far_ratio'][0]:.2f} ± {cr['far_ratio'][1]:.2f} | "
                             f"{cr['near_ratio'][0]:.3f} ± {cr['near_ratio'][1]:.3f} | "
                             f"{', '.join(map(str, cr['bins_worse_than_one_sd'])) or 'none'} | "
                             f"{'yes' if cr['iou_better'] else 'no'} |")
            fr = sm[set_name]["ratios"]["refine"]["far"]
            lines += ["", f"Refinement stage alone: far {_pm(fr, '.2f')} of the initial stage's; better in "
                      f"far bins {', '.join(map(str, c['refine_wins'])) or 'none'} "
                      f"({len(c['refine_wins'])}/{len(FAR_BINS)}).", ""]
    return "\n".join(lines), summary


def resolution_report() -> str:
    """Runs at other resolutions / epochs (``--width``): far test set, beside the same seed
    and variant in the default setting (128x256)."""
    lines: list[str] = []
    for d in sorted(BASE.glob("w*-seed*/results")):
        for p in sorted(d.glob("*.json")):
            if p.name.startswith("_"):
                continue
            res = json.loads(p.read_text())
            base_p = BASE / f"seed{res['seed']}" / "results" / p.name
            ref = json.loads(base_p.read_text()) if base_p.is_file() else None
            w = res["width"]
            lines += [f"#### {p.stem} at {w // 2}x{w} ({d.parent.name}), seed {res['seed']}", "",
                      f"`{res['command']}`; trained in {res['train_s'] / 60:.0f} min "
                      f"(refinement stage; best epoch {res['best'].get('epoch')}).", ""]
            for set_name in EVAL_SETS:
                t = res["test"][set_name]
                rows = {f"Initial stage, {w // 2}x{w}": t["initial"], f"Refinement stage, {w // 2}x{w}": t["refine"],
                        f"Merged, paper 0.2 m / 5 m, {w // 2}x{w}": t["merged_paper"]}
                if ref is not None:
                    r = ref["test"][set_name]
                    rows.update({"Initial stage, 128x256 (same seed)": r["initial"],
                                 "Refinement stage, 128x256": r["refine"],
                                 "Merged, paper 0.2 m / 5 m, 128x256": r["merged_paper"]})
                far = _mean_bins(t["merged_paper"], FAR_BINS) / _mean_bins(t["initial"], FAR_BINS)
                near = _mean_bins(t["merged_paper"], NEAR_BINS) / _mean_bins(t["initial"], NEAR_BINS)
                wins = [k for k in FAR_BINS if t["refine"][f"depth_err_{k}m"] < t["initial"][f"depth_err_{k}m"]]
                lines += [f"{set_name} test set:", "", paper_table(rows), "",
                          f"At {w // 2}x{w}: merged / initial far {far:.2f}, near {near:.3f}; refinement stage "
                          f"better in far bins {', '.join(map(str, wins)) or 'none'}.", ""]
    return "\n".join(lines) if lines else "No run at another resolution yet (`--width 1024`)."


SWEEP_DIR = ROOT / "runs" / "farwall-sweep" / "farwall12"
SWEEP_CMD = ("u2rle sweep --space search_spaces/farwall.yaml --num-samples 6 --num-cpus 2 "
             "--storage runs/farwall-sweep --name farwall12")
# the sweep of farwall.yaml with the safe selection (far_depth_err_safe), its champion also
# scored on the held-out real rooms (--sweep-zind)
SAFE_SWEEP_DIR = ROOT / "runs" / "farwall-sweep" / "farwall_safe"
SAFE_SWEEP_CMD = ("u2rle sweep --space search_spaces/farwall.yaml --num-samples 4 --num-cpus 2 "
                  "--storage runs/farwall-sweep --name farwall_safe")
SWEEP_ZIND = "zind_metrics.json"  # in the best trial's folder


def sweep_real_rooms(sweep_dir: Path) -> dict[str, Any]:
    """The sweep's best trial (chosen on validation) on the held-out real rooms: both stages,
    the merge with the trial's own policy and with the paper's; written into the trial's
    folder as ``zind_metrics.json``."""
    from pipelines.trial import evaluate_trial

    summary = json.loads((sweep_dir / "summary.json").read_text())
    trial_dir = sweep_dir / "trials" / str(summary["best_trial_id"])
    rows = evaluate_trial(trial_dir, "test", data=ZIND_SET)
    out: dict[str, Any] = {k: _short(v) for k, v in rows.items() if isinstance(v, dict)}
    out.update(data=ZIND_SET, split="test", policy=json.loads((trial_dir / "result.json").read_text())["policy"])
    (trial_dir / SWEEP_ZIND).write_text(json.dumps(out, indent=1))
    log.info("best trial %s on the held-out real rooms: %s", trial_dir.name,
             {k: round(v["iou2d"], 4) for k, v in out.items() if isinstance(v, dict) and "iou2d" in v})
    return out


def sweep_report(sweep_dir: Path, cmd: str = SWEEP_CMD) -> str:
    """The far-wall sweep: every trial's parameters and validation objective, and its best
    trial (chosen on validation) scored on the far profile's test split (and on the held-out
    real rooms, when :func:`sweep_real_rooms` ran)."""
    summary_path = sweep_dir / "summary.json"
    if not summary_path.is_file():
        return f"The far-wall sweep has not finished (`{cmd}`; no {summary_path.name} in {sweep_dir})."
    summary = json.loads(summary_path.read_text())
    best = summary.get("best_trial_id")
    search_p = sweep_dir / "trials" / str(best) / "merge_search.json"
    if "objective" not in summary and search_p.is_file():  # the objective the trials' merges were chosen on
        summary["objective"] = json.loads(search_p.read_text()).get("objective")
    lines = [f"`{cmd}` ({summary.get('n_trials')} trials, {summary.get('n_errored')} errored, "
             f"{summary.get('stage_trainings')} stage trainings, {summary.get('wall_s', 0) / 60:.0f} min); MLflow "
             f"experiment `{summary.get('experiment')}`, the best trial chosen on validation "
             f"(`{summary.get('objective', 'depth_err_mean')}` of the merge on far-rich validation rooms"
             + (f": {OBJECTIVES[summary['objective']].rule()}" if summary.get("objective") in OBJECTIVES else "")
             + ").", "",
             "| trial | nu | lambda | stretch max | u (m) | d (m) | val objective | val far_depth_err |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for d in sorted((sweep_dir / "trials").iterdir()):
        res_p, par_p = d / "result.json", d / "params.json"
        if not (res_p.is_file() and par_p.is_file()):
            continue
        par, met = json.loads(par_p.read_text()), json.loads(res_p.read_text())["metrics"]
        mark = " (best)" if d.name == best else ""
        keys = ("refine.loss.nu", "refine.loss.lam", "refine.augment.stretch_max", "merge.u_threshold",
                "merge.distance_threshold")
        cells = [f"{par.get(k, math.nan):.2f}" for k in keys]
        cells += [f"{met.get('objective', math.nan):.4f}", f"{met.get('val/far_depth_err', math.nan):.3f}"]
        lines.append(f"| {d.name}{mark} | " + " | ".join(cells) + " |")
    test_p = sweep_dir / "trials" / str(best) / "test_metrics.json"
    if best and test_p.is_file():
        t = json.loads(test_p.read_text())
        rows = {"Initial stage": t["initial"], "Refinement stage": t["refine"],
                "Merged, the trial's policy": t["merged"]}
        if "merged_paper" in t:
            rows["Merged, paper 0.2 m / 5 m"] = t["merged_paper"]
        def ratios(row: dict[str, Any]) -> str:
            far = _mean_bins(row, FAR_BINS) / _mean_bins(t["initial"], FAR_BINS)
            return f"far (5–10 m) {far:.2f}, near (1–4 m) " \
                   f"{_mean_bins(row, NEAR_BINS) / _mean_bins(t['initial'], NEAR_BINS):.3f}"

        wins = [k for k in FAR_BINS if t["refine"][f"depth_err_{k}m"] < t["initial"][f"depth_err_{k}m"]]
        table = "\n".join([paper_table(rows), *paper_zind_rows()])
        lines += ["", f"Best trial {best} on the far profile's test split "
                  "(`synthetic:n=100,seed=11,profile=far,val_size=40,test_size=100`, split test):", "",
                  table, "",
                  f"Merged / initial with the trial's policy: {ratios(t['merged'])}"
                  + (f"; with the paper's 0.2 m / 5 m: {ratios(t['merged_paper'])}" if "merged_paper" in t else "")
                  + f" (targets ≤ 0.75, ≤ 1.02); refinement stage better in far bins "
                  f"{', '.join(map(str, wins)) or 'none'} ({len(wins)}/{len(FAR_BINS)})."]
    zind_p = sweep_dir / "trials" / str(best) / SWEEP_ZIND
    if best and zind_p.is_file():
        z = json.loads(zind_p.read_text())
        lines += ["", f"Best trial {best} on the held-out real ZInD rooms (the protocol of [results.md](results.md), "
                  "room 06; `python benchmarks/farwall.py --sweep-zind`; depth error by bin, m):", "",
                  "| Model | 1 | 2 | 3 | 4 | 5 | 2D IoU (%) | minus initial (points) |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for key, label in (("initial", "Initial stage"), ("refine", "Refinement stage"),
                           ("merged", f"Merged, the trial's policy ({z['policy']['u_threshold']:.2f} m / "
                                      f"{z['policy']['distance_threshold']:.2f} m)"),
                           ("merged_paper", "Merged, paper 0.2 m / 5 m")):
            if key in z:
                r = z[key]
                lines.append(f"| {label} | " + " | ".join(f"{r.get(f'depth_err_{k}m', math.nan):.2f}"
                                                          for k in range(1, 6))
                             + f" | {100 * r['iou2d']:.1f} | {100 * (r['iou2d'] - z['initial']['iou2d']):+.1f} |")
    return "\n".join(lines)


ZIND_ROWS = (("initial", "Initial stage"), ("refine", "Refinement stage"),
             ("merged_paper", "Merged, paper 0.2 m / 5 m"),
             ("merged_safe", "Merged, the recipe's own policy (safe selection on far_real validation)"),
             ("merged_blend", "Merged, the same selection with the blend weight searched"),
             ("merged_train_rooms", "Merged, policy searched on the training rooms' panoramas (2D IoU)"))


# the real recipe's variants docs/farwall.md prints, each between its own markers
REAL_VARIANTS = {"combo_real": "real", "combo_real_long": "real_long"}


def real_report(by_seed: dict[int, dict[str, Any]], variant: str = "combo_real") -> str:
    """The real recipe (``--recipe real``) over its seeds: the targets of the far-wall claim
    in real-looking rooms, every bin of both far profiles, and the held-out real rooms."""
    sm = seed_summary(by_seed)
    seeds = sm["seeds"]
    res0 = next(iter(by_seed.values()))
    ref_epochs = res0.get("config", {}).get("optim", {}).get("epochs", EPOCHS)
    cmd = (f"OMP_NUM_THREADS=1 python benchmarks/farwall.py --recipe real --seed {','.join(map(str, seeds))} "
           f"--only {variant}")
    lines = ["<!-- generated by `python benchmarks/farwall.py --report`; do not edit by hand -->", "",
             f"`{cmd}`: both stages EfficientNet-Lite0 from its ImageNet weights + CPHC, LSTM 64, "
             f"{WIDTH // 2}x{WIDTH}; the initial stage on 300 real-appearance rooms, {INITIAL_EPOCHS} epochs; the "
             f"refinement stage {res0['what'].split(': ', 1)[-1]}, {ref_epochs} epochs. Training seeds "
             f"{', '.join(map(str, seeds))}; mean ± sample std over seeds. Safe selection: {selection_rule()}.", ""]
    far_r, near_r = sm["far_real"]["checks"], [sm[k]["checks"] for k in ("far", "far_real", "default")]
    zind = [by_seed[s]["test"]["zind"] for s in seeds if "zind" in by_seed[s]["test"]]
    lines += ["| target (issue) | merge | measured | target |", "|---|---|---:|---:|"]
    for r in [r for r in ("merged_paper", "merged_safe", "merged_blend") if r in far_r]:
        c = far_r[r]
        lines.append(f"| merged / initial, 5–10 m, far profile with real appearance | {dict(ROWS)[r]} | "
                     f"{c['far_ratio'][0]:.2f} ± {c['far_ratio'][1]:.2f} | ≤ 0.55 |")
        worse = "; ".join(f"s{s}: {len([k for k in b if k >= 5])}" for s, b in zip(seeds, c["bins_worse_by_seed"],
                                                                                   strict=True))
        lines.append(f"| bins 5–10 m where merged is worse than initial, per seed | {dict(ROWS)[r]} | {worse} | "
                     "0, every seed |")
        near = ", ".join(f"{name} {cc[r]['near_ratio'][0]:.3f}" for name, cc in zip(("far", "far_real", "default"),
                                                                                     near_r, strict=True))
        lines.append(f"| merged / initial, 1–4 m, by test set | {dict(ROWS)[r]} | {near} | ≤ 1.00 |")
        iou = sm["far_real"]["rows"][r]["iou2d"]
        lines.append(f"| merged far-profile 2D IoU, real appearance | {dict(ROWS)[r]} | {_pm(iou, '.1f', 100)} % | "
                     "≥ 88 % |")
    if zind:
        for r in [r for r in ("merged_safe", "merged_blend", "merged_paper", "merged_train_rooms")
                  if all(r in z for z in zind)]:
            m, sd = _stats([100 * (z[r]["iou2d"] - z["initial"]["iou2d"]) for z in zind])
            lines.append(f"| merged minus initial 2D IoU, held-out real ZInD rooms ({zind[0]['n_panoramas']} "
                         f"panoramas) | {dict(ZIND_ROWS)[r]} | {m:+.1f} ± {sd:.1f} points | ≥ +1 |")
    lines.append("")
    for set_name in ("far_real", "far", "default"):
        lines += [*_bin_table(set_name, sm[set_name]["rows"]), ""]
    if zind:
        lines += [f"Held-out real ZInD rooms (the protocol of [results.md](results.md): room 06, "
                  f"{zind[0]['n_panoramas']} panoramas; depth error by bin, m; 2D IoU %):", "",
                  "| Model | 1 | 2 | 3 | 4 | 5 | 2D IoU (%) |", "|---|---:|---:|---:|---:|---:|---:|"]
        for r, label in [(r, label) for r, label in ZIND_ROWS if all(r in z for z in zind)]:
            bins = [[z[r].get(f"depth_err_{k}m", math.nan) for z in zind] for k in range(1, 6)]
            lines.append(f"| {label} | " + " | ".join(_pm(b, ".2f") for b in bins)
                         + f" | {_pm([z[r]['iou2d'] for z in zind], '.1f', 100)} |")
        pol = "; ".join(f"s{s}: safe {_policy_text(z['safe_policy'])}"
                        + (f", blended {_policy_text(z['blend_policy'])}" if "blend_policy" in z else "")
                        + f", training rooms {_policy_text(z['train_rooms_policy'])}"
                        for s, z in zip(seeds, zind, strict=True))
        lines += ["", f"Policies (u / d): {pol}.", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# A depth correction of the refinement stage, fitted on validation (a study; not adopted)
# --------------------------------------------------------------------------------------
CORRECTION_KNOTS_M = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 12.0)
CORRECTION_MIN_COLUMNS = 50  # a knot needs this many validation columns near it, else it keeps ratio 1
CORRECTIONS = ("none", "scale", "per_depth")


def fit_depth_correction(val, kind: str) -> dict[str, Any]:
    """The factor on the refinement stage's wall distance that matches validation: ``scale``,
    one factor (the median of ``d_gt / d_ref`` over the columns under 12 m); ``per_depth``,
    the median ratio near each of :data:`CORRECTION_KNOTS_M` (columns within ±15 % of the
    knot), linear between knots and flat beyond them; ``none``, 1."""
    if kind not in CORRECTIONS:
        raise ValueError(f"unknown correction {kind!r}; choose one of {', '.join(CORRECTIONS)}")
    from u2rle.geometry import floor_lat_to_depth

    d = floor_lat_to_depth(val.ref_floor_lat, val.camera_height_m[:, None] * np.ones_like(val.ref_floor_lat))
    ok = val.valid & np.isfinite(val.gt_depth_m) & np.isfinite(d) & (d > 0)
    ratio = val.gt_depth_m / np.where(ok, d, 1.0)
    if kind == "none":
        return {"kind": kind, "knots": [], "ratios": []}
    if kind == "scale":
        sel = ok & (d < 12.0)
        return {"kind": kind, "knots": [], "ratios": [float(np.median(ratio[sel]))]}
    ratios = []
    for k in CORRECTION_KNOTS_M:
        sel = ok & (np.abs(np.log(np.where(ok, d, 1.0) / k)) < np.log(1.15))
        ratios.append(float(np.median(ratio[sel])) if sel.sum() >= CORRECTION_MIN_COLUMNS else 1.0)
    return {"kind": kind, "knots": list(CORRECTION_KNOTS_M), "ratios": ratios}


def apply_depth_correction(pset, corr: dict[str, Any]):
    """A copy of ``pset`` whose refinement floor boundary puts each wall at ``d x ratio(d)``."""
    import dataclasses

    from u2rle.geometry import depth_to_floor_lat, floor_lat_to_depth

    if corr["kind"] == "none":
        return pset
    h = pset.camera_height_m[:, None] * np.ones_like(pset.ref_floor_lat)
    d = floor_lat_to_depth(pset.ref_floor_lat, h)
    r = corr["ratios"][0] if corr["kind"] == "scale" else np.interp(d, corr["knots"], corr["ratios"])
    lat = np.where(np.isfinite(d) & (d > 0), depth_to_floor_lat(np.maximum(d * r, 1e-3), h), pset.ref_floor_lat)
    return dataclasses.replace(pset, ref_floor_lat=lat)


def _far_near(rows: dict[str, Any]) -> dict[str, Any]:
    m, i = rows["merged"], rows["initial"]
    return {"far_ratio": _mean_bins(m, FAR_BINS) / _mean_bins(i, FAR_BINS),
            "near_ratio": _mean_bins(m, NEAR_BINS) / _mean_bins(i, NEAR_BINS),
            "bins_worse": [k for k in FAR_BINS if m[f"depth_err_{k}m"] > i[f"depth_err_{k}m"]],
            "iou2d": float(m["iou2d"])}


def correction_study(variant: str = "combo_real_long", seeds: tuple[int, ...] = (0, 1, 2)) -> dict[str, Any]:
    """Each correction fitted on the far_real validation split, the safe selection run on the
    corrected validation predictions, then scored on the far_real test split and the held-out
    real rooms (the prediction caches of :func:`evaluate_run`; no forward pass when they exist)."""
    out: dict[str, Any] = {"variant": variant, "seeds": {}, "fit_on": "far_real val", "rule": SAFE_OBJECTIVE}
    for seed in seeds:
        configure(seed, recipe="real")
        ckpt = OUT / "refine" / variant / "best.pt"
        if not ckpt.is_file():
            log.info("correction study: seed %d has no %s (%s)", seed, variant, ckpt)
            continue
        spec = EVAL_SETS["far_real"]
        val, test = (cached_predictions(INITIAL_CKPT, ckpt, spec, split, OUT / "cache", batch_size=16, device="cpu")
                     for split in ("val", "test"))
        zind = cached_predictions(INITIAL_CKPT, ckpt, ZIND_SET, "test", OUT / "cache", batch_size=16, device="cpu")
        rows = {}
        for kind in CORRECTIONS:
            corr = fit_depth_correction(val, kind)
            policy = search_merge_policy(apply_depth_correction(val, corr), SAFE_OBJECTIVE).policy
            far = evaluate_predictions(apply_depth_correction(test, corr), policy)
            real = evaluate_predictions(apply_depth_correction(zind, corr), policy)
            rows[kind] = {"correction": corr, "policy": policy.to_dict(), "far_real": _far_near(far),
                          "zind_iou2d_merged": float(real["merged"]["iou2d"]),
                          "zind_iou2d_initial": float(real["initial"]["iou2d"]),
                          "zind_iou2d_refine": float(real["refine"]["iou2d"])}
        out["seeds"][str(seed)] = rows
    configure(0)
    return out


def correction_report(study: dict[str, Any]) -> str:
    seeds = sorted(study["seeds"], key=int)
    lines = ["<!-- generated by `python benchmarks/farwall.py --correction-study`; do not edit by hand -->", "",
             f"The refinement stage of `{study['variant']}` (seeds {', '.join(seeds)}) with its wall distances "
             f"multiplied by a factor fitted on the {study['fit_on']} split, the safe selection "
             f"(`{study['rule']}`) then run on the corrected validation predictions. Far / near: merged over "
             "initial, mean depth error 5–10 m / 1–4 m, far_real test split. ZInD: merged 2D IoU on the "
             "held-out real room, its change from no correction in brackets. Mean ± sd over seeds.", "",
             "| correction | fitted factors, seed 0 | far (≤ 0.55) | near (≤ 1.00) | bins 5–10 m worse, per seed "
             "| far_real 2D IoU % | ZInD merged 2D IoU % |", "|---|---|---:|---:|---|---:|---:|"]
    for kind in CORRECTIONS:
        per = [study["seeds"][s][kind] for s in seeds]
        base = [study["seeds"][s]["none"]["zind_iou2d_merged"] for s in seeds]
        c0 = per[0]["correction"]
        fac = "–" if kind == "none" else ", ".join(f"{r:.2f}" for r in c0["ratios"])
        zind = [p["zind_iou2d_merged"] for p in per]
        dm, dsd = _stats([100 * (z - b) for z, b in zip(zind, base, strict=True)])
        lines.append(f"| {kind} | {fac} | {_pm([p['far_real']['far_ratio'] for p in per], '.3f')} | "
                     f"{_pm([p['far_real']['near_ratio'] for p in per], '.3f')} | "
                     f"{' / '.join(str(len(p['far_real']['bins_worse'])) for p in per)} | "
                     f"{_pm([p['far_real']['iou2d'] for p in per], '.1f', 100)} | "
                     f"{_pm(zind, '.1f', 100)} ({dm:+.1f} ± {dsd:.1f}) |")
    if "per_depth" in CORRECTIONS:
        lines += ["", f"Per-depth knots (m): {', '.join(f'{k:g}' for k in CORRECTION_KNOTS_M)}."]
    return "\n".join(lines)


def _splice(path: Path, start: str, end: str, text: str, title: str) -> None:
    doc = path.read_text() if path.is_file() else f"# {title}\n"
    if start in doc and end in doc:
        doc = doc[: doc.index(start) + len(start)] + "\n" + text + "\n" + doc[doc.index(end):]
    else:
        doc += f"\n{start}\n{text}\n{end}\n"
    path.write_text(doc)


def write_report(path: Path, results_doc: Path | None = None) -> None:
    configure(0)
    results = {}
    for name in VARIANTS:
        p = OUT / "results" / f"{name}.json"
        if p.is_file():
            results[name] = json.loads(p.read_text())
    dpath = OUT / "results" / "_distribution.json"
    dist = json.loads(dpath.read_text()) if dpath.is_file() else None
    # each section is rewritten only from results that exist: a checkout without the runs
    # keeps the tables its documents already hold
    text = report(results, dist).replace(f"{ROOT}/", "")  # paths relative to the repository
    by_variant = seed_results()
    tail = ("\n### The far-wall sweep\n\n" + sweep_report(SWEEP_DIR) + "\n"
            + "\n### Resolution\n\n" + resolution_report() + "\n")
    seeds_text, summary = seed_report(by_variant)
    seeds_text = (seeds_text + tail).replace(f"{ROOT}/", "")
    if by_variant:
        _splice(path, "<!-- seeds:start -->", "<!-- seeds:end -->", seeds_text, "Far walls")
    if results:
        _splice(path, "<!-- tables:start -->", "<!-- tables:end -->", text, "Far walls")
    if results_doc is not None and by_variant:  # the overview, then the paper's recipe and the best one in full
        short, _ = seed_report(by_variant, RESULTS_VARIANTS)
        _splice(results_doc, "<!-- farwall:start -->", "<!-- farwall:end -->",
                (short + tail).replace(f"{ROOT}/", ""), "Results")
    if (SAFE_SWEEP_DIR / "summary.json").is_file():
        _splice(path, "<!-- sweep_safe:start -->", "<!-- sweep_safe:end -->",
                sweep_report(SAFE_SWEEP_DIR, SAFE_SWEEP_CMD).replace(f"{ROOT}/", ""), "Far walls")
    real_runs = seed_results("real-")
    for variant, marker in REAL_VARIANTS.items():
        real = real_runs.get(variant)
        if real:
            configure(0, recipe="real")
            _splice(path, f"<!-- {marker}:start -->", f"<!-- {marker}:end -->",
                    real_report(real, variant).replace(f"{ROOT}/", ""), "Far walls")
            summary[f"real/{variant}"] = seed_summary(real)
            configure(0)
    if summary:
        (BASE / "seed_summary.json").parent.mkdir(parents=True, exist_ok=True)
        (BASE / "seed_summary.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {path} ({len(results)} variants, seeds of {', '.join(summary) or 'none'})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated variant names (default: all for seed 0, "
                    f"{','.join(SEED_VARIANTS)} for the others)")
    ap.add_argument("--seed", default="0", help="comma-separated training seeds (default 0)")
    ap.add_argument("--width", type=int, default=256, help="panorama width (256: 128x256, 1024: 512x1024)")
    ap.add_argument("--initial-epochs", type=int, default=INITIAL_EPOCHS)
    ap.add_argument("--epochs", type=int, default=EPOCHS, help="refinement epochs")
    ap.add_argument("--recipe", choices=sorted(RECIPES), default="procedural",
                    help="procedural: ResNet-18, procedural initial stage; real: Lite0 (ImageNet), real-appearance "
                    "initial stage (farwall_real.yaml)")
    ap.add_argument("--report", action="store_true", help="only write the tables into docs/farwall.md")
    ap.add_argument("--sweep-zind", action="store_true",
                    help=f"score the best trial of {SAFE_SWEEP_DIR.relative_to(ROOT)} on the held-out real rooms, then "
                    "write the report")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "farwall.md")
    ap.add_argument("--results-doc", type=Path, default=ROOT / "docs" / "results.md",
                    help="where the seed study's table goes (between its markers)")
    ap.add_argument("--distribution", action="store_true", help="also count training columns per bin")
    ap.add_argument("--correction-study", action="store_true",
                    help="fit a depth correction of combo_real_long's refinement stage on far_real validation (no "
                    "training), score it on test and the held-out real room, write its section of docs/farwall.md")
    ap.add_argument("--reevaluate", action="store_true",
                    help="score finished variants again from their checkpoints and prediction caches (new merge "
                    "rows; no training)")
    args = ap.parse_args(argv)
    if args.sweep_zind:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        os.chdir(ROOT)
        _setup_logging(SAFE_SWEEP_DIR / "zind.log")
        sweep_real_rooms(SAFE_SWEEP_DIR)
    if args.correction_study:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        os.chdir(ROOT)
        study = correction_study()
        (BASE / "correction_study.json").write_text(json.dumps(study, indent=1))
        _splice(args.doc, "<!-- correction:start -->", "<!-- correction:end -->", correction_report(study),
                "Far walls")
        print(correction_report(study))
        return
    if args.report or args.sweep_zind:
        write_report(args.doc, args.results_doc)
        return
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    os.chdir(ROOT)
    seeds = [int(x) for x in args.seed.split(",")]
    for seed in seeds:
        configure(seed, args.width, args.initial_epochs, args.epochs, args.recipe)
        _setup_logging(OUT / "farwall.log")
        names = args.only.split(",") if args.only else (list(VARIANTS) if seed == 0 else list(SEED_VARIANTS))
        unknown = [n for n in names if n not in VARIANTS]
        if unknown:
            raise SystemExit(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
        ensure_initial()
        if args.distribution:
            distributions()
        for name in names:
            if args.reevaluate:
                reevaluate(name)
            else:
                run_variant(name)
    write_report(args.doc, args.results_doc)


if __name__ == "__main__":
    main()
