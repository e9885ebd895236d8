"""One sweep trial, independent of Ray: train both stages, merge, evaluate.

    u2rle trial --space search_spaces/debug.yaml [--set refine.loss.nu=3] [--tracking-uri sqlite:///mlflow.db]

:func:`run_trial` trains the initial stage, trains the refinement stage (each through the
stage cache, so identical stages are trained once per sweep), predicts the validation
split with both once (cached), searches the merge thresholds on those predictions (or
uses the ones the trial fixes), evaluates the merged result and returns the metrics
and the paths of its artifacts. It imports nothing from Ray or MLflow; the optional
``report(metrics, checkpoint_dir)`` callable receives each epoch's metrics (the sweep
passes them to Ray Tune, the debug command to MLflow).

Metric names (stable, also in MLflow): per epoch ``initial/train/loss``,
``initial/val/depth_err_mean``, ``refine/val/...``, ``refine/val_merged/...``; at the end
``val/depth_err_1m`` .. ``val/depth_err_10m``, ``val/depth_err_mean``,
``val/far_depth_err``, ``val/iou2d``, ``val/iou3d``, ``val/area_err_m2``,
``val/area_err_pct``, ``val/sigma_coverage`` ... for the merged model, the same under
``val_initial/`` and ``val_refine/`` for each stage and ``val_paper/`` for the merge with
the paper's fixed 0.2 m / 5 m policy, and ``merge/u_threshold``,
``merge/distance_threshold``, ``merge/refine_weight``, ``merge/merged_frac``; ``calib/sigma_scale`` and
``calib/coverage_68[_raw]``, ``calib/coverage_95[_raw]`` (the sigma's calibration on the
validation rooms, :mod:`u2rle.calibration`, also in ``calibration.json`` and ``result.json``,
and so in the packaged model).

``objective`` is the one number the sweep's searcher and scheduler see, comparable across
trials at every step: the **merged validation objective** (``merge.objective``, its
direction from :mod:`u2rle.objectives`). Each refinement epoch reports it with
``refine/epoch`` as the fidelity: the initial stage's cached validation predictions merged
with that epoch's refinement outputs, both thresholds searched on the grids
(:class:`u2rle.selection.MergedSelector`); the refinement stage's ``best.pt`` is the epoch
where it is best. That per-epoch value is a property of the stage (trials that differ only
in the thresholds they fix share it, and the stage); the final report applies the trial's
own fixed thresholds (the conditional search). Initial-stage epochs report ``objective = NaN`` and no fidelity, so they
make no scheduler decision. The final report carries the merged objective of the chosen
checkpoint and policy. ``merge_search.json`` holds the validation table the thresholds
were chosen from.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.stage_cache import StageCache
from u2rle.calibration import calibrate
from u2rle.config import ConfigError, _merge, from_dict, load_yaml, save_config, to_dict
from u2rle.evaluate import cached_predictions, write_report
from u2rle.merge import (
    DEFAULT_DISTANCE_THRESHOLD_M,
    DEFAULT_U_THRESHOLD_M,
    DEFAULT_W_GRID,
    MERGE_HEADS,
    MERGE_MODES,
    SEARCH_MODES,
    MergePolicy,
)
from u2rle.metrics import evaluate_predictions
from u2rle.objectives import Objective, add_constrained_values, get_objective, policy_objectives
from u2rle.plots import plot_policy_heatmap
from u2rle.selection import MergedSelector, policy_value, search_merge_policy
from u2rle.train import TrainConfig

__all__ = ["MergeSection", "TrialConfig", "TrialResult", "run_trial", "evaluate_trial", "InjectedFailure"]

log = logging.getLogger(__name__)

CALIBRATION_WALL_PANOS = 8  # validation panoramas whose floor plans check the walls' ± (tens of ms each)
PAPER_POLICY = {"u_threshold": DEFAULT_U_THRESHOLD_M, "distance_threshold": DEFAULT_DISTANCE_THRESHOLD_M}


@dataclass(frozen=True)
class MergeSection:
    """How the trial merges its stages.

    ``u_threshold`` / ``distance_threshold`` (metres): fixed thresholds (e.g. sampled by
    the sweep); left ``None`` they are searched on the validation predictions for
    ``objective`` over ``u_grid`` x ``d_grid``, *given* the fixed one when only one is
    fixed. ``mode``: ``u2rle`` (both conditions), or the baselines ``distance``,
    ``uncertainty``, ``initial``, ``refine``. ``heads``: what a merged column takes from
    the refinement stage (``floor``, the paper, or ``floor+ceil+depth``).
    ``refine_weight``: the blend of a merged column (:class:`u2rle.merge.MergePolicy`):
    ``1`` takes the refinement stage's boundary (the paper), a number in ``[0, 1)`` blends
    the two stages' wall distances, ``None`` searches it over ``w_grid`` (default
    :data:`u2rle.merge.DEFAULT_W_GRID`) with the thresholds.
    ``select_refine``: how the refinement stage's ``best.pt`` is chosen: ``merged`` (on
    this merge's validation objective with this trial's initial stage) or ``stage`` (on
    the stage's own ``select_metric``, by default its far-wall error; the stage is then
    shared by trials with other initial stages).
    """

    u_threshold: float | None = None
    distance_threshold: float | None = None
    mode: str = "u2rle"
    objective: str = "depth_err_mean"
    u_grid: tuple[float, ...] | None = None
    d_grid: tuple[float, ...] | None = None
    heads: str = "floor"
    select_refine: str = "merged"
    refine_weight: float | None = 1.0
    w_grid: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        get_objective(self.objective, "merge.objective", allowed=policy_objectives())
        if self.mode not in MERGE_MODES:
            raise ValueError(f"merge.mode must be one of {MERGE_MODES}, got {self.mode!r}")
        if self.heads not in MERGE_HEADS:
            raise ValueError(f"merge.heads must be one of {MERGE_HEADS}, got {self.heads!r}")
        if self.select_refine not in ("merged", "stage"):
            raise ValueError(f"merge.select_refine must be 'merged' or 'stage', got {self.select_refine!r}")
        for w in self.refine_weights:
            if not 0.0 <= w <= 1.0:
                raise ValueError(f"merge.refine_weight / merge.w_grid must be in [0, 1], got {w}")
        if self.heads != "floor" and min(self.refine_weights) < 1.0:
            raise ValueError("merge.refine_weight < 1 blends floor boundaries only: merge.heads must be 'floor'")

    @property
    def refine_weights(self) -> tuple[float, ...]:
        """The blends the search may choose: the fixed weight, or ``w_grid``."""
        if self.refine_weight is not None:
            return (float(self.refine_weight),)
        return tuple(float(w) for w in (DEFAULT_W_GRID if self.w_grid is None else self.w_grid))

    @property
    def objective_spec(self) -> Objective:
        return get_objective(self.objective, "merge.objective")


@dataclass(frozen=True)
class TrialConfig:
    """A trial: the two stages' training configs and the merge.

    ``shared`` holds :class:`~u2rle.train.TrainConfig` keys applied to both stages
    (``data``, ``width``, ``model.backbone``, ``loss.lam``, ``optim.epochs``...);
    ``initial`` and ``refine`` hold keys for one stage only (e.g. ``refine.loss.nu``,
    ``refine.augment.stretch_max``) and win over ``shared``. ``overlays``: how many
    validation panoramas to draw as artifacts. ``test``: also score the stages and the
    chosen policy on the test split (ablations report test numbers; a sweep evaluates
    only its best trial on test, after selection). ``refine_init``: ``scratch`` (the
    paper) or ``initial`` (ours: the refinement stage starts from this trial's
    initial-stage weights, every tensor the two stages share, ``init_scope: shared``).
    ``test_data``: the data spec whose test split scores the trial on test (default: the
    initial stage's ``data``), e.g. the ``far`` profile's rooms for the far-wall sweep.
    ``inject_failure`` (``"initial"``,
    ``"refine"`` or ``"merge"``) raises at that point: for testing fault tolerance.
    """

    shared: dict[str, Any] = field(default_factory=dict)
    initial: dict[str, Any] = field(default_factory=dict)
    refine: dict[str, Any] = field(default_factory=dict)
    merge: MergeSection = field(default_factory=MergeSection)
    overlays: int = 3
    test: bool = False
    inject_failure: str | None = None
    refine_init: str = "scratch"
    test_data: str | None = None

    def __post_init__(self) -> None:
        if self.refine_init not in ("scratch", "initial"):
            raise ValueError(f"refine_init must be 'scratch' or 'initial', got {self.refine_init!r}")
        if self.inject_failure not in (None, "initial", "refine", "merge"):
            raise ValueError(f"inject_failure must be initial, refine or merge, got {self.inject_failure!r}")

    def stage_config(self, stage: str, where: str = "trial") -> TrainConfig:
        """The resolved training config of one stage (shared <- stage keys)."""
        own = self.initial if stage == "initial" else self.refine
        data = _merge(copy.deepcopy(self.shared), own)
        if data.get("stage", stage) != stage:
            raise ConfigError(f"{where}: {stage}.stage must not be changed")
        data["stage"] = stage
        return from_dict(TrainConfig, data, f"{where}: {stage}")

    def resolved(self) -> dict[str, Any]:
        """Both stages' full configs and the merge, as plain data (what the trial runs)."""
        return {"initial": to_dict(self.stage_config("initial")), "refine": to_dict(self.stage_config("refine")),
                "merge": to_dict(self.merge), "overlays": self.overlays, "test": self.test,
                "inject_failure": self.inject_failure, "refine_init": self.refine_init,
                "test_data": self.test_data}

    def validate(self, where: str = "trial") -> TrialConfig:
        self.stage_config("initial", where)
        self.stage_config("refine", where)
        return self


class InjectedFailure(RuntimeError):
    """Raised where ``inject_failure`` asks for it."""


@dataclass
class TrialResult:
    metrics: dict[str, Any]
    policy: MergePolicy
    rows: dict[str, dict[str, Any]]
    stages: dict[str, str]  # stage -> checkpoint path
    stage_keys: dict[str, str]
    trained: dict[str, bool]  # stage -> trained by this trial (False: cache hit)
    artifacts: list[str]
    workdir: Path
    seconds: float


def _flat(prefix: str, metrics: dict[str, Any]) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
            continue
        out[f"{prefix}{k}"] = float(v)
    return out


def _stage_reporter(stage: str, report: Callable | None):
    """Per-epoch records of one stage -> the trial's ``report`` (see the module docstring)."""
    if report is None:
        return None

    def _report(record: dict[str, Any], checkpoint: Path) -> None:
        metrics = {f"{stage}/{k}": float(v) for k, v in record.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool) and "/" in k}
        metrics[f"{stage}/epoch"] = float(record["epoch"])
        # the sweep's one metric: the merged validation objective, known from the refinement
        # stage's epochs on; NaN before (Tune requires the key in every result)
        score = record.get("select/score") if stage == "refine" and "val_merged/u_threshold" in record else None
        metrics["objective"] = float(score) if score is not None else float("nan")
        report(metrics, checkpoint.parent)

    return _report


