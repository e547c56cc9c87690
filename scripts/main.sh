#!/usr/bin/env bash
# The main job.  Creates/reuses .venv (through setup_env.sh), then:
#  1. runs scenario II of the paper (4 mm obstacle at 70 mm, cubic desired path 3 mm from its
#     centroid, target at 140 mm, 2 mm/s, U_max 3) as the whole ROS graph through the launcher,
#     at real time (MAIN_RATE, default 1: the 2-core machine keeps up with the graph only at
#     real time; faster runs lose tracking, issue 17), recorded to runs/<timestamp>/bag;
#  2. prints the graph's latency figures (scripts/latency.py) and delivered rates;
#  3. draws the run's figures (scripts/report.py, when present);
#  4. runs the model validation (paper Sec. 7.1 set-up, with a plot);
#  and ends by printing where the bag and the report are.
# Environment: MAIN_RATE (real-time factor), MAIN_SCENARIO (default obstacle), ROS_DOMAIN_ID
# (default: a free-looking id in 102..201, so parallel runs on one machine do not mix).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/setup_env.sh
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
RATE="${MAIN_RATE:-1}"
SCENARIO="${MAIN_SCENARIO:-obstacle}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((102 + RANDOM % 100))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
mkdir -p runs
LOG="$(mktemp "${TMPDIR:-/tmp}/needle_main.XXXXXX")"
echo "[main] scenario $SCENARIO through scripts/launch.py at ${RATE}x real time" \
     "(ROS_DOMAIN_ID $ROS_DOMAIN_ID)"
status=0
python scripts/launch.py --scenario "$SCENARIO" --rate "$RATE" --runs-dir runs | tee "$LOG" \
  || status=$?
RUN="$(sed -n 's/^run \(.*\)$/\1/p' "$LOG" | tail -n 1)"
if [ -z "$RUN" ]; then
  echo "[main] the launcher did not produce a run directory (exit $status); log: $LOG" >&2
  exit 1
fi
mv "$LOG" "$RUN/launcher.txt"
[ "$status" -eq 0 ] || echo "[main] launcher exit code $status (see $RUN/report.txt)" >&2
echo "[main] latency of the graph"
python scripts/latency.py "$RUN/bag" --rates | tee "$RUN/latency.txt" || echo "[main] latency failed"
if [ -f scripts/report.py ]; then
  echo "[main] figures of the run"
  python scripts/report.py "$RUN/bag" --out "$RUN" | tee "$RUN/figures.txt" \
    || echo "[main] report.py failed"
fi
echo "[main] model validation"
python scripts/validate_model.py --out "$RUN/model_validation.png" | tee "$RUN/model_validation.txt"
echo "[main] bag:    $RUN/bag"
echo "[main] report: $RUN/report.txt ($RUN/report.json)"
echo "[main] outputs in $RUN/"
exit "$status"
