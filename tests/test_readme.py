"""The README's commands, run as a new user runs them, from the README's own text.

The slow test copies this checkout (its tracked and untracked, not ignored, files) to a
temporary folder, links the project's environment in as ``.venv`` (installing one is
``tests/test_env_scripts.py``'s part; ``PYTHON`` tells ``run.sh`` to use it rather than
install), and runs every command of the README's fenced ``bash`` blocks, in order, in one
fresh shell (``env -i HOME=... PATH=/usr/bin:/bin bash``), as if pasted. What it changes,
and only that:

- ``bash run.sh`` (the main job) runs with a smaller sweep appended (``SMALL_SWEEP``: the
  arguments run.sh passes on to ``u2rle sweep``); ``bash tests/run.sh`` (the suite this file
  belongs to) is not run;
- server commands (``u2rle mlflow-server``, ``mlflow models serve``) run in the background
  until they answer, and stop at the end; each port the README names is replaced by a free
  one, everywhere it occurs;
- the README's panorama placeholders (``room.jpg``, ``more_rooms/``) are real ZInD sample
  panoramas (``U2RLE_ZIND_SAMPLE``, the rule of ``tests/conftest.py``) put under those names;
- the sections in ``SKIPPED_SECTIONS`` (a cluster's commands) are not run.

Every other command runs verbatim, and must exit 0; what it writes is then checked.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .readme_commands import bash_blocks, foreground, is_server, port_of, split_commands

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
RUN_SH = "bash run.sh"
TESTS_SH = "bash tests/run.sh"
# the main job scaled down: one trial, one epoch a stage, six rooms (the README's command, these appended)
SMALL_SWEEP = ("--num-samples", "1", "--set", "shared.optim.epochs=1",
               "--set", "shared.data=synthetic:n=6,seed=0,val_size=3,test_size=3")
SKIPPED_SECTIONS = {
    "Running on a cluster": "needs a Ray cluster of several nodes and a shared file system or an S3 bucket",
}
PLACEHOLDERS = ("room.jpg", "more_rooms/")
SERVER_START_S = 180
SCRIPT_TIMEOUT_S = 900  # a hang guard: about 2 minutes on a quiet 2-core machine


def test_bash_blocks_are_read_per_section_with_continuations():
    text = "\n".join([
        "# Title", "```bash", "echo before", "```",
        "## First", "text", "```bash", "# a comment", "", "a --x 1   # trailing", "b \\", "  --y 2", "```",
        "```python", "print(1)", "```",
        "## Second", "```sh", "c &", "```",
    ])
    blocks = bash_blocks(text)
    assert [(b.section, b.commands) for b in blocks] == [
        ("", ("echo before",)), ("First", ("a --x 1   # trailing", "b \\\n  --y 2")), ("Second", ("c &",))]
    assert blocks[1].line == 7
    assert split_commands("x \\\n") == ["x \\"]
    assert is_server("MLFLOW_TRACKING_URI=x \\\n  mlflow models serve -m m --port 5001")
    assert is_server("u2rle mlflow-server --port 5000 &") and not is_server("u2rle report --out r")
    assert port_of("u2rle mlflow-server --port 5000") == 5000 and port_of("ls") is None
    server = "u2rle mlflow-server --port 5000"
    assert foreground(f"{server} &  # http://127.0.0.1:5000; kill %1 stops it") == server
    assert foreground("a 'b # c' && d") == "a 'b # c' && d"


def _readme_commands() -> list[tuple[str, str]]:
    """(section, command) for every README command outside the skipped sections."""
    return [(b.section, c) for b in bash_blocks(README.read_text()) if b.section not in SKIPPED_SECTIONS
            for c in b.commands]


def test_readme_says_how_to_put_the_tools_on_the_path():
    """Right after the main job the README gives the line run.sh ends with (the slow test
    checks that run.sh prints it); the skipped sections exist (a renamed one is classified again)."""
    commands = [c for _, c in _readme_commands()]
    assert set(SKIPPED_SECTIONS) <= {b.section for b in bash_blocks(README.read_text())}
    assert commands[0] == RUN_SH and TESTS_SH in commands
    assert commands[1] == "source .venv/bin/activate", commands[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _copy_checkout(dst: Path) -> None:
    """This checkout's files as git sees them (tracked and untracked, minus the ignored)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard", "-z"],
                             capture_output=True, check=True, timeout=60).stdout.decode()
        files = [f for f in out.split("\0") if f]
    except (OSError, subprocess.SubprocessError):
        files = None
    if files is None:  # not a git checkout: everything but the usual ignored folders
        shutil.copytree(ROOT, dst, symlinks=True, ignore=shutil.ignore_patterns(
            ".git", ".venv", "runs", "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache", "mlruns", "*.db"))
        return
    for rel in files:
        src = ROOT / rel
        if src.is_file():  # a tracked file deleted in the working tree is not there
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


