"""
The exact solver of the NMPC problem: exhaustive superposition enumeration on the grid.

``ExactSolver`` enumerates every schedule of at most U_max flips on the candidate grid, costs
all of them at once through the precomputed quadratic form (O(U_max^2) scalar work each), and
returns the cheapest one that satisfies the obstacle constraint: the global optimum on the grid
for the discrete model (no approximation beyond the grid itself).  If no schedule is feasible
it returns the one of least violation.  Two methods give the same optimum: the middle-flip
sweep (U_max <= 3) and the block enumeration (any U_max; the reference the sweep is tested
against).  It satisfies ``needle_mpc.solution.Solver``.
"""

from dataclasses import dataclass
from functools import lru_cache
import math
import time
from typing import Callable, Optional, Union

import numpy as np

from .problem import flip_coefficients, Problem
from .solution import Solution

VIOLATION_QUANTUM_M = 1e-9


def quantize_violation(intrusion_m: np.ndarray) -> np.ndarray:
    """
    Obstacle intrusions [m] rounded up to whole nanometres (0 stays 0, any intrusion >= 1 nm).

    The exact solvers rank schedules by (violation, cost).  Two formulations of the same
    window tips differ by rounding (1e-19 m), which must not decide between two equally
    intruding schedules of very different cost: at 1 nm they compare equal and the cost
    decides.
    """
    q = VIOLATION_QUANTUM_M
    return np.ceil(np.maximum(0.0, intrusion_m) / q) * q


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


EXACT_METHODS = ('auto', 'blocks')


@dataclass(frozen=True)
class ExactConfig:
    """
    Settings of the exact solver.

    max_schedules : refuse (ValueError) problems with more schedules than this.
    method : 'auto' (the middle-flip sweep for U_max <= 3, the block enumeration otherwise) or
        'blocks' (always the block enumeration: the reference the sweep is tested against).
        Both return the same optimum.
    """

    max_schedules: int = 20_000_000
    method: str = 'auto'

    def __post_init__(self) -> None:
        if isinstance(self.max_schedules, bool) or not isinstance(self.max_schedules, int) \
                or self.max_schedules < 1:
            raise ValueError(f'ExactConfig.max_schedules must be a positive integer, '
                             f'got {self.max_schedules!r}')
        if self.method not in EXACT_METHODS:
            raise ValueError(f'ExactConfig.method must be one of {EXACT_METHODS}, '
                             f'got {self.method!r}')


