"""The plant's linear part as a sampled-data model: what the controller sees.

A command u[k] computed from the sample y[k] reaches the plant tau T after the tick (the
command delay) and, with the plant's input delay d, switches the input in period k + n at
the fraction f of it (tau + d/T = n + f, :func:`rt_plant.delay.split_delay`). Per
second-order section b, with Phi, Gamma = Gamma(T), H = Gamma((1 - f) T) of the exact ZOH
(:mod:`rt_plant.linear`, as the plant steps it),

    x_b[k+1] = Phi_b x_b[k] + H_b u[k-n] + (Gamma_b - H_b) u[k-n-1],    y = sum_b c_b x_b
    G_d(z)   = z^-n sum_b c_b (zI - Phi_b)^-1 (H_b + (Gamma_b - H_b) z^-1),

c_b = [n0_b, n1_b]. A force held over the period from the tick (F_d, the force noise)
enters through Gamma(T), undelayed. Without an input delay n = 0 and f = tau.

The same model serves the design layer (:mod:`rt_controller.design`), the per-case margins
of a robust run (a perturbed plant's sections, :meth:`DiscretePlant.from_params`) and the
``frf`` report (:meth:`rt_plant.plant.Plant.discrete_response`).
"""
from __future__ import annotations

import math

import numpy as np

from .delay import split_delay
from .linear import gamma, zoh


class DiscretePlant:
    """The plant's linear part as the controller sees it: ZOH with the command delay and the
    plant's input delay (module doc).

    Built from the section parameters (alpha0, alpha1, n0, n1 per section, as in
    :class:`rt_plant.plant.PlantParams`), so a perturbed plant of a batch designs and is
    judged the same way as the nominal one.
    """

    def __init__(self, alpha0, alpha1, n0, n1, dt: float, delay_fraction: float, input_delay_s: float = 0.0):
        self.dt, self.tau = float(dt), float(delay_fraction)
        self.input_delay_s = float(input_delay_s)
        self.n_delay, self.f = split_delay(self.tau, self.input_delay_s, self.dt)
        self.alpha0, self.alpha1 = np.asarray(alpha0, float), np.asarray(alpha1, float)
        self.n0, self.n1 = np.asarray(n0, float), np.asarray(n1, float)
        P11, P12, P21, P22, G1, G2 = zoh(self.alpha0, self.alpha1, self.dt)
        H1, H2 = gamma(self.alpha0, self.alpha1, (1.0 - self.f) * self.dt)
        self.P = tuple(np.atleast_1d(np.asarray(v, float)) for v in (P11, P12, P21, P22))
        self.G = (np.atleast_1d(np.asarray(G1, float)), np.atleast_1d(np.asarray(G2, float)))
        self.H = (np.atleast_1d(np.asarray(H1, float)), np.atleast_1d(np.asarray(H2, float)))

    @classmethod
    def from_spec(cls, spec, rate_hz: float, delay_fraction: float) -> "DiscretePlant":
        b = spec.blocks
        return cls([x.alpha0 for x in b], [x.alpha1 for x in b], [x.n0 for x in b], [x.n1 for x in b],
                   1.0 / rate_hz, delay_fraction, spec.input_delay_s)

    @classmethod
    def from_params(cls, params, dt: float, delay_fraction: float, input_delay_s: float = 0.0) -> "DiscretePlant":
        """From one plant's :class:`rt_plant.plant.PlantParams` (``params.select(j)`` of a batch)."""
        f = [float(v) for v in params.alpha0], [float(v) for v in params.alpha1]
        return cls(f[0], f[1], [float(v) for v in params.n0], [float(v) for v in params.n1], dt, delay_fraction,
                   input_delay_s)

    def _resp(self, z, v1, v2):
        """sum_b c_b (zI - Phi_b)^-1 [v1_b, v2_b] at the points z."""
        P11, P12, P21, P22 = (p[None, :] for p in self.P)
        z = np.asarray(z)[:, None]
        a, b, c, d = z - P11, -P12, -P21, z - P22
        det = a * d - b * c
        x1 = (d * v1[None, :] - b * v2[None, :]) / det
        x2 = (-c * v1[None, :] + a * v2[None, :]) / det
        return (self.n0[None, :] * x1 + self.n1[None, :] * x2).sum(axis=1)

    def response_u(self, z) -> np.ndarray:
        """G_d(z) from the command (module doc)."""
        z = np.asarray(z)
        zi = 1.0 / z
        (H1, H2), (G1, G2) = self.H, self.G
        g = self._resp(z, H1, H2) + zi * self._resp(z, G1 - H1, G2 - H2)
        return g * zi ** self.n_delay if self.n_delay else g

    def response_f(self, z) -> np.ndarray:
        """From a force held over the period from the tick (F_d, force noise): Gamma(T)."""
        return self._resp(z, *self.G)

    def statespace(self):
        """(A, B, C) of x[k+1] = A x + B u[k], y = C x; states: 2 per section, then the
        commands in flight u[k-1], ..., u[k-n-1]."""
        nb = len(self.n0)
        nd = self.n_delay + 1
        n = 2 * nb + nd
        A, B, C = np.zeros((n, n)), np.zeros((n, 1)), np.zeros((1, n))
        P11, P12, P21, P22 = self.P
        new = None if self.n_delay == 0 else 2 * nb + self.n_delay - 1     # the state holding u[k-n]
        old = 2 * nb + self.n_delay                                        # the state holding u[k-n-1]
        for b in range(nb):
            i = 2 * b
            A[i:i + 2, i:i + 2] = [[P11[b], P12[b]], [P21[b], P22[b]]]
            A[i, old] = self.G[0][b] - self.H[0][b]
            A[i + 1, old] = self.G[1][b] - self.H[1][b]
            if new is None:
                B[i, 0], B[i + 1, 0] = self.H[0][b], self.H[1][b]
            else:
                A[i, new], A[i + 1, new] = self.H[0][b], self.H[1][b]
            C[0, i], C[0, i + 1] = self.n0[b], self.n1[b]
        B[2 * nb, 0] = 1.0                          # u[k-1] <- u[k]
        for j in range(1, nd):
            A[2 * nb + j, 2 * nb + j - 1] = 1.0     # u[k-j-1] <- u[k-j]
        return A, B, C

    def modes(self) -> list[tuple[float, float]]:
        """(frequency Hz, damping) of every resonant section, folded below Nyquist."""
        fs = 1.0 / self.dt
        out = []
        for a0, a1 in zip(self.alpha0, self.alpha1):
            if a0 > 0 and a1 * a1 < 4 * a0:
                f = math.sqrt(a0) / (2 * math.pi)
                fa = abs(f - round(f / fs) * fs)
                if 0 < fa < 0.5 * fs:
                    out.append((fa, a1 / (2 * math.sqrt(a0))))
        return out


