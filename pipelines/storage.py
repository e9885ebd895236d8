"""Where a sweep keeps its state: a local / shared POSIX folder or an S3-compatible bucket.

    u2rle sweep --space S.yaml --storage runs/sweeps            # a folder (NFS on a cluster)
    u2rle sweep --space S.yaml --storage s3://bucket/sweeps     # any S3-compatible store

Credentials and endpoint come the standard way: ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION`` and, for stores
other than AWS (MinIO, Ceph, moto...), ``AWS_ENDPOINT_URL``. Every node of a cluster needs
them in its environment.

On a bucket, Ray Tune writes its experiment state and trial checkpoints straight to
``s3://BUCKET/PREFIX/<sweep>`` (through pyarrow's S3 file system); each node works in a
local mirror folder (:func:`local_mirror`, ``$U2RLE_LOCAL_CACHE`` or the temp folder) and
the stage cache, the prediction caches and the trial folders are uploaded to / downloaded
from the bucket (:class:`ObjectStore`). File locks do not exist on an object store:
:class:`LeaseClaim` is a claim object created with an atomic create-if-absent (``PUT`` with
``If-None-Match: *``) and kept alive by heartbeats (``PUT`` with ``If-Match`` on its own
ETag); a claim whose holder stopped heart-beating for ``lease_s`` seconds is taken over
(again with ``If-Match``, so two nodes cannot both take it). Expiry compares the holder's
``expires_at`` with the reader's clock: nodes need clocks synchronised to well under
``lease_s`` (NTP). On a folder, :class:`FileClaim` is the same claim kept in a file that
only changes under an ``flock``. Both carry a fencing token and the holder's published
state: a write that must not outlive the claim (a stage's checkpoints, its done marker) is
published through the claim (:meth:`LeaseClaim.publish`, :meth:`FileClaim.fenced`), so it
fails with :class:`ClaimLost` once another node holds the claim (see
:mod:`pipelines.stage_cache` for how a stage uses them).

:func:`check_storage` refuses storage that cannot work (unwritable, nearly full, missing
bucket, rejected credentials, unreachable endpoint) before anything starts.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["StorageLocation", "StorageUnusable", "ObjectStore", "LeaseClaim", "FileClaim", "ClaimLost",
           "PreconditionFailed", "parse_storage", "local_mirror", "check_storage", "DEFAULT_LEASE_S", "lease_seconds",
           "MIN_FREE_BYTES"]

log = logging.getLogger(__name__)

DEFAULT_LEASE_S = 60.0
#: storage with less free space than this is refused (``U2RLE_MIN_FREE_MB`` overrides it)
MIN_FREE_BYTES = 256 * 2**20


_SCHEME_PARTS = {"s3:", "s3a:", "gs:", "gcs:", "az:", "abfs:", "hdfs:", "http:", "https:", "file:"}


def lease_seconds() -> float:
    """The stage-claim lease: ``U2RLE_LEASE_S`` seconds (default 60)."""
    return float(os.environ.get("U2RLE_LEASE_S", DEFAULT_LEASE_S))


class StorageUnusable(ValueError):
    """The storage cannot hold a sweep (the message says why and where)."""


@dataclass(frozen=True)
class StorageLocation:
    """A parsed ``--storage``: ``local`` for a folder, ``bucket``/``prefix`` for ``s3://``."""

    uri: str
    local: Path | None = None
    bucket: str | None = None
    prefix: str = ""

    @property
    def is_remote(self) -> bool:
        return self.bucket is not None

    def child(self, name: str) -> StorageLocation:
        if self.local is not None:
            return StorageLocation(str(self.local / name), local=self.local / name)
        prefix = f"{self.prefix}/{name}" if self.prefix else name
        return StorageLocation(f"s3://{self.bucket}/{prefix}", bucket=self.bucket, prefix=prefix)

    def tune_path(self) -> str:
        """What Ray Tune's ``storage_path`` gets: the folder, or the ``s3://`` URI."""
        return str(self.local) if self.local is not None else self.uri

    def store(self) -> ObjectStore:
        if self.bucket is None:
            raise ValueError(f"{self.uri} is a folder, not an object store")
        return ObjectStore(self.bucket, self.prefix)

    def __str__(self) -> str:
        return self.uri


