#!/usr/bin/env bash
# The main job.  Creates/reuses .venv, then:
#  - while the whole graph is not yet wired (issue 6 open), runs what exists: the model validation
#    (paper Sec. 7.1 set-up, with a plot), the model benchmark and, when present, the in-process
#    closed-loop MPC evaluation;
#  - writes everything under runs/<timestamp>/ and prints where.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/setup_env.sh
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
RUN="runs/$(date -u +%Y%m%d-%H%M%S)"
mkdir -p "$RUN"
echo "[main] model validation"
python scripts/validate_model.py --out "$RUN/model_validation.png" | tee "$RUN/model_validation.txt"
echo "[main] model benchmark"
python scripts/bench_model.py --repeat 10 | tee "$RUN/bench_model.txt"
if [ -f scripts/closed_loop_mpc.py ]; then
  echo "[main] in-process closed loop (NMPC on the perturbed plant)"
  python scripts/closed_loop_mpc.py --seeds 5 | tee "$RUN/closed_loop.txt" || echo "[main] closed loop failed"
fi
echo "[main] outputs in $RUN/"