def _same_validation(cfg_init: TrainConfig, cfg_ref: TrainConfig) -> TrainConfig:
    """``cfg_ref`` validating on the initial stage's validation panoramas (the merge needs both)."""
    if (cfg_ref.val_data or None, None if cfg_ref.val_data else cfg_ref.data) == \
            (cfg_init.val_data or None, None if cfg_init.val_data else cfg_init.data) \
            and cfg_ref.max_val_samples == cfg_init.max_val_samples:
        return cfg_ref
    val = cfg_init.val_data or f"{cfg_init.data},split=val"
    if cfg_ref.val_data and cfg_ref.val_data != val:
        raise ConfigError(f"refine.val_data {cfg_ref.val_data!r} differs from the initial stage's validation "
                          f"{val!r}: the merge is chosen on one validation set, so set val_data in 'shared'")
    log.info("refinement stage validates on the initial stage's validation set %s", val)
    return dataclasses.replace(cfg_ref, val_data=val, max_val_samples=cfg_init.max_val_samples)


def _predictions(cache: StageCache, init_ckpt, ref_ckpt, lock: str, spec: str, split: str | None,
                 cfg: TrainConfig):
    with cache.lock(lock):
        return cached_predictions(init_ckpt, ref_ckpt, spec, split, cache.root / "predictions", width=cfg.width,
                                  batch_size=cfg.optim.batch_size, device=cfg.device, precision=cfg.precision,
                                  channels_last=cfg.channels_last)