def _substitute_ports(cmd: str, ports: dict[int, int]) -> str:
    for old, new in ports.items():
        cmd = re.sub(rf"(--port[ =]){old}\b", rf"\g<1>{new}", cmd)
        cmd = re.sub(rf"(?<=:){old}\b", str(new), cmd)
    return cmd


def _script(steps: list[tuple[str, str]], logs: Path) -> str:
    """One bash script: each step as pasted, its output to ``logs/N.out``, its status to
    ``logs/N.rc``; servers in their own session (``logs/N.pid``), stopped on exit."""
    lines = [
        "set -u",
        f"LOGS={shlex.quote(str(logs))}",
        "stop_servers() {",
        '  for f in "$LOGS"/*.pid; do [ -e "$f" ] && kill -TERM -- "-$(cat "$f")" 2>/dev/null; done',
        '  for _ in $(seq 40); do alive=0; for f in "$LOGS"/*.pid; do [ -e "$f" ] && kill -0 "$(cat "$f")" '
        "2>/dev/null && alive=1; done; [ $alive = 0 ] && break; sleep 0.25; done",
        '  for f in "$LOGS"/*.pid; do [ -e "$f" ] && kill -KILL -- "-$(cat "$f")" 2>/dev/null; done; true',
        "}",
        "trap stop_servers EXIT",
        "wait_server() {  # port pid: until it answers /ping or /health, while it lives",
        f"  for _ in $(seq {SERVER_START_S * 4}); do",
        '    curl -sf -o /dev/null "http://127.0.0.1:$1/ping" && return 0',
        '    curl -sf -o /dev/null "http://127.0.0.1:$1/health" && return 0',
        '    kill -0 "$2" 2>/dev/null || return 1',
        "    sleep 0.25",
        "  done; return 1",
        "}",
    ]
    for i, (kind, cmd) in enumerate(steps):
        lines.append(f'date +%s.%N > "$LOGS/{i}.t0"')
        if kind == "server":
            port = port_of(cmd)
            body = foreground(cmd)
            lines += [f'setsid bash -c {shlex.quote(body)} > "$LOGS/{i}.out" 2>&1 < /dev/null &',
                      f'echo $! > "$LOGS/{i}.pid"',
                      f'wait_server {port} "$(cat "$LOGS/{i}.pid")"; rc=$?']
        else:
            lines += ["{", cmd, f'}} > "$LOGS/{i}.out" 2>&1 < /dev/null; rc=$?']
        lines += [f'date +%s.%N > "$LOGS/{i}.t1"; echo $rc > "$LOGS/{i}.rc"', "[ $rc = 0 ] || exit 1"]
    # where the activated shell finds the tools
    lines.append('for t in u2rle mlflow uvicorn ray; do command -v "$t" || echo "$t: not found"; done '
                 '> "$LOGS/tools.txt"')
    return "\n".join(lines) + "\n"


