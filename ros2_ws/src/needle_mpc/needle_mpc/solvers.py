"""
The NMPC solvers by name: ``make_solver`` and the 'none' baseline.

The solvers are split by algorithm: ``exact`` (``ExactSolver``, exhaustive superposition
enumeration: the global optimum on the grid) and ``annealing`` (``SimulatedAnnealing``, the
paper's Algorithm 6.2, and ``paper_annealing_config``); the type they share, ``Solution``, and
the ``Solver`` protocol ``NmpcController`` is typed against live in ``solution`` (a module of
their own, so the implementations import it without importing this registry).  This module
keeps only the registry, ``make_solver``, and ``NoRotation``, the 'none' entry (no algorithm:
it never rotates and reports the open-loop cost).
"""

import time
from typing import Any

from .annealing import AnnealingConfig, paper_annealing_config, SimulatedAnnealing
from .exact import ExactConfig, ExactSolver
from .problem import Problem
from .solution import Solution, Solver

__all__ = ['make_solver', 'NoRotation', 'SOLVERS',
           # re-exported for needle_evaluation until it imports the new modules
           'AnnealingConfig', 'ExactSolver', 'SimulatedAnnealing']


class NoRotation:
    """The 'none' controller: never rotates (the open-loop baseline); reports its cost."""

    name = 'none'

    def solve(self, problem: Problem) -> Solution:
        t0 = time.perf_counter()
        cost = problem.cost([])
        viol = problem.violation_of_tips(problem.base_m)
        return Solution((), cost, viol, 1, time.perf_counter() - t0, self.name)


SOLVERS = ('exact', 'annealing', 'paper-sa', 'none')


def make_solver(name: str, **kwargs: Any) -> Solver:
    """
    A solver by name: 'exact', 'annealing', 'paper-sa' or 'none'.

    kwargs go to the solver's config (ExactConfig, AnnealingConfig; 'paper-sa' overrides
    ``paper_annealing_config``); 'none' takes none.
    """
    if name == 'exact':
        return ExactSolver(ExactConfig(**kwargs))
    if name == 'annealing':
        return SimulatedAnnealing(AnnealingConfig(**kwargs))
    if name == 'paper-sa':
        return SimulatedAnnealing(paper_annealing_config(**kwargs))
    if name == 'none':
        if kwargs:
            raise ValueError(f"solver 'none' takes no settings, got {sorted(kwargs)}")
        return NoRotation()
    raise ValueError(f'solver must be one of {SOLVERS}, got {name!r}')
