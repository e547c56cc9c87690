"""
The regression dump: 32 seeded in-process runs, exact, for checking a refactoring bit for bit.

16 tip-chain runs (the FE plant; straight / obstacle x nmpc / kinematic x seeds 0-3) and 16
ultrasound-chain runs (straight / obstacle x nmpc / none x seeds 0-3; frames 5 Hz, joint samples
every 0.02 s, a decision every 1 s, the robot at 500 Hz), all through ``harness.run``.  Per run
it records the summary without its wall-clock fields (floats as exact hex) and a sha256 digest
of every recorded trajectory (true and tracked tips, joints, frames, predictions, plans,
commands, flips), so two dumps are equal exactly when the runs are.  No figure is computed
here: the dump only compares code versions (``diff`` or ``md5sum`` two outputs).

Usage: ``python scripts/dump_runs.py OUT.json [--workers N]`` (installed as ``needle_dump_runs``).
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import dataclasses
import hashlib
import json
import math
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np

from needle_evaluation.harness import HarnessConfig, run

TIP = dict(plant='fe', sensing='tip')
US = dict(plant='fe', sensing='ultrasound', frame_rate_hz=5.0, joint_dt_s=0.02, period_s=1.0,
          robot_rate_hz=500.0)
JOBS = ([('tip', sc, c, s) for sc in ('straight', 'obstacle') for c in ('nmpc', 'kinematic')
         for s in range(4)]
        + [('us', sc, c, s) for sc in ('straight', 'obstacle') for c in ('nmpc', 'none')
           for s in range(4)])
WALL = frozenset({'wall_s', 'solve_mean_ms', 'solve_max_ms'})  # summary fields left out
TRAJECTORIES = ('true_m', 'tracked_m', 'joints_m', 'tips_m', 'frames', 'predictions', 'paths',
                'commands', 'flips_m', 'flip_lead_m')


def canon(o: Any) -> Any:
    """A module-path-free, exact canonical form of a recorded value (arrays by digest)."""
    if isinstance(o, np.ndarray):
        return {'dtype': str(o.dtype), 'shape': list(o.shape),
                'sha': hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest()}
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {type(o).__name__: {f.name: canon(getattr(o, f.name))
                                   for f in dataclasses.fields(o)}}
    if isinstance(o, dict):
        return {str(k): canon(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [canon(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o).hex()
    if isinstance(o, (bool, int, str, type(None), np.integer, np.bool_)):
        return o.item() if hasattr(o, 'item') else o
    if hasattr(o, '__dict__'):
        return {type(o).__name__: canon(vars(o))}
    if hasattr(o, '__slots__'):
        return {type(o).__name__: {k: canon(getattr(o, k)) for k in o.__slots__}}
    return repr(o)


def one(job: tuple[str, str, str, int]) -> dict[str, Any]:
    """One run of ``JOBS``: its job, summary (no wall-clock fields) and trajectory digests."""
    chain, sc, ctrl, seed = job
    res = run(sc, ctrl, seed, HarnessConfig(**(TIP if chain == 'tip' else US)))
    summ = {k: v for k, v in res.summary().items() if k not in WALL}
    summ = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summ.items()}
    digests = {}
    for f in dataclasses.fields(res):
        if f.name in TRAJECTORIES:
            digests[f.name] = hashlib.sha256(
                json.dumps(canon(getattr(res, f.name)), sort_keys=True).encode()).hexdigest()
    return {'job': list(job), 'summary': summ, 'digests': digests}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the 32 jobs and write them to OUT (JSON, sorted keys)."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('out', help='the JSON file to write')
    ap.add_argument('--workers', type=int, default=2, help='local processes (default 2)')
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error(f'--workers must be >= 1, got {args.workers}')
    t0 = time.monotonic()
    with ProcessPoolExecutor(args.workers) as ex:
        rows = list(ex.map(one, JOBS))
    with open(args.out, 'w') as fh:
        json.dump(rows, fh, indent=1, sort_keys=True, default=str)
    print(f'{len(rows)} runs -> {args.out} ({time.monotonic() - t0:.0f} s, '
          f'{args.workers} workers)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
