"""Content-addressed cache of trained stages (and of their predictions), shared by trials.

A stage is identified by everything that determines its weights: its resolved
:class:`~u2rle.train.TrainConfig` (minus device / worker settings), a fingerprint of the
code that trains it and a fingerprint of its data. Trials that share a stage's
configuration therefore train it once: the first claims the stage and trains, the others
wait for the claim and then load the result. An interrupted training leaves its last
published epoch in the entry, and whoever takes the claim next resumes it.

Layout under ``root``::

    stages/<key>/            config.yaml, metrics.json, best.pt, last.pt (while training),
                             identity.json, trained_epochs.jsonl, DONE (written last)
    stages/<key>.claim       who trains the stage (:class:`pipelines.storage.FileClaim`)
    stages/<key>.work/<tok>/ where the holder with fencing token <tok> trains (private)
    stages/<name>.lock       an advisory file lock (fcntl) of :meth:`StageCache.lock`
    predictions/<key>.npz    cached per-column predictions of a stage pair on a split

Fenced writes. A stage is trained by the holder of its claim, which has a lease of
``U2RLE_LEASE_S`` seconds kept alive by heartbeats; a holder that stops heart-beating
(dead, paused, cut off) loses the claim to the next taker, who resumes from the last
published epoch. The trainer never writes into the shared entry: it works in a folder of
its own, and after each epoch the holder *publishes* the epoch's files, a step that
succeeds only while it still owns the claim. A holder that lost the claim therefore
writes nothing to the entry, and it stops training within one heartbeat: the heartbeat
that finds the claim gone sets a flag that the trainer reads at every training step and
around each validation (``train``'s ``should_stop``; it raises
:class:`~u2rle.train.TrainingStopped` there, turned into
:class:`~pipelines.storage.ClaimLost`), and every publication starts with
:meth:`~pipelines.storage.FileClaim.check` (which renews at once a lease that a pause let
run out).

- On a folder, publishing renames the epoch's files into ``stages/<key>/`` inside
  :meth:`~pipelines.storage.FileClaim.fenced`: the token is checked and the files are
  renamed under the claim's flock, which a take-over also needs, so there is no window
  between the check and the write. ``DONE`` is renamed in last, in the same block.
  Locks are POSIX advisory locks: they work between processes on one machine and on
  shared file systems that support them (NFS with lockd, Lustre, CephFS); the fencing
  is as sound as the file system's locks.
- On an object store (``StageCache("s3://bucket/prefix/cache")``, ``root`` is then a
  local mirror, :func:`pipelines.storage.local_mirror`) there is no lock to hold across
  a check and a write, and a check of the claim followed by an upload leaves a window
  that a pause can stretch without bound. So uploads never go where they could replace
  another holder's objects: the holder uploads each epoch's new files under
  ``stages/<key>/runs/<token>/e<epoch>/`` (its own token), then publishes the epoch by
  writing the list of the entry's objects into its claim with ``If-Match`` on its own
  ETag (:meth:`~pipelines.storage.LeaseClaim.publish`). That conditional write is the
  only commit: a stale holder's objects stay under its own token, named by no claim, and
  a taker resumes from what the claim names. The finished stage is committed the same
  way (its final files and the content of ``DONE`` in the claim); then the files are
  copied to ``stages/<key>/``, ``DONE`` is created (``If-None-Match``) and ``runs/`` is
  deleted. Only a committed claim's files are ever copied there, so if the holder stops
  between the commit and ``DONE``, whoever takes the expired claim over finishes the
  copy with the same bytes. :meth:`StageCache.lock` claims ``locks/<name>.claim`` the
  same way and also syncs ``predictions/``: entering fetches what other nodes wrote,
  leaving uploads what was written here, create-only (a prediction file is named by its
  content's key, so it is never replaced).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipelines.storage import (
    ClaimLost,
    FileClaim,
    LeaseClaim,
    ObjectStore,
    PreconditionFailed,
    lease_seconds,
    local_mirror,
    parse_storage,
)
from u2rle.config import to_dict
from u2rle.data import parse_data_spec, split_mix
from u2rle.fileutil import file_digest
from u2rle.train import TrainConfig, TrainingStopped, TrainResult, train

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


def _entry_files(folder: Path, final: bool = False) -> list[str]:
    """The names a stage publishes from its work folder: every plain file but temp/dot
    files and ``DONE`` (and ``last.pt`` once the stage is finished)."""
    skip = {"DONE", "last.pt"} if final else {"DONE"}
    return sorted(p.name for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                  and p.name not in skip)


def _link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` := ``src``. Checkpoints are hard-linked: the trainer replaces them (a new
    file each save) and never writes into one, so the link keeps this epoch's bytes. Other
    files (``trained_epochs.jsonl`` is appended to) are copied."""
    dst.unlink(missing_ok=True)
    if src.suffix == ".pt":
        try:
            os.link(src, dst)
            return
        except OSError:
            pass  # no hard links here (another file system, or none supported): copy
    shutil.copyfile(src, dst)


