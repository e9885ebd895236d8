"""Declarative search spaces (``search_spaces/*.yaml``).

A space file names values and distributions only; it computes nothing, so any trial
replays as one ``u2rle trial --space FILE --set key=value ...`` command::

    description: what this sweep is for
    trial:                       # fixed settings (a TrialConfig; nested or dotted keys)
      shared: {data: "synthetic:n=64,seed=0", width: 128, model: {backbone: resnet18}}
      refine: {loss: {nu: 5.0}}
    space:                       # dotted TrialConfig keys -> one distribution each
      shared.loss.lam:   {loguniform: [3.0, 30.0]}
      refine.loss.nu:    {uniform: [1.0, 10.0]}
      refine.augment.stretch_max: {choice: [2.0, 2.5, 3.0]}
      merge.u_threshold: {grid: [0.1, 0.2, 0.4]}
      shared.optim.epochs: {int: [2, 6]}
    search:                      # how to search (SearchSettings)
      num_samples: 8
      searcher: optuna           # optuna (TPE) | random | grid
      seed: 0
      max_concurrent: 2
      points_to_evaluate: paper  # paper | none | a list of {key: value}
      scheduler: {type: asha, grace_period: 1}
    resources: {cpu: 1, gpu: 0}
    failure: {max_failures: 0}

Distributions: ``uniform`` / ``loguniform`` ``[low, high]``, ``int`` ``[low, high]``
(inclusive), ``choice`` ``[values...]``, ``grid`` ``[values...]`` (every value, each
crossed with ``num_samples`` draws of the rest; under Optuna a categorical). The
``paper`` starting point sets every sampled key the paper fixes (lambda 10, nu 5,
stretch ``U(1, 2.5)``, merge 0.2 m / 5 m) to the paper's value when the distribution
admits it, and other keys to their first value.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipelines.trial import TrialConfig
from u2rle.config import ConfigError, apply_overrides, from_dict, load_yaml, to_dict
from u2rle.objectives import Objective

__all__ = ["Distribution", "SearchSettings", "SearchSpace", "load_space", "PAPER_DEFAULTS"]

TOP_LEVEL = ("description", "trial", "space", "search", "resources", "failure", "ablation")
KINDS = ("uniform", "loguniform", "int", "choice", "grid")
# keys a space may not sample, and why
FIXED_KEYS = {
    "merge.objective": "trials are only comparable on one objective; set it in trial.merge or with --set",
    "shared.select_metric": "a stage's selection metric is part of the method, not a hyper-parameter",
}

# The paper's settings for keys a space may sample (dotted TrialConfig keys).
PAPER_DEFAULTS: dict[str, Any] = {
    "shared.loss.lam": 10.0,
    "initial.loss.lam": 10.0,
    "refine.loss.lam": 10.0,
    "shared.loss.nu": 5.0,
    "refine.loss.nu": 5.0,
    "refine.augment.stretch_min": 1.0,
    "refine.augment.stretch_max": 2.5,
    "initial.augment.stretch_min": 1.0,
    "initial.augment.stretch_max": 2.0,
    "merge.u_threshold": 0.2,
    "merge.distance_threshold": 5.0,
    "shared.optim.batch_size": 40,
    "shared.model.compression": "cphc",
    "initial.loss.floor_loss": "nll",
    "refine.loss.distance_aware": True,
}


@dataclass(frozen=True)
class Distribution:
    """One searched key: ``kind`` in uniform | loguniform | int | choice | grid."""

    key: str
    kind: str
    args: tuple[Any, ...]

    def to_tune(self):
        from ray import tune

        if self.kind == "uniform":
            return tune.uniform(*self.args)
        if self.kind == "loguniform":
            return tune.loguniform(*self.args)
        if self.kind == "int":
            return tune.randint(self.args[0], self.args[1] + 1)  # Tune's upper bound is exclusive
        if self.kind == "choice":
            return tune.choice(list(self.args))
        return tune.grid_search(list(self.args))

    def to_optuna(self):
        import optuna

        if self.kind == "uniform":
            return optuna.distributions.FloatDistribution(*self.args)
        if self.kind == "loguniform":
            return optuna.distributions.FloatDistribution(*self.args, log=True)
        if self.kind == "int":
            return optuna.distributions.IntDistribution(*self.args)
        return optuna.distributions.CategoricalDistribution(list(self.args))

    def contains(self, value: Any) -> bool:
        """Whether ``value`` lies in the distribution's support."""
        if self.kind in ("choice", "grid"):
            return value in self.args
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        return self.args[0] <= value <= self.args[1]

    def example(self) -> Any:
        """A representative value (for validating the key against the trial config)."""
        if self.kind in ("uniform", "loguniform"):
            return float(self.args[0])
        if self.kind == "int":
            return int(self.args[0])
        return self.args[0]


