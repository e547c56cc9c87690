"""
The solver seam of the NMPC: the ``Solver`` protocol and the ``Solution`` every solver returns.

A solver takes one ``needle_mpc.problem.Problem`` (the superposition basis, weights, desired
path and obstacle of Algorithm 6.1 from the application depth) and returns a ``Solution``.
The implementations live in their own modules: ``exact.ExactSolver`` (exhaustive enumeration
on the grid), ``annealing.SimulatedAnnealing`` (the paper's Algorithm 6.2) and
``solvers.NoRotation`` (the open-loop baseline); ``solvers.make_solver`` builds one by name.
This module is separate from ``solvers`` so the implementations can import the result type
while ``solvers`` imports the implementations.  A new solver is a class with a ``name`` and a
``solve`` method of this signature (no base class needed) plus one entry in ``make_solver``.
"""

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from .problem import Problem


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
    info: dict[str, object] = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return self.violation_m <= 0.0


@runtime_checkable
class Solver(Protocol):
    """
    What ``NmpcController`` needs of a solver.

    Attributes
    ----------
    name : the solver's name, reported in ``Solution.solver``.
    """

    name: str

    def solve(self, problem: Problem) -> Solution:
        """Solve one NMPC problem: the rotation depths beyond its start, with their cost."""
        ...
