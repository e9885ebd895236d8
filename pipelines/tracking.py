"""MLflow tracking, from the driver only: one parent run per sweep, one child run per trial.

Runs are created and ended by the driver (never inside trial processes), so a trial that
crashes or is stopped early by ASHA still has its run ended (``FAILED`` or ``FINISHED``),
and trial processes never pay MLflow's import time. Tags that tools rely on:

- parent: ``u2rle.role = sweep``, ``u2rle.sweep = <name>``;
- child: ``u2rle.role = trial``, ``u2rle.trial_id``, ``mlflow.parentRunId = <parent id>``;
- ablation runs: ``u2rle.role = ablation`` (parent) with ``trial`` children tagged
  ``u2rle.variant`` and ``u2rle.seed``.

Re-attaching after a driver restart finds the parent by its sweep name and each child
by its trial id, so resuming a sweep never duplicates runs.

Outages longer than MLflow's own retries (``MLFLOW_HTTP_REQUEST_MAX_RETRIES`` /
``..._BACKOFF_FACTOR`` / ``..._TIMEOUT``): a :class:`Tracker` given a ``queue_dir``
journals every call it could not make (metrics with their original timestamps, params,
tags, artifact paths, run starts and ends) in ``queue_dir/ops.jsonl`` (fsync'ed) and,
while anything is queued, queues later calls behind it, so order is kept. Once the
server's ``/health`` answers again the journal is replayed in order (before any new call,
also by a later process: ``--resume`` replays first). A run started during an outage gets
a placeholder id (``pending-...``) that the replay maps to the real run. After
``deadline_s`` seconds of outage (``U2RLE_TRACKING_DEADLINE_S``, default 900)
``on_deadline`` is called once (the sweep stops cleanly) and :meth:`Tracker.drain` raises
:class:`TrackingOutage`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import urllib.request
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["Tracker", "TrackingOutage", "OutageQueue", "default_tracking_uri", "flatten_params", "is_remote_uri",
           "prepare_sqlite_store"]

log = logging.getLogger(__name__)

# Metric prefixes u2rle emits; everything else in a Ray result (time_this_iter_s,
# training_iteration, pid, node_ip, ...) is Tune's bookkeeping and is not logged.
METRIC_PREFIXES = ("objective", "val/", "val_initial/", "val_refine/", "initial/", "refine/", "merge/", "test/",
                   "test_initial/", "test_refine/", "cache/", "time/")
MAX_PARAM_LEN = 6000


def default_tracking_uri(root: str | Path = ".") -> str:
    """A local sqlite store: ``sqlite:///<root>/mlflow.db``."""
    return f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def _schema_cache_dir() -> Path:
    base = os.environ.get("U2RLE_CACHE_DIR") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "u2rle" / "mlflow-schema"


def _link_new(src: Path, dst: Path) -> bool:
    """Copy ``src`` to ``dst`` only if ``dst`` does not exist (atomic: never clobbers a store
    another process created meanwhile); True when this call created it."""
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex}.tmp")
    try:
        shutil.copyfile(src, tmp)
        os.link(tmp, dst)
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)


STORE_LOCK_TIMEOUT_S = 300.0  # creating or upgrading a store takes seconds; a held lock this long is a hung process


def sqlite_path(tracking_uri: str) -> Path | None:
    """The database file of a ``sqlite:///PATH`` URI, else None."""
    return Path(tracking_uri[len("sqlite:///"):]) if tracking_uri.startswith("sqlite:///") else None


def _store_lock(path: Path):
    """An exclusive lock beside ``path`` (``<name>.lock``, ``flock``), shared by every process on the host."""
    from filelock import FileLock

    return FileLock(str(path.with_name(path.name + ".lock")), timeout=STORE_LOCK_TIMEOUT_S)


def _revision(db: Path) -> str | None:
    """The schema revision a sqlite store records (``alembic_version``), None if it has none (yet)."""
    import sqlite3

    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
        try:
            row = con.execute("SELECT version_num FROM alembic_version").fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    return row[0] if row else None


def _template_path() -> Path:
    import mlflow

    return _schema_cache_dir() / f"{mlflow.__version__}.db"