def choose_policy(pset, m: MergeSection) -> tuple[MergePolicy, Any, dict[str, Any]]:
    """The merge policy of a trial on validation predictions, and the ``merge_search.json`` record.

    Search modes search the thresholds not fixed by ``m`` (given the fixed one);
    ``initial`` / ``refine`` are fixed policies and search nothing.
    """
    objective = m.objective_spec
    if m.mode in SEARCH_MODES:
        # one search for every objective (a constrained one marks infeasible cells, falls back safely)
        search = search_merge_policy(pset, objective=objective.name, u_grid=m.u_grid, d_grid=m.d_grid,
                                     mode=m.mode, fixed_u=m.u_threshold, fixed_d=m.distance_threshold,
                                     heads=m.heads, refine_weights=m.refine_weights)
        record = search.merge_search_dict()
        record.update(rule=objective.rule(), fallback=search.info.get("fallback"))
        if "weights" in search.info:  # each blend's best score (the table is the chosen blend's)
            record["refine_weights"] = search.info["weights"]
        return search.policy, search, record
    policy = MergePolicy(mode=m.mode, heads=m.heads, refine_weight=1.0 if m.refine_weight is None else m.refine_weight)
    score = policy_value(pset, policy, objective.name)
    record = {"objective": objective.name, "higher_is_better": objective.higher_is_better, "mode": m.mode,
              "split": "val", "u_grid": None, "d_grid": None, "scores": None,
              "fixed": {"u_threshold": None, "distance_threshold": None},
              "chosen": {"u_threshold": None, "distance_threshold": None, "score": float(score)}}
    return policy, None, record


