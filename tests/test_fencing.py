"""Fenced stage writes: a holder that lost its claim writes nothing more, on a folder and
on a bucket (a real local S3 server, moto's).

A paused holder (SIGSTOP for longer than its lease, then SIGCONT) loses the stage to the
next taker; when it wakes it can overwrite none of the new holder's files, whether it was
paused mid-epoch (it stops within one heartbeat) or between its last check of the claim
and its write (the write itself is refused). Several nodes racing to take over one
expired claim: exactly one wins.

The stage holders here train with a stand-in trainer that writes the files the real one
writes (``last.pt``, ``best.pt``, ``metrics.json``, ``config.yaml``, one epoch after the
other, resuming from ``last.pt``) in a fraction of a second per epoch, so the tests are
about the stage cache's writes and take seconds; ``tests/test_stage_cache.py`` and
``tests/test_storage.py`` resume real trainings through the same code.
"""

from __future__ import annotations

import fcntl
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from pipelines.storage import ClaimLost, FileClaim, LeaseClaim, ObjectStore

from .test_storage import AWS, s3, s3_server  # noqa: F401 - fixtures

ROOT = Path(__file__).resolve().parent.parent
DATA = "synthetic:n=6,seed=7,val_size=3,test_size=3"
LEASE_S = 2.0  # short leases: a paused holder loses its claim within seconds
DEADLINE_S = 120.0  # every wait below is bounded by this


# --------------------------------------------------------------------------------------
# A stand-in trainer and a node process
# --------------------------------------------------------------------------------------
def fake_train(epoch_s: dict[int, float], on_epoch_start=None):
    """A trainer with the real one's signature and file protocol; epoch ``e`` lasts
    ``epoch_s.get(e, 0.05)`` seconds, spent in short sleeps (Python code, as training is)."""
    from u2rle.train import TrainingStopped, TrainResult

    def _atomic(path: Path, data: bytes) -> None:
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_bytes(data)
        os.replace(tmp, path)

    def train(cfg, out_dir, resume=False, report=None, progress=True, keep_last=True, selector=None,
              should_stop=None):
        out = Path(out_dir)
        last, best, metrics = out / "last.pt", out / "best.pt", out / "metrics.json"
        history: list[dict[str, Any]] = []
        if resume and last.is_file():
            history = json.loads(last.read_bytes())["history"]
        (out / "config.yaml").write_text(f"stage: {cfg.stage}\n")
        for epoch in range(len(history) + 1, cfg.optim.epochs + 1):
            if on_epoch_start is not None:
                on_epoch_start(epoch)
            t_end = time.monotonic() + epoch_s.get(epoch, 0.05)
            while time.monotonic() < t_end:  # a "step" every 20 ms, each asking should_stop as train's do
                if should_stop is not None and should_stop():
                    raise TrainingStopped(f"asked to stop in epoch {epoch}")
                time.sleep(0.02)
            record = {"epoch": epoch, "pid": os.getpid(), "select/score": float(epoch)}
            history.append(record)
            ckpt = json.dumps({"epoch": epoch, "pid": os.getpid(), "history": history}).encode()
            _atomic(last, ckpt)
            _atomic(best, ckpt)
            _atomic(metrics, json.dumps({"epochs": history}).encode())
            if report is not None:
                report(record, best)
        if not keep_last:
            last.unlink(missing_ok=True)
        return TrainResult(out, best, last, len(history), float(len(history)), history)

    return train


