"""
Clamped-free beam mode shapes (paper eqs. 19-20), evaluated in a numerically stable form.

``W_i(x) = (1/kappa_i) [-gamma_i (cos(b x) - cosh(b x)) + sin(b x) - sinh(b x)]`` with
``b = beta_i / l``; normalised so that ``W_i(l) = 1``.  ``beta_i`` are the roots of
``cos(beta) cosh(beta) = -1`` (1.8751, 4.6941, 7.8548, 10.9955, ...; the paper prints the first
as 1.857, a typo).  The hyperbolic terms are combined as ``(gamma-1) e^y/2 + (gamma+1) e^-y/2``
so that high modes do not lose their digits to cancellation.
"""

from dataclasses import dataclass
from functools import lru_cache
import math

import numpy as np
from scipy.optimize import brentq


@lru_cache(maxsize=None)
def clamped_free_roots(n: int) -> tuple[float, ...]:
    """First ``n`` roots of cos(b) cosh(b) + 1 = 0 (clamped-free beam)."""
    if n < 1:
        raise ValueError(f'number of modes must be >= 1, got {n}')

    def f(b: float) -> float:
        # cos(b) + 1/cosh(b), same roots, no overflow
        return math.cos(b) + 1.0 / math.cosh(b)

    roots = []
    for i in range(1, n + 1):
        guess = (2 * i - 1) * math.pi / 2.0
        roots.append(brentq(f, guess - 1.2 if i == 1 else guess - 0.5, guess + 0.5, xtol=1e-14))
    return tuple(roots)


@dataclass(frozen=True)
class ModeSet:
    """First ``n`` clamped-free modes of a beam of length ``length_m``."""

    n: int
    length_m: float

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f'n_modes must be >= 1, got {self.n}')
        if not self.length_m > 0:
            raise ValueError(f'length_m must be > 0, got {self.length_m}')

    @property
    def beta(self) -> np.ndarray:
        return np.array(clamped_free_roots(self.n))

    @property
    def b(self) -> np.ndarray:
        """Wavenumbers beta_i / l [1/m], shape (n,)."""
        return self.beta / self.length_m

    def _gk(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        beta = self.beta
        c, s = np.cos(beta), np.sin(beta)
        em = np.exp(-beta)
        cosh = np.cosh(beta)
        gamma = (s + np.sinh(beta)) / (c + cosh)
        # (gamma - 1) e^beta, computed without cancellation
        gm1_eb = (s - c - em) / (c * em + 0.5 * (1.0 + em * em))
        kappa = -gamma * c + s + 0.5 * (gm1_eb + (gamma + 1.0) * em)
        return gamma, gm1_eb, kappa

    def _hyper(self, y: np.ndarray, sign: float) -> np.ndarray:
        """Gamma cosh(y) - sinh(y) (sign=+1) or gamma sinh(y) - cosh(y) (sign=-1), stable."""
        gamma, gm1_eb, _ = self._gk()
        beta = self.beta
        # (gamma - 1) e^y = gm1_eb * e^(y - beta)
        return 0.5 * (gm1_eb * np.exp(y - beta) + sign * (gamma + 1.0) * np.exp(-y))

    def w(self, x: np.ndarray, deriv: int = 0) -> np.ndarray:
        """
        Mode shapes or their derivatives.

        Parameters
        ----------
        x : array (M,) positions along the needle from the clamp [m], 0 <= x <= l.
        deriv : 0, 1 or 2.

        Returns
        -------
        array (M, n)
        """
        x = np.asarray(x, dtype=float)[:, None]
        gamma, _, kappa = self._gk()
        b = self.b
        y = b * x
        if deriv == 0:
            v = -gamma * np.cos(y) + np.sin(y) + self._hyper(y, +1.0)
        elif deriv == 1:
            v = b * (gamma * np.sin(y) + np.cos(y) + self._hyper(y, -1.0))
        elif deriv == 2:
            v = b ** 2 * (gamma * np.cos(y) - np.sin(y) + self._hyper(y, +1.0))
        else:
            raise ValueError(f'deriv must be 0, 1 or 2, got {deriv}')
        return v / kappa

    def tip_kernel(self) -> tuple[np.ndarray, np.ndarray]:
        """
        Expansion of W_i(l - s) in exponential-type functions of the distance s behind the tip.

        ``W_i(l - s) = sum_m coef[i, m] e_m(s)`` with, for mode i, the four basis functions
        ``cos(b_i s), sin(b_i s), exp(-b_i s), exp(b_i s)`` at columns ``4i .. 4i+3``.

        Returns
        -------
        coef : array (n, 4n)
        b : array (n,) wavenumbers [1/m]
        """
        gamma, gm1_eb, kappa = self._gk()
        beta = self.beta
        n = self.n
        coef = np.zeros((n, 4 * n))
        c, s = np.cos(beta), np.sin(beta)
        for i in range(n):
            coef[i, 4 * i + 0] = (-gamma[i] * c[i] + s[i]) / kappa[i]
            coef[i, 4 * i + 1] = (-gamma[i] * s[i] - c[i]) / kappa[i]
            coef[i, 4 * i + 2] = 0.5 * gm1_eb[i] / kappa[i]
            coef[i, 4 * i + 3] = 0.5 * (gamma[i] + 1.0) * math.exp(-beta[i]) / kappa[i]
        return coef, self.b


def kernel_basis(b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Basis functions e_m(s) of ModeSet.tip_kernel: array (len(s), 4n)."""
    s = np.asarray(s, dtype=float)[:, None]
    bs = b[None, :] * s
    out = np.empty((s.shape[0], 4 * b.size))
    out[:, 0::4] = np.cos(bs)
    out[:, 1::4] = np.sin(bs)
    out[:, 2::4] = np.exp(-bs)
    out[:, 3::4] = np.exp(bs)
    return out


def kernel_shift(b: np.ndarray, ds: float | np.ndarray) -> np.ndarray:
    """Matrix (4n, 4n) mapping [e_m(s)] to [e_m(s + ds)]; (K, 4n, 4n) for an array of K shifts."""
    ds_arr = np.atleast_1d(np.asarray(ds, dtype=float))
    n = b.size
    lam = np.zeros((ds_arr.size, 4 * n, 4 * n))
    bd = ds_arr[:, None] * b[None, :]  # (K, n)
    c, s = np.cos(bd), np.sin(bd)
    j = 4 * np.arange(n)
    lam[:, j, j], lam[:, j, j + 1] = c, -s
    lam[:, j + 1, j], lam[:, j + 1, j + 1] = s, c
    lam[:, j + 2, j + 2] = np.exp(-bd)
    lam[:, j + 3, j + 3] = np.exp(bd)
    return lam[0] if np.ndim(ds) == 0 else lam
