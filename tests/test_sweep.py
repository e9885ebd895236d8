"""The sweep end to end on real Ray Tune, MLflow (sqlite and an HTTP server) and Optuna:
MLflow run layout, the stage cache, a failing trial, resume after a killed driver, and
a two-node Ray cluster on this machine."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import TINY_TRIAL

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
TINY = TINY_TRIAL


def _space(tmp_path: Path, name: str, space: dict, search: dict, **extra) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump({"trial": {"shared": TINY, "overlays": 1}, "space": space, "search": search,
                                 "resources": {"cpu": 1}, **extra}))
    return p


def _client(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(uri)


def _runs(uri: str, experiment: str):
    c = _client(uri)
    exp = c.get_experiment_by_name(experiment)
    return c, list(c.search_runs([exp.experiment_id], max_results=1000))


def _cli(*args: str, timeout: float = 600, **popen) -> subprocess.CompletedProcess:
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true")
    return subprocess.run([sys.executable, "-m", "u2rle.cli", *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=timeout, **popen)


def test_sweep_into_mlflow_with_a_failing_trial_and_the_stage_cache(tmp_path):
    from pipelines.sweep import run_sweep

    space = _space(tmp_path, "tiny", {"merge.u_threshold": {"grid": [0.1, 0.3]},
                                      "inject_failure": {"grid": [None, "refine"]}},
                   {"searcher": "grid", "num_samples": 1, "max_concurrent": 2})
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    res = run_sweep(space, tracking_uri=uri, storage=tmp_path / "sweeps", num_cpus=2)
    assert res.n_trials == 4 and res.n_errored == 2
    # four trials, two distinct stages: trials differing only in merge thresholds (or failing
    # after the initial stage) reuse the cached stages
    assert res.stage_trainings == 2

    client, runs = _runs(uri, "tiny")  # the experiment is named after the space file
    parents = [r for r in runs if r.data.tags.get("u2rle.role") == "sweep"]
    children = [r for r in runs if r.data.tags.get("u2rle.role") == "trial"]
    # the best policy is that of the finished trial with the lowest validation depth error
    # (the default objective), read back from what each trial logged
    finished = [r for r in children if r.info.status == "FINISHED"]
    assert sorted(r.data.metrics["merge/u_threshold"] for r in finished) == [0.1, 0.3]
    lowest = min(r.data.metrics["val/depth_err_mean"] for r in finished)
    argmin = {r.data.metrics["merge/u_threshold"] for r in finished if r.data.metrics["val/depth_err_mean"] == lowest}
    assert res.best_policy["u_threshold"] in argmin
    assert res.best_metrics["val/depth_err_mean"] == pytest.approx(lowest)
    assert len(parents) == 1 and len(children) == 4
    parent = parents[0]
    assert parent.info.status == "FINISHED"
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in children)
    assert sorted(r.info.status for r in children) == ["FAILED", "FAILED", "FINISHED", "FINISHED"]
    for r in children:
        if r.info.status == "FINISHED":
            m = r.data.metrics
            assert {"val/depth_err_mean", "val/iou2d", "val/iou3d", "val/area_err_m2", "objective",
                    "initial/val/depth_err_mean", "refine/train/loss"} <= set(m)
            assert {a.path for a in client.list_artifacts(r.info.run_id)} >= {
                "metrics.json", "depth_error.png", "policy_heatmap.png", "overlay_0.png"}
            assert r.data.params["refine.loss.nu"] == "5.0" and r.data.params["initial.model.backbone"] == "resnet18"
        else:
            assert "InjectedFailure" in r.data.tags["u2rle.error"]
            assert "val/depth_err_mean" not in r.data.metrics
    p = parent.data.params
    assert float(p["best.merge.u_threshold"]) == res.best_policy["u_threshold"]
    assert float(p["best.merge.distance_threshold"]) == res.best_policy["distance_threshold"]
    assert parent.data.tags["u2rle.best_trial_id"] == res.best_trial_id
    best_child = next(r for r in children if r.data.tags["u2rle.trial_id"] == res.best_trial_id)
    assert best_child.info.status == "FINISHED"  # best selection ignores the failed trials
    assert {"test/depth_err_mean", "test/iou2d", "val/depth_err_mean"} <= set(parent.data.metrics)
    assert parent.data.metrics["test/depth_err_mean"] == pytest.approx(res.test_metrics["test/depth_err_mean"])

    # the comparison page from what MLflow holds
    from pipelines.report import build_report

    html = build_report("tiny", uri, tmp_path / "report")
    text = html.read_text()
    assert res.best_trial_id in text and "data:image/png;base64," in text


def _terminated_in_saved_state(sweep_dir: Path) -> set[str]:
    """Trial ids that the experiment state saved in the storage marks TERMINATED."""
    out = set()
    for f in sweep_dir.glob("experiment_state-*.json"):
        try:
            data = json.loads(f.read_text())
        except (json.JSONDecodeError, OSError):
            continue  # being rewritten
        for trial_json, *_ in data.get("trial_data", []):
            t = json.loads(trial_json)
            if t.get("status") == "TERMINATED":
                out.add(t["trial_id"])
    return out


@pytest.mark.long
def test_resume_after_the_driver_is_killed(tmp_path):
    # five trials, one at a time, each training its own refinement stage
    space = _space(tmp_path, "resumable", {"refine.loss.nu": {"grid": [2.0, 3.0, 4.0, 5.0, 6.0]}},
                   {"searcher": "grid", "num_samples": 1, "max_concurrent": 1})
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    storage = tmp_path / "sweeps"
    args = ["sweep", "--space", str(space), "--tracking-uri", uri, "--storage", str(storage), "--name", "rs",
            "--num-cpus", "1", "--no-test"]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true")
    driver = subprocess.Popen([sys.executable, "-m", "u2rle.cli", *args], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    sweep_dir, trials = storage / "rs", storage / "rs" / "trials"
    try:
        deadline = time.monotonic() + 300
        while not _terminated_in_saved_state(sweep_dir):  # kill as soon as one finished trial is on record
            assert driver.poll() is None, "the sweep driver exited before it could be killed"
            assert time.monotonic() < deadline, "no finished trial was saved in time"
            time.sleep(0.2)
    finally:
        # the driver and what it started (its Ray instance's GCS, raylet and workers), not
        # other Ray instances on the machine (`ray stop` would stop them all)
        started = _descendants(driver.pid)
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
        _kill(started)
    saved = _terminated_in_saved_state(sweep_dir)
    finished_before = {p.parent.name: p.stat().st_mtime for p in trials.glob("*/result.json")}
    assert saved <= set(finished_before) and len(finished_before) < 5

    out = _cli("sweep", "--resume", "rs", "--storage", str(storage), "--tracking-uri", uri, "--num-cpus", "1",
               "--no-test")
    assert out.returncode == 0, out.stderr[-3000:]
    done = {p.parent.name: p.stat().st_mtime for p in trials.glob("*/result.json")}
    assert len(done) == 5
    for trial_id in saved:  # trials finished before the kill were not run again
        assert done[trial_id] == finished_before[trial_id]
    _, runs = _runs(uri, "resumable")
    parents = [r for r in runs if r.data.tags.get("u2rle.role") == "sweep"]
    children = [r for r in runs if r.data.tags.get("u2rle.role") == "trial"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    ids = [r.data.tags["u2rle.trial_id"] for r in children]
    assert len(ids) == len(set(ids)) == 5  # no duplicated MLflow runs
    assert all(r.info.status == "FINISHED" for r in children)
    # the stage cache kept the stages trained before the kill: 1 initial + 5 refinement stages
    assert len(list((sweep_dir / "cache" / "stages").glob("*/DONE"))) == 6


def _descendants(pid: int) -> list:
    import psutil

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _kill(procs: list) -> None:
    import psutil

    for p in procs:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(procs, timeout=30)


def _ray_processes(port: int) -> set[int]:
    """Processes of the Ray cluster whose GCS listens on ``port`` (found by their command lines)."""
    import psutil

    out = set()
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if "ray" in cmd and str(port) in cmd:
            out.add(p.info["pid"])
    return out


@pytest.fixture
def two_node_cluster():
    """A real multi-node Ray cluster on this machine: a head and one worker node. Torn
    down by stopping the processes it started (not `ray stop`, which would stop every Ray
    instance on the machine)."""
    import psutil

    from pipelines.mlflow_server import free_port

    port = free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    head = ["ray", "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=1",
            "--include-dashboard=false", "--disable-usage-stats"]
    worker = ["ray", "start", f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1", "--num-cpus=1",
              "--disable-usage-stats"]
    try:
        for cmd in (head, worker):
            r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=180)
            assert r.returncode == 0, r.stderr[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        procs = []
        for pid in _ray_processes(port):
            try:
                proc = psutil.Process(pid)
                procs += [proc, *proc.children(recursive=True)]
            except psutil.NoSuchProcess:
                pass
        _kill(procs)
        # `ray start --head` points later `ray.init()` calls at this cluster; `ray stop` removes it
        current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if current.is_file() and current.read_text().strip().endswith(f":{port}"):
            current.unlink()


@pytest.mark.long
def test_two_node_cluster_against_an_http_tracking_server(tmp_path, two_node_cluster):
    from pipelines.mlflow_server import MlflowServer

    space = _space(tmp_path, "cluster", {"merge.u_threshold": {"grid": [0.1, 0.3]}},
                   {"searcher": "grid", "num_samples": 1, "max_concurrent": 2})
    with MlflowServer(f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "artifacts",
                      log_path=tmp_path / "server.log") as server:
        assert server.url.startswith("http://127.0.0.1:")
        out = _cli("sweep", "--space", str(space), "--address", two_node_cluster, "--tracking-uri", server.url,
                   "--storage", str(tmp_path / "sweeps"), "--experiment", "cluster-test")
        assert out.returncode == 0, out.stderr[-3000:]
        client, runs = _runs(server.url, "cluster-test")
        children = [r for r in runs if r.data.tags.get("u2rle.role") == "trial"]
        parent = next(r for r in runs if r.data.tags.get("u2rle.role") == "sweep")
        assert len(children) == 2 and all(r.info.status == "FINISHED" for r in children)
        # one CPU per node and one CPU per trial: the two concurrent trials ran on both nodes
        assert len({r.data.tags["u2rle.node_id"] for r in children}) == 2
        assert "best.merge.u_threshold" in parent.data.params
        # artifacts went through the server (no shared file system needed for them)
        assert "metrics.json" in {a.path for a in client.list_artifacts(children[0].info.run_id)}

        # a tracking server nobody can reach is refused before anything starts
        from pipelines.mlflow_server import free_port

        bad = _cli("sweep", "--space", str(space), "--address", two_node_cluster, "--tracking-uri",
                   f"http://127.0.0.1:{free_port()}", "--storage", str(tmp_path / "sweeps"), timeout=120)
        assert bad.returncode == 2
        assert "does not answer" in bad.stderr and "mlflow-server" in bad.stderr


def test_unreadable_space_is_a_clear_error(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("trial: {shared: {optim: {lrr: 1}}}\n")
    out = _cli("sweep", "--space", str(bad), "--storage", str(tmp_path), timeout=120)
    assert out.returncode == 2
    assert "broken.yaml" in out.stderr and "lrr" in out.stderr


@pytest.mark.long
def test_summary_json_written(tmp_path):
    """`u2rle sweep` on the shipped debug space (the README's main command, scaled down).

    Long suite: the main command itself runs the same sweep before the tests in CI."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = _cli("sweep", "--space", str(ROOT / "search_spaces" / "debug.yaml"), "--tracking-uri", uri,
               "--storage", str(tmp_path / "sweeps"), "--num-samples", "2", "--set", "shared.optim.epochs=1",
               "--set", "shared.data=synthetic:n=6,seed=0,val_size=3,test_size=3")
    assert out.returncode == 0, out.stderr[-3000:]
    # a compact console: u2rle's table (a row per trial event) and the summary; no Ray
    # tables, no trial logs, no repeated experiment-state warnings
    from pipelines.progress import HEADER

    lines = out.stdout.splitlines()
    assert HEADER in lines and "snapshotting" not in out.stdout + out.stderr
    rows = [ln for ln in lines[lines.index(HEADER) + 1:] if ln.split()[1:2] and ln.split()[1] in
            ("RUNNING", "TERMINATED", "ERROR", "STOPPED")]
    assert sum(r.split()[1] == "TERMINATED" for r in rows) == 2
    # header, rows, the summary (5 lines) and the registered model's line
    assert len(lines) <= len(rows) + 7 and len(out.stderr.splitlines()) <= 5, out.stdout + out.stderr
    assert "Trial status" not in out.stdout and "(tune_trial pid=" not in out.stdout + out.stderr
    (summary,) = list((tmp_path / "sweeps").glob("*/summary.json"))
    data = json.loads(summary.read_text())
    assert data["n_trials"] == 2 and data["n_errored"] == 0 and data["best_policy"]
    # the objective the trials' merges were chosen on, as the space resolves it
    from pipelines.space import load_space

    space = load_space(ROOT / "search_spaces" / "debug.yaml")
    assert (data["objective"], data["mode"]) == (space.objective().name, space.mode())
    _, runs = _runs(uri, "debug")
    assert {r.data.tags["u2rle.role"] for r in runs} == {"sweep", "trial"}


