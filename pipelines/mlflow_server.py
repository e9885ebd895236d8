"""Start and stop a real MLflow tracking server (loopback by default).

    u2rle mlflow-server --backend-store-uri sqlite:///runs/sweeps/mlflow.db --port 5000

The server runs as its own process group with one worker and job execution disabled
(otherwise it forks ~8 extra workers), serving artifacts itself so that remote clients
need no shared file system for them; ``--artifacts-destination s3://BUCKET/PREFIX`` puts
them in an object store (credentials from the server's ``AWS_*`` environment). It binds
127.0.0.1 unless given another host. ``stop()`` sends SIGTERM to the group (SIGKILL after
``timeout_s``); ``u2rle mlflow-server`` calls it on Ctrl-C and on SIGTERM.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

__all__ = ["MlflowServer", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class MlflowServer:
    """``with MlflowServer(backend_uri, artifacts_dir) as srv: ... srv.url``"""

    def __init__(self, backend_store_uri: str, artifacts_destination: str | Path, host: str = "127.0.0.1",
                 port: int | None = None, startup_timeout_s: float = 90.0, log_path: str | Path | None = None) -> None:
        self.backend_store_uri = backend_store_uri
        # a folder, or an object-store URI (s3://...) handed to the server as it is
        dest = str(artifacts_destination)
        self.artifacts_destination: str | Path = dest if "://" in dest else Path(dest).resolve()
        self.host = host
        self.port = port or free_port(host)
        self.startup_timeout_s = startup_timeout_s
        self.log_path = Path(log_path) if log_path else None
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> MlflowServer:
        # the store is created (or upgraded) here, once, under its lock: a server that creates a
        # new sqlite store itself races any other process opening it
        from pipelines.tracking import prepare_sqlite_store

        prepare_sqlite_store(self.backend_store_uri)
        if isinstance(self.artifacts_destination, Path):
            self.artifacts_destination.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false", MLFLOW_DISABLE_TELEMETRY="true")
        cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", self.backend_store_uri,
               "--artifacts-destination", str(self.artifacts_destination), "--serve-artifacts",
               "--host", self.host, "--port", str(self.port), "--workers", "1"]
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + self.startup_timeout_s
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"mlflow server exited with code {self.proc.returncode} "
                                       f"(see {self.log_path or 'its output'})")
                if self._healthy():
                    return self
                time.sleep(0.5)
        except BaseException:  # e.g. Ctrl-C / SIGTERM while it starts: stop it, it is in its own session
            self.stop()
            raise
        self.stop()
        raise TimeoutError(f"mlflow server did not answer on {self.url} within {self.startup_timeout_s:.0f}s")

    def _healthy(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.url}/health", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def __enter__(self) -> MlflowServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
