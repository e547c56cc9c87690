"""
Solvers of the NMPC problem: exact superposition enumeration and the paper's simulated annealing.

``ExactSolver`` enumerates every schedule of at most U_max flips on the candidate grid, costs
all of them at once through the precomputed quadratic form (O(U_max^2) scalar work each), and
returns the cheapest one that satisfies the obstacle constraint: the global optimum on the grid
for the discrete model (no approximation beyond the grid itself).  If no schedule is feasible
it returns the one of least violation.

``SimulatedAnnealing`` is Algorithm 6.2: the decision variable is the number of rotations and
their depths, encoded in the unit cube [0, 1]^(1 + U_max) (x_0 -> m = floor(x_0 (U_max + 1)),
x_1..x_m -> depths over the horizon, snapped to the same grid so both solvers solve the same
problem); a trial point is the current point plus a step of length |N(0, 1)| T in a uniformly
random direction (reflected into the cube); a worse point is accepted with probability
P = 1 / (1 + exp(Delta / (scale max(T)))); T = T0 / k with k the iteration; the run stops when
the average change of the objective over ``stall_iters`` iterations is below ``tol`` or when
the time budget t_c is spent.  Each evaluation is one model prediction (``evaluation='predict'``,
faithful) or the superposition sum (``'superposition'``).  An obstacle violation adds
``violation_penalty`` per mm to the objective.
"""

from dataclasses import dataclass, field
from functools import lru_cache
import math
import time
from typing import Optional

import numpy as np

from .problem import flip_coefficients, Problem


@dataclass(frozen=True)
class Solution:
    """
    A solver's answer.

    rotations_m : ascending rotation depths [m]; cost : eq. 24 [mm^2]; violation_m : obstacle
    intrusion [m] (0: feasible); evaluations : schedules costed; wall_s : solve time [s];
    solver : its name; info : solver-specific figures.
    """

    rotations_m: tuple[float, ...]
    cost: float
    violation_m: float
    evaluations: int
    wall_s: float
    solver: str
    info: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return self.violation_m <= 0.0


@lru_cache(maxsize=16)
def combinations_array(n: int, m: int) -> np.ndarray:
    """
    All m-subsets of range(n) as sorted rows, lexicographic.

    Returns
    -------
    (C(n, m), m) int32 array (read-only; cached).
    """
    if m == 0:
        out = np.zeros((1, 0), dtype=np.int32)
    elif m > n:
        out = np.zeros((0, m), dtype=np.int32)
    else:
        c = np.arange(n, dtype=np.int32)[:, None]
        for _ in range(m - 1):
            last = c[:, -1].astype(np.int64)
            cnt = n - 1 - last
            rep = np.repeat(np.arange(c.shape[0]), cnt)
            starts = np.cumsum(cnt) - cnt
            off = np.arange(int(cnt.sum())) - np.repeat(starts, cnt)
            c = np.column_stack([c[rep], (last[rep] + 1 + off).astype(np.int32)])
        out = c
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class ExactConfig:
    """max_schedules : refuse (ValueError) problems with more schedules than this."""

    max_schedules: int = 20_000_000

    def __post_init__(self) -> None:
        if not isinstance(self.max_schedules, int) or self.max_schedules < 1:
            raise ValueError(f'ExactConfig.max_schedules must be a positive integer, '
                             f'got {self.max_schedules!r}')


