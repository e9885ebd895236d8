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
``lease_s`` (NTP).

:func:`check_storage` refuses storage that cannot work (unwritable, nearly full, missing
bucket, rejected credentials, unreachable endpoint) before anything starts.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["StorageLocation", "StorageUnusable", "ObjectStore", "LeaseClaim", "parse_storage", "local_mirror",
           "check_storage", "DEFAULT_LEASE_S", "lease_seconds", "MIN_FREE_BYTES"]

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

    def put_file(self, rel: str, path: str | Path) -> None:
        self.client.upload_file(str(path), self.bucket, self.key(rel))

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
# Claims with leases (locks for an object store)
# --------------------------------------------------------------------------------------
class LeaseClaim:
    """An exclusive claim on ``rel`` in ``store``, held by heart-beating (see module doc).

    ``try_acquire()`` returns True when this process now holds the claim (``took_over``
    says it was an expired one); ``release()`` deletes it. ``lost`` turns True if another
    node took the claim over (this holder's heartbeats stopped for a full lease).
    """

    def __init__(self, store: ObjectStore, rel: str, lease_s: float | None = None, owner: str | None = None) -> None:
        self.store = store
        self.rel = rel
        self.lease_s = float(lease_s if lease_s is not None else lease_seconds())
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.etag: str | None = None
        self.took_over = False
        self.lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _body(self) -> bytes:
        return json.dumps({"owner": self.owner, "host": socket.gethostname(), "pid": os.getpid(),
                           "lease_s": self.lease_s, "expires_at": time.time() + self.lease_s}).encode()

    def holder(self) -> dict[str, Any] | None:
        got = self.store.get_bytes(self.rel)
        if got is None:
            return None
        try:
            return {**json.loads(got[0]), "etag": got[1]}
        except json.JSONDecodeError:
            return {"etag": got[1], "expires_at": 0.0}

    def try_acquire(self) -> bool:
        try:
            self.etag = self.store.put_bytes(self.rel, self._body(), if_none_match=True)
        except PreconditionFailed:
            cur = self.holder()
            if cur is None or float(cur.get("expires_at", 0.0)) > time.time():
                return False  # held (or released just now: the next try creates it)
            try:  # expired: take it over, only if nobody else did first
                self.etag = self.store.put_bytes(self.rel, self._body(), if_match=cur["etag"])
            except PreconditionFailed:
                return False
            self.took_over = True
            log.warning("%s: took over the claim of %s (its lease expired)", self.store.uri(self.rel),
                        cur.get("owner"))
        self._thread = threading.Thread(target=self._beat, name=f"lease-{self.rel}", daemon=True)
        self._thread.start()
        return True

    def acquire(self, poll_s: float = 1.0) -> float:
        """Wait for the claim; returns the seconds waited."""
        t0 = time.monotonic()
        while not self.try_acquire():
            time.sleep(poll_s)
        return time.monotonic() - t0

    def _beat(self) -> None:
        period = max(self.lease_s / 3.0, 0.2)
        while not self._stop.wait(period):
            try:
                self.etag = self.store.put_bytes(self.rel, self._body(), if_match=self.etag)
            except PreconditionFailed:
                self.lost = True
                log.error("%s: lost the claim (another node took it over)", self.store.uri(self.rel))
                return
            except Exception as exc:  # noqa: BLE001 - a missed beat is retried; the lease covers a few
                log.warning("%s: heartbeat failed: %s", self.store.uri(self.rel), exc)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        if self.etag is not None and not self.lost:
            try:
                self.store.delete(self.rel, if_match=self.etag)
            except Exception as exc:  # noqa: BLE001 - an undeleted claim simply expires
                log.warning("%s: could not release the claim: %s", self.store.uri(self.rel), exc)
        self.etag = None

    def __enter__(self) -> LeaseClaim:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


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
