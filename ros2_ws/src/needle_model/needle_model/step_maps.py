"""
Cached step maps of the Galerkin model's augmented state (used by ``MechanicsModel``).

Every prediction steps ``z[k+1] = Phi[k] z[k] + Gam[k] * sign[k]`` over a depth grid made of
the model's fixed absolute nodes plus its own start and end.  ``StepMapCache`` keeps, per speed,
the maps of all steps between absolute nodes (assembled once) and the impulse-response table of
that grid (the tip's response at every node to a unit sign on every step, for ``transfer``);
only a partial first or last step is assembled anew (and kept in a small cache of its own).
The cache holds no physics: it calls the model's assembly function.
"""

from collections import OrderedDict
from typing import Callable, Hashable, TypeVar

import numpy as np

Maps = tuple[np.ndarray, np.ndarray]
AssembleFn = Callable[[np.ndarray, float], Maps]
_V = TypeVar('_V')


def forward_responses(Phi: np.ndarray, Gam: np.ndarray, z0: np.ndarray, out_row: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """
    Free response and impulse responses of a chain of step maps by forward propagation.

    Parameters
    ----------
    Phi : (N, D, D); Gam : (N, D) step maps; z0 : (D,) start state; out_row : (D,) output.

    Returns
    -------
    free : (N+1,) output with zero input; T : (N+1, N) output response to a unit input on
    each step.  O(N^2 D^2).
    """
    N = Gam.shape[0]
    Z = np.zeros((z0.size, N + 1))
    Z[:, 0] = z0
    free = np.empty(N + 1)
    T = np.zeros((N + 1, N))
    free[0] = out_row @ Z[:, 0]
    for k in range(N):
        Z[:, : k + 1] = Phi[k] @ Z[:, : k + 1]
        Z[:, k + 1] = Gam[k]
        row = out_row @ Z[:, : k + 2]
        free[k + 1] = row[0]
        T[k + 1, : k + 1] = row[1:]
    return free, T


class _Lru:
    """A small least-recently-used cache of computed values."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: 'OrderedDict[Hashable, object]' = OrderedDict()

    def get(self, key: Hashable, make: Callable[[], _V]) -> _V:
        value = self._items.get(key)
        if value is None:
            value = make()
            self._items[key] = value
            if len(self._items) > self._size:
                self._items.popitem(last=False)
        else:
            self._items.move_to_end(key)
        return value  # type: ignore[return-value]

    def clear(self) -> None:
        self._items.clear()


class StepMapCache:
    """
    Step maps of depth grids, shared by all predictions of one model.

    Parameters
    ----------
    assemble : ``assemble(depths (K+1,), speed_mps) -> (Phi (K, D, D), Gam (K, D))``, the
        model's (uncached) assembly of the maps of the steps between consecutive depths.
    nodes : (M,) the model's absolute depth grid [m], ascending.
    out_row : (D,) the output (tip deflection) as a row on the augmented state.
    speeds : how many speeds keep their absolute maps and impulse table.
    grids : how many other grids (partial steps, off-grid predictions) keep their maps.
    """

    def __init__(self, assemble: AssembleFn, nodes: np.ndarray, out_row: np.ndarray,
                 speeds: int = 8, grids: int = 64) -> None:
        self._assemble = assemble
        self.nodes = nodes
        self.out_row = out_row
        self._absolute = _Lru(speeds)
        self._tables = _Lru(speeds)
        self._grids = _Lru(grids)

    def clear(self) -> None:
        """Forget everything (the next call at any speed assembles anew)."""
        self._absolute.clear()
        self._tables.clear()
        self._grids.clear()

    def absolute(self, speed_mps: float) -> Maps:
        """Maps of every step of the absolute grid: (M-1, D, D), (M-1, D)."""
        speed = float(speed_mps)
        return self._absolute.get(speed, lambda: self._frozen(self.nodes, speed))

    def for_grid(self, depths: np.ndarray, speed_mps: float) -> Maps:
        """Maps of an arbitrary grid (assembled anew unless the same grid was asked for)."""
        depths = np.ascontiguousarray(depths, dtype=float)
        speed = float(speed_mps)
        return self._grids.get((speed, depths.tobytes()),
                               lambda: self._frozen(depths.copy(), speed))

    def impulse_table(self, speed_mps: float) -> np.ndarray:
        """Impulse responses of the absolute grid from a zero state: (M, M-1), read-only."""
        speed = float(speed_mps)

        def make() -> np.ndarray:
            Phi_a, Gam_a = self.absolute(speed)
            T = forward_responses(Phi_a, Gam_a, np.zeros(Gam_a.shape[1]), self.out_row)[1]
            T.setflags(write=False)
            return T
        return self._tables.get(speed, make)

    def transitions(self, depths: np.ndarray, speed_mps: float) -> Maps:
        """
        Step maps of a depth grid: the absolute grid's where its steps are absolute steps.

        Returns
        -------
        Phi : (N, D, D) and Gam : (N, D): z[k+1] = Phi[k] z[k] + Gam[k] * sign[k].
        """
        a = self.nodes
        idx = np.searchsorted(a, depths)
        idx_c = np.clip(idx, 0, a.size - 1)
        on = np.abs(a[idx_c] - depths) <= 1e-12
        step_on = on[:-1] & on[1:] & (idx_c[1:] == idx_c[:-1] + 1)
        if np.all(step_on):
            Phi_a, Gam_a = self.absolute(speed_mps)
            return Phi_a[idx_c[0]: idx_c[-1]], Gam_a[idx_c[0]: idx_c[-1]]
        if not np.any(step_on):
            return self.for_grid(depths, speed_mps)
        Phi_a, Gam_a = self.absolute(speed_mps)
        parts_phi, parts_gam = [], []
        k = 0
        n_steps = depths.size - 1
        while k < n_steps:
            if step_on[k]:
                j = k
                while j < n_steps and step_on[j]:
                    j += 1
                parts_phi.append(Phi_a[idx_c[k]: idx_c[j]])
                parts_gam.append(Gam_a[idx_c[k]: idx_c[j]])
                k = j
            else:
                ph, ga = self.for_grid(depths[k: k + 2], speed_mps)
                parts_phi.append(ph)
                parts_gam.append(ga)
                k += 1
        return np.concatenate(parts_phi), np.concatenate(parts_gam)

    def _frozen(self, depths: np.ndarray, speed: float) -> Maps:
        Phi, Gam = self._assemble(depths, speed)
        Phi.setflags(write=False)
        Gam.setflags(write=False)
        return Phi, Gam