def _template() -> Path:
    """An empty store at this MLflow's schema head, built once a machine (under its own lock)."""
    template = _template_path()
    if template.is_file():
        return template
    template.parent.mkdir(parents=True, exist_ok=True)
    with _store_lock(template):
        if not template.is_file():
            from mlflow.tracking import MlflowClient

            build = template.with_name(f".build-{uuid.uuid4().hex}.db")
            try:
                MlflowClient(tracking_uri=f"sqlite:///{build}").get_experiment("0")  # runs the migrations
                _link_new(build, template)
            finally:
                build.unlink(missing_ok=True)
    return template


def _create_from_template(db: Path) -> bool:
    """Copy the template to a missing ``db`` with the ``Default`` experiment's artifact location and
    times set as MLflow would have set them for this process (``<cwd>/mlruns/0``, now)."""
    import sqlite3

    try:
        template = _template()
        tmp = db.with_name(f".{db.name}.{uuid.uuid4().hex}.tmp")
        try:
            shutil.copyfile(template, tmp)
            now = int(time.time() * 1000)
            con = sqlite3.connect(tmp)
            try:
                with con:
                    con.execute("UPDATE experiments SET artifact_location = ?, creation_time = ?, "
                                "last_update_time = ? WHERE experiment_id = 0",
                                (str(Path.cwd().resolve() / "mlruns" / "0"), now, now))
            finally:
                con.close()
            os.link(tmp, db)  # the store appears complete or not at all
        finally:
            tmp.unlink(missing_ok=True)
        return True
    except FileExistsError:
        return True
    except (OSError, sqlite3.Error) as exc:  # the template is an optimisation: MLflow creates the store itself
        log.debug("tracking: no schema template (%s); MLflow creates %s", exc, db)
        return False


def prepare_sqlite_store(tracking_uri: str) -> None:
    """Make a local sqlite store ready before any MLflow client of this process opens it.

    MLflow creates a missing store's tables and runs its schema migrations in whichever
    client opens it first, with no lock: two processes opening one new store at once fail
    (``table _alembic_tmp_... already exists``, ``duplicate column name``). Every u2rle
    command that can touch a store (sweep, trial, ablate, report, predict and resolve with
    ``models:/``, ``mlflow-server``, ``serve``) calls this first. The store is created, a
    store without tables initialised, or an older schema upgraded (after a copy to
    ``<name>.bak-<revision>``), once, under an exclusive lock on ``<name>.lock`` beside it;
    a store already at the schema head costs one read and no lock.

    A new store is a copy of an empty one kept in
    ``~/.cache/u2rle/mlflow-schema/<mlflow version>.db`` (``U2RLE_CACHE_DIR``), built once a
    machine with MLflow's own migrations (3-8 s that every new store would otherwise pay),
    linked into place so that it appears complete or not at all. Other URIs: nothing is done.
    """
    db = sqlite_path(tracking_uri)
    if db is None:
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    if db.is_file():
        template = _template_path()
        if template.is_file() and _revision(db) is not None and _revision(db) == _revision(template):
            return  # at this MLflow's schema head: nothing to create, nothing to upgrade
    with _store_lock(db):
        if not db.exists() and _create_from_template(db):
            return
        _open_or_upgrade(tracking_uri, db)


def _open_or_upgrade(tracking_uri: str, db: Path) -> None:
    """Under the store's lock: let MLflow create missing tables, or upgrade an older schema."""
    from mlflow.exceptions import MlflowException
    from mlflow.store.db import utils as db_utils

    engine = db_utils.create_sqlalchemy_engine_with_retry(tracking_uri)
    try:
        if not db_utils._all_tables_exist(engine):
            db_utils._initialize_tables(engine)
            return
        found, head = db_utils._get_schema_version(engine), db_utils._get_latest_schema_revision()
        if found != head:
            backup = db.with_name(f"{db.name}.bak-{found}")
            log.warning("tracking: upgrading %s from schema %s to %s (a copy is kept at %s)", db, found, head, backup)
            shutil.copyfile(db, backup)
            try:
                db_utils._upgrade_db(engine)
            except Exception as exc:  # noqa: BLE001 - MLflow's migrations raise several kinds
                raise MlflowException(f"{db}: upgrading the MLflow schema from {found} to {head} failed ({exc}); "
                                      f"the store before the upgrade is at {backup}") from exc
    finally:
        engine.dispose()


def is_remote_uri(uri: str) -> bool:
    return uri.startswith(("http://", "https://", "databricks"))