def node_main(args: dict[str, Any]) -> None:
    """One node training the test stage (run as ``python -c``; see :func:`_start_node`).

    ``hold_publish``: before publishing that epoch (after the claim was checked), write
    ``<role>-holding`` and wait for ``<role>-go``; the claim is then not checked again, the
    worst interleaving. ``started``: write ``<role>-started<e>`` when epoch ``e`` begins.
    ``wait_after``: after publishing that epoch, wait for ``<role>-go``. ``wait_start``:
    once imported, write ``<role>-ready`` and wait for ``<role>-start`` (a node started
    ahead, so that the test does not wait for its imports).
    """
    import pipelines.stage_cache as sc
    from tests.conftest import tiny_train_config

    marks, role = Path(args["marks"]), args["role"]

    def wait_go() -> None:
        while not (marks / f"{role}-go").exists():
            time.sleep(0.02)

    sc.train = fake_train({int(k): v for k, v in args.get("epoch_s", {}).items()},
                          lambda e: (marks / f"{role}-started{e}").write_text(""))
    hold = args.get("hold_publish")
    if hold:
        for cls in (sc._FolderStage, sc._BucketStage):
            def held(self, work, epoch, _orig=cls.publish_epoch):
                if epoch == hold:
                    (marks / f"{role}-token").write_text(json.dumps(self.claim.token))
                    (marks / f"{role}-holding").write_text("")
                    wait_go()
                    type(self.claim).check = lambda self: None  # checked before the pause, not after
                return _orig(self, work, epoch)

            cls.publish_epoch = held

    def report(record, ckpt):
        (marks / f"{role}-epoch{record['epoch']}").write_text("")
        if record["epoch"] == args.get("wait_after"):
            wait_go()

    cfg = tiny_train_config(DATA, width=128, epochs=3)
    if args.get("wait_start"):
        (marks / f"{role}-ready").write_text("")
        while not (marks / f"{role}-start").exists():
            time.sleep(0.02)
    try:
        entry = sc.StageCache(args["cache"], lease_s=LEASE_S).get_or_train(cfg, report=report)
    except ClaimLost as exc:
        (marks / f"{role}-stopped").write_text("")
        print(f"ClaimLost: {exc}", file=sys.stderr, flush=True)
        sys.exit(3)
    print(json.dumps({"trained_here": entry.trained_here}), flush=True)


def _start_node(tmp_path: Path, role: str, **args) -> subprocess.Popen:
    args = {"marks": str(tmp_path / "marks"), "role": role, **args}
    env = dict(os.environ, PYTHONPATH=str(ROOT), U2RLE_LOCAL_CACHE=str(tmp_path / f"mirror-{role}"),
               OMP_NUM_THREADS="1")
    code = f"import json, sys; from tests.test_fencing import node_main; node_main(json.loads({json.dumps(args)!r}))"
    return subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, procs: list[subprocess.Popen]) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not path.exists():
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f"node exited ({p.returncode}) before {path.name}: {p.stderr.read()[-3000:]}")
        assert time.monotonic() < deadline, f"{path.name} never appeared"
        time.sleep(0.02)


def _pause(proc: subprocess.Popen, lock: Path | None) -> None:
    """SIGSTOP ``proc``, outside the claim's file lock (a process paused inside it would
    only make the others wait for it, never let them in)."""
    for _ in range(100):
        os.kill(proc.pid, signal.SIGSTOP)
        if lock is None or not lock.exists():
            return
        with open(lock, "a") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
                return
            except BlockingIOError:
                pass
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.01)
    pytest.fail("could not pause the holder outside its claim lock")


def _finish(proc: subprocess.Popen, timeout: float = DEADLINE_S) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"node did not exit within {timeout:.0f}s: {err[-3000:]}")
    return proc.returncode, out, err


def _kill(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.communicate()


# --------------------------------------------------------------------------------------
# The two storages, seen the same way
# --------------------------------------------------------------------------------------
class _Folder:
    def __init__(self, tmp_path: Path) -> None:
        self.root = tmp_path / "cache"
        self.cache = str(self.root)

    def claim_lock(self, key: str) -> Path:
        return self.root / "stages" / f"{key}.claim.lock"

    def claim(self, key: str) -> dict[str, Any] | None:
        return FileClaim(self.root / "stages" / f"{key}.claim").holder()

    def snapshot(self, key: str) -> dict[str, Any]:
        """The shared entry (every file's bytes) and what the claim publishes."""
        entry = self.root / "stages" / key
        files = {p.name: p.read_bytes() for p in sorted(entry.iterdir())} if entry.is_dir() else {}
        cur = self.claim(key)
        return {"files": files, "claim": cur and (cur["token"], cur["state"])}

    def metrics(self, key: str) -> dict[str, Any]:
        return json.loads((self.root / "stages" / key / "metrics.json").read_text())


class _Bucket:
    def __init__(self, bucket: str) -> None:
        self.store = ObjectStore(bucket, "fence/cache")
        self.cache = f"s3://{bucket}/fence/cache"

    def claim_lock(self, key: str) -> None:
        return None

    def claim(self, key: str) -> dict[str, Any] | None:
        return LeaseClaim(self.store, f"stages/{key}.claim").holder()

    def snapshot(self, key: str) -> dict[str, Any]:
        """Every object of the stage but its claim (ETags), and what the claim publishes."""
        objs = {}
        for page in self.store.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.store.bucket, Prefix=self.store.key(f"stages/{key}")):
            for o in page.get("Contents", []):
                if not o["Key"].endswith(".claim"):
                    objs[o["Key"]] = o["ETag"]
        cur = self.claim(key)
        return {"files": objs, "claim": cur and (cur["token"], cur["state"])}

    def metrics(self, key: str) -> dict[str, Any]:
        return json.loads(self.store.get_bytes(f"stages/{key}/metrics.json")[0])