class ExactSolver:
    """
    Exhaustive superposition search: the exact optimum on the candidate grid.

    Schedules of m flips are costed in blocks: for each prefix of the first m - 2 flips, the
    costs of all (second-to-last, last) pairs after it form one matrix built from slices of the
    Gram matrix (contiguous numpy work, about R^3 / 3 values for m = 3).  With an obstacle the
    schedules are checked in ascending cost until the first feasible one.
    """

    name = 'exact'

    def __init__(self, config: Optional[ExactConfig] = None) -> None:
        self.config = config if config is not None else ExactConfig()

    def solve(self, problem: Problem) -> Solution:
        t0 = time.perf_counter()
        R, U = problem.n_candidates, problem.config.u_max
        total = sum(math.comb(R, m) for m in range(min(U, R) + 1))
        if total > self.config.max_schedules:
            raise ValueError(f'{total} schedules ({R} candidates, U_max = {U}) exceed '
                             f'max_schedules = {self.config.max_schedules}: coarsen grid_m or '
                             f'shorten horizon_m')
        parts = [(m, *self._costs(problem, m)) for m in range(min(U, R) + 1)]
        parts = [p for p in parts if p[1].size]
        viol, cost, idx = self._pick(problem, parts)
        rot = tuple(float(x) for x in problem.candidates_m[idx])
        return Solution(rot, cost, viol, total, time.perf_counter() - t0, self.name,
                        {'candidates': R})

    @staticmethod
    def _costs(problem: Problem, m: int) -> tuple[np.ndarray, object]:
        """All costs of m-flip schedules, flat, and a function flat index -> (K, m) indices."""
        R = problem.n_candidates
        c = flip_coefficients(m, problem.s0)
        e0 = problem.e0 + problem.config.rotation_penalty_mm2 * m
        cross, gram = problem.cross, problem.gram
        diag = np.diag(gram)
        if m == 0:
            return np.array([e0]), lambda f: np.zeros((np.size(f), 0), dtype=int)
        if m == 1:
            J = e0 + 2.0 * c[0] * cross + c[0] ** 2 * diag
            return J, lambda f: np.asarray(f, dtype=int).reshape(-1, 1)
        prefixes = combinations_array(R, m - 2)
        inf_lower = np.where(np.triu(np.ones((R, R), dtype=bool), 1), 0.0, np.inf)
        cp, ca, cb = c[:m - 2], c[m - 2], c[m - 1]
        blocks, starts, offsets = [], [], []
        off = 0
        for p in prefixes:
            st = int(p[-1]) + 1 if m > 2 else 0
            n = R - st
            if n < 2:
                continue
            pc = e0 + 2.0 * cp @ cross[p] + cp @ gram[np.ix_(p, p)] @ cp if m > 2 else e0
            inter = cp @ gram[p, st:] if m > 2 else 0.0
            a = 2.0 * ca * (cross[st:] + inter) + ca * ca * diag[st:]
            b = 2.0 * cb * (cross[st:] + inter) + cb * cb * diag[st:]
            blk = (pc + a[:, None]) + b[None, :] + 2.0 * ca * cb * gram[st:, st:]
            blk += inf_lower[:n, :n]
            blocks.append(blk.ravel())
            starts.append(st)
            offsets.append(off)
            off += n * n
        if not blocks:
            return np.zeros(0), None
        flat = np.concatenate(blocks)
        offs = np.asarray(offsets)
        sts = np.asarray(starts)
        keep = [k for k, p in enumerate(prefixes) if (int(p[-1]) + 1 if m > 2 else 0) < R - 1]
        pre = prefixes[keep]

        def decode(f: np.ndarray) -> np.ndarray:
            f = np.asarray(f, dtype=np.int64).reshape(-1)
            blk = np.searchsorted(offs, f, side='right') - 1
            n = R - sts[blk]
            loc = f - offs[blk]
            j, ll = loc // n + sts[blk], loc % n + sts[blk]
            return np.column_stack([pre[blk], j, ll]).astype(int)
        return flat, decode

    @staticmethod
    def _pick(problem: Problem, parts: list) -> tuple[float, float, np.ndarray]:
        """
        (violation, cost, indices) of the cheapest feasible schedule over all m.

        ``parts`` holds (m, flat costs, decode) per number of flips.  Without an obstacle in
        the horizon it is the global minimum; otherwise schedules are checked in ascending
        cost (growing partial sorts) until one is feasible, or all were (least violation).
        """
        J = np.concatenate([p[1] for p in parts])
        offs = np.cumsum([0] + [p[1].size for p in parts])

        def decode(f: int) -> np.ndarray:
            q = int(np.searchsorted(offs, f, side='right') - 1)
            return parts[q][2](f - offs[q])[0]

        ob, win = problem.obstacle, problem.window
        if ob is None or win.size == 0:
            k = int(np.argmin(J))
            return 0.0, float(J[k]), decode(k)
        dx2 = (problem.depths_m[win] - ob.depth_m) ** 2
        Gw = problem.G_m[:, win]
        base = problem.base_m[win]

        def viol_of(rows: np.ndarray) -> np.ndarray:
            v = np.empty(rows.size)
            q = np.searchsorted(offs, rows, side='right') - 1
            for pi in np.unique(q):
                sel = np.flatnonzero(q == pi)
                m, _, dec = parts[pi]
                ids = dec(rows[sel] - offs[pi])
                c = flip_coefficients(m, problem.s0)
                t = np.broadcast_to(base, (sel.size, win.size)).copy()
                for j in range(m):
                    t += c[j] * Gw[ids[:, j]]
                dist = np.sqrt(dx2[None, :] + (t - ob.y_m) ** 2).min(axis=1)
                v[sel] = np.maximum(0.0, problem.clear_m - dist)
            return v

        n_finite = int(np.isfinite(J).sum())
        done = 0
        k = 4096
        best_v, best_k = math.inf, -1
        while done < n_finite:
            k = min(k, n_finite)
            if k < J.size:
                top = np.argpartition(J, k - 1)[:k]
            else:
                top = np.arange(J.size)
            top = top[np.argsort(J[top], kind='stable')][done:]
            top = top[np.isfinite(J[top])]
            v = viol_of(top)
            ok = np.flatnonzero(v <= 0.0)
            if ok.size:
                f = int(top[ok[0]])
                return 0.0, float(J[f]), decode(f)
            i = int(np.argmin(v))
            if v[i] < best_v:
                best_v, best_k = float(v[i]), int(top[i])
            done = k
            k *= 8
        return best_v, float(J[best_k]), decode(best_k)


