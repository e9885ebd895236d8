"""Content-addressed cache of trained stages (and of their predictions), shared by trials.

A stage is identified by everything that determines its weights: its resolved
:class:`~u2rle.train.TrainConfig` (minus device / worker settings), a fingerprint of the
code that trains it and a fingerprint of its data. Trials that share a stage's
configuration therefore train it once: the first takes the stage's lock and trains, the
others wait on the lock and then load the result. An interrupted training leaves its
``last.pt`` in the entry, and whoever takes the lock next resumes it.

Layout under ``root``::

    stages/<key>/            config.yaml, metrics.json, best.pt, last.pt (while training),
                             identity.json, DONE (written last, atomically)
    stages/<key>.lock        an advisory file lock (fcntl)
    predictions/<key>.npz    cached per-column predictions of a stage pair on a split

Locks are POSIX advisory locks: they work between processes on one machine and on
shared file systems that support them (NFS with lockd, Lustre, CephFS); on an object
store (S3) use a POSIX mount.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from u2rle.config import to_dict
from u2rle.data import parse_data_spec
from u2rle.fileutil import file_digest
from u2rle.train import TrainConfig, TrainResult, train

__all__ = ["StageCache", "StageEntry", "code_fingerprint", "data_fingerprint", "stage_key"]

log = logging.getLogger(__name__)

# the modules whose source decides what a stage's training produces
_TRAINING_SOURCES = ("u2rle/train.py", "u2rle/losses.py", "u2rle/model", "u2rle/data", "u2rle/geometry.py",
                     "u2rle/inference.py", "u2rle/metrics.py", "u2rle/runtime.py", "u2rle/selection.py",
                     "u2rle/merge.py", "u2rle/objectives.py")


def code_fingerprint() -> str:
    """SHA-256 over the source of the training code (model, losses, data, loop)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for rel in _TRAINING_SOURCES:
        p = root / rel
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def data_fingerprint(spec: str) -> str:
    """Identify a dataset: the spec itself for synthetic data (it is deterministic), plus
    the names, sizes and modification times of the annotation files for folder datasets."""
    name, root, _ = parse_data_spec(spec)
    h = hashlib.sha256(spec.encode())
    if root is not None and root.exists():
        pattern = "zind_data.json" if name == "zind" else "*.txt"
        for f in sorted(root.rglob(pattern)):
            st = f.stat()
            h.update(f"{f.relative_to(root)}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


def stage_key(cfg: TrainConfig, selection: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """The cache key of a stage configuration, and the identity it hashes.

    ``selection``: how ``best.pt`` is chosen when that depends on more than the config
    (a refinement stage chosen on its merge with one initial stage: that stage's key and
    the merge search settings); part of the identity.
    """
    identity = {
        "train": cfg.identity(),
        "code": code_fingerprint(),
        "data": data_fingerprint(cfg.data),
        "val_data": data_fingerprint(cfg.val_data) if cfg.val_data else None,
    }
    if selection is not None:
        identity["selection"] = selection
    for field in ("init_checkpoint", "backbone_weights"):  # starting weights count by content
        if getattr(cfg, field):
            identity[f"{field}_sha256"] = file_digest(getattr(cfg, field))
    key = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]
    return f"{cfg.stage}-{key}", identity


@dataclass
class StageEntry:
    key: str
    path: Path
    checkpoint: Path
    trained_here: bool  # False when the stage came from the cache
    wait_s: float
    history: list[dict[str, Any]]


class StageCache:
    """Train-once storage of stages under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        (self.root / "stages").mkdir(parents=True, exist_ok=True)
        (self.root / "predictions").mkdir(parents=True, exist_ok=True)

    @contextlib.contextmanager
    def lock(self, name: str) -> Iterator[float]:
        """Hold the advisory lock ``name``; yields the seconds spent waiting for it."""
        path = self.root / "stages" / f"{name}.lock"
        t0 = time.perf_counter()
        with open(path, "a+") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            waited = time.perf_counter() - t0
            try:
                fh.seek(0)
                fh.truncate()
                fh.write(f"{os.getpid()} {time.time():.0f}\n")
                fh.flush()
                yield waited
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    def entry_dir(self, key: str) -> Path:
        return self.root / "stages" / key

    def is_done(self, key: str) -> bool:
        return (self.entry_dir(key) / "DONE").is_file()

    def get_or_train(
        self,
        cfg: TrainConfig,
        report: Callable[[dict[str, Any], Path], None] | None = None,
        progress: bool = False,
        selector: Any | None = None,
    ) -> StageEntry:
        """The trained stage for ``cfg``: from the cache, or trained now (resuming a
        killed training of the same configuration from its ``last.pt``).

        ``report`` receives the stage's per-epoch records in both cases (replayed from
        ``metrics.json`` on a cache hit), so that trial progress looks the same either way.
        """
        key, identity = stage_key(cfg, selector.describe() if selector is not None else None)
        path = self.entry_dir(key)
        with self.lock(key) as waited:
            if self.is_done(key):
                history = json.loads((path / "metrics.json").read_text())["epochs"]
                log.info("stage %s: cache hit (%s), waited %.1fs", cfg.stage, key, waited)
                if report is not None:
                    for rec in history:
                        report(rec, path / "best.pt")
                return StageEntry(key, path, path / "best.pt", False, waited, history)
            path.mkdir(parents=True, exist_ok=True)
            (path / "identity.json").write_text(json.dumps(identity, indent=2, sort_keys=True))
            resume = (path / "last.pt").is_file()
            log.info("stage %s: training into %s%s", cfg.stage, path, " (resuming)" if resume else "")
            result: TrainResult = train(cfg, path, resume=resume, report=report, progress=progress, keep_last=False,
                                        selector=selector)
            tmp = path / ".DONE.tmp"
            tmp.write_text(json.dumps({"best_epoch": result.best_epoch, "best_score": result.best_score,
                                       "config": to_dict(cfg)}, indent=2))
            tmp.replace(path / "DONE")
            return StageEntry(key, path, result.best_checkpoint, True, waited, result.history)

    def predictions_path(self, key: str) -> Path:
        return self.root / "predictions" / f"{key}.npz"
