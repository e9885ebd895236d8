"""Faults with real processes: signals to a running sweep and to the MLflow server command,
tracking-server outages (shorter and longer than MLflow's retries), and untrusted files."""

from __future__ import annotations

import os
import pickle
import re
import shlex
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pipelines.mlflow_server import MlflowServer, free_port

from .conftest import TINY_TRIAL
from .test_storage import s3, s3_server  # noqa: F401 - the real local S3 server (fixtures)

ROOT = Path(__file__).resolve().parent.parent
TINY = {**TINY_TRIAL, "optim": {"epochs": 2, "batch_size": 3}}  # two epochs: a run to interrupt


def _space(tmp_path: Path, name: str, nus: list[float]) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump({"trial": {"shared": TINY, "overlays": 0},
                                 "space": {"refine.loss.nu": {"grid": nus}},
                                 "search": {"searcher": "grid", "num_samples": 1, "max_concurrent": 1},
                                 "resources": {"cpu": 1}}))
    return p


def _env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true",
                **extra)


def _popen(args: list[str], env: dict[str, str], cwd: Path, log: Path) -> subprocess.Popen:
    fh = open(log, "w")  # noqa: SIM115 - closed with the process
    return subprocess.Popen([sys.executable, "-m", "u2rle.cli", *args], env=env, cwd=cwd, stdout=fh,
                            stderr=subprocess.STDOUT, start_new_session=True, text=True)


def _runs(uri: str, experiment: str):
    from mlflow.tracking import MlflowClient

    from pipelines.tracking import prepare_sqlite_store

    prepare_sqlite_store(uri)  # waits on the store's lock while the driver creates it, never races it
    c = MlflowClient(uri)
    exp = c.get_experiment_by_name(experiment)
    return (c, []) if exp is None else (c, list(c.search_runs([exp.experiment_id], max_results=1000)))


def _wait(cond, what: str, timeout: float = 240, proc: subprocess.Popen | None = None, log: Path | None = None):
    deadline = time.monotonic() + timeout
    while True:
        try:
            got = cond()
        except Exception:  # noqa: BLE001 - the store may be busy or not created yet
            got = None
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited ({proc.returncode}) while waiting for {what}:\n"
                                 + (log.read_text()[-3000:] if log else ""))
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.5)


def _trial_running_with_an_epoch(uri: str, experiment: str):
    _, runs = _runs(uri, experiment)
    return [r for r in runs if r.data.tags.get("u2rle.role") == "trial" and r.info.status == "RUNNING"
            and "initial/epoch" in r.data.metrics]


def _resume_args(output: str) -> list[str]:
    m = re.search(r"Resume with:\n\s+(u2rle sweep --resume .+)", output)
    assert m, output[-3000:]
    cmd = shlex.split(m.group(1))
    assert cmd[:3] == ["u2rle", "sweep", "--resume"]
    return cmd[1:]


def _children(uri: str, experiment: str):
    _, runs = _runs(uri, experiment)
    parents = [r for r in runs if r.data.tags.get("u2rle.role") == "sweep"]
    children = [r for r in runs if r.data.tags.get("u2rle.role") == "trial"]
    return parents, children