def flatten_params(d: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config -> ``{"a.b.c": "value"}`` strings for MLflow params."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten_params(v, key + "."))
        else:
            s = str(v)
            out[key] = s if len(s) <= MAX_PARAM_LEN else s[: MAX_PARAM_LEN - 3] + "..."
    return out


def _metric_items(metrics: Mapping[str, Any]) -> Iterable[tuple[str, float]]:
    for k, v in metrics.items():
        if not k.startswith(METRIC_PREFIXES) or isinstance(v, bool):
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            yield k, f


DEFAULT_DEADLINE_S = 900.0


class TrackingOutage(RuntimeError):
    """The tracking server stayed unreachable past the deadline (what was not sent is queued)."""


class OutageQueue:
    """The on-disk journal of a :class:`Tracker` (``ops.jsonl``, ``done``, ``aliases.json``)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.ops_path = self.folder / "ops.jsonl"
        self.done_path = self.folder / "done"
        self.aliases_path = self.folder / "aliases.json"
        self.aliases: dict[str, str] = (json.loads(self.aliases_path.read_text())
                                        if self.aliases_path.is_file() else {})
        self._entries = self._read()

    def _read(self) -> list[tuple[int, str, list[Any]]]:
        done = int(self.done_path.read_text() or -1) if self.done_path.is_file() else -1
        out = []
        if self.ops_path.is_file():
            for line in self.ops_path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a crash mid-write: it was never acknowledged
                if rec["seq"] > done:
                    out.append((rec["seq"], rec["op"], rec["args"]))
        return out

    def __len__(self) -> int:
        return len(self._entries)

    def entries(self) -> list[tuple[int, str, list[Any]]]:
        return list(self._entries)

    def append(self, op: str, args: list[Any]) -> None:
        seq = (self._entries[-1][0] + 1) if self._entries else self._next_seq()
        with open(self.ops_path, "a") as fh:
            fh.write(json.dumps({"seq": seq, "op": op, "args": args, "time": time.time()}) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self._entries.append((seq, op, args))

    def _next_seq(self) -> int:
        return int(self.done_path.read_text() or -1) + 1 if self.done_path.is_file() else 0

    def _atomic(self, path: Path, text: str) -> None:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)

    def mark_done(self, seq: int) -> None:
        self._atomic(self.done_path, str(seq))
        self._entries = [e for e in self._entries if e[0] > seq]
        if not self._entries:  # drained: start a fresh journal (seq numbers keep growing)
            self._atomic(self.ops_path, "")

    def alias(self, placeholder: str, run_id: str) -> None:
        self.aliases[placeholder] = run_id
        self._atomic(self.aliases_path, json.dumps(self.aliases, indent=1))

    def resolve(self, run_id: str | None) -> str | None:
        return self.aliases.get(run_id, run_id) if run_id else run_id


class Tracker:
    """A thin MLflow client for u2rle's run layout (see the module docstring).

    The sqlite database and the experiment are created here, in the driver, before any
    trial starts (creating them concurrently races on the schema). With ``queue_dir``,
    calls that fail while the server is down are journaled and replayed (module doc).
    """

    _shared: dict[tuple[str, str, str], Tracker] = {}

    @classmethod
    def for_sweep(cls, tracking_uri: str, experiment: str, queue_dir: str | Path) -> Tracker:
        """One tracker (one journal) per sweep and process, shared by the driver and its callback."""
        key = (tracking_uri, experiment, str(Path(queue_dir).resolve()))
        if key not in cls._shared:
            cls._shared[key] = cls(tracking_uri, experiment, queue_dir=queue_dir)
        return cls._shared[key]

    def __init__(self, tracking_uri: str, experiment: str, queue_dir: str | Path | None = None,
                 deadline_s: float | None = None, retry_every_s: float = 2.0) -> None:
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        from mlflow.tracking import MlflowClient

        prepare_sqlite_store(tracking_uri)
        self.uri = tracking_uri
        self.client = MlflowClient(tracking_uri=tracking_uri)
        exp = self.client.get_experiment_by_name(experiment)
        if exp is None:
            artifact_location = None
            if tracking_uri.startswith("sqlite:///"):
                # keep artifacts next to the database, not in the current directory
                artifact_location = (Path(tracking_uri[len("sqlite:///"):]).parent / "mlartifacts" /
                                     experiment).resolve().as_uri()
            self.experiment_id = self.client.create_experiment(experiment, artifact_location=artifact_location)
        else:
            self.experiment_id = exp.experiment_id
        self.experiment = experiment
        self.queue = OutageQueue(queue_dir) if queue_dir is not None else None
        env_deadline = os.environ.get("U2RLE_TRACKING_DEADLINE_S")
        self.deadline_s = float(deadline_s if deadline_s is not None else env_deadline or DEFAULT_DEADLINE_S)
        self.retry_every_s = retry_every_s
        self.outage_since: float | None = None
        self.deadline_passed = False
        self.on_deadline: Callable[[], None] | None = None
        self._last_try = 0.0
        if self.queue is not None and len(self.queue):
            log.warning("tracking: replaying %d calls queued during an earlier outage (%s)", len(self.queue),
                        self.queue.ops_path)
            if not self.flush(force=True):
                self._enter_outage("the server is still not answering")

    # ---- the outage queue -----------------------------------------------------------
    def _healthy(self) -> bool:
        if not is_remote_uri(self.uri):
            return True
        try:
            with urllib.request.urlopen(self.uri.rstrip("/") + "/health", timeout=3) as r:
                return r.status == 200
        except OSError:
            return False

    def _enter_outage(self, why: Any) -> None:
        if self.outage_since is None:
            self.outage_since = time.monotonic()
            log.warning("tracking server %s unreachable (%s): queueing in %s until it answers (deadline %.0f s)",
                        self.uri, str(why)[:300], self.queue.ops_path if self.queue is not None else "-",
                        self.deadline_s)

    def _check_deadline(self) -> None:
        if self.outage_since is None or self.deadline_passed:
            return
        if time.monotonic() - self.outage_since > self.deadline_s:
            self.deadline_passed = True
            log.error("tracking server %s unreachable for more than %.0f s: stopping", self.uri, self.deadline_s)
            if self.on_deadline is not None:
                self.on_deadline()

    def outage_message(self) -> str:
        return (f"the MLflow tracking server {self.uri} did not answer for more than {self.deadline_s:.0f} s "
                f"(U2RLE_TRACKING_DEADLINE_S); {len(self.queue) if self.queue is not None else 0} calls are queued in "
                f"{self.queue.ops_path if self.queue is not None else '-'} and are sent when it answers again")

    def _submit(self, op: str, args: list[Any]) -> Any:
        if self.queue is None:
            return self._apply(op, args)
        if len(self.queue):
            self.flush()
        if not len(self.queue):
            try:
                return self._apply(op, args)
            except Exception as exc:
                if self._healthy():
                    raise  # a real error, not an outage
                self._enter_outage(exc)
        self.queue.append(op, args)
        self._check_deadline()
        return None

    def flush(self, force: bool = False) -> bool:
        """Replay the journal in order if the server answers; True when nothing is left queued."""
        if self.queue is None or not len(self.queue):
            return True
        if not force and time.monotonic() - self._last_try < self.retry_every_s:
            self._check_deadline()
            return False
        self._last_try = time.monotonic()
        if not self._healthy():
            self._enter_outage("no answer on /health")
            self._check_deadline()
            return False
        n = len(self.queue)
        for seq, op, args in self.queue.entries():
            try:
                self._apply(op, args)
            except Exception as exc:
                if not self._healthy():
                    self._enter_outage(exc)
                    return False
                log.error("tracking: dropping queued %s that the server refuses: %s", op, exc)
            self.queue.mark_done(seq)
        log.warning("tracking server %s answers again: replayed %d queued calls", self.uri, n)
        self.outage_since = None
        return True

    def drain(self, poll_s: float = 1.0) -> None:
        """Wait until the journal is sent; raises :class:`TrackingOutage` past the deadline."""
        while not self.flush(force=True):
            if self.deadline_passed:
                raise TrackingOutage(self.outage_message())
            time.sleep(poll_s)
            self._check_deadline()

    def _apply(self, op: str, args: list[Any]) -> Any:
        q = self.queue
        r = q.resolve if q is not None else (lambda x: x)
        if op == "start_run":
            name, tags, parent_id, reuse_tags, placeholder = args
            reuse = {k: r(v) for k, v in (reuse_tags or {}).items()}
            run_id = self._start_run_now(name, tags, r(parent_id), reuse or None)
            if placeholder and q is not None:
                q.alias(placeholder, run_id)
            return run_id
        if op == "end_run":
            run_id, status, end_ms = args
            return self.client.set_terminated(r(run_id), status=status, end_time=end_ms)
        if op == "reopen":
            return self.client.update_run(r(args[0]), status="RUNNING")
        if op == "log_params":
            return self._log_params_now(r(args[0]), args[1])
        if op == "log_metrics":
            return self._log_metrics_now(r(args[0]), args[1])
        if op == "set_tags":
            from mlflow.entities import RunTag

            return self.client.log_batch(r(args[0]), tags=[RunTag(k, v) for k, v in args[1].items()])
        if op == "log_artifacts":
            run_id, paths, artifact_path = args
            n = 0
            for p in paths:
                if Path(p).is_file():
                    self.client.log_artifact(r(run_id), p, artifact_path)
                    n += 1
            return n
        raise ValueError(f"unknown tracking operation {op!r}")

    # ---- runs -----------------------------------------------------------------------
    def resolve(self, run_id: str) -> str:
        """The real id of a run (placeholder ids of runs started during an outage map to it)."""
        return self.queue.resolve(run_id) if self.queue is not None else run_id

    def find_run(self, **tags: str) -> str | None:
        """The newest run of this experiment with all the given tag values, if any."""
        flt = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
        runs = self.client.search_runs([self.experiment_id], filter_string=flt, max_results=1,
                                       order_by=["attributes.start_time DESC"])
        return runs[0].info.run_id if runs else None

    def start_run(self, name: str, tags: Mapping[str, str], parent_id: str | None = None,
                  reuse_tags: Mapping[str, str] | None = None) -> str:
        """Create a run (or re-open the one matching ``reuse_tags``); returns its id
        (a ``pending-...`` placeholder when it had to be queued)."""
        placeholder = f"pending-{uuid.uuid4().hex}" if self.queue is not None else None
        got = self._submit("start_run", [name, dict(tags), parent_id, dict(reuse_tags or {}), placeholder])
        return got if got is not None else placeholder

    def reopen(self, run_id: str) -> None:
        """Mark a run RUNNING again (a resumed sweep's runs, ended KILLED when it stopped)."""
        self._submit("reopen", [run_id])

    def _start_run_now(self, name: str, tags: Mapping[str, str], parent_id: str | None,
                       reuse_tags: Mapping[str, str] | None) -> str:
        if reuse_tags:
            found = self.find_run(**reuse_tags)
            if found is not None:
                self.client.update_run(found, status="RUNNING")
                return found
        all_tags = dict(tags)
        if parent_id:
            all_tags["mlflow.parentRunId"] = parent_id
        run = self.client.create_run(self.experiment_id, tags=all_tags, run_name=name)
        return run.info.run_id

    def end_run(self, run_id: str, status: str = "FINISHED") -> None:
        self._submit("end_run", [run_id, status, int(time.time() * 1000)])

    # ---- logging --------------------------------------------------------------------
    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None:
        self._submit("log_params", [run_id, {k: str(v)[:MAX_PARAM_LEN] for k, v in params.items()}])

    def _log_params_now(self, run_id: str, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        existing = self.client.get_run(run_id).data.params
        items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in params.items() if k not in existing]
        for i in range(0, len(items), 100):
            self.client.log_batch(run_id, params=items[i : i + 100])

    def log_metrics(self, run_id: str, metrics: Mapping[str, Any], step: int | None = None) -> None:
        now = int(time.time() * 1000)
        items = [[k, v, now, int(step or 0)] for k, v in _metric_items(metrics)]
        if items:
            self._submit("log_metrics", [run_id, items])

    def _log_metrics_now(self, run_id: str, items: list[list[Any]]) -> None:
        from mlflow.entities import Metric

        metrics = [Metric(k, v, ts, step) for k, v, ts, step in items]
        for i in range(0, len(metrics), 500):
            self.client.log_batch(run_id, metrics=metrics[i : i + 500])

    def set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None:
        self._submit("set_tags", [run_id, {k: str(v)[:5000] for k, v in tags.items()}])

    def log_artifacts(self, run_id: str, paths: Iterable[str | Path], artifact_path: str | None = None) -> int:
        """Upload the files that exist among ``paths``; returns how many (0 when queued)."""
        files = [str(Path(p).resolve()) for p in paths if Path(p).is_file()]
        if not files:
            return 0
        return self._submit("log_artifacts", [run_id, files, artifact_path]) or 0

    def children(self, parent_id: str) -> list[Any]:
        parent_id = self.resolve(parent_id)
        return list(self.client.search_runs([self.experiment_id],
                                            filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'",
                                            max_results=5000))