@pytest.fixture(params=["folder", "s3"])
def storage(request, tmp_path):
    if request.param == "folder":
        return _Folder(tmp_path)
    return _Bucket(request.getfixturevalue("s3"))


def _key() -> str:
    from pipelines.stage_cache import stage_key
    from tests.conftest import tiny_train_config

    return stage_key(tiny_train_config(DATA, width=128, epochs=3))[0]


# --------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------
def _pause_heartbeat(claim) -> None:
    """What SIGSTOP does to a holder's claim: no more heartbeats (the process lives on)."""
    claim._stop.set()
    claim._thread.join()


def _claims(kind: str, tmp_path: Path, bucket: str | None):
    if kind == "folder":
        return [FileClaim(tmp_path / "x.claim", lease_s=0.6) for _ in range(2)]
    store = ObjectStore(bucket, "claims")
    return [LeaseClaim(store, "x.claim", lease_s=0.6) for _ in range(2)]


@pytest.mark.parametrize("kind", ["folder", pytest.param("s3", marks=pytest.mark.slow)])
def test_a_claim_taken_over_refuses_its_old_holders_writes(kind, tmp_path, request):
    a, b = _claims(kind, tmp_path, request.getfixturevalue("s3") if kind == "s3" else None)
    assert a.try_acquire() and not b.try_acquire()
    a.publish({"epoch": 1})
    _pause_heartbeat(a)
    time.sleep(0.8)  # past the lease
    assert b.try_acquire() and b.took_over
    assert b.state == {"epoch": 1} and b.previous["token"] == a.token  # the published state is inherited
    with pytest.raises(ClaimLost):
        a.publish({"epoch": 2})
    with pytest.raises(ClaimLost):
        a.check()
    if kind == "folder":
        with pytest.raises(ClaimLost), a.fenced():
            pytest.fail("a fenced block ran for a holder that lost its claim")
        with b.fenced():
            pass
    a.release()  # must not delete the new holder's claim
    assert b.holder()["token"] == b.token
    b.publish({"epoch": 2})
    b.release()
    assert b.holder() is None


@pytest.mark.parametrize("kind", ["folder", pytest.param("s3", marks=pytest.mark.slow)])
def test_a_claim_released_unfinished_is_taken_over_at_once_with_its_state(kind, tmp_path, request):
    a, b = _claims(kind, tmp_path, request.getfixturevalue("s3") if kind == "s3" else None)
    a.lease_s = b.lease_s = 60.0
    assert a.try_acquire()
    a.publish({"epoch": 2, "files": {"last.pt": "x"}})
    a.release(keep_state=True)  # a training that failed: its published epochs are kept for the next taker
    assert b.try_acquire() and b.took_over and b.state == {"epoch": 2, "files": {"last.pt": "x"}}
    b.release()
    assert b.holder() is None


def test_a_dead_holders_file_claim_is_taken_over_at_once(tmp_path):
    a, b = FileClaim(tmp_path / "x.claim", lease_s=60), FileClaim(tmp_path / "x.claim", lease_s=60)
    assert a.try_acquire() and not b.try_acquire()
    _pause_heartbeat(a)
    assert not b.try_acquire()  # alive (its .alive lock held) and within its lease
    a._released()  # what the kernel does when the holder dies: its .alive lock is dropped
    t0 = time.monotonic()
    assert b.try_acquire() and b.took_over and time.monotonic() - t0 < 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["x.claim", "x.claim.lock",
                                                                  f"x.claim.{b.token}.alive"])
    b.release()


