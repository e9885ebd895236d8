"""A trained two-stage model as one folder: both checkpoints, the merge policy, the configs.

The folder is what the MLflow pyfunc model carries as its artifact ``u2rle`` (see
:mod:`pipelines.model_registry`), and it is readable without MLflow::

    <model>/artifacts/u2rle/       (or any folder holding these three files)
        u2rle_model.json           u2rle_version, code_revision, policy, width, both stage
                                   configs, file names and SHA-256 of the weights, source,
                                   calibration (the sigma's coverage on validation and its
                                   scale, :mod:`u2rle.calibration`; null when not measured)
        initial.pt                 initial-stage checkpoint (u2rle.train format)
        refine.pt                  refinement-stage checkpoint (absent for a one-stage model)

Loading is safe: the JSON is parsed as data and the checkpoints load with
``weights_only=True`` (:func:`u2rle.train.load_checkpoint`), after their digests were
checked against the JSON. A folder written by another code revision loads when its
checkpoints still match this code's architecture (a warning names both revisions), and
fails otherwise with a ``ValueError`` naming the folder, both revisions and the cause.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from u2rle import __version__

__all__ = ["PACKAGE_FORMAT", "PACKAGE_JSON", "ModelPackage", "write_package", "find_package", "read_package",
           "load_predictor"]

log = logging.getLogger(__name__)

PACKAGE_FORMAT = 1
PACKAGE_JSON = "u2rle_model.json"
WEIGHTS = {"initial": "initial.pt", "refine": "refine.pt"}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_package(out_dir: str | Path, initial: str | Path, refine: str | Path | None, policy: dict[str, Any],
                  configs: dict[str, Any] | None = None, source: dict[str, Any] | None = None,
                  calibration: dict[str, Any] | None = None) -> Path:
    """Write a model folder; returns ``out_dir``.

    Args:
        initial / refine: the stages' checkpoints (``best.pt``), copied byte for byte.
        policy: the merge policy (:meth:`u2rle.merge.MergePolicy.to_dict`).
        configs: the resolved training configs by stage (default: the checkpoints' own).
        source: where the model comes from (trial folder, run id, sweep...), kept as is.
        calibration: the sigma's validation calibration
            (:meth:`u2rle.calibration.Calibration.to_dict`), loaded with the model.
    """
    from u2rle.calibration import Calibration
    from u2rle.merge import MergePolicy
    from u2rle.runtime import code_revision
    from u2rle.train import CHECKPOINT_FORMAT, load_checkpoint

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    MergePolicy.from_dict(policy)  # refuse a malformed policy now, not at load time
    if calibration is not None:
        Calibration.from_dict(calibration)  # likewise
    stages: dict[str, Any] = {}
    width = None
    for stage, ckpt_path in (("initial", initial), ("refine", refine)):
        if ckpt_path is None:
            continue
        ckpt = load_checkpoint(ckpt_path)
        dst = out / WEIGHTS[stage]
        shutil.copyfile(ckpt_path, dst)
        cfg = (configs or {}).get(stage) or ckpt["config"]
        width = width or int(ckpt["config"].get("width", 1024))
        stages[stage] = {"file": dst.name, "sha256": _sha256(dst), "config": cfg,
                         "code_revision": ckpt.get("code_revision"), "epoch": ckpt.get("epoch"),
                         "metrics": ckpt.get("metrics", {})}
    meta = {
        "format": PACKAGE_FORMAT,
        "u2rle_version": __version__,
        "code_revision": code_revision(),
        "checkpoint_format": CHECKPOINT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "width": width,
        "policy": policy if refine is not None else {"mode": "initial"},
        "stages": stages,
        "source": source or {},
        "calibration": calibration,
        "input": "uint8 RGB 2:1 equirectangular panorama, resized to `width`; camera height in metres "
                 "(default 1.6) sets the scale",
    }
    (out / PACKAGE_JSON).write_text(json.dumps(meta, indent=1, default=str))
    return out


def find_package(path: str | Path) -> Path:
    """The folder holding ``u2rle_model.json``: ``path`` itself or an MLflow model's ``artifacts/u2rle``."""
    p = Path(path)
    for cand in (p, p / "artifacts" / "u2rle"):
        if (cand / PACKAGE_JSON).is_file():
            return cand
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such model folder")
    raise ValueError(f"{p}: not a u2rle model folder (no {PACKAGE_JSON} in it nor in artifacts/u2rle/)")


@dataclass
class ModelPackage:
    """A parsed model folder (nothing loaded yet)."""

    root: Path
    meta: dict[str, Any]

    @property
    def code_revision(self) -> str:
        return str(self.meta.get("code_revision", "unknown"))

    @property
    def u2rle_version(self) -> str:
        return str(self.meta.get("u2rle_version", "unknown"))

    def weights(self, stage: str) -> Path | None:
        entry = self.meta["stages"].get(stage)
        return None if entry is None else self.root / entry["file"]

    def describe(self) -> str:
        return f"{self.root} (u2rle {self.u2rle_version}, code revision {self.code_revision})"


def read_package(path: str | Path, verify: bool = True) -> ModelPackage:
    """Parse and check a model folder: its JSON, format and (``verify``) the weights' digests."""
    root = find_package(path)
    meta_path = root / PACKAGE_JSON
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{meta_path}: unreadable model description ({exc})") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("stages"), dict) or "initial" not in meta["stages"]:
        raise ValueError(f"{meta_path}: not a u2rle model description (no stages.initial)")
    pkg = ModelPackage(root, meta)
    fmt = meta.get("format")
    if not isinstance(fmt, int) or fmt > PACKAGE_FORMAT:
        from u2rle.runtime import code_revision

        raise ValueError(f"{pkg.describe()}: model folder format {fmt!r} is newer than this code reads "
                         f"(format {PACKAGE_FORMAT}, code revision {code_revision()}); install u2rle at revision "
                         f"{pkg.code_revision} to load it")
    if verify:
        for stage, entry in meta["stages"].items():
            f = root / str(entry.get("file", ""))
            if not f.is_file():
                raise FileNotFoundError(f"{pkg.describe()}: {stage} weights {f.name!r} are missing")
            if entry.get("sha256") and _sha256(f) != entry["sha256"]:
                raise ValueError(f"{f}: SHA-256 differs from {PACKAGE_JSON} (corrupt or replaced weights)")
    return pkg


def load_predictor(path: str | Path, policy=None, **predictor_kw: Any):
    """A :class:`u2rle.predict.Predictor` from a model folder.

    ``policy`` (a :class:`~u2rle.merge.MergePolicy`) replaces the packaged one;
    ``predictor_kw`` go to the Predictor (``device``, ``precision``, ``width``...).
    """
    from u2rle.calibration import Calibration
    from u2rle.merge import MergePolicy
    from u2rle.predict import Predictor
    from u2rle.runtime import code_revision

    pkg = read_package(path)
    here = code_revision()
    if pkg.code_revision != here:
        log.warning("%s was packaged at code revision %s; running revision %s", pkg.root, pkg.code_revision, here)
    try:
        if policy is None and "refine" in pkg.meta["stages"]:
            policy = MergePolicy.from_dict(pkg.meta["policy"])
        predictor_kw.setdefault("width", pkg.meta.get("width"))
        if pkg.meta.get("calibration") is not None:
            predictor_kw.setdefault("calibration", Calibration.from_dict(pkg.meta["calibration"]))
        return Predictor(pkg.weights("initial"), pkg.weights("refine"), policy, **predictor_kw)
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        hint = "" if pkg.code_revision == here else (f"; this code is revision {here}: install u2rle at "
                                                     f"revision {pkg.code_revision} to use it")
        raise ValueError(f"{pkg.describe()}: cannot load this model{hint}: {exc}") from exc