# --------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------
def _descendants(pid: int) -> set[int]:
    """Process ids below ``pid`` (from /proc)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_stops_the_sweep_ends_runs_killed_and_resume_completes_them(tmp_path, signum):
    space = _space(tmp_path, "sig", [2.0, 3.0, 4.0])
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    storage = tmp_path / "sweeps"
    log = tmp_path / "driver.log"
    driver = _popen(["sweep", "--space", str(space), "--tracking-uri", uri, "--storage", str(storage), "--name",
                     "sig", "--num-cpus", "1", "--no-test"], _env(), tmp_path, log)
    try:
        _wait(lambda: _trial_running_with_an_epoch(uri, "sig"), "a trial in progress", proc=driver, log=log)
        started = _descendants(driver.pid)  # Ray's processes and the trial's worker
        assert started
        driver.send_signal(signum)
        rc = driver.wait(timeout=120)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    out = log.read_text()
    assert rc == 128 + signum, out[-3000:]
    assert f"stopped by {signal.Signals(signum).name}" in out
    args = _resume_args(out)
    assert args == ["sweep", "--resume", "sig", "--storage", str(storage.resolve()), "--tracking-uri", uri]
    _wait(lambda: not [p for p in started if _alive(p)], "the sweep's processes to exit", timeout=60)
    parents, children = _children(uri, "sig")
    assert [p.info.status for p in parents] == ["KILLED"]
    assert "RUNNING" not in {c.info.status for c in children}
    assert "KILLED" in {c.info.status for c in children}

    r = subprocess.run([sys.executable, "-m", "u2rle.cli", *args, "--num-cpus", "1"], env=_env(), cwd=tmp_path,
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    parents, children = _children(uri, "sig")
    assert [p.info.status for p in parents] == ["FINISHED"]
    ids = [c.data.tags["u2rle.trial_id"] for c in children]
    assert len(ids) == len(set(ids)) == 3  # the killed runs were re-opened, not duplicated
    assert all(c.info.status == "FINISHED" for c in children)
    assert all("val/depth_err_mean" in c.data.metrics for c in children)


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp) listening on ``port``."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _, state = line.split()[1:4]
            addr, p = local.rsplit(":", 1)
            if int(p, 16) == port and state == "0A":
                out.append(addr)
    return out


@pytest.mark.slow
@pytest.mark.long
def test_sigterm_to_mlflow_server_command_stops_its_server(tmp_path):
    port = free_port()
    log = tmp_path / "server.log"
    cmd = _popen(["mlflow-server", "--backend-store-uri", f"sqlite:///{tmp_path / 'm.db'}",
                  "--artifacts-destination", str(tmp_path / "art"), "--port", str(port)], _env(), tmp_path, log)
    try:
        line = _wait(lambda: re.search(r"at (http://\S+) \(pid (\d+);", log.read_text()), "the server", proc=cmd,
                     log=log)
        assert line.group(1) == f"http://127.0.0.1:{port}"
        server_pid = int(line.group(2))
        assert _alive(server_pid)
        assert _listening(port) == ["0100007F"]  # loopback only
        cmd.send_signal(signal.SIGTERM)
        assert cmd.wait(timeout=60) == 0
    finally:
        if cmd.poll() is None:
            os.killpg(cmd.pid, signal.SIGKILL)
    _wait(lambda: not _alive(server_pid), "the MLflow server to exit", timeout=30)
    assert not _listening(port)  # the port is free again


# --------------------------------------------------------------------------------------
# Tracking server outages
# --------------------------------------------------------------------------------------
def _server(tmp_path: Path, port: int) -> MlflowServer:
    return MlflowServer(f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "artifacts", port=port,
                        log_path=tmp_path / "server.log")


def _received(db: Path, run_id: str, key: str) -> list[float]:
    """A metric's values in the order the server wrote them into its store (sqlite's rowid is
    the insertion order), not the order of the timestamps the client attached."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [v for (v,) in con.execute("SELECT value FROM metrics WHERE run_uuid = ? AND key = ? ORDER BY rowid",
                                          (run_id, key))]
    finally:
        con.close()


def _assert_complete(url: str, experiment: str, n: int, restarted: bool = False, db: Path | None = None) -> None:
    """Every run ended FINISHED once, with every per-epoch and final metric, in order
    (``restarted``: trials stopped by the sweep's stop ran again and replayed their
    cached epochs, so an epoch may be logged twice, never missing). With ``db`` (the
    server's store) the order is the order the server received them."""
    client, _ = _runs(url, experiment)
    parents, children = _children(url, experiment)
    assert [p.info.status for p in parents] == ["FINISHED"]
    ids = [c.data.tags["u2rle.trial_id"] for c in children]
    assert len(ids) == len(set(ids)) == n
    for c in children:
        assert c.info.status == "FINISHED", c.data.tags
        for stage in ("initial", "refine"):
            hist = sorted(client.get_metric_history(c.info.run_id, f"{stage}/epoch"), key=lambda m: m.step)
            values = [m.value for m in hist]
            if restarted:
                assert set(values) == {1.0, 2.0}, values  # every epoch of both stages arrived
                assert all(b == a + 1 or b == 1.0 for a, b in zip(values, values[1:], strict=False)), values
            else:
                assert values == [1.0, 2.0]
            stamps = [m.timestamp for m in hist]
            assert stamps == sorted(stamps)  # the client's timestamps kept through the replay
            if db is not None:  # and what the server received, in the order it received it
                got = _received(db, c.info.run_id, f"{stage}/epoch")
                if restarted:
                    assert set(got) == {1.0, 2.0}, got
                    assert all(b == a + 1 or b == 1.0 for a, b in zip(got, got[1:], strict=False)), got
                else:
                    assert got == [1.0, 2.0], got
        assert "val/depth_err_mean" in c.data.metrics and "merge/u_threshold" in c.data.metrics
        assert c.data.params["sampled.refine.loss.nu"] in ("2.0", "3.0")


