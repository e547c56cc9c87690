#!/usr/bin/env bash
# The test command: lint (ruff, ament's rules) and the whole pytest suite.
# Usage: bash scripts/test.sh [pytest args...], e.g. -m core (tier A, quick), -m node, -m graph
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/setup_env.sh
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# One BLAS thread per test process and node process (a user's setting wins): the suite's
# matrices are small, and OpenBLAS's spinning worker threads beside the graph's processes
# made CPU-bound tests 3-5x slower on 2 cores (docs/performance.md).
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
# Fast DDS leaves shared-memory segments behind after a SIGKILL; clear stale ones first.
fastdds shm clean >/dev/null 2>&1 || true
echo "[test] ruff"
ruff check .
echo "[test] pytest"
set +e
python -m pytest "$@"
rc=$?
set -e
fastdds shm clean >/dev/null 2>&1 || true
exit $rc
