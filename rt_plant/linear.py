"""Exact zero-order-hold discretisation of the block form, and the split-period update.

Each block of :class:`rt_plant.spec.PlantSpec` is a second-order section in companion
form, driven by the input w (current-equivalent, A):

    x1' = x2
    x2' = -alpha0 x1 - alpha1 x2 + w,          y_b = n0 x1 + n1 x2.

With Phi(s) = e^{A s} and Gamma(s) = int_0^s e^{A r} b dr, an input held at w over one
period T gives the exact ZOH update x[k+1] = Phi(T) x[k] + Gamma(T) w.

Split period. If the command switches from u_old to u_new at tau*T after the tick,

    x(T) = Phi(T) x + Phi((1-tau)T) Gamma(tau T) u_old + Gamma((1-tau)T) u_new
         = Phi(T) x + Gamma(T) u_old + Gamma((1-tau)T) (u_new - u_old),

using Phi((1-tau)T) Gamma(tau T) = Gamma(T) - Gamma((1-tau)T). So one extra vector
H(tau) = Gamma((1-tau)T) per block makes the update exact for an input that switches at
tau; tau = 0 gives H = Gamma(T) and the plain update with u_new.

Phi(T), Gamma(T) (and H for a fixed tau) are computed with the matrix exponential of the
augmented matrix [[A, b], [0, 0]] (Van Loan), vectorised over blocks and plants. For a
tau that changes every period (the real-time plant applies each command at its measured
arrival time), :class:`SplitGamma` evaluates Gamma(s) in closed form from the block's
poles lambda_1, lambda_2 (a few exp/cos/sin, no allocation):

    g2(s) = h(s) = (e^{l1 s} - e^{l2 s}) / (l1 - l2)      (impulse response of x1)
    g1(s) = (E(l1) - E(l2)) / (l1 - l2),  E(l) = (e^{l s} - 1)/l   (E(0) = s)
    double pole l:  h(s) = s e^{l s},  g1(s) = (e^{l s}(l s - 1) + 1)/l^2  (s^2/2 at l = 0).
"""
from __future__ import annotations


import numpy as np
from scipy.linalg import expm


def _augmented(alpha0: np.ndarray, alpha1: np.ndarray, s) -> np.ndarray:
    """Stack of 3x3 matrices [[A, b], [0, 0]] * s for broadcast alpha0, alpha1, s."""
    alpha0, alpha1, s = np.broadcast_arrays(np.asarray(alpha0, float), np.asarray(alpha1, float),
                                            np.asarray(s, float))
    M = np.zeros(alpha0.shape + (3, 3))
    M[..., 0, 1] = s
    M[..., 1, 0] = -alpha0 * s
    M[..., 1, 1] = -alpha1 * s
    M[..., 1, 2] = s
    return M