def _rows(pset, policy: MergePolicy) -> dict[str, dict[str, Any]]:
    """Stage rows, the chosen merge, and the merge with the paper's fixed policy."""
    rows = evaluate_predictions(pset, policy)
    paper = MergePolicy(**PAPER_POLICY, mode="u2rle", heads=policy.heads)
    rows["merged_paper"] = evaluate_predictions(pset, paper)["merged"]
    return add_constrained_values(rows)  # constrained objectives' values (e.g. far_depth_err_safe) in each row


def run_trial(
    config: TrialConfig,
    workdir: str | Path,
    cache_root: str | Path | None = None,
    report: Callable[[dict[str, Any], Path | None], None] | None = None,
    progress: bool = False,
) -> TrialResult:
    """Run one trial end to end (see the module docstring).

    Args:
        config: the trial.
        workdir: this trial's own folder (config, reports, plots).
        cache_root: the sweep's shared stage cache (default ``workdir/cache``).
        report: ``report(metrics, checkpoint_dir)`` after each epoch of each stage and
            once at the end.
    """
    t0 = time.perf_counter()
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    cache = StageCache(cache_root or work / "cache")
    cfg_init = config.stage_config("initial")
    cfg_ref = config.stage_config("refine")
    # both stages must see the same validation panoramas at the same width
    if cfg_init.width != cfg_ref.width:
        raise ConfigError(f"the stages must share the width (initial {cfg_init.width}, refine {cfg_ref.width})")
    cfg_ref = _same_validation(cfg_init, cfg_ref)
    (work / "trial.json").write_text(json.dumps(to_dict(config), indent=2))
    save_config(cfg_init, work / "initial.yaml")
    save_config(cfg_ref, work / "refine.yaml")
    m = config.merge
    objective = m.objective_spec
    val_spec, val_split = (cfg_init.val_data, None) if cfg_init.val_data else (cfg_init.data, "val")

    if config.inject_failure == "initial":
        raise InjectedFailure("inject_failure=initial: failing before the initial stage, as asked")
    init = cache.get_or_train(cfg_init, _stage_reporter("initial", report), progress)
    if config.inject_failure == "refine":
        raise InjectedFailure("inject_failure=refine: failing before the refinement stage, as asked")
    if config.refine_init == "initial":  # warm start (its file digest enters the stage's cache key)
        cfg_ref = dataclasses.replace(cfg_ref, init_checkpoint=str(init.checkpoint), init_scope="shared")
    selector = None
    if m.select_refine == "merged":
        init_val = _predictions(cache, init.checkpoint, None, f"pred-{init.key}", val_spec, val_split, cfg_init)
        if cfg_init.max_val_samples is not None and cfg_init.max_val_samples < len(init_val):
            init_val = init_val.subset(np.arange(cfg_init.max_val_samples))
        # thresholds searched jointly here: the checkpoint is a property of the stage, shared
        # by every trial that differs only in the thresholds it fixes (the merge search is cheap)
        selector = MergedSelector(init_val, objective.name, m.mode, m.u_grid, m.d_grid, initial_key=init.key,
                                  refine_weights=None if m.refine_weights == (1.0,) else m.refine_weights)
    ref = cache.get_or_train(cfg_ref, _stage_reporter("refine", report), progress, selector=selector)
    if config.inject_failure == "merge":
        raise InjectedFailure("inject_failure=merge: failing before the merge, as asked")

    pset = _predictions(cache, init.checkpoint, ref.checkpoint, f"pred-{init.key}-{ref.key}", val_spec, val_split,
                        cfg_init)
    policy, search, record = choose_policy(pset, m)
    rows = _rows(pset, policy)
    # the sigma's coverage on these validation rooms, and its scale: packaged with the model
    calibration = calibrate(pset, policy, rooms=_rooms(val_spec, val_split),
                            max_wall_panos=CALIBRATION_WALL_PANOS).to_dict()
    if val_spec.startswith("synthetic"):
        log.warning("the sigma's calibration (scale %.2f) comes from synthetic validation rooms only: before "
                    "reading the ± on real panoramas, measure it on real rooms (benchmarks/calibration.py, "
                    "docs/calibration.md)", calibration["scale"])

    artifacts = []
    write_report(rows, work, title="validation: initial, refinement, merged",
                 extra={"policy": policy.to_dict(), "searched_on": "val"})
    artifacts += [str(work / "metrics.json"), str(work / "table.md"), str(work / "depth_error.png")]
    (work / "merge_search.json").write_text(json.dumps(record, indent=1))
    artifacts.append(str(work / "merge_search.json"))
    (work / "calibration.json").write_text(json.dumps({"policy": policy.to_dict(), "calibration": calibration},
                                                      indent=1))
    artifacts.append(str(work / "calibration.json"))
    if search is not None:
        search.save(work / "policy_search.json")
        plot_policy_heatmap(search, work / "policy_heatmap.png")
        artifacts += [str(work / "policy_search.json"), str(work / "policy_heatmap.png")]
    if config.overlays:
        artifacts += _draw_overlays(pset, policy, work, config.overlays, val_spec, val_split)

    metrics: dict[str, float] = {}
    metrics.update(_flat("val/", rows["merged"]))
    metrics.update(_flat("val_initial/", rows["initial"]))
    metrics.update(_flat("val_refine/", rows["refine"]))
    metrics.update(_flat("val_paper/", rows["merged_paper"]))
    metrics["merge/u_threshold"] = float(policy.u_threshold)
    metrics["merge/distance_threshold"] = float(policy.distance_threshold)
    metrics["merge/refine_weight"] = float(policy.refine_weight)
    metrics["merge/searched_score"] = float(record["chosen"]["score"])
    metrics["cache/initial_trained"] = float(init.trained_here)
    metrics["cache/refine_trained"] = float(ref.trained_here)
    metrics["objective"] = float(rows["merged"][objective.name])
    metrics["calib/sigma_scale"] = float(calibration["scale"])
    for level in ("68", "95"):
        metrics[f"calib/coverage_{level}_raw"] = float(calibration["coverage_raw"][level])
        metrics[f"calib/coverage_{level}"] = float(calibration["coverage_calibrated"][level])
    # which rule chose what: the merge (and its safe fallback), each stage's best.pt metric
    selection = {"merge": objective.rule(), "merge_fallback": record.get("fallback"),
                 "stages": _stage_selection({"initial": init.checkpoint, "refine": ref.checkpoint})}
    metrics["merge/fallback"] = float(record.get("fallback") is not None)
    for stage, sel in selection["stages"].items():
        metrics[f"select/{stage}_fallback"] = float("fallback_reason" in sel)
    if config.test:
        tset = _predictions(cache, init.checkpoint, ref.checkpoint, f"pred-{init.key}-{ref.key}",
                            config.test_data or cfg_init.data, "test", cfg_init)
        test_rows = _rows(tset, policy)
        (work / "test_metrics.json").write_text(json.dumps(test_rows, indent=2, default=float))
        artifacts.append(str(work / "test_metrics.json"))
        metrics.update(_flat("test/", test_rows["merged"]))
        metrics.update(_flat("test_initial/", test_rows["initial"]))
        metrics.update(_flat("test_refine/", test_rows["refine"]))
        metrics.update(_flat("test_paper/", test_rows["merged_paper"]))
    seconds = time.perf_counter() - t0
    metrics["time/trial_s"] = seconds
    (work / "result.json").write_text(json.dumps({"metrics": metrics, "policy": policy.to_dict(),
                                                  "objective": objective.name,
                                                  "higher_is_better": objective.higher_is_better,
                                                  "test_data": config.test_data, "selection": selection,
                                                  "calibration": calibration,
                                                  "stages": {"initial": str(init.checkpoint),
                                                             "refine": str(ref.checkpoint)}}, indent=2))
    if report is not None:
        report(metrics, None)
    return TrialResult(metrics, policy, rows, {"initial": str(init.checkpoint), "refine": str(ref.checkpoint)},
                       {"initial": init.key, "refine": ref.key}, {"initial": init.trained_here,
                                                                   "refine": ref.trained_here},
                       artifacts, work, seconds)