def parse_storage(value: str | Path | StorageLocation) -> StorageLocation:
    """``s3://bucket/prefix`` -> a bucket location; anything else -> a resolved local folder.

    Only ``s3://`` URIs are object storage; other ``scheme://`` values are refused rather
    than turned into a local folder named after the scheme.
    """
    if isinstance(value, StorageLocation):
        return value
    text = str(value)
    if text.startswith("s3://"):
        rest = text[len("s3://"):].strip("/")
        bucket, _, prefix = rest.partition("/")
        if len(bucket) < 3:
            raise StorageUnusable(f"{text}: an S3 URI needs a bucket name of 3+ characters (s3://BUCKET/PREFIX)")
        prefix = prefix.strip("/")
        return StorageLocation(f"s3://{bucket}/{prefix}" if prefix else f"s3://{bucket}", bucket=bucket,
                               prefix=prefix)
    if "://" in text:
        raise StorageUnusable(f"{text}: unsupported storage scheme (use a folder or s3://BUCKET/PREFIX)")
    path = Path(text).expanduser().resolve()
    mangled = [part for part in path.parts if part.lower() in _SCHEME_PARTS]
    if mangled:  # Path("s3://b/x") is "s3:/b/x": a URI that lost a slash, never a folder to create
        raise StorageUnusable(f"{text}: looks like a URI turned into a path ({mangled[0]!r} folder); pass it "
                              "as s3://BUCKET/PREFIX to a command that accepts object storage")
    return StorageLocation(str(path), local=path)


def local_mirror(loc: StorageLocation) -> Path:
    """The local working folder of a location: the folder itself, or for a bucket
    ``$U2RLE_LOCAL_CACHE/s3/<bucket>/<prefix>`` (default under the temp folder)."""
    if loc.local is not None:
        return loc.local
    base = Path(os.environ.get("U2RLE_LOCAL_CACHE") or Path(tempfile.gettempdir()) / "u2rle-cache")
    return base.expanduser().resolve() / "s3" / loc.bucket / loc.prefix


# --------------------------------------------------------------------------------------
# S3
# --------------------------------------------------------------------------------------
def s3_client():
    """A boto3 S3 client configured from the standard ``AWS_*`` variables (and
    ``AWS_ENDPOINT_URL``); short retries, so a dead endpoint is reported quickly."""
    import boto3
    from botocore.config import Config

    cfg = Config(retries={"max_attempts": 3, "mode": "standard"}, connect_timeout=5, read_timeout=60,
                 s3={"addressing_style": "path"})
    return boto3.client("s3", endpoint_url=os.environ.get("AWS_ENDPOINT_URL") or None,
                        region_name=os.environ.get("AWS_DEFAULT_REGION") or os.environ.get("AWS_REGION")
                        or "us-east-1", config=cfg)


def _code(exc: Exception) -> str:
    return str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))


class PreconditionFailed(RuntimeError):
    """A conditional write lost: the object exists (or changed) already."""


