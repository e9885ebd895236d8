"""Object storage against a real local S3 server (moto's, on 127.0.0.1): parsing, storage
that cannot work (refused before anything starts), stage claims with leases (two
claimants, a killed claimant), and a whole sweep whose state lives in the bucket."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import pytest

from pipelines.mlflow_server import free_port
from pipelines.storage import (
    LeaseClaim,
    ObjectStore,
    StorageUnusable,
    check_storage,
    local_mirror,
    parse_storage,
)

ROOT = Path(__file__).resolve().parent.parent
DATA = "synthetic:n=6,seed=7,val_size=3,test_size=3"
AWS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


def start_moto(env_extra: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """A real S3 server (``python -m moto.server``) on a free loopback port."""
    port = free_port()
    env = dict(os.environ, **(env_extra or {}))
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            urllib.request.urlopen(url + "/moto-api/", timeout=1).close()
            return proc, url
        except OSError:
            assert proc.poll() is None, "moto server exited"
            assert time.monotonic() < deadline, "moto server did not start"
            time.sleep(0.2)


def stop_moto(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=20)


@pytest.fixture(scope="module")
def s3_server():
    proc, url = start_moto()
    try:
        yield url
    finally:
        stop_moto(proc)


@pytest.fixture
def s3(s3_server, monkeypatch, tmp_path):
    """The standard AWS variables pointing at the local server, and a fresh bucket."""
    for k, v in {**AWS, "AWS_ENDPOINT_URL": s3_server, "U2RLE_LOCAL_CACHE": str(tmp_path / "mirror")}.items():
        monkeypatch.setenv(k, v)
    from pipelines.storage import s3_client

    bucket = f"u2rle-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    s3_client().create_bucket(Bucket=bucket)
    return bucket


# --------------------------------------------------------------------------------------
def test_parse_storage(tmp_path):
    loc = parse_storage("s3://my-bucket/sweeps/a/")
    assert (loc.bucket, loc.prefix, loc.uri, loc.is_remote) == ("my-bucket", "sweeps/a", "s3://my-bucket/sweeps/a",
                                                                 True)
    assert loc.child("x").uri == "s3://my-bucket/sweeps/a/x" and loc.tune_path() == "s3://my-bucket/sweeps/a"
    assert parse_storage("s3://bkt").prefix == ""
    local = parse_storage(tmp_path / "runs")
    assert local.local == (tmp_path / "runs").resolve() and not local.is_remote
    assert local_mirror(local) == local.local
    with pytest.raises(StorageUnusable, match="bucket name"):
        parse_storage("s3://ab/x")
    with pytest.raises(StorageUnusable, match="unsupported storage scheme"):
        parse_storage("gs://bucket/x")  # never a local folder named "gs:"
    with pytest.raises(StorageUnusable, match="looks like a URI turned into a path"):
        parse_storage(Path("s3://bucket/x"))  # what a pathlib.Path makes of the URI: "s3:/bucket/x"


def _mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


@pytest.fixture
def tiny_and_readonly_disks(tmp_path):
    """A 1 MiB tmpfs (a full disk) and a read-only tmpfs, when mounting is allowed (root)."""
    full, ro = tmp_path / "full", tmp_path / "ro"
    mounted = [p for p, opt in ((full, "size=1m"), (ro, "ro,size=1m")) if _mount_tmpfs(p, opt)]
    try:
        yield (full if full in mounted else None), (ro if ro in mounted else None)
    finally:
        for p in mounted:
            subprocess.run(["umount", str(p)], capture_output=True)


def test_storage_that_cannot_work_is_refused_with_the_reason(tmp_path, tiny_and_readonly_disks, monkeypatch):
    full, ro = tiny_and_readonly_disks
    if full is not None:
        with pytest.raises(StorageUnusable, match=r"only 1\.0 MiB free .*needs at least 256 MiB"):
            check_storage(full / "sweeps")
        # the disk fills up while writing the probe: the write error is the reason given
        fd = os.open(full / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:
            pass  # the disk is full now
        finally:
            os.close(fd)
        with pytest.raises(StorageUnusable, match="not writable: No space left on device"):
            check_storage(full, min_free_bytes=0)
    else:  # no mount allowed: a limit above the free space stands in for a full disk
        monkeypatch.setenv("U2RLE_MIN_FREE_MB", str(10**9))
        with pytest.raises(StorageUnusable, match="MiB free"):
            check_storage(tmp_path / "sweeps")
        monkeypatch.delenv("U2RLE_MIN_FREE_MB")
    if ro is not None:
        with pytest.raises(StorageUnusable, match="cannot create .*Read-only file system"):
            check_storage(ro / "sweeps")
    elif os.getuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(StorageUnusable, match="Permission denied"):
            check_storage(locked / "sweeps")
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    with pytest.raises(StorageUnusable, match="cannot create"):
        check_storage(a_file / "sweeps")
    assert check_storage(tmp_path / "fine").local == (tmp_path / "fine").resolve()


@pytest.mark.slow
def test_bucket_that_cannot_work_is_refused_before_any_trial(s3, tmp_path, monkeypatch):
    from pipelines.storage import s3_client

    assert check_storage(f"s3://{s3}/sweeps").bucket == s3
    with pytest.raises(StorageUnusable, match="bucket 'no-such-bucket' does not exist"):
        check_storage("s3://no-such-bucket/sweeps")
    # an endpoint nobody answers on
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")
    with pytest.raises(StorageUnusable, match="cannot reach"):
        check_storage(f"s3://{s3}/sweeps")
    # a server that checks credentials (moto with authentication on) refuses unknown keys
    proc, url = start_moto({"INITIAL_NO_AUTH_ACTION_COUNT": "0"})
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", url)
        with pytest.raises(StorageUnusable, match="refused the credentials"):
            check_storage(f"s3://{s3}/sweeps")
        # the command line: exit code 2, the reason, and nothing started (no Ray, no MLflow store)
        space = tmp_path / "s.yaml"
        space.write_text("trial: {shared: {data: 'synthetic:n=6,seed=0,val_size=3,test_size=3'}}\n")
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        out = subprocess.run([sys.executable, "-m", "u2rle.cli", "sweep", "--space", str(space), "--storage",
                              f"s3://{s3}/sweeps"], capture_output=True, text=True, env=env, cwd=tmp_path,
                             timeout=120)
        assert out.returncode == 2, out.stderr[-2000:]
        assert "refused the credentials" in out.stderr and "AWS_ACCESS_KEY_ID" in out.stderr
        assert "Started a local Ray instance" not in out.stderr + out.stdout
        assert not list(tmp_path.rglob("mlflow.db")) and not (tmp_path / "s3:").exists()
    finally:
        stop_moto(proc)
    del s3_client


@pytest.mark.slow
def test_lease_claim_is_exclusive_and_expires(s3):
    store = ObjectStore(s3, "claims")
    a, b = LeaseClaim(store, "x.claim", lease_s=1.0), LeaseClaim(store, "x.claim", lease_s=1.0)
    assert a.try_acquire()
    assert not b.try_acquire()
    time.sleep(2.0)  # a's heartbeats keep it alive past its lease
    assert not b.try_acquire()
    a._stop.set()  # a stops beating without releasing, as a dead node would
    a._thread.join()
    time.sleep(1.3)
    assert b.try_acquire() and b.took_over
    assert json.loads(store.get_bytes("x.claim")[0])["owner"] == b.owner
    b.release()
    assert store.get_bytes("x.claim") is None


# --------------------------------------------------------------------------------------
def _claimant(cache_uri: str, mirror: str, env: dict[str, str], q) -> None:
    os.environ.update(env, U2RLE_LOCAL_CACHE=mirror)  # each process plays a node with its own disk
    from pipelines.stage_cache import StageCache
    from tests.conftest import tiny_train_config

    entry = StageCache(cache_uri, lease_s=4).get_or_train(tiny_train_config(DATA, width=128))
    q.put((entry.trained_here, Path(entry.checkpoint).is_file()))


@pytest.mark.slow
@pytest.mark.long
def test_two_nodes_claiming_one_stage_train_it_once(s3, tmp_path):
    env = {k: os.environ[k] for k in (*AWS, "AWS_ENDPOINT_URL")}
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    cache = f"s3://{s3}/shared/cache"
    procs = [ctx.Process(target=_claimant, args=(cache, str(tmp_path / f"node{i}"), env, q)) for i in range(2)]
    for p in procs:
        p.start()
    results = sorted(q.get(timeout=240) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    assert results == [(False, True), (True, True)]  # one trained; the other downloaded its result
    names = ObjectStore(s3, "shared/cache").list("stages")
    assert len([n for n in names if n.endswith("/DONE")]) == 1
    assert not [n for n in names if n.endswith((".claim", "last.pt")) or "/runs/" in n]  # released, no leftovers


KILLABLE = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    sys.path.insert(0, {root!r})
    os.environ["U2RLE_LOCAL_CACHE"] = {mirror!r}
    from tests.conftest import tiny_train_config
    from pipelines.stage_cache import StageCache

    def report(record, ckpt):
        if record["epoch"] == 1:
            Path({marker!r}).write_text("epoch 1 uploaded")
            time.sleep(300)  # the test kills this node here

    StageCache({cache!r}, lease_s=3).get_or_train(tiny_train_config({data!r}, width=128, epochs=2), report=report)
""")