def _racer(kind: str, where: str, env: dict[str, str], barrier, rounds: int, q) -> None:
    os.environ.update(env)
    from pipelines.storage import FileClaim, LeaseClaim, ObjectStore

    for _ in range(rounds):
        if kind == "folder":
            claim = FileClaim(Path(where), lease_s=30)
        else:
            bucket, prefix = where.split("/", 1)
            claim = LeaseClaim(ObjectStore(bucket, prefix), "race.claim", lease_s=30)
        barrier.wait(timeout=DEADLINE_S)
        won = claim.try_acquire()
        q.put(claim.token if won else None)
        if won:
            _pause_heartbeat(claim)  # keep the claim as it is for the check
        barrier.wait(timeout=DEADLINE_S)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["folder", "s3"])
def test_nodes_racing_to_take_over_an_expired_claim_exactly_one_wins(kind, tmp_path, request):
    nodes, rounds = 4, 3
    if kind == "folder":
        where = str(tmp_path / "race.claim")
        env = {}

        def expire() -> None:
            Path(where).write_text(json.dumps({"owner": "dead", "token": "t-dead", "expires_at": 0.0, "state": {}}))

        def holder() -> dict[str, Any]:
            return FileClaim(Path(where)).holder()
    else:
        bucket = request.getfixturevalue("s3")
        where = f"{bucket}/race"
        env = {k: os.environ[k] for k in (*AWS, "AWS_ENDPOINT_URL")}
        store = ObjectStore(bucket, "race")

        def expire() -> None:
            store.put_bytes("race.claim", json.dumps({"owner": "dead", "token": "t-dead", "expires_at": 0.0,
                                                      "state": {}, "nonce": time.time_ns()}).encode())

        def holder() -> dict[str, Any]:
            return LeaseClaim(store, "race.claim").holder()

    ctx = mp.get_context("spawn")
    barrier, q = ctx.Barrier(nodes + 1), ctx.Queue()
    procs = [ctx.Process(target=_racer, args=(kind, where, env, barrier, rounds, q)) for _ in range(nodes)]
    for p in procs:
        p.start()
    try:
        for _ in range(rounds):
            expire()  # a claim whose holder stopped beating long ago
            barrier.wait(timeout=DEADLINE_S)
            winners = [t for t in (q.get(timeout=DEADLINE_S) for _ in range(nodes)) if t is not None]
            assert len(winners) == 1, winners
            assert holder()["token"] == winners[0]
            barrier.wait(timeout=DEADLINE_S)
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()


# --------------------------------------------------------------------------------------
# A paused holder
# --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_holder_paused_between_its_check_and_its_write_overwrites_nothing(storage, tmp_path):
    """A publishes epoch 1, checks its claim for epoch 2 and is paused (SIGSTOP) past its
    lease right there; B takes the stage over, resumes from epoch 1 and publishes epoch 2.
    A is woken (SIGCONT) and goes on to write its epoch 2 without checking again: the
    write is refused, A fails with ClaimLost, and B's entry is exactly as B left it; B
    then finishes the stage: epoch 1 by A, epochs 2 and 3 by B."""
    (tmp_path / "marks").mkdir()
    key, marks = _key(), tmp_path / "marks"
    a = _start_node(tmp_path, "A", cache=storage.cache, hold_publish=2)
    b = _start_node(tmp_path, "B", cache=storage.cache, wait_after=2, wait_start=True)
    procs = [a, b]
    try:
        _wait_for(marks / "A-holding", procs)
        _pause(a, storage.claim_lock(key))
        paused_at = time.monotonic()
        _wait_for(marks / "B-ready", [b])
        (marks / "B-start").write_text("")
        _wait_for(marks / "B-epoch2", [b])
        # B took over an expired claim (A's last heartbeat was at most a third of a lease before the pause)
        assert time.monotonic() - paused_at >= LEASE_S * 2 / 3
        before = storage.snapshot(key)
        assert before["claim"][0] != json.loads((marks / "A-token").read_text())  # B holds the claim now
        (marks / "A-go").write_text("")
        os.kill(a.pid, signal.SIGCONT)
        rc, _, err = _finish(a)
        assert rc == 3 and "ClaimLost" in err and "took over" in err, err[-3000:]
        assert storage.snapshot(key) == before  # not one byte of A's epoch 2 reached the entry
        (marks / "B-go").write_text("")
        rc, out, err = _finish(b)
        assert rc == 0 and json.loads(out.splitlines()[-1]) == {"trained_here": True}, err[-3000:]
    finally:
        _kill(procs)
    assert [e["pid"] for e in storage.metrics(key)["epochs"]] == [a.pid, b.pid, b.pid]
    assert storage.claim(key) is None


