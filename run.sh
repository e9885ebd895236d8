#!/usr/bin/env bash
# One command on a fresh machine: set up the environment (scripts/setup_env.sh: creates .venv
# and installs on the first run, a sub-second check afterwards), then run the main job, the
# debug sweep on the embedded synthetic data. Extra arguments go to `u2rle sweep`
# (e.g. bash run.sh --num-samples 2). PYTHON=/path/to/python uses that interpreter's
# environment instead (as in tests/run.sh). Tests: bash tests/run.sh.
#
# The sweep ends by printing the one line that puts the environment's tools (u2rle, mlflow,
# ray, uvicorn) on the PATH of a shell, e.g. `source .venv/bin/activate`: the README's commands
# after this one need it.
set -euo pipefail
cd "$(dirname "$0")"
if [ -n "${PYTHON:-}" ]; then
  PY="$PYTHON"
else
  PY="$(bash scripts/setup_env.sh)"
fi
"$PY" -m u2rle.cli sweep --space search_spaces/debug.yaml "$@"
# the activate script next to the interpreter, relative to this folder where it lies inside it
BIN="$(dirname "$PY")"
case "$BIN" in
  "$PWD"/*) BIN="${BIN#"$PWD"/}" ;;
esac
if [ -f "$BIN/activate" ]; then
  printf 'source %q\n' "$BIN/activate"
else  # an interpreter outside a virtual environment: its folder first on the PATH does the same
  printf 'export PATH=%q:"$PATH"\n' "$BIN"
fi
