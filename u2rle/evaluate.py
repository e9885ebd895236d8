"""Evaluate trained stages and their merge in the paper's format.

    u2rle evaluate --initial runs/initial/best.pt --refine runs/refine/best.pt \\
        --data synthetic:n=2000,seed=0 --split test [--policy policy.json] --out eval/

Writes ``metrics.json`` (rows ``initial``, ``refine``, ``merged``: per-bin depth error,
2D/3D IoU, area error, calibration...), ``table.md`` (the paper's layout: rows by stage,
columns 1..10 m and 2D IoU, with the paper's own rows when its tables are available,
see :func:`u2rle.tables.load_paper_tables`) and ``depth_error.png``. Predictions are
cached in ``predictions-<key>.npz`` (the key hashes both checkpoints' bytes, the data,
split, width and precision), so scoring another merge policy costs no forward pass.
``--search OBJECTIVE`` also searches the merge thresholds on this split and writes
``policy_search.json`` and ``policy_heatmap.png`` (do it on validation, then pass the
result with ``--policy`` to the test split).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from u2rle.data import open_spec
from u2rle.fileutil import file_digest
from u2rle.inference import predict_dataset
from u2rle.merge import MergePolicy, PolicySearchResult, search_policy
from u2rle.metrics import evaluate_predictions
from u2rle.objectives import get_objective, merge_objectives
from u2rle.plots import plot_depth_error, plot_policy_heatmap
from u2rle.predictions import PredictionSet
from u2rle.runtime import resolve_device
from u2rle.tables import load_paper_tables, paper_table
from u2rle.train import model_from_checkpoint

__all__ = ["EvalResult", "cached_predictions", "evaluate_checkpoints", "write_report"]

log = logging.getLogger(__name__)

SEARCH_SPLIT = "val"  # merge thresholds are only ever tuned here


@dataclass
class EvalResult:
    rows: dict[str, dict[str, Any]]
    predictions: PredictionSet
    policy: MergePolicy
    search: PolicySearchResult | None
    out_dir: Path | None


def cached_predictions(initial: str | Path, refine: str | Path | None, data: str, split: str | None,
                       cache_dir: str | Path, width: int | None = None, batch_size: int = 8, device: str = "auto",
                       precision: str = "fp32", channels_last: bool = False, workers: int = 0) -> PredictionSet:
    """Both stages' predictions on a split, from the cache when the same inputs were seen."""
    dev = resolve_device(device)
    init_model, ckpt = model_from_checkpoint(initial, dev)
    width = int(width or ckpt["config"].get("width", 1024))
    key_src = json.dumps({"initial": file_digest(initial), "refine": file_digest(refine) if refine else None,
                          "data": data, "split": split, "width": width, "precision": precision}, sort_keys=True)
    key = hashlib.sha256(key_src.encode()).hexdigest()[:16]
    cache = Path(cache_dir) / f"predictions-{key}.npz"
    if cache.is_file():
        log.info("predictions from cache %s", cache)
        return PredictionSet.load(cache)
    samples = open_spec(data, split=split) if split else open_spec(data)
    if len(samples) == 0:
        raise ValueError(f"{data} (split {split}) has no samples to evaluate")
    ref_model = model_from_checkpoint(refine, dev)[0] if refine else None
    pset = predict_dataset(init_model, samples, width, ref_model, batch_size=batch_size, device=dev,
                           precision=precision, channels_last=channels_last, workers=workers)
    pset.meta.update({"data": data, "split": split, "initial": str(initial), "refine": str(refine or ""),
                      "cache_key": key})
    cache.parent.mkdir(parents=True, exist_ok=True)
    pset.save(cache)
    return pset


def write_report(rows: dict[str, dict[str, Any]], out_dir: str | Path, title: str = "",
                 extra: dict[str, Any] | None = None, paper_key: str | None = "ablation_two_stage_zind") -> None:
    """``metrics.json``, ``table.md`` and ``depth_error.png`` for a set of rows."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps({"rows": rows, **(extra or {})}, indent=2, default=float))
    paper = load_paper_tables()
    paper_rows = paper.get(paper_key) if (paper and paper_key) else None
    text = f"# {title or 'Evaluation'}\n\nMean depth error (m) by ground-truth depth bin (bin k holds " \
           "k-1 <= d < k m; bin 10 holds d >= 9 m) and 2D IoU.\n\n" + paper_table(rows, paper_rows) + "\n"
    (out / "table.md").write_text(text)
    plot_depth_error(rows, out / "depth_error.png", paper_rows=paper_rows)


def evaluate_checkpoints(initial: str | Path, data: str, split: str | None = "test", refine: str | Path | None = None,
                         policy: MergePolicy | None = None, out_dir: str | Path | None = None,
                         search: str | None = None, **predict_kw: Any) -> EvalResult:
    """Predict (or reuse the cache), optionally search the policy, score and report.

    ``search``: a merge objective (:mod:`u2rle.objectives`); the thresholds are searched on
    the **validation** split of the same data spec and the split asked for is reported
    with that policy. Searching on the reported split is refused: ``split`` must not be
    ``"val"`` nor ``None`` (all splits, which include validation).
    """
    cache_dir = Path(out_dir) if out_dir else Path(".u2rle-cache")
    result = None
    searched_on = None
    if search:
        get_objective(search, "--search", allowed=merge_objectives())
        if refine is None:
            raise ValueError("--search needs a refinement checkpoint (--refine)")
        if split in (SEARCH_SPLIT, None):
            raise ValueError(f"--search tunes the merge thresholds on the {SEARCH_SPLIT!r} split, so it cannot "
                             f"report {'all splits' if split is None else repr(split)} (that would tune on the "
                             f"split it reports); report --split test (or train)")
        vset = cached_predictions(initial, refine, data, SEARCH_SPLIT, cache_dir, **predict_kw)
        result = search_policy(vset, objective=search)
        policy, searched_on = result.policy, SEARCH_SPLIT
    pset = cached_predictions(initial, refine, data, split, cache_dir, **predict_kw)
    policy = policy or MergePolicy()
    rows = evaluate_predictions(pset, policy)
    if out_dir:
        out = Path(out_dir)
        extra = {"policy": {**policy.to_dict(), "searched_on": searched_on,
                            **({"objective": search} if search else {})},
                 "data": data, "split": split, "n": len(pset)}
        write_report(rows, out, title=f"{data} ({split})", extra=extra)
        if result is not None:
            result.save(out / "policy_search.json")
            plot_policy_heatmap(result, out / "policy_heatmap.png")
    return EvalResult(rows, pset, policy, result, Path(out_dir) if out_dir else None)