class ObjectStore:
    """Objects under ``s3://bucket/prefix``; ``rel`` paths use ``/``."""

    def __init__(self, bucket: str, prefix: str = "", client: Any = None) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self._client = client

    @property
    def client(self):
        if self._client is None:
            self._client = s3_client()
        return self._client

    def __getstate__(self) -> dict:
        return {"bucket": self.bucket, "prefix": self.prefix, "_client": None}

    def key(self, rel: str) -> str:
        rel = rel.strip("/")
        return f"{self.prefix}/{rel}" if self.prefix else rel

    def sub(self, rel: str) -> ObjectStore:
        return ObjectStore(self.bucket, self.key(rel), self._client)

    def uri(self, rel: str = "") -> str:
        return f"s3://{self.bucket}/{self.key(rel)}" if rel or self.prefix else f"s3://{self.bucket}"

    # ---- objects --------------------------------------------------------------------
    def head(self, rel: str) -> dict[str, Any] | None:
        from botocore.exceptions import ClientError

        try:
            return self.client.head_object(Bucket=self.bucket, Key=self.key(rel))
        except ClientError as exc:
            if _code(exc) in ("404", "NoSuchKey", "NotFound"):
                return None
            raise

    def exists(self, rel: str) -> bool:
        return self.head(rel) is not None

    def get_bytes(self, rel: str) -> tuple[bytes, str] | None:
        """The object's bytes and ETag, or None when it does not exist."""
        from botocore.exceptions import ClientError

        try:
            r = self.client.get_object(Bucket=self.bucket, Key=self.key(rel))
        except ClientError as exc:
            if _code(exc) in ("404", "NoSuchKey", "NotFound"):
                return None
            raise
        return r["Body"].read(), r["ETag"]

    def put_bytes(self, rel: str, data: bytes, if_none_match: bool = False, if_match: str | None = None) -> str:
        """Write an object; returns its ETag. Conditional writes raise :class:`PreconditionFailed`."""
        from botocore.exceptions import ClientError

        kw: dict[str, Any] = {}
        if if_none_match:
            kw["IfNoneMatch"] = "*"
        if if_match is not None:
            kw["IfMatch"] = if_match
        try:
            r = self.client.put_object(Bucket=self.bucket, Key=self.key(rel), Body=data, **kw)
        except ClientError as exc:
            if _code(exc) in ("PreconditionFailed", "412", "ConditionalRequestConflict", "NoSuchKey", "404"):
                raise PreconditionFailed(f"{self.uri(rel)}: {_code(exc)}") from exc
            raise
        return r["ETag"]

    def delete(self, rel: str, if_match: str | None = None) -> None:
        kw = {"IfMatch": if_match} if if_match else {}
        self.client.delete_object(Bucket=self.bucket, Key=self.key(rel), **kw)

    def put_file(self, rel: str, path: str | Path, if_none_match: bool = False) -> None:
        """Upload a file; ``if_none_match``: only if no object ``rel`` exists yet (one ``PUT``,
        :class:`PreconditionFailed` otherwise)."""
        if not if_none_match:
            self.client.upload_file(str(path), self.bucket, self.key(rel))
            return
        from botocore.exceptions import ClientError

        with open(path, "rb") as fh:
            try:
                self.client.put_object(Bucket=self.bucket, Key=self.key(rel), Body=fh, IfNoneMatch="*")
            except ClientError as exc:
                if _code(exc) in ("PreconditionFailed", "412", "ConditionalRequestConflict"):
                    raise PreconditionFailed(f"{self.uri(rel)}: {_code(exc)}") from exc
                raise

    def copy(self, src: str, dst: str) -> None:
        """Copy the object ``src`` to ``dst`` inside the bucket (server side)."""
        self.client.copy({"Bucket": self.bucket, "Key": self.key(src)}, self.bucket, self.key(dst))

    def get_file(self, rel: str, path: str | Path) -> bool:
        """Download to ``path`` atomically (a temp file then a rename); False when missing."""
        from botocore.exceptions import ClientError

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.part")
        try:
            self.client.download_file(self.bucket, self.key(rel), str(tmp))
        except ClientError as exc:
            tmp.unlink(missing_ok=True)
            if _code(exc) in ("404", "NoSuchKey", "NotFound"):
                return False
            raise
        tmp.replace(path)
        return True

    def list(self, rel: str = "") -> list[str]:
        """Relative names of every object under ``rel`` (recursively)."""
        base = self.key(rel).rstrip("/")
        base = base + "/" if base else ""
        out = []
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=base):
            for obj in page.get("Contents", []):
                out.append(obj["Key"][len(base):])
        return out

    def upload_dir(self, local: str | Path, rel: str, names: Iterable[str] | None = None,
                   skip: Iterable[str] = ()) -> int:
        """Upload the files of ``local`` (recursively, or only ``names``) under ``rel``."""
        local = Path(local)
        skip = set(skip)
        files = [local / n for n in names] if names is not None else sorted(p for p in local.rglob("*") if p.is_file())
        n = 0
        for f in files:
            r = f.relative_to(local).as_posix()
            if f.is_file() and r not in skip and not f.name.startswith("."):
                self.put_file(f"{rel}/{r}", f)
                n += 1
        return n

    def download_dir(self, rel: str, local: str | Path, skip: Iterable[str] = (), last: str | None = None) -> int:
        """Download everything under ``rel`` into ``local``; ``last`` (e.g. a DONE marker) is fetched last."""
        skip = set(skip)
        names = [n for n in self.list(rel) if n not in skip]
        names.sort(key=lambda n: n == last)
        for n in names:
            self.get_file(f"{rel}/{n}", Path(local) / n)
        return len(names)


