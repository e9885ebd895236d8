#!/usr/bin/env bash
# Run the test suite. As root with iproute2, the suite runs in a private network
# namespace with only the loopback interface, so Ray, MLflow and the cluster tests
# talk to 127.0.0.1 and nothing else (Ray otherwise picks the host's own address).
# Arguments go to pytest (e.g. tests/run.sh -k sweep -x). Pytest's exit code is kept:
# "no tests ran" (5) fails like any other failure. Works from any shell: without PYTHON=
# it finds (or creates and installs) the project's .venv through scripts/setup_env.sh,
# a sub-second check when it is up to date; PYTHON=/path/to/python uses that interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
export RAY_USAGE_STATS_ENABLED=0 MLFLOW_DISABLE_TELEMETRY=true DO_NOT_TRACK=1 TQDM_DISABLE=1
export U2RLE_ZIND_SAMPLE="${U2RLE_ZIND_SAMPLE:-$(cd .. && pwd)/shared/data/zind_sample}"
if [ -n "${PYTHON:-}" ]; then
  PY="$PYTHON"
else
  PY="$(bash scripts/setup_env.sh)"
fi
# the environment's command-line tools (ray, mlflow, uvicorn) come first on PATH
export PATH="$(dirname "$(command -v "$PY")"):$PATH"
if [ "$(id -u)" = 0 ] && command -v ip >/dev/null 2>&1 && ip netns add "u2rle-test-$$" 2>/dev/null; then
  trap 'ip netns del "u2rle-test-$$" 2>/dev/null || true' EXIT
  ip netns exec "u2rle-test-$$" ip link set lo up
  echo "tests/run.sh: running in network namespace u2rle-test-$$ (loopback only)"
  ip netns exec "u2rle-test-$$" "$PY" -m pytest "$@"
else
  echo "tests/run.sh: no private network namespace available; running on the host network"
  "$PY" -m pytest "$@"
fi