@pytest.mark.long
def test_asha_stopped_trials_end_finished_and_tagged(tmp_path):
    from pipelines.sweep import run_sweep

    # one good learning rate first, then hopeless ones: ASHA stops some of those at its first rung
    space = _space(tmp_path, "asha", {"shared.optim.lr": {"grid": [3e-3, 1e-7, 2e-7, 3e-7]}},
                   {"searcher": "grid", "num_samples": 1, "max_concurrent": 1,
                    "scheduler": {"type": "asha", "grace_period": 1, "reduction_factor": 2, "max_t": 5}})
    space.write_text(space.read_text().replace("epochs: 1", "epochs: 2"))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    res = run_sweep(space, tracking_uri=uri, storage=tmp_path / "sweeps", num_cpus=2, evaluate_test=False)
    _, runs = _runs(uri, "asha")
    children = [r for r in runs if r.data.tags.get("u2rle.role") == "trial"]
    assert len(children) == 4 and all(r.info.status == "FINISHED" for r in children)  # none left RUNNING
    stopped = [r for r in children if r.data.tags.get("u2rle.stopped_early") == "true"]
    assert stopped, "ASHA stopped no trial"
    assert all("val/depth_err_mean" not in r.data.metrics for r in stopped)
    assert all(float(r.data.params["sampled.shared.optim.lr"]) < 1e-6 for r in stopped)
    best = next(r for r in children if r.data.tags["u2rle.trial_id"] == res.best_trial_id)
    assert "u2rle.stopped_early" not in best.data.tags  # selection uses finished merges only