@dataclass(frozen=True)
class SchedulerSettings:
    type: str = "none"
    grace_period: int = 1
    reduction_factor: float = 3.0
    max_t: int | None = None

    def __post_init__(self) -> None:
        if self.type not in ("none", "asha"):
            raise ValueError(f"scheduler.type must be 'none' or 'asha', got {self.type!r}")


@dataclass(frozen=True)
class SearchSettings:
    """How to search. ``mode`` is derived from ``merge.objective`` (its direction in
    :mod:`u2rle.objectives`); a file may state it only where it agrees."""

    metric: str = "objective"
    mode: str | None = None
    num_samples: int = 4
    searcher: str = "optuna"
    seed: int = 0
    max_concurrent: int = 2
    points_to_evaluate: Any = "paper"
    scheduler: SchedulerSettings = field(default_factory=SchedulerSettings)

    def __post_init__(self) -> None:
        if self.mode not in (None, "min", "max"):
            raise ValueError(f"mode must be 'min' or 'max' (or left out: it is derived), got {self.mode!r}")
        if self.metric != "objective":
            raise ValueError(f"metric must be 'objective' (the merged validation objective), got {self.metric!r}")
        if self.searcher not in ("optuna", "random", "grid"):
            raise ValueError(f"searcher must be optuna, random or grid, got {self.searcher!r}")
        if self.num_samples < 1 or self.max_concurrent < 1:
            raise ValueError("num_samples and max_concurrent must be >= 1")


@dataclass(frozen=True)
class Resources:
    cpu: float = 1.0
    gpu: float = 0.0


@dataclass(frozen=True)
class FailureSettings:
    max_failures: int = 0


@dataclass
class SearchSpace:
    """A parsed space file."""

    path: Path
    description: str
    trial: dict[str, Any]
    params: list[Distribution]
    search: SearchSettings
    resources: Resources
    failure: FailureSettings
    ablation: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        return self.path.stem

    def trial_config(self, params: dict[str, Any] | None = None, overrides: list[str] = ()) -> TrialConfig:
        """The fixed trial settings with sampled ``params`` (dotted keys) and ``key=value`` overrides."""
        data = copy.deepcopy(self.trial)
        if params:
            data = apply_overrides(data, [f"{k}={_yaml(v)}" for k, v in params.items()])
        if overrides:
            data = apply_overrides(data, overrides)
        where = f"{self.path}" + (" + overrides" if overrides else "")
        return from_dict(TrialConfig, data, where).validate(where)

    def objective(self, overrides: list[str] = ()) -> Objective:
        """The registered objective the sweep optimises (``merge.objective`` after overrides)."""
        return self.trial_config({}, overrides).merge.objective_spec

    def mode(self, overrides: list[str] = ()) -> str:
        """``"min"`` or ``"max"``: derived from the objective; a contradicting ``search.mode`` is refused."""
        obj = self.objective(overrides)
        if self.search.mode is not None and self.search.mode != obj.mode:
            where = f"{self.path}" + (" + overrides" if overrides else "")
            raise ConfigError(f"{where}: search.mode: {self.search.mode!r} contradicts merge.objective "
                              f"{obj.name!r} ({'higher' if obj.higher_is_better else 'lower'} is better, so "
                              f"mode {obj.mode!r}); leave search.mode out, it is derived from the objective")
        return obj.mode

    def starting_points(self) -> list[dict[str, Any]]:
        """``points_to_evaluate`` resolved: ``paper`` -> the paper's values of sampled keys."""
        pts = self.search.points_to_evaluate
        if pts in (None, "none", [], False):
            return []
        sampled = {d.key: d for d in self.params if d.kind != "grid"}
        if pts == "paper":
            point = {}
            for key, d in sampled.items():
                value = PAPER_DEFAULTS.get(key)
                point[key] = value if value is not None and d.contains(value) else d.example()
            return [point] if point else []
        if not isinstance(pts, list):
            raise ConfigError(f"{self.path}: search.points_to_evaluate must be 'paper', 'none' or a list")
        out = []
        for i, p in enumerate(pts):
            unknown = sorted(set(p) - set(sampled))
            if unknown:
                raise ConfigError(f"{self.path}: search.points_to_evaluate[{i}]: {unknown[0]!r} is not a sampled key")
            out.append(dict(p))
        return out


def _yaml(v: Any) -> str:
    import json

    return json.dumps(v)


