"""A new local sqlite store from the cached empty schema: the same store MLflow would make."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.tracking import Tracker, _link_new, prepare_sqlite_store

REPO = Path(__file__).resolve().parent.parent


def _schema(db: Path) -> tuple[list[tuple], str]:
    """Every table and index with its definition's clauses as a set (MLflow's own migrations
    order a table's CHECK constraints differently from one process to the next)."""
    con = sqlite3.connect(db)
    try:
        tables = sorted((kind, name, tuple(sorted(line.strip().rstrip(",") for line in (sql or "").split("\n"))))
                        for kind, name, sql in con.execute(
                            "SELECT type, name, sql FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'"))
        (rev,) = con.execute("SELECT version_num FROM alembic_version").fetchone()
    finally:
        con.close()
    return tables, rev


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("U2RLE_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "u2rle" / "mlflow-schema"


def test_store_from_template_matches_mlflows_own(tmp_path, cache, monkeypatch):
    from mlflow.tracking import MlflowClient

    native = tmp_path / "native.db"
    MlflowClient(tracking_uri=f"sqlite:///{native}").get_experiment("0")
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    first, second = tmp_path / "a" / "m.db", tmp_path / "b" / "m.db"
    prepare_sqlite_store(f"sqlite:///{first}")  # builds the template, then copies it
    assert len(list(cache.glob("*.db"))) == 1
    prepare_sqlite_store(f"sqlite:///{second}")  # a copy of the template
    for db in (first, second):
        assert _schema(db) == _schema(native)
        con = sqlite3.connect(db)
        (loc,) = con.execute("SELECT artifact_location FROM experiments WHERE experiment_id = 0").fetchone()
        con.close()
        assert loc == str(work.resolve() / "mlruns" / "0")
    # MLflow opens it and works in it
    tracker = Tracker(f"sqlite:///{second}", "exp")
    run = tracker.start_run("r", {"k": "v"})
    tracker.log_metrics(run, {"objective": 1.5}, step=0)
    tracker.end_run(run)
    got = MlflowClient(tracking_uri=f"sqlite:///{second}").get_run(run)
    assert got.data.metrics["objective"] == 1.5 and got.info.status == "FINISHED"


def test_existing_store_is_left_alone(tmp_path, cache):
    db = tmp_path / "m.db"
    prepare_sqlite_store(f"sqlite:///{db}")
    con = sqlite3.connect(db)
    with con:
        con.execute("UPDATE experiments SET name = 'kept' WHERE experiment_id = 0")
    con.close()
    prepare_sqlite_store(f"sqlite:///{db}")
    con = sqlite3.connect(db)
    assert con.execute("SELECT name FROM experiments WHERE experiment_id = 0").fetchone() == ("kept",)
    con.close()


def test_copy_never_clobbers(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.write_bytes(b"template")
    dst.write_bytes(b"another process's store")
    assert _link_new(src, dst) is False
    assert dst.read_bytes() == b"another process's store"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dst", "src"]  # no temporary left behind
    dst.unlink()
    assert _link_new(src, dst) is True and dst.read_bytes() == b"template"



_OPEN_AT = """
import os, sys, time
uri, start = sys.argv[1], float(sys.argv[2])
while time.time() < start:  # every process leaves this loop within a millisecond of the others
    time.sleep(0.0005)
from pipelines.tracking import prepare_sqlite_store
prepare_sqlite_store(uri)
from mlflow.tracking import MlflowClient
client = MlflowClient(uri)
client.search_experiments()
print(os.getpid(), client.create_experiment(f"e{os.getpid()}"))
"""


@pytest.mark.long
@pytest.mark.parametrize("template", ["cold", "warm"])
def test_four_processes_open_one_new_store_at_the_same_moment(tmp_path, template, monkeypatch):
    """Plain MLflow clients started together on a new sqlite store fail (``duplicate column
    name: step``, ``table _alembic_tmp_... already exists``: 3 of 4 failed in each try here);
    every u2rle command prepares the store first, under its lock, so all four succeed: with the
    schema template still to be built (cold: four processes build it at once) or cached (warm)."""
    from mlflow.tracking import MlflowClient

    monkeypatch.setenv("U2RLE_CACHE_DIR", str(tmp_path / "cache"))
    if template == "warm":
        prepare_sqlite_store(f"sqlite:///{tmp_path / 'first.db'}")  # builds the template
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true", PYTHONPATH=str(REPO))
    uri = f"sqlite:///{tmp_path / 'new.db'}"
    start = time.time() + 8  # past every interpreter's start-up
    procs = [subprocess.Popen([sys.executable, "-c", _OPEN_AT, uri, str(start)], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    created = {}
    for p in procs:
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err[-3000:]
        pid, exp_id = out.split()
        created[exp_id] = f"e{pid}"
    got = {e.experiment_id: e.name for e in MlflowClient(uri).search_experiments()}
    assert got == {"0": "Default", **created}


def test_a_store_file_without_tables_is_initialised(tmp_path, cache):
    """An empty file (a client that died before creating the tables) is brought up under the lock."""
    from mlflow.tracking import MlflowClient

    db = tmp_path / "empty.db"
    db.touch()
    prepare_sqlite_store(f"sqlite:///{db}")
    assert _schema(db)[1] and MlflowClient(f"sqlite:///{db}").get_experiment("0").name == "Default"
