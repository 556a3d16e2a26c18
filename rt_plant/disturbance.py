"""Disturbances of a run: force steps/impulses, runout (RRO, NRRO) and sensor noise.

All seeded and reproducible. Where each enters:

* force disturbance F_d (current-equivalent, A) enters the actuator input, eq. (1): force
  events (steps) and a white force noise (windage, amplifier noise), one normal sample
  per period held over it;
* RRO, NRRO and sensor noise enter the *measured* position only, never the true head
  position: y_m = y + rro + nrro + noise, and PES = target track - y_m.

RRO is a sum of spindle harmonics sum_h a_h sin(h w_s t + phi_h), evaluated exactly at
each sample time (no recursion, no drift). NRRO is white noise through second-order
shaping filters (``lowpass``: w^2/(s^2 + 2 zeta w s + w^2); ``bandpass``:
2 zeta w s/(s^2 + 2 zeta w s + w^2)), discretised exactly for a noise sample held over a
period, each scaled so that its stationary standard deviation is ``sigma_m``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace


from .linear import zoh
from .spec import Harmonic, NrroComponent, Runout


@dataclass(frozen=True)
class ForceEvent:
    """F_d = amplitude_a for t_on <= t < t_off (a step when t_off is inf)."""

    t_on: float
    amplitude_a: float
    t_off: float = math.inf


@dataclass(frozen=True)
class Disturbance:
    force: tuple[ForceEvent, ...] = ()
    rro: tuple[Harmonic, ...] = ()
    nrro: tuple[NrroComponent, ...] = ()
    sensor_noise_m: float = 0.0
    force_noise_a: float = 0.0      # A, std of the white force noise held over each period
    extras: dict = field(default_factory=dict, compare=False)

    @classmethod
    def none(cls) -> "Disturbance":
        return cls()

    @classmethod
    def from_runout(cls, runout: Runout, *, rro: bool = True, nrro: bool = True,
                    noise: bool = True, force: tuple[ForceEvent, ...] = (),
                    force_noise: bool = False) -> "Disturbance":
        return cls(force=force, rro=runout.rro if rro else (), nrro=runout.nrro if nrro else (),
                   sensor_noise_m=runout.sensor_noise_m if noise else 0.0,
                   force_noise_a=runout.force_noise_a if force_noise else 0.0)

    def with_force(self, *events: ForceEvent) -> "Disturbance":
        return replace(self, force=self.force + tuple(events))


def force_at(events: tuple[ForceEvent, ...], t: float) -> float:
    d = 0.0
    for ev in events:
        if ev.t_on <= t < ev.t_off:
            d += ev.amplitude_a
    return d


def nrro_filters(components: tuple[NrroComponent, ...], dt: float):
    """Discrete shaping filters: per component (P11, P12, P21, P22, G1, G2, c1, c2).

    The output y = c1 z1 + c2 z2 has stationary std ``sigma_m`` for unit-variance white
    input held over each period (discrete Lyapunov equation of the exact ZOH model).
    Memoised per (components, dt): the variance's sum takes ~6 ms a filter, and every plant
    a process builds (the study builds 64) has the same ones.
    """
    return list(_nrro_filters(tuple(components), float(dt)))


@functools.lru_cache(maxsize=64)
def _nrro_filters(components: tuple[NrroComponent, ...], dt: float) -> tuple:
    out = []
    for c in components:
        w = 2 * math.pi * c.freq_hz
        a0, a1 = w * w, 2 * c.zeta * w
        n0, n1 = (w * w, 0.0) if c.kind == "lowpass" else (0.0, 2 * c.zeta * w)
        P11, P12, P21, P22, G1, G2 = (float(v) for v in zoh(a0, a1, dt))
        std = math.sqrt(_output_variance((P11, P12, P21, P22), (G1, G2), (n0, n1)))
        scale = c.sigma_m / std if std > 0 else 0.0
        out.append((P11, P12, P21, P22, G1, G2, n0 * scale, n1 * scale))
    return tuple(out)


def _output_variance(P, G, c, rtol: float = 1e-15, max_terms: int = 10_000_000) -> float:
    """Stationary output variance for unit white input: sum_k (c Phi^k Gamma)^2.

    Summed directly (the impulse response decays geometrically); the 2x2 Lyapunov
    solver is ill-conditioned here because x1 and x2 differ by w^2 in scale.
    """
    P11, P12, P21, P22 = P
    a, b = G
    c1, c2 = c
    total = 0.0
    for _ in range(max_terms):
        h = c1 * a + c2 * b
        total += h * h
        a, b = P11 * a + P12 * b, P21 * a + P22 * b
        if abs(a) + abs(b) < rtol * (abs(G[0]) + abs(G[1])):   # decayed to 1e-15 of the impulse
            break
    return total