@pytest.mark.slow
@pytest.mark.long
def test_a_30s_tracking_outage_is_carried_by_the_client_retries(tmp_path):
    port = free_port()
    space = _space(tmp_path, "outage30", [2.0, 3.0])
    log = tmp_path / "driver.log"
    srv = _server(tmp_path, port).start()
    driver = None
    try:
        # MLflow's default number of retries; a backoff factor of 1 (default 2) only shortens the
        # wait between the server's return and the client's next try
        driver = _popen(["sweep", "--space", str(space), "--tracking-uri", srv.url, "--storage",
                         str(tmp_path / "sweeps"), "--name", "o30", "--num-cpus", "1", "--no-test"],
                        _env(MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR="1"), tmp_path, log)
        _wait(lambda: _trial_running_with_an_epoch(srv.url, "outage30"), "a trial in progress", proc=driver,
              log=log)
        srv.stop()
        time.sleep(30)
        srv = _server(tmp_path, port).start()  # same port, same store
        assert driver.wait(timeout=400) == 0, log.read_text()[-3000:]
    finally:
        if driver is not None and driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
        srv.stop()
    srv = _server(tmp_path, port).start()
    try:
        _assert_complete(srv.url, "outage30", 2, db=tmp_path / "server.db")
    finally:
        srv.stop()


@pytest.mark.slow
@pytest.mark.long
def test_the_server_returns_while_the_sweep_runs_and_the_journal_is_replayed_in_order(tmp_path):
    """An outage past the client's retries but within the deadline: calls are journaled while
    trials keep training, and when the server answers again (the sweep still running) the
    journal goes first, in order: the server's own store holds each metric in step order."""
    port = free_port()
    space = _space(tmp_path, "midsweep", [2.0, 3.0])
    log = tmp_path / "driver.log"
    env = _env(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT="3")
    srv = _server(tmp_path, port).start()
    driver = None
    try:
        driver = _popen(["sweep", "--space", str(space), "--tracking-uri", srv.url, "--storage",
                         str(tmp_path / "sweeps"), "--name", "mid", "--num-cpus", "1", "--no-test",
                         "--tracking-deadline", "600"], env, tmp_path, log)
        _wait(lambda: _trial_running_with_an_epoch(srv.url, "midsweep"), "a trial in progress", proc=driver,
              log=log)
        srv.stop()
        _wait(lambda: "queueing in" in log.read_text(), "the driver to journal a call", timeout=120, proc=driver,
              log=log)
        srv = _server(tmp_path, port).start()  # back while trials still train
        assert driver.poll() is None, "the sweep ended before the server came back: the test proves nothing"
        assert driver.wait(timeout=400) == 0, log.read_text()[-3000:]
    finally:
        if driver is not None and driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
        srv.stop()
    out = log.read_text()
    assert re.search(r"answers again: replayed [1-9]\d* queued calls", out), out[-3000:]
    assert not (tmp_path / "sweeps" / "mid" / "tracking_queue" / "ops.jsonl").read_text().strip()
    srv = _server(tmp_path, port).start()
    try:
        _assert_complete(srv.url, "midsweep", 2, db=tmp_path / "server.db")
    finally:
        srv.stop()


