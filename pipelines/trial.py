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
``initial/val/depth_err_mean``, ``refine/val/...``; at the end ``val/depth_err_1m`` ..
``val/depth_err_10m``, ``val/depth_err_mean``, ``val/far_depth_err``, ``val/iou2d``,
``val/iou3d``, ``val/area_err_m2``, ``val/area_err_pct``, ``val/sigma_coverage`` ... for
the merged model, the same under ``val_initial/`` and ``val_refine/`` for each stage, and
``merge/u_threshold``, ``merge/distance_threshold``, ``merge/merged_frac``. Every report
also carries ``objective``, the value the sweep optimises (the current stage's
validation metric during training, the merged one at the end).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.stage_cache import StageCache
from u2rle.config import ConfigError, _merge, from_dict, load_yaml, save_config, to_dict
from u2rle.evaluate import cached_predictions, write_report
from u2rle.merge import MergePolicy, search_policy
from u2rle.metrics import evaluate_predictions
from u2rle.plots import plot_policy_heatmap
from u2rle.train import TrainConfig

__all__ = ["MergeSection", "TrialConfig", "TrialResult", "run_trial", "evaluate_trial", "InjectedFailure"]

log = logging.getLogger(__name__)

OBJECTIVES = {"depth_err_mean": "min", "far_depth_err": "min", "iou2d": "max"}


@dataclass(frozen=True)
class MergeSection:
    """How the trial merges its stages.

    ``u_threshold`` / ``distance_threshold`` (metres): fixed thresholds (e.g. sampled by
    the sweep); left ``None`` they are searched on the validation predictions for
    ``objective`` over ``u_grid`` x ``d_grid``. ``mode``: ``u2rle`` (both conditions), or
    the baselines ``distance``, ``uncertainty``, ``initial``, ``refine``.
    """

    u_threshold: float | None = None
    distance_threshold: float | None = None
    mode: str = "u2rle"
    objective: str = "depth_err_mean"
    u_grid: tuple[float, ...] | None = None
    d_grid: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"merge.objective must be one of {sorted(OBJECTIVES)}, got {self.objective!r}")


@dataclass(frozen=True)
class TrialConfig:
    """A trial: the two stages' training configs and the merge.

    ``shared`` holds :class:`~u2rle.train.TrainConfig` keys applied to both stages
    (``data``, ``width``, ``model.backbone``, ``loss.lam``, ``optim.epochs``...);
    ``initial`` and ``refine`` hold keys for one stage only (e.g. ``refine.loss.nu``,
    ``refine.augment.stretch_max``) and win over ``shared``. ``overlays``: how many
    validation panoramas to draw as artifacts. ``test``: also score the stages and the
    chosen policy on the test split (ablations report test numbers; a sweep evaluates
    only its best trial on test, after selection). ``inject_failure`` (``"initial"``,
    ``"refine"`` or ``"merge"``) raises at that point: for testing fault tolerance.
    """

    shared: dict[str, Any] = field(default_factory=dict)
    initial: dict[str, Any] = field(default_factory=dict)
    refine: dict[str, Any] = field(default_factory=dict)
    merge: MergeSection = field(default_factory=MergeSection)
    overlays: int = 3
    test: bool = False
    inject_failure: str | None = None

    def __post_init__(self) -> None:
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
                "inject_failure": self.inject_failure}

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