def _stage_selection(checkpoints: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each stage's ``selection`` record from its ``metrics.json`` (metric used, fallback and why)."""
    out = {}
    for stage, ckpt in checkpoints.items():
        path = Path(ckpt).parent / "metrics.json"
        if path.is_file():
            sel = json.loads(path.read_text()).get("selection", {})
            out[stage] = {k: sel[k] for k in ("metric", "requested", "fallback_reason") if k in sel}
    return out


def _rooms(spec: str, split: str | None) -> str:
    """Which rooms a calibration was measured on, for people: the data spec, split and kind."""
    kind = "synthetic rooms" if spec.startswith("synthetic") else "real rooms"
    return f"{spec}" + (f", split={split}" if split else "") + f" ({kind})"


def _draw_overlays(pset, policy: MergePolicy, work: Path, n: int, spec: str, split: str | None) -> list[str]:
    """Overlays of the first ``n`` validation panoramas: GT (white), merged prediction."""
    import cv2

    from u2rle import geometry
    from u2rle.data import open_spec

    samples = open_spec(spec, split=split) if split else open_spec(spec)
    floor, mask = policy.apply(pset.init_floor_lat, pset.ref_floor_lat, pset.init_sigma_lat, pset.camera_height_m)
    out = []
    w = pset.width
    h = w // 2
    for i in range(min(n, len(pset))):
        img = samples[i].load_image(w).copy()
        cols = np.arange(w)
        for lat, colour in ((pset.gt_floor_lat[i], (255, 255, 255)), (floor[i], (40, 255, 40)),
                            (pset.init_ceil_lat[i], (60, 160, 255))):
            rows = np.clip(geometry.lat_to_row(lat, h), 0, h - 1)
            img[np.round(rows).astype(int), cols] = colour
        img[h - 3 : h][:, mask[i]] = (255, 160, 0)
        path = work / f"overlay_{i}.png"
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out.append(str(path))
    return out


def evaluate_trial(result_dir: str | Path, split: str = "test", data: str | None = None) -> dict[str, dict[str, Any]]:
    """Score a finished trial's stages and chosen policy on another split (e.g. test), of
    the trial's own data (its ``test_data`` for the test split) or of ``data``."""
    result_dir = Path(result_dir)
    res = json.loads((result_dir / "result.json").read_text())
    cfg = from_dict(TrainConfig, load_yaml(result_dir / "initial.yaml"), str(result_dir / "initial.yaml"))
    spec = data or ((res.get("test_data") or cfg.data) if split == "test" else cfg.data)
    cache = StageCache(Path(res["stages"]["initial"]).parent.parent.parent)
    pset = cached_predictions(res["stages"]["initial"], res["stages"]["refine"], spec, split,
                              cache.root / "predictions", width=cfg.width, batch_size=cfg.optim.batch_size,
                              device=cfg.device, precision=cfg.precision, channels_last=cfg.channels_last)
    return _rows(pset, MergePolicy.from_dict(res["policy"]))
