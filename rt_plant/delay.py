"""The plant's input delay: a pure delay on the command, on top of the command delay.

A command computed from the sample of tick k reaches the plant tau T after the tick
(tau: the scenario's ``delay_fraction``, or the arrival fraction the real-time plant
measures); a plant with an input delay d (``input_delay_s``: the amplifier's, the DAC's,
the computation a drive reports with its model) applies it d later still, at

    t_k + (tau + d/T) T = t_{k+n} + f T,      n = floor(tau + d/T),  f = tau + d/T - n.

So command k switches the input in period k + n, at the fraction f of it: the split-period
update of :mod:`rt_plant.linear` with H(f), n periods later. Both the plant
(:class:`CommandDelay`, used at the top of :meth:`rt_plant.plant.Plant.step`) and the
design's discrete model (:class:`rt_plant.discrete.DiscretePlant`: z^-n times the
split-period model at f) take n and f from :func:`split_delay`, so they agree exactly.

With a fixed tau every period has exactly one switch (command k - n at f). With an arrival
fraction that changes from period to period (the real-time plant) two commands can land
in the same period (tau_k near 1, tau_{k+1} near 0 with d shifting both past a tick) and
a period can have none: the later command supersedes the earlier one (it is applied at its
own arrival, the earlier is dropped: an error of at most |u_k - u_{k-1}| over the part of a
period between them, the rule the emulator applies to late commands), and a period without
a switch holds the input (docs/decisions.md D18). A command equal to the one pending for
the same period (the real-time plant re-sends the held command in a period without a new
one) leaves the pending switch as it was.
"""
from __future__ import annotations

import math

#: a total delay within this many periods of a whole number is that whole number (the sum
#: tau + d/T of decimal inputs is not exact in binary: 0.2 + 20e-6 * 40000 = 0.9999999999999999)
_SNAP = 1e-9


def split_delay(delay_fraction: float, input_delay_s: float, dt: float) -> tuple[int, float]:
    """(n, f): the command of tick k switches the input in period k + n at f T (module doc).

    Without an input delay this is exactly ``(0, delay_fraction)``."""
    if not input_delay_s:
        return 0, float(delay_fraction)
    D = float(delay_fraction) + float(input_delay_s) / float(dt)
    n = math.floor(D + _SNAP)
    f = D - n
    if abs(f) < _SNAP:
        f = 0.0
    return int(n), float(f)


class CommandDelay:
    """The commands in flight: a ring of one slot per period, preallocated.

    ``push(k, u, tau)`` files command k (``tau=None``: the fixed fraction) in the slot of the
    period it switches in; ``pop(k)`` returns ``(u, tau)`` of the switch in period k, with
    ``tau=None`` for the fixed fraction f, or ``(None, None)`` when nothing switches in it.
    ``u`` may be a float or a numpy array (a batch, fixed fraction only)."""

    def __init__(self, delay_fraction: float, input_delay_s: float, dt: float):
        self.dt = float(dt)
        self.d = float(input_delay_s) / self.dt                 # the input delay in periods
        self.n, self.f = split_delay(delay_fraction, input_delay_s, dt)
        self.size = int(math.floor(1.0 + self.d + _SNAP)) + 2  # n_k <= floor(tau + d) < 1 + d
        self.reset()

    def reset(self) -> None:
        self.slot_u = [None] * self.size
        self.slot_f = [None] * self.size

    def push(self, k: int, u, tau=None) -> None:
        if tau is None:
            j, f = k + self.n, None
        else:
            D = tau + self.d
            n = math.floor(D + _SNAP)
            f = D - n
            if abs(f) < _SNAP:
                f = 0.0
            j = k + n
        i = j % self.size
        old = self.slot_u[i]
        if old is not None and old.__class__ is float and old == u:
            return                  # the same value again (a held period re-sends it): no new switch
        self.slot_u[i] = u          # a later command landing in the same period supersedes
        self.slot_f[i] = f

    def pop(self, k: int):
        i = k % self.size
        u = self.slot_u[i]
        if u is None:
            return None, None
        f = self.slot_f[i]
        self.slot_u[i] = None
        self.slot_f[i] = None
        return u, f