def _stage_reporter(stage: str, objective_key: str, report: Callable | None):
    if report is None:
        return None

    def _report(record: dict[str, Any], checkpoint: Path) -> None:
        metrics = {f"{stage}/{k}": float(v) for k, v in record.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool) and "/" in k}
        metrics[f"{stage}/epoch"] = float(record["epoch"])
        value = record.get(f"val/{objective_key}", record.get("train/loss"))
        metrics["objective"] = float(value) if value is not None else float("nan")
        report(metrics, checkpoint.parent)

    return _report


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
    (work / "trial.json").write_text(json.dumps(to_dict(config), indent=2))
    save_config(cfg_init, work / "initial.yaml")
    save_config(cfg_ref, work / "refine.yaml")
    objective = config.merge.objective

    if config.inject_failure == "initial":
        raise InjectedFailure("inject_failure=initial: failing before the initial stage, as asked")
    init = cache.get_or_train(cfg_init, _stage_reporter("initial", objective, report), progress)
    if config.inject_failure == "refine":
        raise InjectedFailure("inject_failure=refine: failing before the refinement stage, as asked")
    ref = cache.get_or_train(cfg_ref, _stage_reporter("refine", objective, report), progress)
    if config.inject_failure == "merge":
        raise InjectedFailure("inject_failure=merge: failing before the merge, as asked")

    # both stages must see the same validation panoramas at the same width
    if cfg_init.width != cfg_ref.width:
        raise ConfigError(f"the stages must share the width (initial {cfg_init.width}, refine {cfg_ref.width})")
    val_spec, val_split = (cfg_init.val_data, None) if cfg_init.val_data else (cfg_init.data, "val")
    with cache.lock(f"pred-{init.key}-{ref.key}"):
        pset = cached_predictions(init.checkpoint, ref.checkpoint, val_spec, val_split, cache.root / "predictions",
                                  width=cfg_init.width, batch_size=cfg_init.optim.batch_size,
                                  device=cfg_init.device, precision=cfg_init.precision,
                                  channels_last=cfg_init.channels_last)

    m = config.merge
    search = search_policy(pset, objective=objective, u_grid=m.u_grid, d_grid=m.d_grid,
                           mode=m.mode if m.mode in ("u2rle", "distance", "uncertainty") else "u2rle")
    if m.u_threshold is None and m.distance_threshold is None and m.mode in ("u2rle", "distance", "uncertainty"):
        policy = search.policy
    else:
        policy = MergePolicy(
            u_threshold=search.policy.u_threshold if m.u_threshold is None else m.u_threshold,
            distance_threshold=search.policy.distance_threshold if m.distance_threshold is None
            else m.distance_threshold,
            mode=m.mode,
        )
    rows = evaluate_predictions(pset, policy)

    artifacts = []
    write_report(rows, work, title="validation: initial, refinement, merged",
                 extra={"policy": policy.to_dict(), "searched": search.to_dict()})
    artifacts += [str(work / "metrics.json"), str(work / "table.md"), str(work / "depth_error.png")]
    search.save(work / "policy_search.json")
    plot_policy_heatmap(search, work / "policy_heatmap.png")
    artifacts += [str(work / "policy_search.json"), str(work / "policy_heatmap.png")]
    if config.overlays:
        artifacts += _draw_overlays(pset, policy, work, config.overlays, val_spec, val_split)

    metrics: dict[str, float] = {}
    metrics.update(_flat("val/", rows["merged"]))
    metrics.update(_flat("val_initial/", rows["initial"]))
    metrics.update(_flat("val_refine/", rows["refine"]))
    metrics["merge/u_threshold"] = float(policy.u_threshold)
    metrics["merge/distance_threshold"] = float(policy.distance_threshold)
    metrics["merge/searched_score"] = float(search.score)
    metrics["cache/initial_trained"] = float(init.trained_here)
    metrics["cache/refine_trained"] = float(ref.trained_here)
    metrics["objective"] = float(rows["merged"][objective])
    if config.test:
        test_spec, test_split = (cfg_init.data, "test")
        with cache.lock(f"pred-{init.key}-{ref.key}"):
            tset = cached_predictions(init.checkpoint, ref.checkpoint, test_spec, test_split,
                                      cache.root / "predictions", width=cfg_init.width,
                                      batch_size=cfg_init.optim.batch_size, device=cfg_init.device,
                                      precision=cfg_init.precision, channels_last=cfg_init.channels_last)
        test_rows = evaluate_predictions(tset, policy)
        (work / "test_metrics.json").write_text(json.dumps(test_rows, indent=2, default=float))
        artifacts.append(str(work / "test_metrics.json"))
        metrics.update(_flat("test/", test_rows["merged"]))
        metrics.update(_flat("test_initial/", test_rows["initial"]))
        metrics.update(_flat("test_refine/", test_rows["refine"]))
    seconds = time.perf_counter() - t0
    metrics["time/trial_s"] = seconds
    (work / "result.json").write_text(json.dumps({"metrics": metrics, "policy": policy.to_dict(),
                                                  "stages": {"initial": str(init.checkpoint),
                                                             "refine": str(ref.checkpoint)}}, indent=2))
    if report is not None:
        report(metrics, None)
    return TrialResult(metrics, policy, rows, {"initial": str(init.checkpoint), "refine": str(ref.checkpoint)},
                       {"initial": init.key, "refine": ref.key}, {"initial": init.trained_here,
                                                                   "refine": ref.trained_here},
                       artifacts, work, seconds)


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


def evaluate_trial(result_dir: str | Path, split: str = "test") -> dict[str, dict[str, Any]]:
    """Score a finished trial's stages and chosen policy on another split (e.g. test)."""
    result_dir = Path(result_dir)
    res = json.loads((result_dir / "result.json").read_text())
    cfg = from_dict(TrainConfig, load_yaml(result_dir / "initial.yaml"), str(result_dir / "initial.yaml"))
    spec = cfg.data
    cache = StageCache(Path(res["stages"]["initial"]).parent.parent.parent)
    pset = cached_predictions(res["stages"]["initial"], res["stages"]["refine"], spec, split,
                              cache.root / "predictions", width=cfg.width, batch_size=cfg.optim.batch_size,
                              device=cfg.device, precision=cfg.precision, channels_last=cfg.channels_last)
    return evaluate_predictions(pset, MergePolicy.from_dict(res["policy"]))