class ExactSolver:
    """
    Exhaustive superposition search: the exact optimum on the candidate grid.

    Schedules of m flips are costed in blocks: for each prefix of the first m - 2 flips, the
    costs of all (second-to-last, last) pairs after it form one matrix built from slices of the
    Gram matrix (contiguous numpy work, about R^3 / 3 values for m = 3).

    The obstacle constraint uses causality: the tip at a depth depends only on the flips before
    it, so a candidate at or beyond the last depth node of the obstacle window has an all-zero
    row of G on the window and the violation of a schedule is that of its flips before the
    window's far edge (the first P candidates).  Each block's violations are therefore built
    from three smaller pieces: the prefix alone (both last flips beyond the window), the prefix
    plus one pre-window flip (a vector of length P'), and the prefix plus two pre-window flips
    (a P' x P' matrix), where P' <= P is the number of pre-window candidates after the prefix.
    The answer is the lexicographic minimum of (violation, cost) over every schedule: the
    cheapest feasible schedule if any is feasible, else the least violating one.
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
        if self.config.method == 'auto' and U <= 3:
            found, method = _sweep(problem), 'sweep'
        else:
            method = 'blocks'
            search = _Search(problem)
            for m in range(min(U, R) + 1):
                search.run(m)
            found = (search.best.v, search.best.cost, search.best.idx, search.P)
        viol, cost, best_idx, P = found
        idx = np.asarray(best_idx, dtype=int)
        rot = tuple(float(x) for x in problem.candidates_m[idx])
        return Solution(rot, float(cost), float(viol), total, time.perf_counter() - t0,
                        self.name, {'candidates': R, 'pre_window_candidates': P,
                                    'method': method})


class _Best:
    """The running lexicographic minimum of (violation, cost) over blocks of schedules."""

    def __init__(self) -> None:
        self.v = math.inf
        self.cost = math.inf
        self.idx: tuple[int, ...] = ()

    def offer(self, V: Union[float, np.ndarray], J: np.ndarray,
              rows: Callable[[int], tuple[int, ...]]) -> None:
        """
        Fold a block into the minimum.

        V : the block's violations [m], an array broadcastable to J or one float for all of it;
        J : costs [mm^2] (inf: not a schedule); rows : flat index -> candidate indices.
        """
        v = float(np.min(V)) if np.ndim(V) else float(V)
        if v > self.v:
            return
        if np.ndim(V):
            J = np.where(V <= v, J, np.inf)
        k = int(np.argmin(J))
        cost = float(J.flat[k])
        if math.isfinite(cost) and (v, cost) < (self.v, self.cost):
            self.v, self.cost = v, cost
            self.idx = tuple(int(i) for i in rows(k))


class _Window:
    """
    The obstacle constraint on a problem's window nodes, in the form both methods use.

    Gw : (P, W) rows of G on the window for the first P candidates (the rows of later
    candidates are exactly zero: causality); base : (W,) no-flip tips minus the obstacle's y;
    dx2 : (W,) squared depth offsets from the centroid; clear : (W,) the distance from the
    centroid each window node must keep (radius + margin, or the clearance tube) [m].
    """

    def __init__(self, pb: Problem) -> None:
        ob, win = pb.obstacle, pb.window
        Gw = pb.G_m[:, win]
        nz = np.flatnonzero(np.any(Gw != 0.0, axis=1))
        self.P = int(nz[-1]) + 1 if nz.size else 0
        self.Gw = Gw[:self.P]
        self.base = pb.base_m[win] - ob.y_m
        self.dx2 = (pb.depths_m[win] - ob.depth_m) ** 2
        self.clear = pb.clear_w
        self.uniform = bool(np.all(pb.clear_w == pb.clear_m))
        self.clear_max = pb.clear_m

    def min_d2(self, t: np.ndarray) -> np.ndarray:
        """Smallest squared distance to the centroid of window tips - y (..., W) -> (...)."""
        return np.min(self.dx2 + t * t, axis=-1)

    def viol(self, t: np.ndarray) -> np.ndarray:
        """Obstacle intrusion [m] (on the 1 nm grid) of window tips - y (..., W) -> (...)."""
        if self.uniform:  # one distance for every node: the nearest node decides
            return quantize_violation(self.clear_max - np.sqrt(self.min_d2(t)))
        return quantize_violation(np.max(self.clear - np.sqrt(self.dx2 + t * t), axis=-1))

    def intrudes(self, t: np.ndarray) -> np.ndarray:
        """Whether window tips - y (..., W) violate the constraint (exactly viol > 0)."""
        if self.uniform:
            return np.sqrt(self.min_d2(t)) < self.clear_max
        return np.any(np.sqrt(self.dx2 + t * t) < self.clear, axis=-1)

    @staticmethod
    def applies(pb: Problem) -> bool:
        return pb.obstacle is not None and pb.window.size > 0


def _sweep(pb: Problem) -> tuple[float, float, tuple[int, ...], int]:
    """
    The lexicographic minimum of (violation, cost) over every schedule of <= U_max <= 3 flips.

    Costs: with u_a = 2 c_a cross + c_a^2 diag (the flip coefficients c_a do not depend on m),
    J(i, j, l) = e0 + 3 Lambda + u_0[i] + u_1[j] + u_2[l] + 2 (c_0 c_1 g_ij + c_0 c_2 g_il
    + c_1 c_2 g_jl), swept by the middle flip j: for each j the block over (i < j, l > j) is
    a contiguous slice of two R x R matrices plus one row, so the whole sweep costs C(R, 3)
    additions in R numpy calls.  Violations use causality as ``_Search`` does: only flips
    before the window's far edge (the first P candidates) move the window's tips, so a block
    needs new tips only for l < P, a (j, P - 1 - j, W) array, and takes the rest from the
    tables of singles and pairs.  A block whose least violation exceeds the best so far is
    skipped after its violations, before its costs are masked.

    Returns
    -------
    (violation [m], cost [mm^2], candidate indices, P).
    """
    R, U = pb.n_candidates, min(pb.config.u_max, pb.n_candidates)
    lam = pb.config.rotation_penalty_mm2
    c = flip_coefficients(3, pb.s0)
    gram, cross, diag = pb.gram, pb.cross, np.diag(pb.gram)
    u = [2.0 * c[a] * cross + c[a] ** 2 * diag for a in range(3)]
    con = _Window.applies(pb)
    P = 0
    best = _Best()
    offer = best.offer
    if con:
        w = _Window(pb)
        P, Gw, bw, viol = w.P, w.Gw, w.base, w.viol
        v0 = float(viol(bw))
        v1 = np.full(R, v0)
        v1[:P] = viol(bw + c[0] * Gw)
        v2 = np.repeat(v1[:, None], R, axis=1)  # j >= P: only i can move the window
        v2[:P, :P] = viol(bw + c[0] * Gw[:, None, :] + c[1] * Gw[None, :, :])
    offer(v0 if con else 0.0, np.array([pb.e0]), lambda k: ())
    if U >= 1:
        offer(v1 if con else 0.0, pb.e0 + lam + u[0], lambda k: (k,))
    if U >= 2:
        Ga = (2.0 * c[0] * c[1]) * gram
        Ga += u[0][:, None]
        Ga += u[1][None, :]
        upper = np.triu(np.ones((R, R), dtype=bool), 1)  # i < j: a schedule
        J2 = np.where(upper, Ga + (pb.e0 + 2.0 * lam), np.inf)
        offer(np.where(upper, v2, np.inf) if con else 0.0, J2, lambda k: (k // R, k % R))
    if U >= 3:
        Ga += pb.e0 + 3.0 * lam
        Gb = (2.0 * c[0] * c[2]) * gram
        Gb += u[2][None, :]
        Gc = (2.0 * c[1] * c[2]) * gram
        if con:
            A = c[0] * Gw  # (P, W)
            B = c[2] * Gw
        for j in range(1, R - 1):
            nl = R - 1 - j
            blk = Gb[:j, j + 1:] + Ga[:j, j, None]
            blk += Gc[j, j + 1:]

            def rows(k: int, j: int = j, nl: int = nl) -> tuple[int, ...]:
                return (k // nl, j, j + 1 + k % nl)
            if not con:
                offer(0.0, blk, rows)
            elif j >= P:  # only the first flip can move the window
                offer(v1[:j, None], blk, rows)
            else:
                q = P - 1 - j  # last flips l in (j, P) move the window
                if q > 0:
                    t = A[:j, None, :] + (B[j + 1:P] + (bw + c[1] * Gw[j]))[None, :, :]
                if best.v == 0.0:  # only feasible schedules can still win: no magnitudes
                    # (sqrt(d2) >= clear is exactly 'quantized violation == 0')
                    blk[v2[:j, j] > 0.0, q:] = np.inf
                    if q > 0:
                        sub = blk[:, :q]
                        sub[w.intrudes(t)] = np.inf
                    offer(0.0, blk, rows)
                    continue
                V = np.empty((j, nl))
                V[:, q:] = v2[:j, j, None]
                if q > 0:
                    V[:, :q] = viol(t)
                offer(V, blk, rows)
    return best.v, best.cost, best.idx, P


class _Search:
    """The block enumeration of ExactSolver with its running (violation, cost) minimum."""

    def __init__(self, pb: Problem) -> None:
        self.pb = pb
        self.R = pb.n_candidates
        self.cross, self.gram = pb.cross, pb.gram
        self.diag = np.diag(pb.gram)
        self.best = _Best()
        self.offer = self.best.offer
        self.constrained = _Window.applies(pb)
        self.P = 0
        if self.constrained:
            w = _Window(pb)
            self.P, self.Gw, self.base_w, self.viol = w.P, w.Gw, w.base, w.viol

    def run(self, m: int) -> None:
        pb, R, P = self.pb, self.R, self.P
        c = flip_coefficients(m, pb.s0)
        e0 = pb.e0 + pb.config.rotation_penalty_mm2 * m
        cross, gram, diag = self.cross, self.gram, self.diag
        con = self.constrained
        v_free = float(self.viol(self.base_w)) if con else 0.0  # no pre-window flip
        if m == 0:
            self.offer(v_free, np.array([e0]), lambda k: ())
            return
        if m == 1:
            J = e0 + 2.0 * c[0] * cross + c[0] ** 2 * diag
            if con and P:
                V = np.full(R, v_free)
                V[:P] = self.viol(self.base_w + c[0] * self.Gw)
                self.offer(V, J, lambda k: (k,))
            else:
                self.offer(v_free, J, lambda k: (k,))
            return
        cp, ca, cb = c[:m - 2], c[m - 2], c[m - 1]
        cab = 2.0 * ca * cb
        inf_lower = np.where(np.triu(np.ones((R, R), dtype=bool), 1), 0.0, np.inf)
        for p in combinations_array(R, m - 2):
            st = int(p[-1]) + 1 if m > 2 else 0
            n = R - st
            if n < 2:
                continue
            if m > 2:
                pc = e0 + 2.0 * cp @ cross[p] + cp @ gram[np.ix_(p, p)] @ cp
                lin = cross[st:] + cp @ gram[p, st:]
            else:
                pc, lin = e0, cross
            a = (2.0 * ca) * lin + (ca * ca) * diag[st:] + pc
            b = (2.0 * cb) * lin + (cb * cb) * diag[st:]
            blk = cab * gram[st:, st:]
            blk += a[:, None]
            blk += b[None, :]
            blk += inf_lower[:n, :n]

            def rows(k: int, p: np.ndarray = p, st: int = st, n: int = n) -> tuple:
                return (*p, st + k // n, st + k % n)
            q = max(0, P - st) if con else 0
            if not con:
                self.offer(0.0, blk, rows)
                continue
            pre = [int(i) for i in p if i < P]
            tp = self.base_w + cp[:len(pre)] @ self.Gw[pre] if pre else self.base_w
            v_p = float(self.viol(tp)) if pre else v_free
            if q == 0:  # the last two flips are beyond the window
                self.offer(v_p, blk, rows)
                continue
            V = np.full((n, n), v_p)
            t1 = tp + ca * self.Gw[st:st + q]  # (q, W)
            V[:q, :] = self.viol(t1)[:, None]
            V[:q, :q] = self.viol(t1[:, None, :] + cb * self.Gw[None, st:st + q])
            V += inf_lower[:n, :n]  # j >= l: not a schedule
            self.offer(V, blk, rows)