@pytest.mark.slow
@pytest.mark.long
def test_an_outage_past_the_retry_budget_is_queued_stopped_at_the_deadline_and_resumed(tmp_path):
    port = free_port()
    space = _space(tmp_path, "outagelong", [2.0, 3.0])
    log = tmp_path / "driver.log"
    # MLflow's own retries cut to one quick try, so the outage outlasts them at once
    env = _env(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT="3")
    storage = tmp_path / "sweeps"
    srv = _server(tmp_path, port).start()
    driver = None
    try:
        driver = _popen(["sweep", "--space", str(space), "--tracking-uri", srv.url, "--storage", str(storage),
                         "--name", "olong", "--num-cpus", "1", "--no-test", "--tracking-deadline", "20"], env,
                        tmp_path, log)
        _wait(lambda: _trial_running_with_an_epoch(srv.url, "outagelong"), "a trial in progress", proc=driver,
              log=log)
        srv.stop()
        rc = driver.wait(timeout=300)
    finally:
        if driver is not None and driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
        srv.stop()
    out = log.read_text()
    assert rc == 75, out[-3000:]
    assert "did not answer for more than 20 s" in out and "queued" in out
    queue = storage / "olong" / "tracking_queue" / "ops.jsonl"
    assert queue.is_file() and queue.read_text().strip()  # what could not be sent is on disk
    args = _resume_args(out)
    srv = _server(tmp_path, port).start()  # the server is back (same port, same store)
    try:
        r = subprocess.run([sys.executable, "-m", "u2rle.cli", *args, "--num-cpus", "1"], env=env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=400)
        assert r.returncode == 0, r.stderr[-3000:]
        assert "replaying" in r.stderr
        _assert_complete(srv.url, "outagelong", 2, restarted=True, db=tmp_path / "server.db")
        assert not queue.read_text().strip()  # everything was sent
    finally:
        srv.stop()