@pytest.mark.slow
@pytest.mark.long  # minutes: a whole sweep, a tracking server, predict and a served model, as pasted
def test_readme_commands_work_in_a_fresh_shell(tmp_path, zind_root):
    venv = Path(sys.prefix)
    if venv == Path(sys.base_prefix) or not (venv / "bin" / "activate").is_file():
        pytest.skip(f"the tests run outside a virtual environment ({sys.executable}); the README's "
                    "`source .venv/bin/activate` needs one")
    work, home, logs = tmp_path / "u2rle", tmp_path / "home", tmp_path / "logs"
    for d in (work, home, logs):
        d.mkdir()
    _copy_checkout(work)
    (work / ".venv").symlink_to(venv, target_is_directory=True)
    panos = sorted((zind_root / "000" / "panos").glob("*.jpg"))
    assert len(panos) >= 2, f"fewer than two panoramas in {zind_root / '000' / 'panos'}"
    shutil.copy(panos[0], work / "room.jpg")
    (work / "more_rooms").mkdir()
    shutil.copy(panos[1], work / "more_rooms" / panos[1].name)

    commands = _readme_commands()
    text = "\n".join(c for _, c in commands)
    assert all(p in text for p in PLACEHOLDERS), "the README's placeholders changed: update PLACEHOLDERS"
    ports: dict[int, int] = {}
    steps: list[tuple[str, str]] = []
    for _, cmd in commands:
        if cmd == TESTS_SH:
            continue
        if cmd == RUN_SH:
            steps.append(("run", f"{cmd} {shlex.join(SMALL_SWEEP)}"))
            continue
        if is_server(cmd):
            port = port_of(cmd)
            assert port is not None, f"a server command without --port: {cmd!r}"
            ports.setdefault(port, _free_port())
        steps.append(("server" if is_server(cmd) else "command", cmd))
    steps = [(kind, _substitute_ports(cmd, ports)) for kind, cmd in steps]
    (tmp_path / "readme.sh").write_text(_script(steps, logs))

    env = {"HOME": str(home), "PATH": "/usr/bin:/bin", "PYTHON": str(work / ".venv" / "bin" / "python")}
    for k in ("OMP_NUM_THREADS", "TMPDIR", "TQDM_DISABLE"):  # the machine's sizing, nothing of the project
        if k in os.environ:
            env[k] = os.environ[k]
    t0 = time.perf_counter()
    proc = subprocess.Popen(["env", "-i", *(f"{k}={v}" for k, v in env.items()), "bash", str(tmp_path / "readme.sh")],
                            cwd=work, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        out, _ = proc.communicate(timeout=SCRIPT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    finally:
        for pid_file in logs.glob("*.pid"):  # servers left by a killed script
            with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
                os.killpg(int(pid_file.read_text()), signal.SIGKILL)
    wall = time.perf_counter() - t0

    def log(i: int) -> str:
        p = logs / f"{i}.out"
        return p.read_text(errors="replace") if p.exists() else ""

    timings = []
    for i, (_, cmd) in enumerate(steps):
        rc_file = logs / f"{i}.rc"
        assert rc_file.exists(), (f"README command not reached or still running after {wall:.0f} s: {cmd!r}\n"
                                  f"{log(i)[-3000:]}\n{out.decode(errors='replace')[-2000:]}")
        assert rc_file.read_text().strip() == "0", (
            f"README command failed (exit {rc_file.read_text().strip()}): {cmd!r}\n{log(i)[-4000:]}")
        took = float((logs / f"{i}.t1").read_text()) - float((logs / f"{i}.t0").read_text())
        timings.append(f"{took:6.1f} s  {cmd.splitlines()[0][:80]}")
    print(f"{len(steps)} README commands in {wall:.0f} s:\n" + "\n".join(timings))

    # the main job ends with the line that puts the tools on the PATH, the README's next command
    i_run = next(i for i, (kind, _) in enumerate(steps) if kind == "run")
    last = [ln for ln in log(i_run).splitlines() if ln.strip()][-1]
    assert last == steps[i_run + 1][1], (last, steps[i_run + 1][1])
    for line in (logs / "tools.txt").read_text().splitlines():
        assert Path(line).resolve().parent == (venv / "bin").resolve(), f"after activation: {line}"

    for i, (_, cmd) in enumerate(steps):
        words = shlex.split(cmd.replace("\\\n", " "), comments=True)
        if "--out" in words:  # everything that writes a folder wrote something into it
            out_dir = work / words[words.index("--out") + 1]
            assert out_dir.is_dir() and any(out_dir.iterdir()), f"{cmd!r} wrote nothing to {out_dir}"
        if words[:2] == ["u2rle", "predict"]:
            out_dir = work / words[words.index("--out") + 1]
            exports = words[words.index("--export") + 1].split(",") if "--export" in words else []
            for stem in ("room", panos[1].stem):
                result = json.loads((out_dir / f"{stem}.json").read_text())
                assert result["floor_plan"]["walls"] and result["area_m2"] > 0, stem
                for ext in exports:
                    assert (out_dir / f"{stem}.{ext}").stat().st_size > 0, (stem, ext)
        if words[:2] == ["u2rle", "report"]:
            out_dir = work / words[words.index("--out") + 1]
            assert (out_dir / "report.html").stat().st_size > 0 and (out_dir / "report.md").is_file()
        if words and words[0] == "curl" and any("/invocations" in w for w in words):
            answer = json.loads(log(i))
            (pred,) = answer["predictions"]
            assert pred["area_m2"] > 0 and len(pred["polygon_m"]) >= 3, answer
