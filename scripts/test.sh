#!/usr/bin/env bash
# The test command: lint (ruff, ament's rules) and the whole pytest suite.
# Usage: bash scripts/test.sh [pytest args...], e.g. -m core (tier A, quick), -m node, -m graph
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/setup_env.sh
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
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