def _signature(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_ino, st.st_size, st.st_mtime_ns


class _FolderStage:
    """Publishing one stage's files into ``stages/<key>/`` on a folder (module docstring)."""

    def __init__(self, entry: Path, claim: FileClaim) -> None:
        self.entry, self.claim = entry, claim

    def fetch(self, work: Path) -> None:
        """The last published epoch -> ``work`` (a take-over resumes from it)."""
        if self.entry.is_dir():
            for name in _entry_files(self.entry):
                if name != "identity.json":
                    _link_or_copy(self.entry / name, work / name)

    def _install(self, work: Path, names: list[str], done: bool) -> None:
        stage = work / ".publish"
        stage.mkdir(exist_ok=True)
        for name in names + (["DONE"] if done else []):  # prepared in the private folder, same file system
            _link_or_copy(work / name, stage / name)
        self.entry.mkdir(parents=True, exist_ok=True)
        with self.claim.fenced():  # ours, and nobody can take it over until the renames are done
            for name in names:
                os.replace(stage / name, self.entry / name)
            if done:
                (self.entry / "last.pt").unlink(missing_ok=True)
                os.replace(stage / "DONE", self.entry / "DONE")  # last: the entry is complete

    def publish_epoch(self, work: Path, epoch: int) -> None:
        self._install(work, _entry_files(work), done=False)

    def finish(self, work: Path) -> None:
        self._install(work, _entry_files(work, final=True), done=True)


class _BucketStage:
    """Publishing one stage's files on an object store through its claim (module docstring)."""

    def __init__(self, store: ObjectStore, key: str, claim: LeaseClaim) -> None:
        self.store, self.rel, self.claim = store, f"stages/{key}", claim
        self.sent: dict[str, tuple[tuple[int, int, int], str]] = {}  # name -> (local signature, object)

    def fetch(self, work: Path) -> None:
        files = dict(self.claim.state.get("files") or {})
        if not files and self.claim.took_over:  # a claim of an older layout: files beside the entry
            files = {n: f"{self.rel}/{n}" for n in ("last.pt", "best.pt", "metrics.json", "trained_epochs.jsonl")
                     if self.store.exists(f"{self.rel}/{n}")}
        for name, obj in files.items():
            if name != "identity.json" and self.store.get_file(obj, work / name):
                self.sent[name] = (_signature(work / name), obj)

    def _upload(self, work: Path, names: list[str], tag: str) -> tuple[dict[str, str], list[str]]:
        """Upload what changed since the last publication under this holder's own token."""
        files, new = {}, []
        for name in names:
            sig = _signature(work / name)
            if name in self.sent and self.sent[name][0] == sig:
                files[name] = self.sent[name][1]
                continue
            self.claim.check()  # known lost: upload nothing (the publication below is the fence)
            obj = f"{self.rel}/runs/{self.claim.token}/{tag}/{name}"
            self.store.put_file(obj, work / name)
            files[name], self.sent[name] = obj, (sig, obj)
            new.append(obj)
        return files, new

    def _publish(self, state: dict[str, Any], new: list[str]) -> None:
        before = {obj for _, obj in self.sent.values()}
        try:
            self.claim.publish(state)
        except ClaimLost:
            for obj in new:  # named by no claim: this holder's own leftovers
                self._delete(obj)
            raise
        named = set(state["files"].values())
        for obj in before - named:  # superseded by this publication
            if obj.startswith(f"{self.rel}/runs/"):
                self._delete(obj)
        self.sent = {n: v for n, v in self.sent.items() if v[1] in named}

    def _delete(self, obj: str) -> None:
        try:
            self.store.delete(obj)
        except Exception as exc:  # noqa: BLE001 - a leftover object only costs space
            log.warning("%s: not deleted: %s", self.store.uri(obj), exc)

    def publish_epoch(self, work: Path, epoch: int) -> None:
        files, new = self._upload(work, _entry_files(work), f"e{epoch}")
        self._publish({"epoch": epoch, "files": files}, new)

    def finish(self, work: Path) -> None:
        files, new = self._upload(work, _entry_files(work, final=True), "final")
        self._publish({"files": files, "done": (work / "DONE").read_text()}, new)  # the commit
        self.complete(self.claim.state)

    def complete(self, state: dict[str, Any]) -> None:
        """Copy a committed stage to ``stages/<key>/`` and create ``DONE``. Idempotent: run
        again by whoever takes the claim over if the committing holder stopped halfway."""
        try:
            for name, obj in sorted(state["files"].items()):
                self.store.copy(obj, f"{self.rel}/{name}")
        except Exception:
            if self.store.exists(f"{self.rel}/DONE"):
                return  # another taker finished it (and deleted runs/)
            raise
        try:
            self.store.put_bytes(f"{self.rel}/DONE", state["done"].encode(), if_none_match=True)
        except PreconditionFailed:
            pass  # created by another taker of the same commit: the same content
        for obj in [f"{self.rel}/last.pt"] + [f"{self.rel}/runs/{n}" for n in self.store.list(f"{self.rel}/runs")]:
            if obj != f"{self.rel}/last.pt" or self.store.exists(obj):
                self._delete(obj)
        self.sent = {}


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
            claim.check()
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
                try:  # create-only: a prediction file is named by its content's key
                    self.remote.put_file(f"predictions/{n}", self.root / "predictions" / n, if_none_match=True)
                except PreconditionFailed:
                    pass

    def _fetch_entry(self, key: str) -> None:
        """Download a finished stage from the bucket (``DONE`` last); ``last.pt`` and the
        holders' ``runs/`` are not needed."""
        rel, entry = f"stages/{key}", self.entry_dir(key)
        names = sorted((n for n in self.remote.list(rel) if "/" not in n and n != "last.pt"), key=lambda n: n == "DONE")
        for n in names:
            self.remote.get_file(f"{rel}/{n}", entry / n)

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

    def _claim(self, key: str) -> FileClaim | LeaseClaim:
        if self.remote is not None:
            return LeaseClaim(self.remote, f"stages/{key}.claim", self.lease_s)
        return FileClaim(self.root / "stages" / f"{key}.claim", self.lease_s)

    def get_or_train(
        self,
        cfg: TrainConfig,
        report: Callable[[dict[str, Any], Path], None] | None = None,
        progress: bool = False,
        selector: Any | None = None,
    ) -> StageEntry:
        """The trained stage for ``cfg``: from the cache, or trained now (resuming a
        killed training of the same configuration from its last published epoch).

        ``report`` receives the stage's per-epoch records in both cases (replayed from
        ``metrics.json`` on a cache hit), so that trial progress looks the same either way.

        Raises:
            ClaimLost: another node took this stage over while it trained here (this
                process was paused or cut off for longer than the lease); nothing of it was
                written after that.
        """
        key, identity = stage_key(cfg, selector.describe() if selector is not None else None)
        path = self.entry_dir(key)
        t0 = time.monotonic()
        while True:
            if self.is_done(key):
                return self._cache_hit(cfg, key, time.monotonic() - t0, report)
            claim = self._claim(key)
            if claim.try_acquire():
                break
            time.sleep(self.poll_s)
        waited = time.monotonic() - t0
        work = self.root / "stages" / f"{key}.work" / claim.token
        finished = False
        try:
            if self.is_done(key):  # finished between the check and the claim
                finished = True
                return self._cache_hit(cfg, key, waited, report)
            if self.remote is not None:
                stage: _FolderStage | _BucketStage = _BucketStage(self.remote, key, claim)
                if claim.state.get("done"):  # committed by a holder that stopped before DONE
                    log.warning("stage %s: finishing the publication of %s's committed result", cfg.stage,
                                (claim.previous or {}).get("owner"))
                    stage.complete(claim.state)
                    finished = True
                    return self._cache_hit(cfg, key, waited, report)
            else:
                stage = _FolderStage(path, claim)
                self._remove_dead_work(key, claim)
            work.mkdir(parents=True, exist_ok=True)
            stage.fetch(work)  # a claim taken over resumes from its last published epoch
            (work / "identity.json").write_text(json.dumps(identity, indent=2, sort_keys=True))
            resume = (work / "last.pt").is_file()
            log.info("stage %s: training into %s%s", cfg.stage, f"{self.uri}/stages/{key}",
                     " (resuming)" if resume else "")

            def publish_then_report(record: dict[str, Any], checkpoint: Path) -> None:
                claim.check()
                stage.publish_epoch(work, int(record["epoch"]))
                if report is not None:
                    report(record, (path if self.remote is None else work) / checkpoint.name)

            lost = threading.Event()  # set by the claim's heartbeat; read by the trainer every step
            claim.on_lost = lost.set
            try:
                result: TrainResult = train(cfg, work, resume=resume, progress=progress, keep_last=False,
                                            report=_logging_epochs(work, publish_then_report), selector=selector,
                                            should_stop=lost.is_set)
            except TrainingStopped as exc:
                raise ClaimLost(f"stage {cfg.stage} {key}: another node took over this stage's claim: "
                                f"training stopped ({exc})") from exc
            claim.check()
            _write_done(work, result, cfg)
            stage.finish(work)
            if self.remote is not None:  # this node's mirror gets the entry it has just committed
                path.mkdir(parents=True, exist_ok=True)
                for name in _entry_files(work, final=True) + ["DONE"]:
                    os.replace(work / name, path / name)
            finished = True
            return StageEntry(key, path, path / "best.pt", True, waited, result.history)
        finally:
            claim.release(keep_state=not finished)  # unfinished: the next taker resumes from the claim
            shutil.rmtree(work, ignore_errors=True)

    def _remove_dead_work(self, key: str, claim: FileClaim) -> None:
        """Delete the work folders that holders which died left behind (a live one, even
        paused, keeps its own: it deletes it when it finds out that it lost the claim)."""
        for d in (self.root / "stages" / f"{key}.work").glob("*"):
            if d.name != claim.token and not claim.is_alive(d.name):
                shutil.rmtree(d, ignore_errors=True)

    def trained_epochs(self, key: str) -> list[dict[str, Any]]:
        """Who trained which epoch of a stage (``trained_epochs.jsonl``: epoch, pid, host,
        time); for a stage still training, as of its last published epoch."""
        if self.remote is not None:
            got = self.remote.get_bytes(f"stages/{key}/trained_epochs.jsonl")
            if got is None:
                cur = LeaseClaim(self.remote, f"stages/{key}.claim").holder() or {}
                obj = ((cur.get("state") or {}).get("files") or {}).get("trained_epochs.jsonl")
                got = self.remote.get_bytes(obj) if obj else None
            text = got[0].decode() if got else ""
        else:
            f = self.entry_dir(key) / "trained_epochs.jsonl"
            text = f.read_text() if f.is_file() else ""
        return [json.loads(ln) for ln in text.splitlines() if ln.strip()]

    def predictions_path(self, key: str) -> Path:
        return self.root / "predictions" / f"{key}.npz"
