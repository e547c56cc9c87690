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
if [ "$#" -eq 0 ] && [ "${NEEDLE_TEST_SERIAL:-0}" != 1 ]; then
  # The whole suite: the core tier (pure CPU: cores, CLIs, packaging; no ROS graph, no real-time
  # wait) runs in a second pytest process beside the node and graph tiers, which wait on
  # discovery and real time and leave a core idle most of the time.  It runs under nice 10, so
  # the real-time tests keep the CPU they need; its output follows theirs.  Each process
  # claims its own ROS domain id (tests/conftest.py).  NEEDLE_TEST_SERIAL=1: one process.
  core_log="$(mktemp /tmp/needle_test_core.XXXXXX)"
  nice -n 10 python -m pytest -m core -o cache_dir=.pytest_cache/core >"$core_log" 2>&1 &
  core_pid=$!
  trap 'kill "$core_pid" 2>/dev/null' INT TERM
  python -m pytest -m 'not core'
  rc=$?
  wait "$core_pid"
  core_rc=$?
  trap - INT TERM
  echo "[test] the core tier (run beside the node and graph tiers, nice 10):"
  cat "$core_log"
  rm -f "$core_log"
  if [ "$rc" -eq 0 ] || [ "$rc" -eq 5 ]; then rc=$core_rc; fi
else
  python -m pytest "$@"
  rc=$?
fi
set -e
fastdds shm clean >/dev/null 2>&1 || true
exit $rc
