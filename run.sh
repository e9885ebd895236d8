#!/usr/bin/env bash
# One command on a fresh machine: set up the environment (scripts/setup_env.sh: creates .venv
# and installs on the first run, a sub-second check afterwards), then run the main job, the
# debug sweep on the embedded synthetic data. Extra arguments go to `u2rle sweep`
# (e.g. bash run.sh --num-samples 2). Tests: bash tests/run.sh.
set -euo pipefail
cd "$(dirname "$0")"
PY="$(bash scripts/setup_env.sh)"
exec "$PY" -m u2rle.cli sweep --space search_spaces/debug.yaml "$@"