def section_zeros(alpha0, alpha1, n0, n1, w_ref: float | None = None) -> np.ndarray:
    """Zeros of G(s) = sum_b (n1_b s + n0_b)/(s^2 + alpha1_b s + alpha0_b) [rad/s]: the
    finite generalised eigenvalues of the system's Rosenbrock pencil
    [[A, B], [C, 0]] - s [[I, 0], [0, 0]] (the transmission zeros of the block-diagonal
    companion realisation), computed with time scaled by ``w_ref`` (default: the geometric
    mean of the sections' natural frequencies) so that the pencil is well conditioned."""
    from scipy.linalg import eigvals

    a0, a1 = np.asarray(alpha0, float), np.asarray(alpha1, float)
    b0, b1 = np.asarray(n0, float), np.asarray(n1, float)
    nb = len(a0)
    if w_ref is None:
        w = np.sqrt(a0[a0 > 0])
        w_ref = float(np.exp(np.mean(np.log(w)))) if w.size else 1.0
    # s = w_ref s': per section x1'' = -a0 x1 - a1 x1' + u, in s': a0/w^2, a1/w; y scaled by w^2
    n = 2 * nb
    M, N = np.zeros((n + 1, n + 1)), np.zeros((n + 1, n + 1))
    for b in range(nb):
        i = 2 * b
        M[i, i + 1] = 1.0
        M[i + 1, i] = -a0[b] / w_ref ** 2
        M[i + 1, i + 1] = -a1[b] / w_ref
        M[i + 1, n] = 1.0
        M[n, i] = b0[b] / w_ref ** 2
        M[n, i + 1] = b1[b] / w_ref
        N[i, i] = N[i + 1, i + 1] = 1.0
    with np.errstate(all="ignore"):
        ev = eigvals(M, N)
    ev = ev[np.isfinite(ev)]
    return ev * w_ref