@dataclass(frozen=True)
class AnnealingConfig:
    """
    Settings of Algorithm 6.2.

    t0 : initial temperature (a step length in the unit cube of the decision variables).
    time_budget_s : t_c, the computation time limit [s] (the paper: 10 s).
    tol, stall_iters : stop when the mean |change| of the current objective over the last
        ``stall_iters`` iterations is below tol * max(1, |J|).
    reanneal : when stalled before the budget is spent, restart at T0 from the best point
        (keeps searching for the whole t_c) instead of stopping.
    cost_scale_mm2 : Delta is divided by this before the acceptance function.
    evaluation : 'predict' (one model prediction per evaluation) or 'superposition'.
    violation_penalty : objective added per mm of obstacle intrusion.
    max_iter : iteration cap; seed : random seed.
    """

    t0: float = 1.0
    time_budget_s: float = 10.0
    tol: float = 1e-6
    stall_iters: int = 500
    reanneal: bool = False
    cost_scale_mm2: float = 1.0
    evaluation: str = 'predict'
    violation_penalty: float = 1e3
    max_iter: int = 10_000_000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ('t0', 'time_budget_s', 'tol', 'cost_scale_mm2', 'violation_penalty'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'AnnealingConfig.{name} must be finite and > 0, got {v!r}')
        if self.evaluation not in ('predict', 'superposition'):
            raise ValueError(f"AnnealingConfig.evaluation must be 'predict' or "
                             f"'superposition', got {self.evaluation!r}")
        for name in ('stall_iters', 'max_iter'):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f'AnnealingConfig.{name} must be a positive integer, '
                                 f'got {v!r}')


