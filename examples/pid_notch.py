"""PID + lead + notches: the track-following loop a drive engineer writes first, as a law of
your own for hdd-hil (docs/controllers.md).

    hdd-hil design   --controller examples/pid_notch.py:PidNotch                     # its margins
    hdd-hil simulate --controller examples/pid_notch.py:PidNotch --scenario runout
    hdd-hil run      --controller examples/pid_notch.py:PidNotch --scenario runout --mode realtime

The numbers are not invented here: they come from the design layer of hdd-hil
(rt_controller/design.py, docs/design.md) for the plant the rig runs, the track-following part
of its MSC design, the same law examples/c_dut/ runs in C:

    C(z) = k_p + k_d D(z) + k_i I(z),   D = (1 - z^-1)/T,   I = T z^-1 / (1 - z^-1)
    k_p = k_s k1,  k_d = k_s,  k_i = k_s k1 k_i^MSC       (docs/design.md: C = k_s (D + k1) + k_s k1 k_i I)

The derivative's zero at k1 (below crossover) is the loop's phase lead. The PID's output goes
through the designed command filter F(z): a 2nd-order low-pass, on idcarc_drive the inverse of
the 70 Hz pole/zero doublet, and the notches on the modes that would eat the gain margin
(2.2 and 4 kHz): biquads in transposed direct form II. So u = u_ff - F(z) C(z) e with
e = y_m - y_d and the model feedforward u_ff = J a_d + B v_d + K y_d of the reference where the
command acts. ``linear()`` gives F C to the design layer, which judges it on the discretised
plant with the command delay (``hdd-hil design`` / every run's ``design`` in its JSON).

Anti-windup: the integrator holds while the command is at the amplifier limit (in a long
seek); in track following nothing saturates and the law is exactly ``linear()``.
"""
from __future__ import annotations

import numpy as np


class PidNotch:
    """PID + lead + low-pass + notches (the design layer's MSC track-following loop), with feedforward."""

    def __init__(self, setup):
        from rt_controller.design import cached_design     # the design layer: gains and filter for this plant

        dsg = cached_design(setup.plant, "msc", setup.rate_hz, setup.delay_fraction)
        g = dsg.params["msc"]
        T = setup.dt
        self.T = T
        self.kp = g["k_s"] * g["k1"]                # A/m
        self.kd = g["k_s"]                          # A s/m
        self.ki = g["k_s"] * g["k1"] * g["k_i"]     # A/(m s)
        #: (b0, b1, b2, a1, a2) of every section, in z^-1 (a0 = 1)
        self.sections = [(s.b0, s.b1, s.b2, s.a1, s.a2) for s in dsg.sections]
        self.labels = [s.describe() for s in dsg.sections]
        d = setup.design
        self.J, self.B, self.K, self.i_max = d.J, d.B, d.K, d.current_limit
        self.reference = setup.reference
        self.lead = 0.5 + setup.delay_fraction      # the command acts, on average, this many periods on
        self.reset()

    def reset(self) -> None:
        self.e_prev = 0.0                            # e[-1]: at rest on the reference
        self.integral = 0.0                          # sum of T e[j], j < k
        self.state = [[0.0, 0.0] for _ in self.sections]
        self.u = self.u_ff = self.e = 0.0

    def step(self, y_m: float, k: int) -> float:
        y_d = self.reference(k)[0]
        e = y_m - y_d
        de = (e - self.e_prev) / self.T
        self.e_prev = e
        x = self.kp * e + self.kd * de + self.ki * self.integral      # C(z) e
        for (b0, b1, b2, a1, a2), s in zip(self.sections, self.state):   # F(z): transposed direct form II
            y = b0 * x + s[0]
            s[0] = b1 * x - a1 * y + s[1]
            s[1] = b2 * x - a2 * y
            x = y
        r, v, a = self.reference(k + self.lead)
        u_ff = self.J * a + self.B * v + self.K * r
        u = u_ff - x
        self.integral = self.integral + self.T * e * (abs(u) < self.i_max)   # anti-windup: hold at the limit
        self.u, self.u_ff, self.e = u, u_ff, e
        return u

    #: the same arithmetic on arrays of runs (robust, tolerance: one object for a batch)
    step_batch = step

    def telemetry(self) -> dict:
        return {"e_nm": float(self.e) * 1e9, "integral_a": float(self.ki * self.integral), "u_ff_a": float(self.u_ff)}

    def linear(self):
        """(num, den) of F(z) C(z) in powers of z^-1: u = -F C y in track following."""
        T, kp, kd, ki = self.T, self.kp, self.kd, self.ki
        # C = kp + kd (1 - z^-1)/T + ki T z^-1/(1 - z^-1), over the common denominator 1 - z^-1
        num = np.array([kp + kd / T, -kp - 2 * kd / T + ki * T, kd / T])
        den = np.array([1.0, -1.0])
        for b0, b1, b2, a1, a2 in self.sections:
            num = np.polymul(num, [b0, b1, b2])
            den = np.polymul(den, [1.0, a1, a2])
        return num, den