@pytest.mark.slow
@pytest.mark.long
def test_a_killed_claimants_lease_expires_and_another_node_resumes(s3, tmp_path):
    from pipelines.stage_cache import StageCache, stage_key
    from tests.conftest import tiny_train_config

    cache = f"s3://{s3}/kill/cache"
    marker = tmp_path / "marker"
    code = KILLABLE.format(root=str(ROOT), mirror=str(tmp_path / "dead-node"), marker=str(marker), cache=cache,
                           data=DATA)
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, "the claimant died early"
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    cfg = tiny_train_config(DATA, width=128, epochs=2)
    key, _ = stage_key(cfg)
    store = ObjectStore(s3, "kill/cache")
    holder = json.loads(store.get_bytes(f"stages/{key}.claim")[0])
    assert holder["pid"] == proc.pid  # the dead node's claim is still there, naming its published epoch
    assert holder["state"]["epoch"] == 1 and store.exists(holder["state"]["files"]["last.pt"])
    assert holder["state"]["files"]["last.pt"].startswith(f"stages/{key}/runs/{holder['token']}/")
    assert not store.exists(f"stages/{key}/DONE")

    os.environ["U2RLE_LOCAL_CACHE"] = str(tmp_path / "other-node")  # another node, empty disk
    seen: list[int] = []
    t0 = time.monotonic()
    entry = StageCache(cache, lease_s=3).get_or_train(cfg, report=lambda rec, ck: seen.append(rec["epoch"]))
    assert entry.trained_here and seen == [2]  # took over once the lease expired, resumed at epoch 2
    assert entry.wait_s <= time.monotonic() - t0 and entry.wait_s < 30
    assert store.exists(f"stages/{key}/DONE") and not store.exists(f"stages/{key}.claim")
    assert len(json.loads(store.get_bytes(f"stages/{key}/metrics.json")[0])["epochs"]) == 2
    assert not [n for n in store.list(f"stages/{key}") if n.startswith("runs/") or n == "last.pt"]  # cleaned up
    trained = StageCache(cache).trained_epochs(key)  # epoch 1 by the dead node, epoch 2 here: none twice
    assert [(r["epoch"], r["pid"]) for r in trained] == [(1, proc.pid), (2, os.getpid())]