@pytest.mark.slow
def test_a_holder_paused_mid_epoch_stops_within_a_heartbeat_and_writes_nothing(storage, tmp_path):
    """A is paused (SIGSTOP) in the middle of its epoch 2, past its lease; B takes the
    stage over and finishes it. A is woken (SIGCONT): its next heartbeat finds the claim
    gone and stops its training at once (it does not finish the epoch): nothing of A
    reaches the finished entry."""
    (tmp_path / "marks").mkdir()
    key, marks = _key(), tmp_path / "marks"
    a = _start_node(tmp_path, "A", cache=storage.cache, epoch_s={"2": 60.0})
    b = _start_node(tmp_path, "B", cache=storage.cache, wait_start=True)
    procs = [a, b]
    try:
        _wait_for(marks / "A-started2", procs)
        _pause(a, storage.claim_lock(key))
        _wait_for(marks / "B-ready", [b])
        (marks / "B-start").write_text("")
        rc, out, err = _finish(b)
        assert rc == 0 and json.loads(out.splitlines()[-1]) == {"trained_here": True}, err[-3000:]
        before = storage.snapshot(key)
        t0 = time.monotonic()
        os.kill(a.pid, signal.SIGCONT)
        _wait_for(marks / "A-stopped", [])
        stopped_s = time.monotonic() - t0
        rc, _, err = _finish(a, timeout=30)
        assert rc == 3 and "training stopped" in err, err[-3000:]
        # a heartbeat is LEASE_S / 3 apart; its epoch had 55 s left to run
        assert stopped_s < LEASE_S, f"the stale holder took {stopped_s:.1f}s to stop"
        print(f"stale holder stopped {stopped_s:.2f}s after SIGCONT")
        assert storage.snapshot(key) == before
    finally:
        _kill(procs)
    assert [e["pid"] for e in storage.metrics(key)["epochs"]] == [a.pid, b.pid, b.pid]


@pytest.mark.slow
def test_a_holder_stopping_between_its_commit_and_done_is_finished_by_the_next_taker(s3, tmp_path, monkeypatch):  # noqa: F811
    """The bucket's holder commits the finished stage in its claim, then stops before
    copying it into place and creating ``DONE``; the next node takes the expired claim
    over and finishes the publication with the committed bytes, training nothing."""
    import pipelines.stage_cache as sc
    from tests.conftest import tiny_train_config

    cache, key = f"s3://{s3}/commit/cache", _key()
    store = ObjectStore(s3, "commit/cache")

    class Stopped(Exception):
        pass

    def stop_here(self, state):
        raise Stopped

    cfg = tiny_train_config(DATA, width=128, epochs=3)
    with monkeypatch.context() as m:
        m.setattr(sc, "train", fake_train({}))
        m.setattr(sc._BucketStage, "complete", stop_here)
        m.setattr(LeaseClaim, "release", lambda self, keep_state=False: self._stop.set())  # it dies: no release
        with pytest.raises(Stopped):
            sc.StageCache(cache, lease_s=1.0).get_or_train(cfg)
    committed = LeaseClaim(store, f"stages/{key}.claim").holder()["state"]
    assert committed["done"] and not store.exists(f"stages/{key}/DONE")
    monkeypatch.setattr(sc, "train", lambda *a, **k: pytest.fail("a committed stage was trained again"))
    entry = sc.StageCache(cache, lease_s=1.0).get_or_train(cfg)
    assert not entry.trained_here and [r["epoch"] for r in entry.history] == [1, 2, 3]
    assert store.get_bytes(f"stages/{key}/DONE")[0].decode() == committed["done"]
    mirror = tmp_path / "mirror" / "s3" / s3 / "commit" / "cache" / "stages" / key
    for name in committed["files"]:  # the committed files, copied byte for byte (the mirror has this node's copy)
        assert store.get_bytes(f"stages/{key}/{name}")[0] == (mirror / name).read_bytes()
    names = store.list(f"stages/{key}")
    assert not [n for n in names if n.startswith("runs/")] and not store.exists(f"stages/{key}.claim")
