"""A trial that trains nothing: known objective curves, for checking the sweep machinery.

    u2rle sweep --space SPACE.yaml --trial-fn pipelines.stub_trial:stub_trial

:func:`stub_trial` has :func:`pipelines.trial.run_trial`'s signature and reporting
contract (initial epochs with ``objective = NaN``, refinement epochs with
``refine/epoch`` and the merged objective, a final report, ``result.json``) but its
numbers are a closed-form function of the trial's ``refine.loss.nu``, so a test (or a
user dry-running a cluster setup in seconds) knows which trial must win and which ones
a scheduler must stop:

    objective(nu, epoch) = nu + STUB_DECAY / epoch        (any objective's name)

The refinement stage's epochs are ``refine.optim.epochs`` (from the resolved config);
the final value is the last epoch's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipelines.trial import TrialConfig

__all__ = ["stub_trial", "stub_objective", "STUB_DECAY"]

STUB_DECAY = 1.0


def stub_objective(nu: float, epoch: int) -> float:
    """The stub's objective after refinement epoch ``epoch`` (1-based)."""
    return float(nu) + STUB_DECAY / int(epoch)


def stub_trial(config: TrialConfig, workdir: str | Path, cache_root: str | Path | None = None,
               report: Callable[[dict[str, Any], Path | None], None] | None = None, progress: bool = False) -> None:
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    init_cfg, ref_cfg = config.stage_config("initial"), config.stage_config("refine")
    nu = ref_cfg.loss.nu
    name = config.merge.objective
    for e in range(1, init_cfg.optim.epochs + 1):
        if report is not None:
            report({"initial/epoch": float(e), "objective": math.nan}, None)
    value = math.nan
    for e in range(1, ref_cfg.optim.epochs + 1):
        value = stub_objective(nu, e)
        if report is not None:
            report({"refine/epoch": float(e), f"refine/val_merged/{name}": value, "objective": value}, None)
    metrics = {f"val/{name}": value, "val/depth_err_mean": value, "objective": value,
               "merge/u_threshold": 0.2, "merge/distance_threshold": 5.0, "time/trial_s": 0.0}
    (work / "result.json").write_text(json.dumps({"metrics": metrics, "policy": {
        "u_threshold": 0.2, "distance_threshold": 5.0, "mode": "u2rle", "heads": "floor"},
        "objective": name, "stages": {}}, indent=2))
    if report is not None:
        report(metrics, None)