# --------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.long
def test_sweep_with_s3_storage_keeps_its_state_in_the_bucket(s3, tmp_path):
    import yaml
    from mlflow.tracking import MlflowClient

    shared = {"data": "synthetic:n=6,seed=11,val_size=3,test_size=3", "width": 128,
              "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
              "optim": {"epochs": 1, "batch_size": 3}, "workers": 0}
    space = tmp_path / "s3tiny.yaml"
    space.write_text(yaml.safe_dump({"trial": {"shared": shared, "overlays": 1},
                                     "space": {"merge.u_threshold": {"grid": [0.1, 0.3]}},
                                     "search": {"searcher": "grid", "num_samples": 1, "max_concurrent": 2},
                                     "resources": {"cpu": 1}}))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    run = tmp_path / "cwd"
    run.mkdir()
    out = subprocess.run([sys.executable, "-m", "u2rle.cli", "sweep", "--space", str(space), "--storage",
                          f"s3://{s3}/sweeps", "--name", "s3sweep", "--tracking-uri", uri, "--num-cpus", "2"],
                         capture_output=True, text=True, env=env, cwd=run, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert not (run / "s3:").exists() and not (ROOT / "s3:").exists()
    names = ObjectStore(s3, "sweeps/s3sweep").list()
    assert "tuner.pkl" in names and any(n.startswith("experiment_state-") for n in names)
    assert "u2rle_sweep.json" in names and "summary.json" in names
    assert len([n for n in names if n.startswith("cache/stages/") and n.endswith("/DONE")]) == 2
    assert len([n for n in names if n.startswith("cache/predictions/") and n.endswith(".npz")]) >= 1
    results = [n for n in names if n.startswith("trials/") and n.endswith("/result.json")]
    assert len(results) == 2
    # a trial's checkpoints are its stages' (Tune keeps no per-report checkpoint: a restarted
    # trial resumes from the stage cache), and they are in the bucket
    assert len([n for n in names if n.startswith("cache/stages/") and n.endswith("/best.pt")]) == 2
    summary = json.loads(ObjectStore(s3, "sweeps/s3sweep").get_bytes("summary.json")[0])
    assert summary["n_trials"] == 2 and summary["stage_trainings"] == 2 and summary["best_policy"]
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("s3tiny")
    children = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags.get("u2rle.role") == "trial"]
    assert len(children) == 2 and all(r.info.status == "FINISHED" for r in children)
    assert "metrics.json" in {a.path for a in client.list_artifacts(children[0].info.run_id)}
    # a finished sweep on the bucket can be resumed by name (it has nothing left to do)
    again = subprocess.run([sys.executable, "-m", "u2rle.cli", "sweep", "--resume", "s3sweep", "--storage",
                            f"s3://{s3}/sweeps", "--tracking-uri", uri, "--num-cpus", "2", "--no-test"],
                           capture_output=True, text=True, env=env, cwd=run, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    children = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags.get("u2rle.role") == "trial"]
    assert len(children) == 2


@pytest.mark.slow
@pytest.mark.long
def test_mlflow_server_keeps_artifacts_in_the_bucket(s3, tmp_path):
    from mlflow.tracking import MlflowClient

    from pipelines.mlflow_server import MlflowServer

    with MlflowServer(f"sqlite:///{tmp_path / 'm.db'}", f"s3://{s3}/mlartifacts",
                      log_path=tmp_path / "server.log") as srv:
        client = MlflowClient(srv.url)
        run = client.create_run(client.create_experiment("art"))
        f = tmp_path / "table.md"
        f.write_text("| a |\n")
        client.log_artifact(run.info.run_id, str(f))
        assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["table.md"]
    keys = ObjectStore(s3, "mlartifacts").list()
    assert [k for k in keys if k.endswith("/artifacts/table.md")], keys  # stored in the bucket, via the server
    assert not (tmp_path / "s3:").exists()
