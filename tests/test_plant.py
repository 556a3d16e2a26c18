"""The plant stepping object (rt_plant.plant, rt_plant.linear, rt_plant.disturbance).

* exact ZOH: step (and random-input) responses equal a scipy reference at the samples;
* split-period update at tau equals two exact sub-updates; tau = 0 equals the plain one;
* Coulomb friction (sign, stiction, no chatter) and Dahl hysteresis (loop, saturation);
* runout: RRO at the spindle harmonics, seeds, measured-only, NRRO level;
* batches: the same math on arrays equals single runs.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import block_diag, expm
from scipy.signal import cont2discrete, dlsim

from rt_plant.disturbance import Disturbance, ForceEvent
from rt_plant.linear import SplitGamma, gamma, zoh
from rt_plant.plant import Plant, PlantParams
from rt_plant.spec import Friction, Hysteresis, load_plant


@pytest.fixture(scope="module")
def paper():
    return load_plant("idcarc_paper")


HORIZON = 8192   # noise samples drawn per stream at reset (>= the steps of every test here)


def mk(spec, dt, dist=None, **kw):
    """A Plant with a short noise horizon (drawing 2^20 normals per reset is slow)."""
    kw.setdefault("horizon", HORIZON)
    return Plant(spec, dt, dist, **kw)


def linear_only(spec):
    return dataclasses.replace(spec, friction=Friction(), hysteresis=Hysteresis())


def rigid_pos_vel(p: Plant):
    rb = p.params.rigid
    n0, n1 = p._c[rb]
    return n0 * p.x1[rb] + n1 * p.x2[rb], p._rv * p.x2[rb]


def block_state_space(spec):
    """Block-diagonal companion form, the same realisation as rt_plant.linear."""
    A = block_diag(*[np.array([[0.0, 1.0], [-b.alpha0, -b.alpha1]]) for b in spec.blocks])
    B = np.tile([0.0, 1.0], len(spec.blocks))[:, None]
    C = np.concatenate([[b.n0, b.n1] for b in spec.blocks])[None, :]
    return A, B, C, np.zeros((1, 1))


def zoh_ref(alpha0, alpha1, s):
    """Independent reference ZOH of blocks: scipy expm of [[A, b], [0, 0]] s, block by block.

    Returns (P11, P12, P21, P22, G1, G2) as arrays over the blocks.
    """
    out = []
    for a0, a1 in zip(alpha0, alpha1):
        M = np.array([[0.0, 1.0, 0.0], [-a0, -a1, 1.0], [0.0, 0.0, 0.0]]) * s
        E = expm(M)
        out.append((E[0, 0], E[0, 1], E[1, 0], E[1, 1], E[0, 2], E[1, 2]))
    return tuple(np.array(v) for v in zip(*out))


def run(p: Plant, u, tau=None, seed=0):
    """Outputs (k = 0 .. len(u)) as an array (len(u)+1, 6) (or (len, 6, n) for a batch)."""
    out = [p.reset(seed)]
    for k in range(len(u)):
        out.append(p.step(u[k], None if tau is None else tau[k]))
    shape = () if p.n_runs is None else (p.n_runs,)
    return np.array([[np.broadcast_to(np.asarray(v, float), shape) for v in o] for o in out])


# ----------------------------------------------------------------------------- exact ZOH

@pytest.mark.parametrize("name", ["idcarc_paper", "modal_example"])
@pytest.mark.parametrize("rate", [5_000.0, None, 50_000.0])
def test_zoh_step_and_random_response_equal_scipy(name, rate):
    spec = linear_only(load_plant(name))
    T = 1.0 / (rate or spec.default_rate_hz)
    Ad, Bd, Cd, Dd, _ = cont2discrete(block_state_space(spec), T, method="zoh")
    rng = np.random.default_rng(3)
    for u in (np.full(1500, 1e-3), rng.uniform(-5e-3, 5e-3, 1500)):
        _, yref, xref = dlsim((Ad, Bd, Cd, Dd, T), u)
        p = mk(spec, T)
        y = [p.reset(0)[0]]
        xs = [np.zeros(2 * len(spec.blocks))]
        for uk in u[:-1]:
            y.append(p.step(uk)[0])
            xs.append(np.ravel(np.column_stack([p.x1, p.x2])))
        y, xs = np.array(y), np.array(xs)
        err = np.max(np.abs(y - yref[:, 0])) / np.max(np.abs(yref))
        # every block's state separately, so the small resonant parts are checked too
        xerr = np.max(np.abs(xs - xref), axis=0) / np.max(np.abs(xref), axis=0)
        print(f"\n{name} T={T * 1e6:.1f} us: y rel err {err:.2g}, worst state rel err {xerr.max():.2g}")
        assert err < 1e-10
        assert xerr.max() < 1e-8


@pytest.mark.parametrize("name", ["idcarc_paper", "modal_example"])
def test_zoh_and_split_gamma_equal_expm_reference(name):
    """linear.zoh / gamma / SplitGamma against scipy expm, for hold times 0 .. 200 us."""
    spec = load_plant(name)
    a0 = [b.alpha0 for b in spec.blocks]
    a1 = [b.alpha1 for b in spec.blocks]
    sg = SplitGamma(a0, a1)
    g1, g2 = [0.0] * len(a0), [0.0] * len(a0)
    for s in np.linspace(0.0, 200e-6, 23):
        ref = zoh_ref(a0, a1, s)
        got = zoh(np.array(a0), np.array(a1), s)
        w2 = np.maximum(a0, 1.0)
        # natural size of each entry (P11, P12, P21, P22, G1, G2) for a block of |pole|^2 w2
        scale = (1.0, s, w2 * s, 1.0, s * s, s)
        for r, g, sc in zip(ref, got, scale):
            assert np.all(np.abs(np.asarray(g) - r) <= 1e-10 * np.asarray(sc) + 1e-300)
        sg.eval(float(s), g1, g2)
        e1, e2 = gamma(np.array(a0), np.array(a1), s)
        for closed, lin, r in ((g1, e1, ref[4]), (g2, e2, ref[5])):
            tol = 1e-10 * np.abs(r) + 1e-15 * np.abs(r).max()
            assert np.all(np.abs(np.asarray(closed) - r) <= tol)
            assert np.all(np.abs(np.asarray(lin) - r) <= tol)


def two_sub_updates(spec, T, u, taus):
    """Reference: hold u_old over tau T, then u_new over (1 - tau) T, each by zoh_ref()."""
    a0 = np.array([b.alpha0 for b in spec.blocks])
    a1 = np.array([b.alpha1 for b in spec.blocks])
    n0 = np.array([b.n0 for b in spec.blocks])
    n1 = np.array([b.n1 for b in spec.blocks])
    x1, x2 = np.zeros(len(a0)), np.zeros(len(a0))
    u_old, ys = 0.0, [0.0]
    cache = {}
    for uk, tau in zip(u, taus):
        if tau not in cache:
            cache[tau] = (zoh_ref(a0, a1, tau * T), zoh_ref(a0, a1, (1.0 - tau) * T))
        for (P11, P12, P21, P22, G1, G2), w in zip(cache[tau], (u_old, uk)):
            x1, x2 = P11 * x1 + P12 * x2 + G1 * w, P21 * x1 + P22 * x2 + G2 * w
        u_old = uk
        ys.append(float(np.sum(n0 * x1 + n1 * x2)))
    return np.array(ys)


@pytest.mark.parametrize("name", ["idcarc_paper", "modal_example"])
def test_split_period_equals_two_sub_updates(name):
    spec = linear_only(load_plant(name))
    T = 1.0 / spec.default_rate_hz
    rng = np.random.default_rng(5)
    n = 600
    u = rng.uniform(-3e-3, 3e-3, n)
    worst = 0.0
    for tau in (0.0, 0.1, 0.37, 0.5, 0.9, 0.999):
        ref = two_sub_updates(spec, T, u, [tau] * n)
        y = run(mk(spec, T, delay_fraction=tau), u)[:, 0]          # fixed tau (expm H)
        err = np.max(np.abs(y - ref)) / np.max(np.abs(ref))
        worst = max(worst, err)
        assert err < 1e-10, (tau, err)
        if tau > 0:  # the arrival matters: a plain update would be far off
            plain = two_sub_updates(spec, T, u, [0.0] * n)
            assert np.max(np.abs(plain - ref)) / np.max(np.abs(ref)) > 1e-4
    # a tau that changes every period (closed-form SplitGamma), incl. 0 and repeats
    taus = [float(t) for t in rng.uniform(0.0, 0.95, n)]
    taus[::7] = [0.0] * len(taus[::7])
    taus[3::11] = [0.25] * len(taus[3::11])
    ref = two_sub_updates(spec, T, u, taus)
    for delay in (0.0, 0.25):
        y = run(mk(spec, T, delay_fraction=delay), u, taus)[:, 0]
        err = np.max(np.abs(y - ref)) / np.max(np.abs(ref))
        worst = max(worst, err)
        assert err < 1e-10, (delay, err)
    print(f"\n{name}: split-period update vs two exact sub-updates: max rel err {worst:.2g}")


def test_tau_zero_equals_plain_update(paper):
    """tau = 0 per step (through SplitGamma) equals the plain ZOH plant, full nonlinear model."""
    T = 1.0 / paper.default_rate_hz
    dist = Disturbance.from_runout(paper.runout, force=(ForceEvent(0.01, 5e-4),))
    rng = np.random.default_rng(8)
    u = rng.uniform(-2e-3, 2e-3, 400)
    plain = run(mk(paper, T, dist), u, seed=4)
    via_split = run(mk(paper, T, dist, delay_fraction=0.4), u, [0.0] * len(u), seed=4)
    assert np.max(np.abs(via_split - plain)) <= 1e-12 * np.max(np.abs(plain))
    # and tau=None on a plant built for tau equals tau per step on a tau=0 plant
    fixed = run(mk(paper, T, dist, delay_fraction=0.4), u, seed=4)
    per_step = run(mk(paper, T, dist), u, [0.4] * len(u), seed=4)
    assert np.max(np.abs(fixed - per_step)) <= 1e-12 * np.max(np.abs(fixed))
    assert np.max(np.abs(fixed - plain)[:, 0]) > 1e-6 * np.max(np.abs(plain[:, 0]))


def test_force_disturbance_enters_the_input(paper):
    T = 1.0 / paper.default_rate_hz
    n = 400
    u = np.full(n, 1e-3)
    with_force = run(mk(paper, T, Disturbance(force=(ForceEvent(0.01, 5e-4),))), u)
    t = np.arange(n) * T
    by_hand = run(mk(paper, T), u + np.where(t >= 0.01, 5e-4, 0.0))
    assert np.max(np.abs(with_force[:, 0] - by_hand[:, 0])) <= 1e-12 * np.max(np.abs(by_hand[:, 0]))
    k_on = int(np.ceil(0.01 / T))
    assert np.all(with_force[1:k_on + 1, 4] == 0) and np.all(with_force[k_on + 1:, 4] == 5e-4)


def test_current_limit_saturates(paper):
    T = 1.0 / paper.default_rate_hz
    big = run(mk(paper, T), np.full(50, 1.0))
    lim = run(mk(paper, T), np.full(50, paper.current_limit))
    assert np.array_equal(big, lim)


# ----------------------------------------------------------------------------- friction

def test_coulomb_friction_opposes_motion(paper):
    """While moving, the input is u - A_f sign(y'): equal to a frictionless plant fed that."""
    T = 1.0 / paper.default_rate_hz
    A_f = 1e-5
    fr = dataclasses.replace(paper, friction=Friction(coulomb=A_f), hysteresis=Hysteresis())
    lin = linear_only(paper)
    for sign in (+1.0, -1.0):
        u = np.full(100, sign * 2e-3)
        y_f = run(mk(fr, T), u)[:, 0]
        y_ref = run(mk(lin, T), u - sign * A_f)[:, 0]
        y_free = run(mk(lin, T), u)[:, 0]
        assert np.max(np.abs(y_f - y_ref)) <= 1e-12 * np.max(np.abs(y_ref))
        assert np.all(sign * (y_f[5:] - y_free[5:]) < 0)          # friction holds it back


def test_coulomb_friction_stops_the_head_without_chatter(paper):
    """Coasting against friction: decelerates, stops, then sticks exactly (Karnopp)."""
    T = 1.0 / paper.default_rate_hz
    fr = dataclasses.replace(paper, friction=Friction(coulomb=1e-5, stick_velocity=1e-4),
                             hysteresis=Hysteresis())
    p = mk(fr, T)
    p.reset(0)
    for _ in range(10):
        p.step(2e-4)                   # a short push: v ~ 2e-4 * 10 T / J ~ 0.1 m/s
    pos, vel = [], []
    for _ in range(4000):
        p.step(0.0)
        y_r, v = rigid_pos_vel(p)
        pos.append(y_r)
        vel.append(v)
    pos, vel = np.array(pos), np.array(vel)
    assert vel[0] > 1e-3
    assert np.all(vel >= 0.0)                       # never reverses: no chatter
    assert np.all(np.diff(pos) >= 0.0)
    k_stop = int(np.argmax(vel == 0.0))
    assert 0 < k_stop < 3000
    # deceleration A_f / J (the viscous pole adds a little)
    t_stop = k_stop * T
    assert 0.8 < (vel[0] / t_stop) / (1e-5 / paper.design.J) < 1.3
    assert np.all(vel[k_stop:] == 0.0) and np.all(pos[k_stop:] == pos[k_stop])
    # at rest, small commands of either sign below A_f: still exactly stuck
    for k in range(2000):
        p.step(0.9e-5 * (1 if k % 2 else -1))
        y_r, v = rigid_pos_vel(p)
        assert v == 0.0 and y_r == pos[k_stop] and p.stuck


@pytest.mark.parametrize("hyst", [False, True])
def test_at_rest_below_A_f_does_not_move_above_it_moves(paper, hyst):
    T = 1.0 / paper.default_rate_hz
    spec = paper if hyst else dataclasses.replace(paper, hysteresis=Hysteresis())
    A_f = spec.friction.coulomb
    rng = np.random.default_rng(1)
    below = run(mk(spec, T), rng.uniform(-0.99 * A_f, 0.99 * A_f, 1000))
    assert np.all(below[:, 0] == 0.0)
    # above A_f (and above A_f + f_c with hysteresis): it breaks away in the sign of u
    u_break = A_f + (spec.hysteresis.f_c if hyst else 0.0)
    for sign in (1.0, -1.0):
        y = run(mk(spec, T), np.full(1000, sign * 1.5 * u_break))[:, 0]
        assert sign * y[-1] > 1e-9
        assert np.all(sign * np.diff(y[1:]) >= -1e-15)


def test_dahl_hysteresis_loop(paper):
    """Slow sinusoidal motion: F_hys vs displacement follows the Dahl ODE, loop area > 0,
    saturates near f_c, |F| <= f_c, and opposes the motion."""
    T = 1.0 / paper.default_rate_hz
    spec = dataclasses.replace(paper, friction=Friction())
    h = spec.hysteresis
    assert h.model == "dahl"
    L = h.f_c / h.sigma                                 # Dahl length: f_c reached over ~L
    p = mk(spec, T)
    p.reset(0)
    X, f0, fc_loop, J = 8 * L, 20.0, 150.0, spec.design.J
    w, wc = 2 * math.pi * f0, 2 * math.pi * fc_loop
    n = int(3 / f0 / T)
    y_prev, xr, F = 0.0, [0.0], [0.0]
    for k in range(n):   # a PD loop tracking X (1 - cos w t): back and forth over ~16 L
        t = k * T
        r, rd, rdd = X * (1 - math.cos(w * t)), X * w * math.sin(w * t), X * w * w * math.cos(w * t)
        v = (p.y - y_prev) / T
        y_prev = p.y
        p.step(J * (rdd + wc * wc * (r - p.y) + 2 * wc * (rd - v)) + spec.design.B * rd)
        xr.append(p.y_r)
        F.append(p.F_hys)
    xr, F = np.array(xr), np.array(F)
    assert np.all(np.abs(F) <= h.f_c * (1 + 1e-12))
    last = slice(n - int(1 / f0 / T), n + 1)           # the last full cycle
    x, Fl = xr[last], F[last]
    D = x.max() - x.min()
    assert D > 10 * L                                   # many Dahl lengths of travel
    area = np.sum(0.5 * (Fl[1:] + Fl[:-1]) * np.diff(x))
    # Dahl is rate independent: the steady loop over a travel D has F = +/- f_c tanh(D/2L)
    # at the turning points and area 2 [f_c D - (f_c + F0) L (1 - e^{-D/L})]
    F0 = h.f_c * math.tanh(D / (2 * L))
    expect = 2 * (h.f_c * D - (h.f_c + F0) * L * (1 - math.exp(-D / L)))
    print(f"\nDahl loop over {D / L:.1f} L: area {area:.4g} A m, model {expect:.4g} "
          f"({area / expect - 1:+.2%}); max |F| {np.abs(Fl).max() / h.f_c:.4f} f_c")
    assert area > 0
    assert abs(area / expect - 1) < 0.02
    assert np.abs(Fl).max() > 0.99 * h.f_c
    # away from the turning points (> 3 L of travel since the last reversal) F is
    # saturated and opposes the motion (it is subtracted from the input)
    dx = np.diff(xr)
    since, far = 0.0, []
    for k in range(1, len(dx)):
        since = since + abs(dx[k]) if np.sign(dx[k]) == np.sign(dx[k - 1]) else abs(dx[k])
        if since > 3 * L:
            far.append(k)
    far = np.array(far)
    assert len(far) > 0.5 * len(dx)
    assert np.all(np.sign(F[far + 1]) == np.sign(dx[far]))
    assert np.all(np.abs(F[far + 1]) > 0.9 * h.f_c)
    # the model itself: integrate dF/dx = sigma (1 - F/f_c sgn(dx)) along the same path
    Fi = [0.0]
    for k in range(400):
        if dx[k] == 0:
            Fi.append(Fi[-1])
            continue
        s = math.copysign(1.0, dx[k])
        sol = solve_ivp(lambda _x, f: h.sigma * (1 - f / h.f_c * s), (0.0, abs(dx[k])), [Fi[-1]],
                        rtol=1e-10, atol=1e-18)
        Fi.append(sol.y[0, -1])
    assert np.max(np.abs(np.array(Fi) - F[:401])) < 1e-8 * h.f_c


# ----------------------------------------------------------------------------- runout

def test_rro_peaks_at_spindle_harmonics(paper):
    T = 1.0 / paper.default_rate_hz
    revs = 32
    n = paper.servo_sectors * revs                       # an integer number of revolutions
    p = mk(paper, T, Disturbance.from_runout(paper.runout), horizon=1 << 14)
    out = run(p, np.zeros(n - 1))
    spec_rro = np.fft.rfft(out[:, 2]) * 2 / n
    amps = {h.harmonic: h for h in paper.runout.rro}
    for b in range(1, len(spec_rro)):
        if b % revs == 0 and b // revs in amps:
            hm = amps[b // revs]
            assert abs(abs(spec_rro[b]) - hm.amplitude_m) < 1e-6 * hm.amplitude_m
            # sin(w t + phi) -> rfft phase phi - 90 deg
            dphi = (np.degrees(np.angle(spec_rro[b])) - (hm.phase_deg - 90) + 180) % 360 - 180
            assert abs(dphi) < 1e-3
        else:
            assert abs(spec_rro[b]) < 1e-9 * 5e-8
    # in the full measurement too (NRRO + noise): the harmonics stand out
    ym = np.abs(np.fft.rfft(out[:, 1] - out[:, 0]))
    floor = np.median(ym[1:])
    for h, hm in amps.items():
        if hm.amplitude_m >= 1e-8:          # the harmonics of 10 nm and more: the smaller ones sit in the noise
            assert ym[h * revs] > 30 * floor
    f_bins = np.fft.rfftfreq(n, T)
    assert abs(f_bins[revs] - 3623 / 60) < 1e-9


def test_same_seed_same_sequence_different_seed_different(paper):
    T = 1.0 / paper.default_rate_hz
    dist = Disturbance.from_runout(paper.runout, force=(ForceEvent(0.01, 5e-4),))
    u = np.random.default_rng(2).uniform(-1e-3, 1e-3, 500)
    p = mk(paper, T, dist)
    a = run(p, u, seed=7)
    b = run(p, u, seed=7)                                 # same object, reset again
    c = run(mk(paper, T, dist), u, seed=7)             # a fresh object
    d = run(p, u, seed=8)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    assert np.array_equal(a[:, 2], d[:, 2])               # RRO is deterministic
    assert np.array_equal(a[:, 0], d[:, 0])               # runout never moves the head
    assert np.max(np.abs(a[:, 3] - d[:, 3])) > 1e-10      # NRRO differs
    assert np.max(np.abs(a[:, 5] - d[:, 5])) > 1e-10      # sensor noise differs
    assert np.corrcoef(a[50:, 5], d[50:, 5])[0, 1] < 0.2


def test_runout_enters_measured_position_only(paper):
    T = 1.0 / paper.default_rate_hz
    u = np.random.default_rng(9).uniform(-3e-3, 3e-3, 800)
    force = (ForceEvent(0.01, 5e-4),)
    full = run(mk(paper, T, Disturbance.from_runout(paper.runout, force=force)), u, seed=3)
    bare = run(mk(paper, T, Disturbance(force=force)), u, seed=3)
    assert np.array_equal(full[:, 0], bare[:, 0])          # true position: bit-identical
    assert np.array_equal(bare[:, 0], bare[:, 1])          # no runout: measured = true
    parts = full[:, 2] + full[:, 3] + full[:, 5]
    assert np.max(np.abs(full[:, 1] - full[:, 0] - parts)) < 1e-12 * np.max(np.abs(full[:, 0]))
    assert np.std(parts) > 1e-8


def test_nrro_std_matches_spec(paper):
    T = 1.0 / paper.default_rate_hz
    p = mk(paper, T, Disturbance.from_runout(paper.runout, rro=False, noise=False), horizon=1 << 18)
    n = 150_000
    p.reset(21)
    step = p.step
    nrro = np.array([step(0.0)[3] for _ in range(n)])
    expect = math.sqrt(sum(c.sigma_m ** 2 for c in paper.runout.nrro))
    got = nrro[2000:].std()
    print(f"\nNRRO std {got:.4g} m, spec sqrt(sum sigma^2) = {expect:.4g} m ({got / expect - 1:+.2%})")
    assert abs(got / expect - 1) < 0.05
    # sensor noise alone: white with the given std
    p = mk(paper, T, Disturbance.from_runout(paper.runout, rro=False, nrro=False), horizon=1 << 15)
    p.reset(22)
    noise = np.array([p.step(0.0)[5] for _ in range(20_000)])
    assert abs(noise.std() / paper.runout.sensor_noise_m - 1) < 0.03
    assert abs(np.corrcoef(noise[1:], noise[:-1])[0, 1]) < 0.05


# ----------------------------------------------------------------------------- batches

def batch_params(spec, n, rng=None):
    """PlantParams for n plants: identical (rng None) or perturbed."""
    nom = PlantParams.nominal(spec)
    full = lambda v: np.full(n, float(v))  # noqa: E731
    if rng is None:
        g = np.ones(n)
        pert = lambda v, rel: full(v)       # noqa: E731
    else:
        g = rng.uniform(0.8, 1.2, n)        # Set 3: +/-20 % gain
        pert = lambda v, rel: float(v) * rng.uniform(1 - rel, 1 + rel, n)  # noqa: E731
    return PlantParams(alpha0=[pert(v, 0.05) for v in nom.alpha0],
                       alpha1=[pert(v, 0.2) for v in nom.alpha1],
                       n0=[v * g for v in nom.n0], n1=[v * g for v in nom.n1], rigid=nom.rigid,
                       viscous=pert(1e-6, 0.5), coulomb=pert(nom.coulomb, 0.3),
                       stick_velocity=full(nom.stick_velocity), hyst_fc=pert(nom.hyst_fc, 0.3),
                       hyst_sigma=pert(nom.hyst_sigma, 0.3), current_limit=full(nom.current_limit),
                       n_runs=n)


def _batch_vs_single(spec, params, seeds, tol_rel):
    T = 1.0 / spec.default_rate_hz
    n = params.n_runs
    dist = Disturbance.from_runout(spec.runout, force=(ForceEvent(0.01, 5e-4, 0.02),))
    rng = np.random.default_rng(6)
    steps = 600
    u = rng.uniform(-4e-3, 4e-3, (steps, n))
    u[::13] = 0.3e-5                          # some slow, stuck-prone stretches
    u[:40] = 0.5e-5 * np.sign(rng.standard_normal((40, n)))
    batch = run(mk(spec, T, dist, params=params, delay_fraction=0.3), u, seed=seeds)
    assert batch.shape == (steps + 1, 6, n)
    worst = 0.0
    for j in range(n):
        single = run(mk(spec, T, dist, params=params.select(j), delay_fraction=0.3), u[:, j],
                     seed=seeds[j])
        scale = np.max(np.abs(single), axis=0) + 1e-30
        err = np.max(np.abs(batch[:, :, j] - single) / scale)
        worst = max(worst, err)
        assert err <= tol_rel, (j, err)
    return worst, batch


def test_batch_of_identical_plants_equals_single_runs(paper):
    worst, batch = _batch_vs_single(paper, batch_params(paper, 3), [11, 12, 13], 1e-12)
    print(f"\nbatch (identical params) vs single runs: max rel diff {worst:.2g}")
    assert np.max(np.abs(batch[:, 3, 0] - batch[:, 3, 1])) > 0       # the seeds differ


def test_batch_of_perturbed_plants_equals_selected_single_runs(paper):
    params = batch_params(paper, 5, np.random.default_rng(42))
    worst, batch = _batch_vs_single(paper, params, [1, 2, 3, 4, 5], 1e-9)
    print(f"\nbatch (perturbed params) vs params.select(j) single runs: max rel diff {worst:.2g}")
    spread = np.std(batch[-1, 0, :]) / np.max(np.abs(batch[-1, 0, :]))
    assert spread > 1e-3                                              # the plants differ


def test_batch_per_run_tau_equals_single_runs_with_that_tau(paper):
    """Plant.step(u, tau) with tau an array (n_runs,): every run its own arrival fraction
    each step (incl. 0, the fixed delay_fraction, and None steps in between), equal to a single
    plant of params.select(j) stepped with run j's fractions (the kernel's one body), and the
    linear part equal to two exact sub-updates."""
    T = 1.0 / paper.default_rate_hz
    n, steps = 4, 500
    params = batch_params(paper, n, np.random.default_rng(7))
    dist = Disturbance.from_runout(paper.runout, force=(ForceEvent(0.01, 5e-4, 0.02),))
    rng = np.random.default_rng(9)
    u = rng.uniform(-4e-3, 4e-3, (steps, n))
    taus = rng.uniform(0.0, 0.99, (steps, n))
    taus[::5, 0] = 0.0
    taus[::7, 1] = 0.3                       # the plant's delay_fraction
    batch_p = mk(paper, T, dist, params=params, delay_fraction=0.3)
    out = [batch_p.reset([3, 4, 5, 6])]
    for k in range(steps):
        out.append(batch_p.step(u[k], None if k % 11 == 10 else taus[k]))
    batch = np.array([[np.asarray(v, float) * np.ones(n) for v in o] for o in out])
    worst = 0.0
    for j in range(n):
        single_p = mk(paper, T, dist, params=params.select(j), delay_fraction=0.3)
        tj = [None if k % 11 == 10 else float(taus[k, j]) for k in range(steps)]
        single = run(single_p, u[:, j], tj, seed=3 + j)
        err = np.max(np.abs(batch[:, :, j] - single) / (np.max(np.abs(single), axis=0) + 1e-30))
        worst = max(worst, err)
        assert err <= 1e-9, (j, err)
    # the runs really had different arrivals: the same plant, two runs' taus swapped, differs
    assert np.max(np.abs(batch[:, 0, 0] - run(mk(paper, T, dist, params=params.select(0), delay_fraction=0.3),
                                               u[:, 0], [float(t) for t in taus[:, 1]], seed=3)[:, 0])) > 0
    # the linear part alone: each run equals the two-sub-update reference at its own taus
    lin = linear_only(paper)
    bl = mk(lin, T, params=dataclasses.replace(batch_params(lin, n), viscous=np.zeros(n)), delay_fraction=0.0)
    ys = [bl.reset(list(range(n)))[0]]
    for k in range(steps):
        ys.append(bl.step(u[k], taus[k])[0])
    ys = np.array(ys)
    for j in range(n):
        ref = two_sub_updates(lin, T, u[:, j], [float(t) for t in taus[:, j]])
        assert np.max(np.abs(ys[:, j] - ref)) / np.max(np.abs(ref)) < 1e-10
    print(f"\nbatch with per-run tau vs single runs: max rel diff {worst:.2g}")
