"""The two commands of a fresh machine: scripts/setup_env.sh (create or reuse the
environment, idempotently) and tests/run.sh (finds the environment itself, PYTHON=
override, pytest's exit code kept). Checked through the scripts' dry run and stand-in
interpreters: nothing is installed."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _setup(venv: Path, **env: str) -> subprocess.CompletedProcess:
    full = dict(os.environ, U2RLE_VENV=str(venv), U2RLE_SETUP_DRY_RUN="1", **env)
    full.pop("U2RLE_TORCH", None)
    return subprocess.run(["bash", str(ROOT / "scripts" / "setup_env.sh")], capture_output=True, text=True,
                          env=full, timeout=60)


def _stamp() -> str:
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + (ROOT / "constraints.txt").read_bytes())
    return f"{digest.hexdigest()[:16]} torch==2.13.0 {ROOT}"


def _python_wrapper(venv: Path) -> Path:
    """A venv-like folder whose python is this interpreter with this checkout importable."""
    (venv / "bin").mkdir(parents=True)
    py = venv / "bin" / "python"
    py.write_text(f'#!/bin/sh\nPYTHONPATH="{ROOT}" exec "{sys.executable}" "$@"\n')
    py.chmod(0o755)
    return py


def test_setup_on_a_fresh_machine_plans_venv_torch_then_project(tmp_path):
    venv = tmp_path / "venv"
    r = _setup(venv)
    assert r.returncode == 0, r.stderr
    planned = [line.split("would run: ", 1)[1] for line in r.stderr.splitlines() if "would run: " in line]
    assert planned == [f"python3 -m venv {venv}", f"{venv}/bin/python -m pip install torch==2.13.0",
                       f"{venv}/bin/python -m pip install -c constraints.txt -e .[dev]"]
    assert r.stdout.strip() == f"{venv}/bin/python"  # the only line on stdout: callers capture it
    assert not venv.exists()  # a dry run changes nothing


def test_setup_reuses_an_environment_and_is_a_fast_no_op_when_current(tmp_path):
    venv = tmp_path / "venv"
    py = _python_wrapper(venv)
    r = _setup(venv)  # an environment without the stamp: its torch is kept, the project (re)installed
    assert r.returncode == 0, r.stderr
    assert "keeping the installed torch (2.13.0" in r.stderr
    assert [line for line in r.stderr.splitlines() if "would run" in line] == [
        f"setup_env: would run: {py} -m pip install -c constraints.txt -e .[dev]"]

    (venv / ".u2rle-setup").write_text(_stamp())
    t0 = time.perf_counter()
    r = _setup(venv)
    seconds = time.perf_counter() - t0
    assert r.returncode == 0 and "is up to date" in r.stderr and "would run" not in r.stderr, r.stderr
    assert r.stdout.strip() == str(py)
    assert seconds < 10, seconds  # one python start-up; nothing is installed

    # a changed dependency list (stale stamp) or another checkout's install: install again
    (venv / ".u2rle-setup").write_text(_stamp().replace(" torch", "0 torch", 1))
    assert "would run" in _setup(venv).stderr
    (venv / ".u2rle-setup").write_text(_stamp())
    py.write_text(f'#!/bin/sh\nexec "{sys.executable}" -I -S "$@"\n')  # no site-packages: u2rle not importable
    assert "-e .[dev]" in _setup(venv).stderr


def _fake_python(path: Path, log: Path, rc: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\ncase "$1" in -m) exit {rc};; esac\nexit 0\n')
    path.chmod(0o755)
    return path


def test_tests_run_sh_finds_the_environment_and_keeps_pytest_exit_code(tmp_path):
    log = tmp_path / "calls.log"
    env = dict(os.environ)
    env.pop("PYTHON", None)
    # PYTHON= wins and the exit code of pytest (5: no tests ran) comes back
    fake = _fake_python(tmp_path / "other" / "python", log, 5)
    r = subprocess.run(["bash", str(ROOT / "tests" / "run.sh"), "-k", "nothing"], capture_output=True, text=True,
                       env=dict(env, PYTHON=str(fake)), timeout=60)
    assert r.returncode == 5, r.stdout + r.stderr
    assert log.read_text().splitlines()[-1] == "-m pytest -k nothing"

    # without PYTHON: the environment's own python (found through setup_env.sh, up to date here)
    log.unlink()
    venv = tmp_path / "venv"
    vpy = _fake_python(venv / "bin" / "python", log, 0)
    (venv / ".u2rle-setup").write_text(_stamp())
    r = subprocess.run(["bash", str(ROOT / "tests" / "run.sh"), "tests/test_x.py", "-x"], capture_output=True,
                       text=True, env=dict(env, U2RLE_VENV=str(venv)), timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "is up to date" in r.stderr
    assert log.read_text().splitlines()[-1] == "-m pytest tests/test_x.py -x"
    assert vpy.is_file()


def test_ci_calls_exactly_the_two_commands():
    lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
    # the README's two commands, then the minutes-long fault tests through the same test command
    assert lines == ["set -euo pipefail", 'cd "$(dirname "$0")/.."', "bash scripts/install_browser.sh",
                     "bash run.sh", "bash tests/run.sh", "bash tests/run.sh -m long"]
    run = (ROOT / "run.sh").read_text()
    assert "scripts/setup_env.sh" in run and "sweep --space search_spaces/debug.yaml" in run