# --------------------------------------------------------------------------------------
# Claims with leases: who may write a stage (on a bucket and on a shared folder)
# --------------------------------------------------------------------------------------
class ClaimLost(RuntimeError):
    """This holder no longer owns its claim (another node took it over): it must write nothing more."""


class _Claim:
    """What both kinds of claim share (see :class:`LeaseClaim` and :class:`FileClaim`).

    Every acquisition gets a fresh ``token`` (the fencing token) written into the claim;
    the holder's ``state`` (a small JSON dict: what it has published so far) lives in the
    claim too, so whoever takes an expired claim over inherits it (``previous`` is the
    claim it replaced). A daemon thread renews the lease every third of ``lease_s``;
    :meth:`publish` renews it and replaces ``state`` in one conditional write, so a
    publication succeeds only while this holder owns the claim. :meth:`check` (cheap
    unless the lease needs renewing) raises :class:`ClaimLost` once the claim is known
    lost, and renews synchronously when the last renewal is older than two thirds of the
    lease (a process that was paused and just woke finds out at once, without waiting
    for its heartbeat thread). ``on_lost`` is called by the heartbeat that finds the
    claim gone (the stage cache stops its training there).
    """

    def __init__(self, where: str, lease_s: float | None, owner: str | None) -> None:
        self.where = where
        self.lease_s = float(lease_s if lease_s is not None else lease_seconds())
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.token: str | None = None
        self.state: dict[str, Any] = {}
        self.previous: dict[str, Any] | None = None
        self.took_over = False
        self.lost = False
        self.expires_at = 0.0
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: called (from the heartbeat thread) when a heartbeat finds the claim lost
        self.on_lost: Callable[[], None] | None = None

    def _body(self, token: str, state: dict[str, Any], expires_at: float) -> bytes:
        return json.dumps({"owner": self.owner, "token": token, "host": socket.gethostname(), "pid": os.getpid(),
                           "lease_s": self.lease_s, "expires_at": expires_at, "state": state}).encode()

    # ---- what each kind implements -------------------------------------------------------
    def _take(self, token: str) -> bool:  # create the claim, or take an expired one over
        raise NotImplementedError

    def _rewrite(self, state: dict[str, Any], expires_at: float) -> None:  # only if still ours, else ClaimLost
        raise NotImplementedError

    def _drop(self) -> None:  # delete the claim, only if still ours
        raise NotImplementedError

    def _released(self) -> None:
        pass

    # ---- the protocol ----------------------------------------------------------------------
    def try_acquire(self) -> bool:
        """True when this process now holds the claim (``took_over``: it had expired)."""
        with self._mutex:
            if self.token is not None:
                raise RuntimeError(f"{self.where}: already held by this claim object")
            self.lost, self.took_over, self.previous, self.state = False, False, None, {}
            token = uuid.uuid4().hex
            if not self._take(token):
                return False
            self.token = token
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._beat, name=f"lease-{self.where}", daemon=True)
            self._thread.start()
        return True

    def acquire(self, poll_s: float = 1.0) -> float:
        """Wait for the claim; returns the seconds waited."""
        t0 = time.monotonic()
        while not self.try_acquire():
            time.sleep(poll_s)
        return time.monotonic() - t0

    def renew(self, state: dict[str, Any] | None = None) -> None:
        """Extend the lease (replacing ``state`` when given) if this holder still owns the
        claim; :class:`ClaimLost` otherwise."""
        with self._mutex:
            self._owned()
            new = dict(self.state if state is None else state)
            expires_at = time.time() + self.lease_s
            try:
                self._rewrite(new, expires_at)
            except ClaimLost:
                self.lost = True
                raise
            self.state, self.expires_at = new, expires_at

    def _owned(self) -> None:
        if self.token is None:
            raise RuntimeError(f"{self.where}: not held")
        if self.lost:
            raise ClaimLost(f"{self.where}: another node took over this claim")

    def publish(self, state: dict[str, Any]) -> None:
        """Record ``state`` in the claim: the commit point of whatever it names."""
        self.renew(state)

    def check(self) -> None:
        """Raise :class:`ClaimLost` if the claim is lost (see the class docstring)."""
        if self.lost:
            raise ClaimLost(f"{self.where}: another node took over this claim")
        if time.time() > self.expires_at - self.lease_s / 3.0:
            try:
                self.renew()
            except ClaimLost:
                raise
            except Exception as exc:  # noqa: BLE001 - unreachable store: the writes stay fenced
                log.warning("%s: could not renew the claim: %s", self.where, exc)

    def _beat(self) -> None:
        period = max(self.lease_s / 3.0, 0.2)
        while not self._stop.wait(period):
            try:
                self.renew()
            except ClaimLost:
                log.error("%s: lost the claim (another node took it over)", self.where)
                if self.on_lost is not None:
                    self.on_lost()
                return
            except Exception as exc:  # noqa: BLE001 - a missed beat is retried; the lease covers a few
                log.warning("%s: heartbeat failed: %s", self.where, exc)

    def release(self, keep_state: bool = False) -> None:
        """Stop heart-beating and delete the claim if it is still ours. ``keep_state``
        (work left unfinished): leave the claim in place, expired, with its ``state``, so
        that the next taker takes it over at once and resumes from what was published."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)
        with self._mutex:
            if self.token is not None and not self.lost:
                try:
                    if keep_state and self.state:
                        self._rewrite(self.state, 0.0)
                    else:
                        self._drop()
                except Exception as exc:  # noqa: BLE001 - an undeleted claim simply expires
                    log.warning("%s: could not release the claim: %s", self.where, exc)
            self._released()
            self.token = None

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class LeaseClaim(_Claim):
    """An exclusive claim on ``rel`` in ``store``, held by heart-beating (see module doc).

    ``try_acquire()`` creates the claim object with ``If-None-Match: *``, or replaces an
    expired one with ``If-Match`` on the ETag it read; every renewal and publication is a
    ``PUT`` with ``If-Match`` on this holder's own last ETag, so it fails (412) as soon as
    another node has replaced the claim: that is the fence. S3 evaluates the condition
    and writes atomically; some S3-compatible servers (moto among them) check and write
    without a lock, so after a winning conditional write the claim is read back after
    ``settle_s`` and kept only if it still carries this holder's token. A renewal whose
    ``If-Match`` fails because an earlier retried request of this holder had already
    landed is recognised by the token and not counted as a loss.
    """

    def __init__(self, store: ObjectStore, rel: str, lease_s: float | None = None, owner: str | None = None,
                 settle_s: float | None = None) -> None:
        super().__init__(store.uri(rel), lease_s, owner)
        self.store = store
        self.rel = rel
        self.etag: str | None = None
        self.settle_s = min(0.1, self.lease_s / 20.0) if settle_s is None else float(settle_s)

    def holder(self) -> dict[str, Any] | None:
        got = self.store.get_bytes(self.rel)
        if got is None:
            return None
        try:
            return {**json.loads(got[0]), "etag": got[1]}
        except json.JSONDecodeError:
            log.warning("%s: not a claim (unreadable JSON); treated as expired", self.where)
            return {"etag": got[1], "expires_at": 0.0}

    def _take(self, token: str) -> bool:
        expires_at = time.time() + self.lease_s
        previous, state = None, {}
        try:
            self.store.put_bytes(self.rel, self._body(token, state, expires_at), if_none_match=True)
        except PreconditionFailed:
            cur = self.holder()
            if cur is None or float(cur.get("expires_at", 0.0)) > time.time():
                return False  # held (or released just now: the next try creates it)
            state = dict(cur.get("state") or {})
            expires_at = time.time() + self.lease_s
            try:  # expired: take it over, only if nobody else did first
                self.store.put_bytes(self.rel, self._body(token, state, expires_at), if_match=cur["etag"])
            except PreconditionFailed:
                return False
            previous = cur
        time.sleep(self.settle_s)
        now = self.holder()
        if now is None or now.get("token") != token:
            log.info("%s: another node's conditional write won the claim", self.where)
            return False
        self.etag, self.state, self.expires_at = now["etag"], state, expires_at
        if previous is not None:
            self.previous, self.took_over = previous, True
            log.warning("%s: took over the claim of %s (its lease expired)", self.where, previous.get("owner"))
        return True

    def _rewrite(self, state: dict[str, Any], expires_at: float) -> None:
        body = self._body(self.token, state, expires_at)
        try:
            self.etag = self.store.put_bytes(self.rel, body, if_match=self.etag)
            return
        except PreconditionFailed:
            cur = self.holder()
        if cur is None or cur.get("token") != self.token:
            raise ClaimLost(f"{self.where}: another node took over this claim (now held by "
                            f"{cur.get('owner') if cur else 'nobody'})")
        try:  # still ours: an earlier request of ours had landed after all
            self.etag = self.store.put_bytes(self.rel, body, if_match=cur["etag"])
        except PreconditionFailed as exc:
            raise ClaimLost(f"{self.where}: another node took over this claim") from exc

    def _drop(self) -> None:
        if self.etag is not None:
            self.store.delete(self.rel, if_match=self.etag)
        self.etag = None


# File descriptors of claim locks, closed in a forked child (a DataLoader worker, say): an
# inherited flock descriptor would keep the lock held for as long as the child lives.
_fd_guard = threading.Lock()
_claim_fds: set[int] = set()


def _open_fd(path: Path, flags: int) -> int:
    with _fd_guard:
        fd = os.open(path, flags | os.O_CLOEXEC, 0o644)
        _claim_fds.add(fd)
        return fd


def _close_fd(fd: int) -> None:
    with _fd_guard:
        _claim_fds.discard(fd)
        os.close(fd)


def _after_fork_in_child() -> None:
    for fd in list(_claim_fds):
        try:
            os.close(fd)
        except OSError:
            pass
    _claim_fds.clear()
    _fd_guard.release()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_fd_guard.acquire, after_in_parent=_fd_guard.release,
                        after_in_child=_after_fork_in_child)


class FileClaim(_Claim):
    """The claim of :class:`LeaseClaim` on a POSIX folder (local, or a shared file system
    whose ``flock`` works between nodes: NFS with lockd, Lustre, CephFS).

    ``path`` holds the holder's JSON (owner, token, expiry, ``state``); it is read and
    replaced (write a temp file, then rename) only while holding an ``flock`` on
    ``<path>.lock``, by acquisitions, take-overs, renewals, releases and :meth:`fenced`
    alike. A writer that checks the token and renames its files inside one :meth:`fenced`
    block therefore has no window: nobody can take the claim over between the check and
    the rename. A paused process that holds the lock (for the few milliseconds of a
    rename) makes the others wait until it runs again or dies; it never lets them in
    early. The lock file is never deleted (deleting a lock file races with its users).

    Besides the lease, the holder keeps an ``flock`` on ``<path>.<token>.alive`` for as
    long as it holds the claim; the kernel drops it when the process dies, so a claim whose
    holder died (SIGKILL, a lost node's processes) is taken over at once, and only one
    whose holder is alive but silent (paused, hung) waits for its lease to expire.
    """

    def __init__(self, path: str | Path, lease_s: float | None = None, owner: str | None = None) -> None:
        super().__init__(str(path), lease_s, owner)
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._alive_fd: int | None = None

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        fd = _open_fd(self.lock_path, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            _close_fd(fd)  # closing the descriptor releases the lock

    def _alive_path(self, token: str) -> Path:
        return self.path.with_name(f"{self.path.name}.{token}.alive")

    def holder(self) -> dict[str, Any] | None:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        try:
            cur = json.loads(text)
            if not isinstance(cur, dict):
                raise ValueError("not an object")
            return cur
        except ValueError:
            log.warning("%s: not a claim (unreadable JSON); treated as expired", self.path)
            return {"expires_at": 0.0}

    def is_alive(self, token: str | None) -> bool:
        """Whether the holder with ``token`` still runs (holds its ``.alive`` lock)."""
        if not token:
            return False
        try:
            fd = _open_fd(self._alive_path(token), os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            _close_fd(fd)
        return False

    def _write(self, token: str, state: dict[str, Any], expires_at: float) -> None:
        tmp = self.path.with_name(f".{self.path.name}.{token}.tmp")
        tmp.write_bytes(self._body(token, state, expires_at))
        os.replace(tmp, self.path)

    def _take(self, token: str) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._locked():
            cur = self.holder()
            if cur is not None and float(cur.get("expires_at", 0.0)) > time.time() and self.is_alive(cur.get("token")):
                return False
            alive = self._alive_path(token)
            fd = _open_fd(alive, os.O_RDWR | os.O_CREAT | os.O_EXCL)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a new file: nobody else can hold it
            state = dict(cur.get("state") or {}) if cur is not None else {}
            expires_at = time.time() + self.lease_s
            try:
                self._write(token, state, expires_at)
            except BaseException:
                alive.unlink(missing_ok=True)
                _close_fd(fd)
                raise
            self._alive_fd, self.state, self.expires_at = fd, state, expires_at
            for other in self.path.parent.glob(f"{self.path.name}.*.alive"):  # dead holders' markers
                tok = other.name[len(self.path.name) + 1: -len(".alive")]
                if tok != token and not self.is_alive(tok):
                    other.unlink(missing_ok=True)
        if cur is not None:
            self.previous, self.took_over = cur, True
            why = "its lease expired" if float(cur.get("expires_at", 0.0)) <= time.time() else "its holder died"
            log.warning("%s: took over the claim of %s (%s)", self.path, cur.get("owner"), why)
        return True

    def _check_owner(self) -> None:
        cur = self.holder()
        if cur is None or cur.get("token") != self.token:
            raise ClaimLost(f"{self.path}: another node took over this claim (now held by "
                            f"{cur.get('owner') if cur else 'nobody'})")

    def _rewrite(self, state: dict[str, Any], expires_at: float) -> None:
        with self._locked():
            self._check_owner()
            self._write(self.token, state, expires_at)

    @contextlib.contextmanager
    def fenced(self) -> Iterator[None]:
        """A block in which this holder owns the claim and nobody can take it over: rename
        files into place inside it. Raises :class:`ClaimLost` (before the block runs) when
        the claim is no longer ours. Renews the lease on the way in."""
        with self._mutex:
            self._owned()
            with self._locked():
                try:
                    self._check_owner()
                except ClaimLost:
                    self.lost = True
                    raise
                expires_at = time.time() + self.lease_s
                self._write(self.token, self.state, expires_at)
                self.expires_at = expires_at
                yield

    def _drop(self) -> None:
        with self._locked():
            cur = self.holder()
            if cur is not None and cur.get("token") == self.token:
                self.path.unlink()

    def _released(self) -> None:
        if self._alive_fd is not None:
            self._alive_path(self.token).unlink(missing_ok=True)
            _close_fd(self._alive_fd)
            self._alive_fd = None


# --------------------------------------------------------------------------------------
# Checks before anything starts
# --------------------------------------------------------------------------------------
def _min_free_bytes() -> int:
    env = os.environ.get("U2RLE_MIN_FREE_MB")
    return int(float(env) * 2**20) if env else MIN_FREE_BYTES


def check_storage(value: str | Path | StorageLocation, min_free_bytes: int | None = None) -> StorageLocation:
    """Refuse storage that cannot hold a sweep; returns the parsed location.

    A folder must be creatable, writable (a probe file is written, read back and removed)
    and have ``min_free_bytes`` free (default 256 MiB, ``U2RLE_MIN_FREE_MB``). A bucket
    must exist and accept a probe object with the credentials at hand; its local mirror
    folder is checked like a folder.

    Raises:
        StorageUnusable: with the location and the reason.
    """
    loc = parse_storage(value)
    need = _min_free_bytes() if min_free_bytes is None else int(min_free_bytes)
    _check_folder(local_mirror(loc), need, f"storage {loc.uri}" if loc.local else f"local mirror of {loc.uri}")
    if loc.is_remote:
        _check_bucket(loc)
    return loc


def _check_folder(path: Path, need: int, what: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageUnusable(f"{what}: cannot create {path}: {exc.strerror or exc}") from exc
    if not path.is_dir():
        raise StorageUnusable(f"{what}: {path} is not a folder")
    probe = path / f".u2rle-write-probe-{uuid.uuid4().hex[:8]}"
    try:
        with open(probe, "wb") as fh:
            fh.write(b"u2rle" * 200)
            fh.flush()
            os.fsync(fh.fileno())
        if probe.read_bytes()[:5] != b"u2rle":
            raise StorageUnusable(f"{what}: {path} does not read back what was written")
    except OSError as exc:
        raise StorageUnusable(f"{what}: {path} is not writable: {exc.strerror or exc}") from exc
    finally:
        try:
            probe.unlink(missing_ok=True)
        except OSError:
            pass
    free = shutil.disk_usage(path).free
    if free < need:
        raise StorageUnusable(f"{what}: only {free / 2**20:.1f} MiB free in {path}, a sweep needs at least "
                              f"{need / 2**20:.0f} MiB (U2RLE_MIN_FREE_MB sets the limit)")


def _check_bucket(loc: StorageLocation) -> None:
    from botocore.exceptions import BotoCoreError, ClientError, NoCredentialsError

    store = loc.store()
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or "AWS S3"
    try:
        store.client.head_bucket(Bucket=loc.bucket)
        probe = f".u2rle-write-probe-{uuid.uuid4().hex[:8]}"
        store.put_bytes(probe, b"u2rle")
        store.delete(probe)
    except NoCredentialsError as exc:
        raise StorageUnusable(f"storage {loc.uri}: no credentials (set AWS_ACCESS_KEY_ID and "
                              "AWS_SECRET_ACCESS_KEY, or a profile)") from exc
    except ClientError as exc:
        code = _code(exc)
        if code in ("404", "NoSuchBucket", "NotFound"):
            raise StorageUnusable(f"storage {loc.uri}: bucket {loc.bucket!r} does not exist at {endpoint}; "
                                  "create it first") from exc
        if code in ("403", "AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch", "Forbidden"):
            raise StorageUnusable(f"storage {loc.uri}: {endpoint} refused the credentials ({code}): check "
                                  "AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY and the bucket's permissions") from exc
        raise StorageUnusable(f"storage {loc.uri}: {endpoint} answered {code or exc}") from exc
    except BotoCoreError as exc:
        raise StorageUnusable(f"storage {loc.uri}: cannot reach {endpoint}: {exc}") from exc