# --------------------------------------------------------------------------------------
# Untrusted files
# --------------------------------------------------------------------------------------
class _Payload:
    """Unpickling this runs a command (what a hostile file would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def test_files_that_try_to_run_code_are_refused(tmp_path):
    import torch

    from pipelines.space import load_space
    from u2rle.config import ConfigError, load_yaml
    from u2rle.predict import load_policy
    from u2rle.train import load_checkpoint

    marker = tmp_path / "pwned"
    # a YAML space file with a tag that would construct a Python object
    space = tmp_path / "evil.yaml"
    space.write_text(f"trial: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ConfigError, match=r"evil\.yaml.*refused.*python/object"):
        load_space(space)
    with pytest.raises(ConfigError, match="refused"):
        load_yaml(space)
    # a merge-policy "JSON" that is a pickle
    policy = tmp_path / "policy.json"
    policy.write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError, match=r"policy\.json: cannot read merge policy"):
        load_policy(policy)
    # a checkpoint whose pickle runs a command: weights_only=True refuses it
    ckpt = tmp_path / "evil.pt"
    torch.save({"state_dict": {}, "model_config": {}, "extra": _Payload(marker)}, ckpt)
    with pytest.raises(ValueError, match=r"evil\.pt: not a loadable u2rle checkpoint"):
        load_checkpoint(ckpt)
    assert not marker.exists()  # nothing ran
    # and the command line says so
    r = subprocess.run([sys.executable, "-m", "u2rle.cli", "sweep", "--space", str(space), "--storage",
                        str(tmp_path / "s")], env=_env(), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "refused" in r.stderr and not marker.exists()


def test_no_unsafe_loader_and_servers_on_loopback_in_the_code():
    """Every ``torch.load`` passes ``weights_only=True``; no pickle / yaml.load / unsafe_load /
    allow_pickle=True; the MLflow server and the CLI default to 127.0.0.1."""
    bad = []
    for folder in ("u2rle", "pipelines", "benchmarks"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            text = f.read_text()
            for m in re.finditer(r"torch\.load\(([^)]*)\)", text):
                if "weights_only=True" not in m.group(1):
                    bad.append(f"{f.relative_to(ROOT)}: {m.group(0)}")
            for pat in (r"\bpickle\.loads?\(", r"\byaml\.load\(", r"unsafe_load", r"allow_pickle=True",
                        r"\bcloudpickle\.loads?\(", r"\bdill\.loads?\(", r"yaml\.(Unsafe|Full)?Loader\b"):
                bad += [f"{f.relative_to(ROOT)}: {m.group(0)}" for m in re.finditer(pat, text)]
            for m in re.finditer(r"""(host|--host)["']?\s*[,=]\s*(default=)?["']0\.0\.0\.0["']""", text):
                bad.append(f"{f.relative_to(ROOT)}: binds all interfaces by default: {m.group(0)}")
    assert not bad, "\n".join(bad)
    assert MlflowServer("sqlite:///x.db", "a").host == "127.0.0.1"
    import argparse

    from pipelines.cli import add_pipeline_commands

    parser = argparse.ArgumentParser()
    add_pipeline_commands(parser.add_subparsers(dest="command"))
    assert parser.parse_args(["mlflow-server"]).host == "127.0.0.1"


# --------------------------------------------------------------------------------------
# A worker node dies mid-trial; two sweeps share one stage cache
# --------------------------------------------------------------------------------------
def _epochs_trained(cache_root: Path) -> dict[str, list[tuple[int, int]]]:
    """Per stage entry: (epoch, pid) of every epoch actually trained (cache hits add none)."""
    import json

    out = {}
    for f in sorted((cache_root / "stages").glob("*/trained_epochs.jsonl")):
        out[f.parent.name] = [(r["epoch"], r["pid"]) for r in map(json.loads, f.read_text().splitlines())]
    return out


@pytest.mark.slow
@pytest.mark.long
def test_worker_node_dies_mid_trial_and_the_retry_resumes_from_its_last_epoch(tmp_path):
    import threading

    import ray
    from ray.cluster_utils import Cluster

    from pipelines.sweep import run_sweep

    space = _space(tmp_path, "nodedeath", [2.0, 3.0])
    data = yaml.safe_load(space.read_text())
    data["trial"]["refine"] = {"optim": {"epochs": 3}}
    data["search"]["max_concurrent"] = 2
    data["failure"] = {"max_failures": 2}
    space.write_text(yaml.safe_dump(data))
    storage = tmp_path / "sweeps"
    cache = storage / "nd" / "cache"
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = cluster.add_node(num_cpus=1)
    removed: list[int] = []
    stop = threading.Event()

    def remove_worker_mid_refinement() -> None:
        raylet = worker.all_processes["raylet"][0].process.pid
        while not stop.wait(0.3):
            on_worker = _descendants(raylet)
            for stage, rows in _epochs_trained(cache).items():
                if stage.startswith("refine-") and rows and rows[-1][1] in on_worker:
                    removed.append(rows[-1][1])
                    cluster.remove_node(worker, allow_graceful=False)
                    return

    killer = threading.Thread(target=remove_worker_mid_refinement, daemon=True)
    try:
        ray.init(address=cluster.address)
        killer.start()
        res = run_sweep(space, tracking_uri=uri, storage=storage, name="nd", address=cluster.address,
                        evaluate_test=False)
    finally:
        stop.set()
        killer.join(timeout=30)
        ray.shutdown()
        cluster.shutdown()
    assert removed, "the worker node was never removed mid-trial"
    assert res.n_trials == 2 and res.n_errored == 0
    parents, children = _children(uri, "nodedeath")
    ids = [c.data.tags["u2rle.trial_id"] for c in children]
    assert len(ids) == len(set(ids)) == 2 and all(c.info.status == "FINISHED" for c in children)
    trained = _epochs_trained(cache)
    # one shared initial stage (2 epochs) and two refinement stages (3 epochs each), every
    # epoch trained exactly once: the retried trial took the initial stage from the cache and
    # resumed its refinement after the last epoch the dead node finished
    assert sorted(len(v) for v in trained.values()) == [2, 3, 3]
    assert sum(len(v) for v in trained.values()) == 8
    for rows in trained.values():
        assert [e for e, _ in rows] == list(range(1, len(rows) + 1))
    # one stage was begun on the dead node and ended elsewhere (the dead trial process, reused
    # by Tune, may have trained an earlier stage whole)
    split = [rows for rows in trained.values() if len({p for _, p in rows}) == 2]
    assert len(split) == 1 and removed[0] in {p for _, p in split[0]}


@pytest.mark.slow
@pytest.mark.long
def test_two_sweeps_share_one_stage_cache_on_s3_and_train_each_stage_once(tmp_path, s3):  # noqa: F811
    from pipelines.stage_cache import StageCache

    # both sweeps: the same initial stage; refinement nu=2 in both, nu=3 only in the second
    a = _space(tmp_path, "share_a", [2.0])
    b = _space(tmp_path, "share_b", [2.0, 3.0])
    for p in (a, b):
        p.write_text(p.read_text().replace("epochs: 2", "epochs: 1"))
    cache = f"s3://{s3}/shared-cache"
    env = _env()
    procs = []
    for space, name in ((a, "sa"), (b, "sb")):
        log = tmp_path / f"{name}.log"
        procs.append((_popen(["sweep", "--space", str(space), "--storage", f"s3://{s3}/sweeps", "--name", name,
                              "--stage-cache", cache, "--tracking-uri", f"sqlite:///{tmp_path / (name + '.db')}",
                              "--num-cpus", "1", "--no-test"], env, tmp_path, log), log))
    for proc, log in procs:
        assert proc.wait(timeout=400) == 0, log.read_text()[-3000:]
    sc = StageCache(cache)
    keys = sc.done_keys()
    assert len(keys) == 3  # initial, refine nu=2, refine nu=3
    for key in keys:
        assert [r["epoch"] for r in sc.trained_epochs(key)] == [1], key  # trained once, by one sweep


def test_outage_journal_survives_a_restart_and_keeps_order(tmp_path):
    from pipelines.tracking import OutageQueue

    q = OutageQueue(tmp_path / "q")
    q.append("start_run", ["t1", {}, None, {}, "pending-1"])
    q.append("log_metrics", ["pending-1", [["objective", 0.5, 1000, 1]]])
    q.append("end_run", ["pending-1", "FINISHED", 2000])
    q.mark_done(0)
    q.alias("pending-1", "abc123")
    with open(q.ops_path, "a") as fh:
        fh.write('{"seq": 3, "op": "set_ta')  # a crash in the middle of a write
    again = OutageQueue(tmp_path / "q")  # what a restarted driver reads
    assert [(seq, op) for seq, op, _ in again.entries()] == [(1, "log_metrics"), (2, "end_run")]
    assert again.resolve("pending-1") == "abc123" and again.resolve("other") == "other"
    again.mark_done(1)
    again.mark_done(2)
    assert len(again) == 0 and again.ops_path.read_text() == ""
    again.append("set_tags", ["abc123", {"a": "b"}])
    assert OutageQueue(tmp_path / "q").entries() == [(3, "set_tags", ["abc123", {"a": "b"}])]


# --------------------------------------------------------------------------------------
# One store, many processes
# --------------------------------------------------------------------------------------
def _health(port: int) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.long
def test_two_mlflow_servers_started_together_on_one_new_store_both_answer(tmp_path):
    uri = f"sqlite:///{tmp_path / 'NEW.db'}"
    ports = [free_port(), free_port()]
    cmds = [_popen(["mlflow-server", "--backend-store-uri", uri, "--port", str(p), "--artifacts-destination",
                    str(tmp_path / f"art{p}")], _env(), tmp_path, tmp_path / f"server{p}.log") for p in ports]
    try:
        for p, cmd in zip(ports, cmds, strict=True):
            _wait(lambda p=p: _health(p), f"the server on port {p}", timeout=180, proc=cmd,
                  log=tmp_path / f"server{p}.log")
    finally:
        for cmd in cmds:
            if cmd.poll() is None:
                cmd.send_signal(signal.SIGTERM)
        for cmd in cmds:
            try:
                cmd.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(cmd.pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize("n", [2, 4])
def test_sweeps_started_together_on_one_new_store_all_finish(tmp_path, n):
    """The issue's command, n times at once on one new store (its own --storage and --experiment each)."""
    uri = f"sqlite:///{tmp_path / 'NEW.db'}"
    procs = [_popen(["sweep", "--trial-fn", "pipelines.stub_trial:stub_trial", "--space",
                     str(ROOT / "search_spaces" / "debug.yaml"), "--tracking-uri", uri, "--storage",
                     str(tmp_path / f"sweeps{i}"), "--experiment", f"exp{i}"], _env(), tmp_path,
                    tmp_path / f"sweep{i}.log") for i in range(n)]
    try:
        for i, p in enumerate(procs):
            rc = p.wait(timeout=600)
            assert rc == 0, (tmp_path / f"sweep{i}.log").read_text()[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    for i in range(n):
        parents, children = _children(uri, f"exp{i}")
        assert [r.info.status for r in parents] == ["FINISHED"], i
        assert children and all(c.info.status == "FINISHED" for c in children)