def zoh(alpha0, alpha1, s, method: str = "auto"):
    """Exact ZOH of blocks over a hold time ``s``.

    Returns ``(P11, P12, P21, P22, G1, G2)``, arrays broadcast over the inputs, where
    Phi(s) = [[P11, P12], [P21, P22]] and Gamma(s) = [G1, G2].

    ``method="expm"``: matrix exponential of the augmented matrix (Van Loan);
    ``"closed"``: the closed forms below, vectorised (a batch of 1000 plants in ~1 ms
    instead of ~1 s); ``"auto"``: closed forms when every block is a rigid body or a
    resonance, else expm. Closed forms, poles sigma +/- j omega:
    Phi = e^{sigma s} [cos(omega s) I + sin(omega s) (A - sigma I)/omega], Gamma as in
    :class:`SplitGamma`; rigid body 1/(s (s + a)): Phi = [[1, g], [0, e^{-a s}]],
    g = (1 - e^{-a s})/a, Gamma = ((s - g)/a, g).
    """
    a0, a1, s_ = np.broadcast_arrays(np.asarray(alpha0, float), np.asarray(alpha1, float),
                                     np.asarray(s, float))
    rigid = a0 == 0.0
    resonant = a1 * a1 < 4.0 * a0
    if method == "expm" or (method == "auto" and not np.all(rigid | resonant)):
        E = expm(_augmented(alpha0, alpha1, s))
        return (E[..., 0, 0], E[..., 0, 1], E[..., 1, 0], E[..., 1, 1], E[..., 0, 2], E[..., 1, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        # resonant sections
        sigma = -a1 / 2.0
        omega = np.sqrt(np.where(resonant, 4.0 * a0 - a1 * a1, 1.0)) / 2.0
        es, c, sn = np.exp(sigma * s_), np.cos(omega * s_), np.sin(omega * s_)
        k = es * sn / omega
        R = (es * c - sigma * k, k, -a0 * k, es * c + (-a1 - sigma) * k,
             # 1 - e^{sigma s} cos = -expm1(sigma s) cos + 2 sin^2(omega s / 2)
             (-np.expm1(sigma * s_) * c + 2.0 * np.sin(omega * s_ / 2.0) ** 2 + sigma * k) / a0, k)
        # rigid body, a = alpha1 (a = 0: double integrator)
        a = a1
        g = np.where(a > 0, -np.expm1(-a * s_) / np.where(a > 0, a, 1.0), s_)
        G1r = np.where(a > 0, (s_ - g) / np.where(a > 0, a, 1.0), 0.5 * s_ * s_)
        Q = (np.ones_like(s_), g, np.zeros_like(s_), np.where(a > 0, np.exp(-a * s_), 1.0), G1r, g)
    return tuple(np.where(rigid, q, r) for q, r in zip(Q, R))


def gamma(alpha0, alpha1, s):
    """Gamma(s) = int_0^s e^{A r} b dr, as ``(G1, G2)``."""
    out = zoh(alpha0, alpha1, s)
    return out[4], out[5]


class SplitGamma:
    """Closed-form Gamma(s) of a set of blocks, for plain floats (one plant).

    ``eval(s, g1, g2)`` writes Gamma_b(s) of every block b into ``g1`` and ``g2`` (lists or
    arrays of one float per block).

    * resonant block, poles l = sigma +/- j omega: with q = e^{l s},
      Gamma(s) = (Re q - 1) A^{-1} b + Im q A^{-1}(A - sigma I) b / omega, i.e.
      g1 = (1 - Re q + Im q sigma/omega) / alpha0,  g2 = Im q / omega
      (the step and impulse responses of 1/(s^2 + alpha1 s + alpha0));
    * rigid body 1/(s (s + a)): g2 = (1 - e^{-a s})/a, g1 = (s - g2)/a
      (s and s^2/2 for the double integrator a = 0).

    The arithmetic is the plant kernel's (:func:`rt_plant.kernel.gamma_split`, the same code
    the plant steps with a per-step arrival fraction). Blocks with two distinct real poles
    away from the origin are not supported (the plant loader rejects them).
    """

    def __init__(self, alpha0: list[float], alpha1: list[float]):
        from . import kernel
        a0 = np.asarray(alpha0, float)[:, None]
        a1 = np.asarray(alpha1, float)[:, None]
        for x0, x1 in zip(a0[:, 0], a1[:, 0]):
            if x0 != 0.0 and x1 * x1 - 4.0 * x0 >= 0:
                raise ValueError("SplitGamma: a block with real poles away from the origin "
                                 f"(alpha0={x0}, alpha1={x1}) is not supported")
        z = np.zeros_like(a0)
        self._C = kernel.coefficients(a0, a1, z, z, (z,) * 4, (z,) * 2, (z,) * 2)
        self._g = np.zeros((2, len(a0)))
        self._kernel = kernel.gamma_split

    def eval(self, s: float, g1, g2) -> None:
        g = self._g
        self._kernel(self._C, float(s), 0, g[0], g[1])
        g1[:] = g[0]
        g2[:] = g[1]