class SimulatedAnnealing:
    """The paper's simulated annealing (Algorithm 6.2) on the same grid problem."""

    name = 'annealing'

    def __init__(self, config: Optional[AnnealingConfig] = None) -> None:
        self.config = config if config is not None else AnnealingConfig()

    def decode(self, problem: Problem, x: np.ndarray) -> np.ndarray:
        """Candidate indices of the schedule encoded by ``x`` (pairs at one depth cancel)."""
        U, R = problem.config.u_max, problem.n_candidates
        if R == 0 or U == 0:
            return np.zeros(0, dtype=int)
        m = min(U, int(x[0] * (U + 1)))
        idx = np.clip(np.rint(x[1:1 + m] * (R - 1)).astype(int), 0, R - 1)
        vals, counts = np.unique(idx, return_counts=True)
        return vals[counts % 2 == 1]

    def _objective(self, problem: Problem, idx: np.ndarray) -> tuple[float, float, float]:
        if self.config.evaluation == 'predict':
            cost, viol = problem.predict_cost(problem.candidates_m[idx])
        else:
            tips = problem.tips(idx)
            cost = problem.cost(idx)
            viol = problem.violation_of_tips(tips)
        return cost + self.config.violation_penalty * viol * 1e3, cost, viol

    def solve(self, problem: Problem) -> Solution:
        cfg = self.config
        t_start = time.perf_counter()
        rng = np.random.default_rng(cfg.seed)
        dim = 1 + problem.config.u_max
        x = rng.uniform(0.0, 1.0, dim)  # (1) a random initial point
        f, cost, viol = self._objective(problem, self.decode(problem, x))
        best = (f, cost, viol, self.decode(problem, x), 0.0)
        best_x = x.copy()
        evals, k, it, restarts = 1, 0, 0, 0
        changes: list[float] = []
        stop = 'budget'
        while True:
            if time.perf_counter() - t_start >= cfg.time_budget_s:
                break
            if it >= cfg.max_iter:
                stop = 'max_iter'
                break
            it += 1
            k += 1
            T = cfg.t0 / k  # (3) T = T0 / k
            direction = rng.normal(size=dim)
            direction /= np.linalg.norm(direction) + 1e-300
            y = x + abs(rng.normal()) * T * direction
            y = np.abs(y)  # reflect into [0, 1]
            y = 1.0 - np.abs(1.0 - np.mod(y, 2.0))
            idx = self.decode(problem, y)
            fy, cy, vy = self._objective(problem, idx)
            evals += 1
            delta = fy - f
            if delta <= 0.0:
                accept = True
            else:  # (2) P = 1 / (1 + exp(Delta / max(T)))
                z = delta / (cfg.cost_scale_mm2 * T)
                accept = z < 700.0 and rng.uniform() < 1.0 / (1.0 + math.exp(z))
            changes.append(abs(delta) if accept else 0.0)
            if accept:
                x, f = y, fy
                if fy < best[0]:
                    best = (fy, cy, vy, idx, time.perf_counter() - t_start)
                    best_x = y.copy()
            if len(changes) >= cfg.stall_iters:  # (4) average change below tolerance
                window = changes[-cfg.stall_iters:]
                if sum(window) / len(window) < cfg.tol * max(1.0, abs(f)):
                    if not cfg.reanneal:
                        stop = 'tolerance'
                        break
                    restarts += 1
                    k = 0
                    changes = []
                    # alternate restarts from a random point and from the best point
                    x = rng.uniform(0.0, 1.0, dim) if restarts % 2 else best_x.copy()
                    f = self._objective(problem, self.decode(problem, x))[0]
                    evals += 1
                if len(changes) > 4 * cfg.stall_iters:
                    del changes[:-cfg.stall_iters]
        idx = np.sort(best[3])
        rot = tuple(float(v) for v in problem.candidates_m[idx])
        return Solution(rot, float(best[1]), float(best[2]), evals,
                        time.perf_counter() - t_start, self.name,
                        {'iterations': it, 'stop': stop, 'restarts': restarts,
                         'time_to_best_s': best[4]})


def make_solver(name: str, **kwargs: object) -> object:
    """'exact' or 'annealing' (kwargs go to the solver's config)."""
    if name == 'exact':
        return ExactSolver(ExactConfig(**kwargs))
    if name == 'annealing':
        return SimulatedAnnealing(AnnealingConfig(**kwargs))
    raise ValueError(f"solver must be 'exact' or 'annealing', got {name!r}")