def test_local_ray_polls_its_sockets_fast_with_the_same_budget(monkeypatch):
    """A local instance starts with 100 ms socket polling (Ray's 10 s budget kept); a value
    the user set wins; connecting to a running cluster (``--address``) sets nothing."""
    import ray

    import pipelines.sweep as sweep

    seen: list[dict] = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: seen.append({**kw, "env": dict(os.environ)}))
    for key in sweep.LOCAL_RAY_ENV:  # recorded, so that what _init_ray sets is undone after the test
        monkeypatch.setenv(key, "unset")
        monkeypatch.delenv(key)
    assert sweep._init_ray("127.0.0.1:6379", None) is False
    assert not any(k in seen[-1]["env"] for k in sweep.LOCAL_RAY_ENV)

    assert sweep._init_ray(None, 2) is True
    env = seen[-1]["env"]
    timeout_ms = int(env["RAY_raylet_client_connect_timeout_milliseconds"])
    attempts = int(env["RAY_raylet_client_num_connect_attempts"])
    assert timeout_ms == 100 and timeout_ms * attempts == 10 * 1000  # Ray's default: 10 x 1000 ms
    assert seen[-1]["num_cpus"] == 2 and seen[-1]["include_dashboard"] is False

    monkeypatch.setenv("RAY_raylet_client_connect_timeout_milliseconds", "2000")
    sweep._init_ray(None, 2)
    assert seen[-1]["env"]["RAY_raylet_client_connect_timeout_milliseconds"] == "2000"
