"""Shared fixtures.

The real ZInD sample is found by the same rule as ``tests/run.sh``: ``U2RLE_ZIND_SAMPLE``
when set, else ``<repo>/../shared/data/zind_sample``; tests that need it skip, saying
where they looked, only when that folder is absent.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DO_NOT_TRACK", "1")

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ZIND_SAMPLE = REPO_ROOT.parent / "shared" / "data" / "zind_sample"
# the shared trial config of the sweep tests: two stages that train in seconds
TINY_TRIAL = {
    "data": "synthetic:n=6,seed=11,val_size=3,test_size=3",
    "width": 128,
    "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
    "optim": {"epochs": 1, "batch_size": 3},
    "workers": 0,
}


@contextlib.contextmanager
def serving(cmd: list[str], port: int, log_path: Path, env: dict[str, str], timeout_s: float = 180,
            cwd: Path | None = None) -> Iterator[tuple[str, subprocess.Popen, float]]:
    """A model server ``cmd`` (listening on 127.0.0.1:``port``) in its own process group,
    output to ``log_path``; yields ``(url, process, start-up seconds)`` once ``/ping``
    answers 200, and stops the whole group afterwards (SIGTERM, then SIGKILL)."""
    t0 = time.perf_counter()
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=cwd)
    url = f"http://127.0.0.1:{port}"
    try:
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"{' '.join(cmd[:4])} exited with {proc.returncode}:\n"
                                     f"{log_path.read_text()[-3000:]}")
            if time.perf_counter() - t0 > timeout_s:
                raise AssertionError(f"no answer on {url}/ping after {timeout_s:g} s:\n{log_path.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(url + "/ping", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.25)
        yield url, proc, time.perf_counter() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def zind_sample_root() -> Path:
    """``$U2RLE_ZIND_SAMPLE`` if set (and not empty), else :data:`DEFAULT_ZIND_SAMPLE`."""
    env = os.environ.get("U2RLE_ZIND_SAMPLE")
    return Path(env) if env else DEFAULT_ZIND_SAMPLE


@pytest.fixture(scope="session")
def zind_root() -> Path:
    root = zind_sample_root()
    if not root.is_dir():
        how = "U2RLE_ZIND_SAMPLE" if os.environ.get("U2RLE_ZIND_SAMPLE") else "the default (U2RLE_ZIND_SAMPLE unset)"
        pytest.skip(f"ZInD sample not found at {root} ({how}); set U2RLE_ZIND_SAMPLE to a ZInD folder")
    return root


def tiny_train_config(tmp_data: str = "synthetic:n=8,seed=0,val_size=4,test_size=4", **kw):
    """A training config small enough for CPU tests (ResNet-18, small LSTM, 256 wide)."""
    import dataclasses

    from u2rle.model import ModelConfig
    from u2rle.train import OptimConfig, TrainConfig

    optim = dataclasses.replace(OptimConfig(), epochs=kw.pop("epochs", 1), batch_size=kw.pop("batch_size", 4),
                                lr=kw.pop("lr", 3e-4))
    model = ModelConfig(backbone="resnet18", compression=kw.pop("compression", "cphc"), rnn_hidden=32,
                        rnn_layers=1, dropout=kw.pop("dropout", 0.5))
    return TrainConfig(stage=kw.pop("stage", "initial"), data=tmp_data, width=kw.pop("width", 256), model=model,
                       optim=optim, workers=kw.pop("workers", 0), **kw)


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not a package: their
    folder goes on ``sys.path`` as it is for a script, for ``common``)."""
    import importlib.util
    import sys

    if str(REPO_ROOT / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO_ROOT / "benchmarks"))

    spec = importlib.util.spec_from_file_location(f"{name}_bench", REPO_ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def untrained_checkpoints(root: Path, width: int = 256) -> dict[str, Path]:
    """Untrained initial and refinement checkpoints of the tiny config (architecture and
    plumbing only), seeded: ``{"initial": path, "refine": path}``."""
    import torch

    from u2rle.model import build_model
    from u2rle.train import save_checkpoint

    out = {}
    for stage in ("initial", "refine"):
        torch.manual_seed(0)
        cfg = tiny_train_config("synthetic:n=6,seed=5,val_size=3,test_size=3", stage=stage, width=width)
        out[stage] = save_checkpoint(root / f"{stage}.pt", build_model(cfg.model), cfg)
    return out


@pytest.fixture
def tiny_config():
    return tiny_train_config
