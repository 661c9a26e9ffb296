"""Motion models: the constant-jerk transition and its exact process covariance, the thesis's discretised
constant-jerk filter matrices, and the constant-velocity model. Pure numpy, per axis (the three axes are independent
and share the same matrices).

Constant jerk, per axis, state ``x = [p, v, a, j]`` driven by white jerk-rate noise of density ``q`` (m^2/s^7):

    F(T) = [[1, T, T^2/2, T^3/6],          Q(T) = q [[T^7/252, T^6/72, T^5/30, T^4/24],
            [0, 1, T,     T^2/2],                    [T^6/72,  T^5/20, T^4/8,  T^3/6 ],
            [0, 0, 1,     T    ],                    [T^5/30,  T^4/8,  T^3/3,  T^2/2 ],
            [0, 0, 0,     1    ]]                    [T^4/24,  T^3/6,  T^2/2,  T     ]]

(``Q = int_0^T F(s) G q G^T F(s)^T ds`` with ``G = e_4``; identical to filterpy's ``Q_continuous_white_noise(dim=4)``.)
At T = 0.1 s the eigenvalues of Q span about 1e-11: see :mod:`.factor_graph` for how the chain copes.

Scaled state ``s = D x`` with ``D = diag(1, T0, T0^2, T0^3)`` (``[p, v T0, a T0^2, j T0^3]``, all in metres) makes the
blocks of F and Q comparable in size: ``F_s = D F D^-1``, ``Q_s = D Q D``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DEFAULT_P0_SIGMAS", "cj_F", "cj_Q", "cv_F", "cv_Q", "scale_matrix", "thesis_F", "thesis_Q"]

# Prior sigmas of a new constant-jerk chain's [v m/s, a m/s^2, j m/s^3] (TrackerConfig.p0_sigmas). Defined here, not in
# .factor_graph, so that the configuration does not import GTSAM.
DEFAULT_P0_SIGMAS = (2.0, 0.5, 1.0)


def cj_F(dt_s: float, order: int = 4) -> np.ndarray:
    """(order, order) transition of the nearly-constant (order-1)-th derivative model over ``dt_s`` (s)."""
    F = np.eye(order)
    for i in range(order):
        for j in range(i + 1, order):
            F[i, j] = dt_s ** (j - i) / math.factorial(j - i)
    return F


def cj_Q(dt_s: float, q: float, order: int = 4) -> np.ndarray:
    """Exact process covariance of white noise of density ``q`` on the derivative after the last state (per axis).

    ``Q[i, j] = q T^(a+b+1) / ((a+b+1) a! b!)`` with ``a = order-1-i``, ``b = order-1-j``. order 4: constant jerk
    (q in m^2/s^7); order 2: constant velocity (white acceleration, q in m^2/s^3).
    """
    Q = np.empty((order, order))
    for i in range(order):
        for j in range(order):
            a, b = order - 1 - i, order - 1 - j
            Q[i, j] = dt_s ** (a + b + 1) / ((a + b + 1) * math.factorial(a) * math.factorial(b))
    return q * Q


def cv_F(dt_s: float) -> np.ndarray:
    """(2, 2) constant-velocity transition."""
    return cj_F(dt_s, 2)


def cv_Q(dt_s: float, q: float) -> np.ndarray:
    """(2, 2) white-acceleration process covariance, density ``q`` (m^2/s^3): q [[T^3/3, T^2/2], [T^2/2, T]]."""
    return cj_Q(dt_s, q, 2)


def thesis_F(dt_s: float) -> np.ndarray:
    """The thesis's equation 4.2: the discretised constant-jerk transition (the same matrix as :func:`cj_F`)."""
    return cj_F(dt_s, 4)


def thesis_Q() -> np.ndarray:
    """The thesis's process noise, used per step as written: diag(0, 0, 0, 1e-5)."""
    return np.diag([0.0, 0.0, 0.0, 1e-5])


def scale_matrix(dt0_s: float, order: int = 4) -> np.ndarray:
    """``D = diag(1, T0, T0^2, ...)``: maps ``[p, v, a, j]`` to the metre-valued scaled state."""
    return np.diag([dt0_s**k for k in range(order)])


class StackedModel:
    """Full-state (derivative-major, 3 axes) ``F = F1 (x) I3`` and ``Q = Q1 (x) I3`` for a per-axis model, cached
    per step length (ns) because a 10 Hz tracker sees the same few step lengths over and over.

    f1(dt) -> (n, n), q1(dt) -> (n, n): the per-axis transition and process covariance.
    """

    def __init__(self, f1, q1, max_cache: int = 256) -> None:
        self._f1, self._q1 = f1, q1
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per-axis (F1, Q1), the first max_cache steps
        self._full: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # their (F, Q), built when a caller needs them
        self._max = max_cache

    def _axis(self, dt_s: float) -> tuple[int, np.ndarray, np.ndarray, bool]:
        """(key, F1, Q1, cached) for a step of ``dt_s``."""
        key = int(round(dt_s * 1e9))
        hit = self._cache.get(key)
        if hit is not None:
            return key, hit[0], hit[1], True
        F1, Q1 = self._f1(dt_s), self._q1(dt_s)
        if len(self._cache) < self._max:
            self._cache[key] = (F1, Q1)
            return key, F1, Q1, True
        return key, F1, Q1, False

    def get(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F (3n, 3n), Q (3n, 3n), F1 (n, n), Q1 (n, n)) for a step of ``dt_s``."""
        key, F1, Q1, cached = self._axis(dt_s)
        full = self._full.get(key) if cached else None
        if full is None:
            I3 = np.eye(3)
            full = (np.kron(F1, I3), np.kron(Q1, I3))
            if cached:
                self._full[key] = full
        return full[0], full[1], F1, Q1

    def predict_positions(self, x: np.ndarray, P: np.ndarray, dts_s: np.ndarray):
        """Positions (H, 3), position covariances (H, 3, 3) and velocities (H, 3) at ``dts_s`` ahead of (x, P),
        using only the position/velocity rows of F (no full propagation)."""
        n = x.size // 3
        per_axis = [self._axis(float(h)) for h in dts_s]  # (the 3n x 3n F and Q are not needed here)
        rows = np.array([e[1][:2] for e in per_axis])  # (H, 2, n): position and velocity rows
        qpp = np.array([e[2][0, 0] for e in per_axis])
        xb = x.reshape(n, 3)
        Pb = P.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)  # (n, n, 3, 3) blocks
        pos = rows[:, 0, :] @ xb
        vel = rows[:, 1, :] @ xb
        f = rows[:, 0, :]
        cov = np.einsum("hi,hj,ijab->hab", f, f, Pb) + qpp[:, None, None] * np.eye(3)[None]
        return pos, cov, vel