def _parse_distribution(key: str, spec: Any, where: str) -> Distribution:
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ConfigError(f"{where}: space.{key}: expected one of {{{', '.join(KINDS)}: [...]}}, got {spec!r}")
    kind, args = next(iter(spec.items()))
    if kind not in KINDS:
        raise ConfigError(f"{where}: space.{key}: unknown distribution {kind!r} (use {', '.join(KINDS)})")
    if not isinstance(args, list) or not args:
        raise ConfigError(f"{where}: space.{key}: {kind} needs a list, got {args!r}")
    if kind in ("uniform", "loguniform", "int"):
        if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
            raise ConfigError(f"{where}: space.{key}: {kind} needs [low, high] numbers, got {args!r}")
        if not args[0] < args[1] and not (kind == "int" and args[0] == args[1]):
            raise ConfigError(f"{where}: space.{key}: low must be below high, got {args!r}")
        if kind == "loguniform" and args[0] <= 0:
            raise ConfigError(f"{where}: space.{key}: loguniform needs low > 0, got {args!r}")
        if kind == "int" and not all(isinstance(a, int) for a in args):
            raise ConfigError(f"{where}: space.{key}: int needs integer bounds, got {args!r}")
    return Distribution(key, kind, tuple(args))


def load_space(path: str | Path) -> SearchSpace:
    """Parse and validate a space file; errors name the file and the key."""
    path = Path(path)
    data = load_yaml(path)
    unknown = sorted(set(data) - set(TOP_LEVEL))
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key {unknown[0]!r} (allowed: {', '.join(TOP_LEVEL)})")
    trial = data.get("trial") or {}
    if not isinstance(trial, dict):
        raise ConfigError(f"{path}: 'trial' must be a mapping")
    # dotted keys in the trial section are expanded like overrides
    dotted = [k for k in trial if "." in k]
    if dotted:
        nested = {k: v for k, v in trial.items() if "." not in k}
        trial = apply_overrides(nested, [f"{k}={_yaml(trial[k])}" for k in dotted])
    space_raw = data.get("space") or {}
    if not isinstance(space_raw, dict):
        raise ConfigError(f"{path}: 'space' must be a mapping of dotted keys to distributions")
    params = [_parse_distribution(k, v, str(path)) for k, v in space_raw.items()]
    for d in params:
        if d.key in FIXED_KEYS:
            raise ConfigError(f"{path}: space.{d.key}: cannot be searched ({FIXED_KEYS[d.key]})")
    space = SearchSpace(
        path=path,
        description=str(data.get("description", "")),
        trial=trial,
        params=params,
        search=from_dict(SearchSettings, data.get("search") or {}, f"{path}: search"),
        resources=from_dict(Resources, data.get("resources") or {}, f"{path}: resources"),
        failure=from_dict(FailureSettings, data.get("failure") or {}, f"{path}: failure"),
        ablation=data.get("ablation"),
    )
    # every sampled key must be a real trial-config key with a value of the right type
    space.trial_config()
    for d in params:
        try:
            space.trial_config({d.key: d.example()})
        except ConfigError as exc:
            raise ConfigError(f"{path}: space.{d.key}: {exc}") from exc
    for p in space.starting_points():
        space.trial_config(p)
    space.mode()  # a search.mode that contradicts the objective is refused here
    if space.ablation is not None:
        _check_ablation(space)
    return space


def _check_ablation(space: SearchSpace) -> None:
    ab = space.ablation
    where = f"{space.path}: ablation"
    if not isinstance(ab, dict) or set(ab) - {"seeds", "variants"}:
        extra = sorted(set(ab) - {"seeds", "variants"}) if isinstance(ab, dict) else ab
        raise ConfigError(f"{where}: expected 'seeds' and 'variants' (unknown: {extra})")
    seeds = ab.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(x, int) and not isinstance(x, bool)
                                                          for x in seeds):
        raise ConfigError(f"{where}.seeds: expected a list of integers, got {seeds!r}")
    variants = ab.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise ConfigError(f"{where}.variants: expected a mapping of name -> overrides")
    for name, ov in variants.items():
        if not isinstance(ov, dict):
            raise ConfigError(f"{where}.variants.{name}: expected a mapping of dotted keys to values")
        try:
            space.trial_config({}, [f"{k}={_yaml(v)}" for k, v in ov.items()])
        except ConfigError as exc:
            raise ConfigError(f"{where}.variants.{name}: {exc}") from exc


def describe(space: SearchSpace) -> dict[str, Any]:
    """A plain summary (for the sweep's parent run)."""
    return {
        "space": {d.key: {d.kind: list(d.args)} for d in space.params},
        "search": to_dict(space.search),
        "resources": to_dict(space.resources),
    }
