#!/usr/bin/env bash
# Set up the project's Python environment: create the virtual environment if it is missing,
# install torch (the small CPU build, pinned) and the project with its dev extras. Idempotent:
# when the environment already holds this checkout's install of the current pyproject.toml
# and constraints.txt, it only checks that and returns (well under a second).
#
#   bash scripts/setup_env.sh             # .venv in the repository root
#   U2RLE_VENV=/path/venv bash scripts/setup_env.sh
#   U2RLE_SETUP_DRY_RUN=1 bash scripts/setup_env.sh   # print what would run, change nothing
#
# Variables: U2RLE_VENV (environment folder, default .venv), PYTHON3 (interpreter that creates
# it, default python3), U2RLE_TORCH (torch requirement installed first, default torch==2.13.0;
# an environment that already has a torch keeps it). Prints the environment's python last.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"
VENV="${U2RLE_VENV:-$ROOT/.venv}"
case "$VENV" in /*) ;; *) VENV="$ROOT/$VENV" ;; esac
TORCH="${U2RLE_TORCH:-torch==2.13.0}"
DRY="${U2RLE_SETUP_DRY_RUN:-0}"
PY="$VENV/bin/python"
STAMP="$VENV/.u2rle-setup"

run() {
  # everything but the final python path goes to stderr: callers capture stdout
  if [ "$DRY" = 1 ]; then echo "setup_env: would run: $*" >&2; else echo "setup_env: $*" >&2; "$@" >&2; fi
}

# what the install depends on: the dependency lists, the torch requirement, this checkout
want="$(cat pyproject.toml constraints.txt | sha256sum | cut -c1-16) $TORCH $ROOT"

if [ ! -x "$PY" ]; then
  run "${PYTHON3:-python3}" -m venv "$VENV"
fi
if [ -x "$PY" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] \
   && "$PY" -c "import sys, u2rle, pathlib; sys.exit(pathlib.Path(u2rle.__file__).resolve().parent.parent != pathlib.Path(sys.argv[1]).resolve())" "$ROOT" 2>/dev/null; then
  echo "setup_env: $VENV is up to date" >&2
else
  # an installed torch (e.g. a CUDA build installed on purpose) is kept; found without importing it
  if [ -x "$PY" ] && torch_version="$("$PY" -c "from importlib.metadata import version; print(version('torch'))" 2>/dev/null)"; then
    echo "setup_env: keeping the installed torch ($torch_version)" >&2
  else
    run "$PY" -m pip install "$TORCH"
  fi
  run "$PY" -m pip install -c constraints.txt -e ".[dev]"
  if [ "$DRY" != 1 ]; then printf '%s' "$want" > "$STAMP"; fi
fi
echo "$PY"
