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
shared file systems that support them (NFS with lockd, Lustre, CephFS).

On an object store (``StageCache("s3://bucket/prefix/cache")``) the same layout lives in
the bucket and ``root`` is a local mirror (:func:`pipelines.storage.local_mirror`). A stage
is claimed with :class:`pipelines.storage.LeaseClaim` (``stages/<key>.claim``, an atomic
create-if-absent with a heart-beaten lease of ``U2RLE_LEASE_S`` seconds); the trainer
uploads ``last.pt``, ``best.pt`` and ``metrics.json`` after every epoch and ``DONE`` last,
so a claim left by a dead node expires and whoever takes it over resumes from the last
uploaded epoch. :meth:`StageCache.lock` claims ``locks/<name>.claim`` the same way and
also syncs ``predictions/``: entering fetches what other nodes wrote, leaving uploads
what was written here.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipelines.storage import LeaseClaim, ObjectStore, lease_seconds, local_mirror, parse_storage
from u2rle.config import to_dict
from u2rle.data import parse_data_spec, split_mix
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
    the names, sizes and modification times of the annotation files for folder datasets
    (of every part of a mixed spec)."""
    h = hashlib.sha256(spec.encode())
    for _, part in split_mix(spec):
        name, root, _ = parse_data_spec(part)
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


def _logging_epochs(path: Path, report: Callable | None) -> Callable[[dict[str, Any], Path], None]:
    """Wrap ``report`` to append each epoch trained here to ``<entry>/trained_epochs.jsonl``
    (an audit trail: a stage resumed after a crash shows which process trained which epoch)."""
    host = socket.gethostname()

    def _report(record: dict[str, Any], checkpoint: Path) -> None:
        with open(path / "trained_epochs.jsonl", "a") as fh:
            fh.write(json.dumps({"epoch": int(record["epoch"]), "pid": os.getpid(), "host": host,
                                 "time": time.time()}) + "\n")
        if report is not None:
            report(record, checkpoint)

    return _report


@dataclass
class StageEntry:
    key: str
    path: Path
    checkpoint: Path
    trained_here: bool  # False when the stage came from the cache
    wait_s: float
    history: list[dict[str, Any]]


def _write_done(path: Path, result: TrainResult, cfg: TrainConfig) -> None:
    """Mark a stage entry complete (atomically): its best epoch, score and config."""
    tmp = path / ".DONE.tmp"
    tmp.write_text(json.dumps({"best_epoch": result.best_epoch, "best_score": result.best_score,
                               "config": to_dict(cfg)}, indent=2))
    tmp.replace(path / "DONE")


class StageCache:
    """Train-once storage of stages under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path, lease_s: float | None = None, poll_s: float | None = None) -> None:
        self.remote: ObjectStore | None = None
        self.lease_s = float(lease_s if lease_s is not None else lease_seconds())
        self.poll_s = float(poll_s if poll_s is not None else min(2.0, max(self.lease_s / 6.0, 0.2)))
        if str(root).startswith("s3://"):
            loc = parse_storage(str(root))
            self.remote = loc.store()
            self.uri = loc.uri
            self.root = local_mirror(loc)
        else:
            self.root = Path(root)
            self.uri = str(self.root)
        (self.root / "stages").mkdir(parents=True, exist_ok=True)
        (self.root / "predictions").mkdir(parents=True, exist_ok=True)

    @contextlib.contextmanager
    def lock(self, name: str) -> Iterator[float]:
        """Hold the lock ``name``; yields the seconds spent waiting for it (see module doc)."""
        if self.remote is not None:
            with self._remote_lock(name) as waited:
                yield waited
            return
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
        if (self.entry_dir(key) / "DONE").is_file():
            return True
        return self.remote is not None and self.remote.exists(f"stages/{key}/DONE")

    def done_keys(self) -> list[str]:
        """Keys of every finished stage (in the bucket for an object store)."""
        if self.remote is not None:
            return sorted(n[: -len("/DONE")] for n in self.remote.list("stages") if n.endswith("/DONE"))
        return sorted(p.parent.name for p in (self.root / "stages").glob("*/DONE"))

    @contextlib.contextmanager
    def _remote_lock(self, name: str) -> Iterator[float]:
        claim = LeaseClaim(self.remote, f"locks/{name}.claim", self.lease_s)
        waited = claim.acquire(self.poll_s)
        try:
            self._sync_predictions(down=True)
            yield waited
            self._sync_predictions(down=False)
        finally:
            claim.release()

    def _sync_predictions(self, down: bool) -> None:
        local = {p.name for p in (self.root / "predictions").glob("*.npz")}
        remote = {n for n in self.remote.list("predictions") if n.endswith(".npz") and "/" not in n}
        if down:
            for n in sorted(remote - local):
                self.remote.get_file(f"predictions/{n}", self.root / "predictions" / n)
        else:
            for n in sorted(local - remote):
                self.remote.put_file(f"predictions/{n}", self.root / "predictions" / n)

    def _fetch_entry(self, key: str) -> None:
        """Download a finished stage from the bucket (``DONE`` last); ``last.pt`` is not needed."""
        self.remote.download_dir(f"stages/{key}", self.entry_dir(key), skip={"last.pt"}, last="DONE")

    def _cache_hit(self, cfg: TrainConfig, key: str, waited: float, report) -> StageEntry:
        path = self.entry_dir(key)
        if self.remote is not None and not (path / "DONE").is_file():
            self._fetch_entry(key)
        history = json.loads((path / "metrics.json").read_text())["epochs"]
        log.info("stage %s: cache hit (%s), waited %.1fs", cfg.stage, key, waited)
        if report is not None:
            for rec in history:
                report(rec, path / "best.pt")
        return StageEntry(key, path, path / "best.pt", False, waited, history)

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
        if self.remote is not None:
            return self._get_or_train_remote(cfg, key, identity, report, progress, selector)
        path = self.entry_dir(key)
        with self.lock(key) as waited:
            if self.is_done(key):
                return self._cache_hit(cfg, key, waited, report)
            path.mkdir(parents=True, exist_ok=True)
            (path / "identity.json").write_text(json.dumps(identity, indent=2, sort_keys=True))
            resume = (path / "last.pt").is_file()
            log.info("stage %s: training into %s%s", cfg.stage, path, " (resuming)" if resume else "")
            result: TrainResult = train(cfg, path, resume=resume, report=_logging_epochs(path, report),
                                        progress=progress, keep_last=False, selector=selector)
            _write_done(path, result, cfg)
            return StageEntry(key, path, result.best_checkpoint, True, waited, result.history)

    def _get_or_train_remote(self, cfg: TrainConfig, key: str, identity: dict[str, Any], report,
                             progress: bool, selector: Any | None = None) -> StageEntry:
        """The object-store path of :meth:`get_or_train`: claim, resume, upload per epoch."""
        path = self.entry_dir(key)
        rel = f"stages/{key}"
        t0 = time.monotonic()
        while True:
            if self.is_done(key):
                return self._cache_hit(cfg, key, time.monotonic() - t0, report)
            claim = LeaseClaim(self.remote, f"{rel}.claim", self.lease_s)
            if claim.try_acquire():
                break
            time.sleep(self.poll_s)
        waited = time.monotonic() - t0
        try:
            if self.remote.exists(f"{rel}/DONE"):  # finished between the check and the claim
                claim.release()
                return self._cache_hit(cfg, key, waited, report)
            path.mkdir(parents=True, exist_ok=True)
            # a claim taken over from a dead node resumes from its last uploaded epoch
            for name in ("last.pt", "best.pt", "metrics.json", "trained_epochs.jsonl"):
                if not self.remote.get_file(f"{rel}/{name}", path / name):
                    (path / name).unlink(missing_ok=True)  # the bucket is the truth, not this node's leftovers
            (path / "identity.json").write_text(json.dumps(identity, indent=2, sort_keys=True))
            self.remote.put_file(f"{rel}/identity.json", path / "identity.json")
            resume = (path / "last.pt").is_file()
            log.info("stage %s: training into %s (%s/%s)%s", cfg.stage, path, self.uri, rel,
                     " (resuming)" if resume else "")

            def upload_then_report(record: dict[str, Any], checkpoint: Path) -> None:
                for name in ("trained_epochs.jsonl", "best.pt", "metrics.json", "last.pt"):  # last.pt last
                    if (path / name).is_file():
                        self.remote.put_file(f"{rel}/{name}", path / name)
                if claim.lost:
                    raise RuntimeError(f"{self.uri}/{rel}: another node took over this stage's claim")
                if report is not None:
                    report(record, checkpoint)

            result: TrainResult = train(cfg, path, resume=resume, report=_logging_epochs(path, upload_then_report),
                                        progress=progress, keep_last=False, selector=selector)
            _write_done(path, result, cfg)
            self.remote.upload_dir(path, rel, skip={"DONE", "last.pt"})
            self.remote.put_file(f"{rel}/DONE", path / "DONE")  # written last: the entry is complete
            try:
                self.remote.delete(f"{rel}/last.pt")
            except Exception as exc:  # noqa: BLE001 - a leftover last.pt only costs space
                log.warning("%s/%s/last.pt: not deleted: %s", self.uri, rel, exc)
            return StageEntry(key, path, result.best_checkpoint, True, waited, result.history)
        finally:
            claim.release()

    def trained_epochs(self, key: str) -> list[dict[str, Any]]:
        """Who trained which epoch of a stage (``trained_epochs.jsonl``: epoch, pid, host, time)."""
        if self.remote is not None:
            got = self.remote.get_bytes(f"stages/{key}/trained_epochs.jsonl")
            text = got[0].decode() if got else ""
        else:
            f = self.entry_dir(key) / "trained_epochs.jsonl"
            text = f.read_text() if f.is_file() else ""
        return [json.loads(ln) for ln in text.splitlines() if ln.strip()]

    def predictions_path(self, key: str) -> Path:
        return self.root / "predictions" / f"{key}.npz"
