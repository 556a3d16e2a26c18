"""The plant emulator process: the clock master of the two-process run.

Per period k (docs/realtime.md has the full timing model):

* **realtime**: tick k is at ``t_k = t0 + k T`` on a fixed grid (CLOCK_MONOTONIC).
  The plant waits for it (:class:`hdd_core.rt.Waiter`: sleep to ``spin_us`` before it,
  poll the clock for the rest, under SCHED_FIFO where permitted), sends PositionSample k,
  and **sleeps** until ``spin_us`` before ``t_{k+1}``.  Then it reads what the bus holds
  and polls it until the tick.  Every frame carries the kernel's receive time ``t_a``
  (SO_TIMESTAMPNS, :func:`bridge.bus.fast_io`), so the plant knows when CurrentCommand k
  arrived however late it reads it: command k with ``t_a < t_{k+1}`` is on time and is
  applied from its arrival, ``plant.step(u, tau)`` with ``tau = (t_a - t_k) / T`` (the
  split-period update).  No command k with ``t_a < t_{k+1}``: a **deadline miss**; the
  plant holds the last command, or applies a **late** command (one for an earlier sample,
  newer than the last applied) from its arrival inside this period (the newest such
  command wins; older ones are *superseded*).  Commands whose sequence number is not newer
  than the last one applied, or from the future (compared modulo 2**16) are **stale**:
  counted, ignored.  A frame that arrived at or after ``t_{k+1}`` belongs to the next
  period.  (``--wait spin``: the old loop, polling the whole period at normal priority.)
* **lockstep**: the plant sends sample k and waits for command k (``--timeout``),
  applying it with the scenario's fixed ``delay_fraction``: bit for bit
  :func:`rt_controller.simulate.run_closed_loop` (a package this process never imports).

The loop allocates nothing but the frames the bus hands over and the floats of the
arithmetic; every per-sample figure goes into preallocated numpy arrays
(:class:`PlantRecords`), statistics are computed after the run.  The frame of the process
(open, start, records, errors) is :class:`bridge.servonode.ServoNode`'s.

Excitation (``--excite SPEC``, a loop measurement: docs/measure.md): the plant adds d[k] of
:class:`rt_plant.excitation.Excitation` to the current it applies in period k, at the one
``step`` call of that period (on time, late or held alike: ``u_p = u_c + d``); d is built
before the start (a list of floats) and recorded (``excitation``); ``u`` stays the
controller's command in force.

Telemetry hook: ``publisher(k)`` (when given) is called once per period after the
period's command has been applied and the records of sample k written, i.e. after
the time-critical part; its cost per call is recorded in ``pub_ns``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from bridge import codec
from bridge.codec import (CURRENT_LSB_A, ID_CURRENT_COMMAND, ID_HEARTBEAT_CONTROLLER, ID_HEARTBEAT_PLANT,
                          ID_RUN_CONTROL, NODE_CONTROLLER, NODE_PLANT, PS_LATE_COMMAND, PS_REALTIME, PS_SAFE_STATE,
                          REJ_IMPLAUSIBLE, REJ_SEQUENCE, RUN_STOP, STATE_FAULT, STATE_RUNNING, STATE_STOPPED,
                          quantize_position)
from bridge import rtnode
from bridge.rtnode import NodeFailure
from bridge.servonode import Records, ServoNode
from hdd_core.rt import clock_ns
from hdd_scenario.scenario import Scenario, load_scenario
from hdd_scenario.verdict import RULES as VERDICT
from rt_plant.plant import Plant

DIVERGE_M = VERDICT.diverge_m   # |e| beyond it: diverged (hdd_scenario.verdict, as simulate judges it)

MODES = ("realtime", "lockstep")
NODE = "plant"
#: lockstep: a sample not answered within this (or 4x the slowest answer yet, if longer) is
#: sent again (a lost frame must not end the run; the controller answers a repeated sample
#: with the command it already sent)
LOCKSTEP_RESEND_S = 0.02
CONSUMES = frozenset({ID_RUN_CONTROL, ID_CURRENT_COMMAND})


@dataclass
class PlantOptions(rtnode.NodeOptions):
    mode: str = "realtime"
    seed: int | None = None
    autostart: bool = False
    #: a tick the plant itself reaches later than this (it lost the CPU) pauses the virtual
    #: clock (the grid slips); None: half a period; math.inf: never (wall clock)
    slip_us: float | None = None
    #: consecutive periods without a command applied before the safe state (0 A); None: never
    watchdog_periods: int | None = 100
    #: the excitation added to the applied current (:func:`rt_plant.excitation.parse` spec); None: none
    excite: str | None = None
    extra: dict = field(default_factory=dict)


class PlantRecords(Records):
    """Per-sample (= per-period) columns of the plant, preallocated, index k.

    Times are CLOCK_MONOTONIC ns (``-1``: never happened).

    ``grid_ns``      nominal tick t_k (realtime; lockstep: the send time)
    ``tick_ns``      when the wait for tick k returned (tick lateness = tick - grid)
    ``sent_ns``      when ``send`` of PositionSample k returned
    ``arrival_ns``   first arrival of CurrentCommand k: the kernel's receive time (round trip =
                     arrival - tick), -1 never
    ``read_ns``      when the plant read that frame (read - arrival: how late the plant looked)
    ``arrival_period`` period in which command k first arrived (k: on time), -1 never
    ``applied_seq``  sample whose command was applied in period k (k on time, < k late, -1 held)
    ``tau``          arrival fraction of the switch applied in period k (NaN: held / lockstep)
    ``miss``         1 when command k had not arrived by tick k+1 (deadline miss)
    ``done_ns``      when period k's plant step was done
    ``pub_ns``       cost of the telemetry publisher call after period k (0: none)
    ``slip_ns``      how far the grid slipped at tick k because the plant itself lost the
                     CPU (virtual time paused; 0 normally)
    ``u``            current in force in period k after its switch [A], as applied (decoded,
                     quantized; 0 in the safe state)
    ``safe``         1 when period k ran in the safe state (watchdog tripped)
    ``excitation``   d[k] added to the current applied in period k [A] (``--excite``; NaN: none):
                     the current applied is ``u + excitation``
    ``rejected``     frames rejected so far, all causes, at the end of period k
    ``y`` ``y_m_raw`` ``rro`` ``nrro`` ``f_d``  sample k: true and measured position before
                     quantization [m], runout parts [m], force disturbance [A]
    ``y_d`` ``target`` reference and target at sample k [m] (precomputed)
    """

    INT_COLUMNS = ("grid_ns", "tick_ns", "sent_ns", "arrival_ns", "read_ns", "arrival_period", "applied_seq",
                   "done_ns", "pub_ns", "slip_ns", "rejected")
    FLOAT_COLUMNS = ("tau", "u", "y", "y_m_raw", "rro", "nrro", "f_d", "y_d", "target", "excitation")
    FLAG_COLUMNS = ("miss", "safe")
    ZERO_COLUMNS = ("pub_ns", "slip_ns", "rejected")


class PlantEmulator(ServoNode):
    """Build with :class:`PlantOptions`, then :meth:`run` (returns the exit status)."""

    NODE = NODE
    NODE_ID = NODE_PLANT
    CONSUMES = CONSUMES

    def __init__(self, opts: PlantOptions):
        if opts.mode not in MODES:
            raise NodeFailure(f"mode {opts.mode!r}: choose one of {', '.join(MODES)}")
        super().__init__(opts)
        scn = load_scenario(opts.scenario, plant=opts.plant, rate_hz=opts.rate_hz, duration_s=opts.duration_s,
                            delay_fraction=opts.delay_fraction)
        self.scn: Scenario = scn
        self.seed = scn.seed if opts.seed is None else opts.seed
        self.n = scn.n_steps
        self.plant = Plant(scn.plant, scn.dt, scn.disturbance, delay_fraction=scn.delay_fraction,
                           horizon=scn.n_steps + 2)
        self.rec = PlantRecords(self.n)
        traj = scn.trajectory()
        dt = scn.dt
        at, target_at = traj.at, traj.target_at
        for k in range(self.n):               # exactly as run_closed_loop evaluates them
            self.rec.y_d[k] = at(k * dt)[0]
            self.rec.target[k] = target_at(k * dt)
        self.counts = {"pos_sent": 0, "cmd_received": 0, "on_time": 0, "late_applied": 0, "superseded": 0,
                       "stale": 0, "bad": 0, "other": 0, "after_end": 0, "misses": 0, "held": 0,
                       "max_consecutive_held": 0, "safe_entries": 0, "safe_periods": 0, "resent": 0}
        self._s0 = None                  # the sample at k = 0, once reset before READY (run)
        #: the amplifier limit, with one LSB for the quantization of a command clamped at it
        self.i_lim = float(scn.plant.current_limit) + CURRENT_LSB_A
        self.meta = {"node": NODE, "mode": opts.mode, "scenario": scn.name, "seed": self.seed,
                     "rate_hz": scn.rate_hz, "n_steps": self.n, "delay_fraction": scn.delay_fraction,
                     "status": "booting", "reason": "", "n_run": 0, "n_valid": 0, "diverged": False,
                     "stopped_by": "", "fault": "",
                     "watchdog_periods": opts.watchdog_periods if opts.mode == "realtime" else None,
                     "current_limit_a": float(scn.plant.current_limit)}
        self._carry = None
        self._excitation = None          # d[k] as floats, and the steps that added it (_stepper)
        if opts.excite:
            from rt_plant.excitation import parse
            exc = parse(opts.excite)
            self._excitation = exc.signal(self.n).tolist()
            self.meta["excitation"] = {"spec": exc.spec(), "description": exc.describe(), "steps": 0}
        #: the loops' clock (CLOCK_MONOTONIC ns); replaceable, with ``bus`` and ``waiter``,
        #: to drive a loop in simulated time (tests/test_runner.py)
        self.clock = clock_ns

    # ------------------------------------------------------------------ the node's part of the frame
    def _start_line(self) -> str:
        return f"{self.n} samples at {self.scn.rate_hz:g} Hz, {self.opts.mode}"

    def _before_start(self) -> None:
        # the seed is known: reset now, before READY (it draws every noise stream and filters
        # the NRRO for the whole run: hundreds of ms for a long run, which after START would
        # keep sample 0 from the controller past its timeout)
        self._s0 = self.plant.reset(self.seed)

    def _autostart_peer(self) -> int | None:
        return NODE_CONTROLLER if self.opts.autostart else None

    def _seed(self) -> int:
        return self.seed

    def _misses(self) -> int:
        return self.counts["misses"]

    def _rows(self) -> int:
        return self.meta["n_run"]

    def _holds_fifo(self) -> bool:
        return self.opts.mode == "realtime"      # lockstep polls for each command: never under FIFO

    def _loop(self, first):
        self.t_start = clock_ns()
        return self._loop_realtime() if self.opts.mode == "realtime" else self._loop_lockstep()

    def _end_meta(self) -> dict:
        return {"safe_entries": self.counts["safe_entries"]}

    def _done_line(self) -> str:
        c = self.counts
        return (f"done: {self.meta['n_run']} samples, {c['misses']} deadline misses, {c['stale']} stale, "
                f"{c['bad']} bad frames, {c['safe_entries']} safe-state entries"
                + (", diverged" if self.meta["diverged"] else "")
                + (f"; loop CPU duty {100 * self.meta['cpu_duty']:.0f} %" if self.meta.get("cpu_duty") else ""))

    def _before_save(self) -> None:
        wired = getattr(self, "_wired", None)
        if wired is not None:
            self.meta["wire"].update(wired.stats(self.meta.get("t_end_ns", 0) - self.meta.get("t0_ns", 0)))

    def _after_loop(self, reason: str | None) -> None:
        """Tell the controller to stop, drain what is still on its way, STOPPED heartbeat."""
        bus = self.bus
        c = self.counts
        cdc = self.codec
        self.meta["t_end_ns"] = clock_ns()
        io = getattr(self, "_fio", None) or rtnode.fast_io(bus, self.opts, clock_ns, {})[0]
        recv, send = io.recv, io.send
        try:
            send(ID_RUN_CONTROL, rtnode.run_control_frame(cdc, RUN_STOP).data)
        except Exception:           # noqa: BLE001 - the bus may be gone; the drain still ends
            pass
        deadline = time.monotonic() + (0.5 if reason else 1.0)
        arr, n = self.rec.arrival_ns, self.n
        last = self.meta["n_run"] - 1
        carry, self._carry = self._carry, None
        rej = self.rej
        while time.monotonic() < deadline:
            f, carry = (carry, None) if carry is not None else (recv(), None)
            if f is None:
                io.wait(0.02)
                continue
            aid, data, t_a = f
            if aid == ID_CURRENT_COMMAND:
                cause, j, _u, _mode, _st = cdc.read_current_command_data(data, last)
                if cause:
                    rej[cause] += 1
                    continue
                c["cmd_received"] += 1
                c["after_end"] += 1
                if 0 <= j < n and arr[j] < 0:
                    arr[j] = t_a
                    self.rec.arrival_period[j] = self.meta["n_run"]
            elif aid == ID_HEARTBEAT_CONTROLLER:
                cause, state, *_ = cdc.read_heartbeat_data(aid, data)   # STOPPED or FAULT: the drain may end
                if cause:
                    rej[cause] += 1
                elif state in (STATE_STOPPED, STATE_FAULT):
                    break
                else:
                    c["other"] += 1
            else:
                cause = rtnode.is_foreign_raw(aid)
                if cause:
                    rej[cause] += 1
                else:
                    c["other"] += 1
        safe = bool(self.meta.get("safe_at_end"))
        if reason:
            rtnode.send_fault(bus, cdc, NODE_PLANT, self.waiter.rt, c["misses"], self.t_boot, safe)
        else:
            try:
                send(ID_HEARTBEAT_PLANT, self.beat(STATE_STOPPED, c["misses"], safe))
            except Exception:       # noqa: BLE001
                pass

    def _warm_up(self) -> None:
        """Run every path of the loop once before the start (first calls are slow:
        adaptive specialization, lazy imports, first-touch page faults) on a scratch plant."""
        scn = self.scn
        scratch = Plant(scn.plant, scn.dt, scn.disturbance, delay_fraction=scn.delay_fraction, horizon=64)
        scratch.reset(self.seed)
        cdc = codec.ServoCodec(self.codec.data_id)
        for i in range(48):
            s = scratch.step(1e-4 * ((i % 5) - 2), None if i % 3 == 0 else 0.1 + 0.01 * (i % 7))
            cdc.encode_position_sample(i, s[1], PS_REALTIME)
            cdc.read_current_command_data(cdc.encode_current_command(i, 1e-4 * (i % 3), 3, 0), i)
            quantize_position(s[1])
        io = rtnode.fast_io(self.bus, self.opts, clock_ns, {})[0]
        for _ in range(200):
            io.recv()
            clock_ns()
        self.waiter.sleep_until(clock_ns() + 20_000)

    # ------------------------------------------------------------------ loops
    def _first_sample(self):
        """The sample at k = 0 of the plant reset before READY (:meth:`run`)."""
        rec = self.rec
        s, self._s0 = self._s0, None
        if s is None:                   # a loop run without run() (tests): reset here
            s = self.plant.reset(self.seed)
        self._sample_recorder()(0, s)
        diverged = not (abs(quantize_position(s[1]) - rec.y_d[0]) <= DIVERGE_M)
        return s[1], diverged

    def _sample_recorder(self):
        """``put(k, s)``: sample k of the plant (its step's ``(y, y_m, rro, nrro, f_d)``) into
        the records, as both loops and the first sample record it."""
        rec = self.rec
        A_y, A_ym, A_rro, A_nrro, A_fd = rec.y, rec.y_m_raw, rec.rro, rec.nrro, rec.f_d

        def put(k: int, s) -> None:
            A_y[k] = s[0]
            A_ym[k] = s[1]
            A_rro[k] = s[2]
            A_nrro[k] = s[3]
            A_fd[k] = s[4]
        return put

    def _open_io(self):
        """The loop's fast path (:func:`bridge.rtnode.fast_io`), kept for the drain after it."""
        io, self._wired = rtnode.fast_io(self.bus, self.opts, self.clock, self.meta)
        self._fio = io
        return io

    def _stepper(self):
        """The loops' ``step``: the plant's, or with an excitation the plant's with d[k] added to the
        current (every period steps exactly once, so the k-th call adds d[k])."""
        step = self.plant.step
        if self._excitation is None:
            return step
        nxt = iter(self._excitation).__next__
        calls = self._excitation_calls = [0]

        def step_excited(u, tau=None):
            calls[0] += 1
            return step(u + nxt(), tau)
        return step_excited

    def _record_excitation(self) -> None:
        """After the loop: the excitation column (d of every period run) and the steps that added it."""
        if self._excitation is not None:
            n = self.meta["n_run"]
            self.rec.excitation[:n] = self._excitation[:n]
            self.meta["excitation"]["steps"] = self._excitation_calls[0]

    def _loop_realtime(self) -> str | None:
        """The realtime loop; returns None when the run completed, else the reason it failed."""
        n = self.n
        rec = self.rec
        A_grid, A_tick, A_sent, A_arr, A_read = rec.grid_ns, rec.tick_ns, rec.sent_ns, rec.arrival_ns, rec.read_ns
        A_arrp, A_app, A_tau, A_miss = rec.arrival_period, rec.applied_seq, rec.tau, rec.miss
        A_done, A_pub, A_u = rec.done_ns, rec.pub_ns, rec.u
        A_yd, put_sample = rec.y_d, self._sample_recorder()
        A_safe, A_rej, A_slip = rec.safe, rec.rejected, rec.slip_ns
        # the fast path: (flagged id, data, kernel receive time); through the modelled wire with --wire
        io = self._open_io()
        recv, send = io.recv, io.send
        offset = io.offset
        cdc = self.codec
        POS, CMD, HB = codec.ID_POSITION_SAMPLE, ID_CURRENT_COMMAND, ID_HEARTBEAT_PLANT
        enc, readc, quant = cdc.encode_position_sample, cdc.read_current_command_data, quantize_position
        step = self._stepper()
        wait = self.waiter.wait_until
        spin = self.waiter.spin_ns
        idle, rest = self.waiter.pacer(1e9 / self.scn.rate_hz)    # the sleep after a send, its guaranteed share
        clock = self.clock
        pub = self.publisher
        LIM = DIVERGE_M
        ILIM = self.i_lim
        rate = self.scn.rate_hz
        Tf = 1e9 / rate
        inv_T = rate / 1e9
        max_held = max(1, int(math.ceil(self.opts.timeout_s * rate)))
        wd = self.opts.watchdog_periods
        wd = n + max_held + 1 if wd is None else max(1, int(wd))
        hb_every = max(1, int(rate * rtnode.HEARTBEAT_PERIOD_S))
        rej = self.rej
        nrej = sum(rej)
        c = self.counts
        slip_us = self.opts.slip_us
        slip_ns = (1 << 62) if slip_us == math.inf else int((slip_us if slip_us is not None else 0.5e6 / rate) * 1000)
        self.meta["slip_us"] = None if slip_ns == (1 << 62) else slip_ns / 1000
        slips = 0
        R_SEQ, R_IMP = REJ_SEQUENCE, REJ_IMPLAUSIBLE
        control = rtnode.ControlFrames(cdc, NODE_PLANT, ID_HEARTBEAT_CONTROLLER, rej, c)
        REJECTED, STOP, PEER_FAULT = rtnode.REJECTED, rtnode.STOP, rtnode.PEER_FAULT

        ym, div = self._first_sample()
        payload = enc(0, ym, PS_REALTIME)
        hb = [hb_every]                # the sample of the next heartbeat

        def done(k, u_hold, now, t_sent, t_d, nrej, safe, s, misses):
            """Period k's records (sample k+1 included), heartbeat and telemetry hook."""
            A_u[k] = u_hold
            A_tick[k] = now
            A_sent[k] = t_sent
            A_done[k] = t_d
            A_rej[k] = nrej
            k1 = k + 1
            if safe:
                A_safe[k] = 1
            if k1 < n:
                put_sample(k1, s)
            if k1 >= hb[0]:
                hb[0] += hb_every
                send(HB, self.beat(STATE_RUNNING, misses, safe))
                offset.refresh()            # kernel receive times: CLOCK_REALTIME, which NTP slews
            # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
            if pub is not None:
                tp = clock()
                pub(k)
                A_pub[k] = clock() - tp

        pend_rec = None
        t0 = clock() + rtnode.START_LEAD_NS
        self.meta["t0_ns"] = t0
        carry = None
        pj = -1
        last_applied = -1
        u_hold = 0.0
        held = max_run = 0
        misses = late = superseded = stale = cmd_rx = 0
        safe = False
        safe_entries = safe_periods = 0
        stop = False
        reason = None
        fault = ""
        k = 0
        try:
            while k < n:
                grid = t0 + int(k * Tf)
                now = wait(grid)
                send(POS, payload)
                t_sent = clock()
                if pend_rec is not None:
                    done(*pend_rec)
                    pend_rec = None
                A_grid[k] = grid
                # Slip: whenever the plant itself loses the CPU for more than slip_ns (late for its tick,
                # its send, its wake, between two polls) its virtual clock pauses for that gap: the grid
                # moves on by it.  A frame that arrived during such a gap arrived, in virtual time, when
                # the gap began; one before it, that much earlier (min(t_a + sh_g, sh_end) below).
                sh_g = sh_end = 0
                g = now - grid
                if g > slip_ns:      # late for its tick
                    t0 += g
                    grid += g
                    A_slip[k] = g
                    slips += 1
                nxt = t0 + int((k + 1) * Tf)
                g = t_sent - now
                if g > slip_ns:      # its send took that long
                    t0 += g
                    grid += g
                    nxt += g
                    A_slip[k] += g
                    slips += 1
                    sh_g, sh_end = g, t_sent
                # ---- sleep a share of the period (SCHED_FIFO must leave the core now and then),
                # never closer to the tick than the spin window; then read what came, poll to the tick ----
                t_w = t_sent + idle
                if t_w > nxt - spin:            # up to the spin window before the tick (the guaranteed
                    t_w = nxt - spin            # share on average: Waiter.pacer)
                t_w = rest(t_sent, t_w)
                t_p = clock()
                g = t_p - t_w
                if g > slip_ns:      # woke that late
                    t0 += g
                    grid += g
                    nxt += g
                    A_slip[k] += g
                    slips += 1
                    sh_g, sh_end = sh_g + g, t_p
                stepped = pend = False
                while True:
                    if carry is None:
                        t = clock()         # before the read: a frame that is not there yet arrives after t
                        f = recv()
                        if f is None:
                            g = t - t_p
                            t_p = t
                            if g > slip_ns:      # lost the CPU between two polls
                                t0 += g
                                grid += g
                                nxt += g
                                A_slip[k] += g
                                slips += 1
                                sh_g, sh_end = sh_g + g, t
                            if t >= nxt:     # the tick, and nothing more that arrived before it
                                break
                            continue
                    else:
                        f, carry = carry, None
                    aid, data, t_a = f
                    if t_a < sh_end:            # arrived before or while the plant lost the CPU (above)
                        t_a = t_a + sh_g if t_a + sh_g < sh_end else sh_end
                    if t_a >= nxt:              # arrived after this period (kernel time): the next one's
                        carry = f
                        break
                    if t_a < grid:              # (a frame of the period before, read late: at the tick)
                        t_a = grid
                    if aid == CMD:
                        cause, j, u, _mode, _status = readc(data, k)
                        if cause or not -ILIM <= u <= ILIM:
                            rej[cause or R_IMP] += 1
                            nrej += 1
                            continue
                        if j == k:
                            cmd_rx += 1
                            tau = (t_a - grid) * inv_T
                            s = step(u, tau)
                            t_d = clock()
                            stepped = True
                            break
                        if j > k:                      # for a sample not sent yet
                            rej[R_SEQ] += 1
                            nrej += 1
                            continue
                        cmd_rx += 1
                        if j > last_applied and (not pend or j > pj) and (not safe or j == k - 1):
                            if A_arr[j] < 0:           # late, and newer
                                A_arr[j] = t_a
                                A_read[j] = clock()
                                A_arrp[j] = k
                            if pend:
                                superseded += 1
                            pend = True
                            pu, ptau, pj = u, (t_a - grid) * inv_T, j
                        else:
                            stale += 1
                    else:                       # not a command: RunControl, heartbeats, the rest
                        act = control(aid, data)
                        if act == REJECTED:
                            nrej += 1
                        elif act == STOP:
                            stop = True
                        elif act == PEER_FAULT:
                            fault = "the controller reported FAULT (its heartbeats)"
                # ---- after the time-critical part: bookkeeping ----
                if stepped:
                    A_arr[k] = t_a
                    A_read[k] = t_d
                    A_arrp[k] = k
                    A_app[k] = k
                    A_tau[k] = tau
                    u_hold = u
                    last_applied = k
                    held = 0
                    safe = False
                    if pend:
                        superseded += 1
                else:
                    misses += 1
                    A_miss[k] = 1
                    if pend:
                        s = step(pu, ptau)
                        A_app[k] = pj
                        A_tau[k] = ptau
                        u_hold = pu
                        last_applied = pj
                        late += 1
                        held = 0
                        safe = False
                    else:
                        held += 1
                        if held > max_run:
                            max_run = held
                        if held >= wd and not safe:   # the watchdog: the safe state from this period on
                            safe = True
                            safe_entries += 1
                            u_hold = 0.0
                        s = step(u_hold, None)   # held: no switch, the arrival fraction is moot
                        if held >= max_held:
                            reason = (f"no command from the controller for {held} periods "
                                      f"({held / rate:.2f} s, since sample {k - held + 1}); "
                                      "is the controller alive?")
                    t_d = clock()
                if safe:
                    safe_periods += 1
                k1 = k + 1
                ym = s[1]
                if k1 < n:
                    payload = enc(k1, ym, (PS_REALTIME if stepped else PS_REALTIME | PS_LATE_COMMAND)
                                  | (PS_SAFE_STATE if safe else 0))
                # the rest of period k's records, its heartbeat and telemetry hook wait until sample k+1
                # has gone out (done(), at the top of the loop): off the path from command k to sample k+1
                pend_rec = (k, u_hold, now, t_sent, t_d, nrej, safe, s, misses)
                k = k1
                if div:          # sample k-1 was beyond DIVERGE_M of the reference: stop, as simulate does
                    self.meta["diverged"] = True
                    break
                if reason is not None or stop or fault:
                    break
                if k < n:
                    div = not (abs(quant(ym) - A_yd[k]) <= LIM)
        except (ValueError, rtnode.Interrupted) as exc:      # a non-finite position cannot be encoded
            reason = self.loop_failed(exc, k)
        if pend_rec is not None:
            done(*pend_rec)
        if fault and reason is None:
            reason = f"{fault} at sample {k}"
            self.meta["fault"] = fault
        c.update(cmd_received=c["cmd_received"] + cmd_rx, misses=misses, late_applied=late,
                 superseded=superseded, stale=c["stale"] + stale, held=int(np.count_nonzero(A_app[:k] < 0)),
                 max_consecutive_held=max_run, pos_sent=int(np.count_nonzero(A_sent >= 0)),
                 on_time=int(np.count_nonzero(A_app[:k] == np.arange(k))), slips=slips,
                 slipped_us=float(A_slip[:k].sum()) / 1000, safe_entries=safe_entries, safe_periods=safe_periods,
                 clock_steps=offset.steps)
        self.meta["safe_at_end"] = safe
        self.meta["n_run"] = k
        self.meta["n_valid"] = k
        self._carry = carry
        if stop and reason is None and k < n and not self.meta["diverged"]:
            reason = f"stopped by RunControl STOP at sample {k}"
            self.meta["stopped_by"] = "RunControl"
        self._record_excitation()
        return reason

    def _loop_lockstep(self) -> str | None:
        """Lockstep: wait for command k (``timeout_s``), apply it with the fixed delay."""
        n = self.n
        rec = self.rec
        A_grid, A_tick, A_sent, A_arr, A_arrp = rec.grid_ns, rec.tick_ns, rec.sent_ns, rec.arrival_ns, rec.arrival_period
        A_app, A_done, A_pub, A_u, A_rej = rec.applied_seq, rec.done_ns, rec.pub_ns, rec.u, rec.rejected
        A_yd, put_sample = rec.y_d, self._sample_recorder()
        # the fast path: (flagged id, data, receive time); through the modelled wire with --wire
        io = self._open_io()
        recv, send_raw = io.recv, io.send
        cdc = self.codec
        POS, HB = codec.ID_POSITION_SAMPLE, ID_HEARTBEAT_PLANT
        enc, readc, quant = cdc.encode_position_sample, cdc.read_current_command_data, quantize_position
        step = self._stepper()
        clock = self.clock
        pub = self.publisher
        CMD = ID_CURRENT_COMMAND
        LIM = DIVERGE_M
        ILIM = self.i_lim
        timeout_ns = int(self.opts.timeout_s * 1e9)
        resend_ns = int(LOCKSTEP_RESEND_S * 1e9)
        rt_max = 0                  # the longest round trip answered without a resend, ns
        resent = answered_again = 0
        k_resent = -1               # the last sample sent again: a second answer to it is expected
        hb_every_ns = int(rtnode.HEARTBEAT_PERIOD_S * 1e9)
        rej = self.rej
        nrej = sum(rej)
        c = self.counts
        R_SEQ, R_IMP = REJ_SEQUENCE, REJ_IMPLAUSIBLE
        control = rtnode.ControlFrames(cdc, NODE_PLANT, ID_HEARTBEAT_CONTROLLER, rej, c)
        REJECTED, STOP, PEER_FAULT = rtnode.REJECTED, rtnode.STOP, rtnode.PEER_FAULT

        ym, div = self._first_sample()
        payload = enc(0, ym, 0)
        self.meta["t0_ns"] = clock()
        hb_next = self.meta["t0_ns"] + hb_every_ns
        stale = cmd_rx = 0
        stop = False
        reason = None
        fault = ""
        k = 0
        try:
            while k < n:
                now = clock()
                send_raw(POS, payload)
                t_sent = clock()
                A_grid[k] = now
                A_tick[k] = now
                A_sent[k] = t_sent
                give_up = t_sent + timeout_ns
                resent_k = False
                resend_at = t_sent + (resend_ns if resend_ns > 4 * rt_max else 4 * rt_max)
                got = False
                while True:
                    msg = recv()
                    t_a = clock()
                    if t_a > give_up:           # checked for every frame: a flood cannot starve it
                        # past it, a command already queued (this process lost the CPU) is still
                        # read; only a flood of commands that do not check holds it, for one more
                        # timeout at most
                        if msg is None or msg[0] != CMD or t_a > give_up + timeout_ns:
                            break
                    if t_a > resend_at:         # no answer yet: the sample or its command may have been
                        send_raw(POS, payload)  # lost (a full receive buffer); the same frame again
                        resend_at = t_a + (resend_ns if resend_ns > 4 * rt_max else 4 * rt_max)
                        resent += 1
                        resent_k = True
                        k_resent = k
                    if msg is None:
                        continue
                    aid, data, _t = msg
                    if aid == CMD:
                        cause, j, u, _mode, _status = readc(data, k)
                        if cause or not -ILIM <= u <= ILIM:
                            rej[cause or R_IMP] += 1
                            nrej += 1
                            continue
                        if j > k:
                            rej[R_SEQ] += 1
                            nrej += 1
                            continue
                        cmd_rx += 1
                        if j == k:
                            s = step(u, None)
                            got = True
                            break
                        if j == k_resent:
                            answered_again += 1     # the second answer to a sample sent again
                        else:
                            stale += 1
                    else:                       # not a command: RunControl, heartbeats, the rest
                        act = control(aid, data)
                        if act == REJECTED:
                            nrej += 1
                        elif act == STOP:
                            stop = True
                            break
                        elif act == PEER_FAULT:
                            fault = "the controller reported FAULT (its heartbeats)"
                            break
                if not got:
                    if not stop and not fault:
                        reason = (f"no command for sample {k} within {self.opts.timeout_s:g} s; "
                                  "is the controller alive?")
                    break
                t_d = clock()
                if t_a - t_sent > rt_max and not resent_k:
                    rt_max = t_a - t_sent    # the slowest answer yet: a slow machine waits longer
                A_arr[k] = t_a
                A_arrp[k] = k
                A_app[k] = k
                A_u[k] = u
                A_done[k] = t_d
                A_rej[k] = nrej
                k1 = k + 1
                ym = s[1]
                if k1 < n:
                    put_sample(k1, s)
                    payload = enc(k1, ym, 0)
                if t_d >= hb_next:
                    hb_next += hb_every_ns
                    send_raw(HB, self.beat(STATE_RUNNING))
                # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
                if pub is not None:
                    tp = clock()
                    pub(k)
                    A_pub[k] = clock() - tp
                k = k1
                if div:
                    self.meta["diverged"] = True
                    break
                if k < n:
                    div = not (abs(quant(ym) - A_yd[k]) <= LIM)
        except (ValueError, rtnode.Interrupted) as exc:
            reason = self.loop_failed(exc, k)
        if fault and reason is None:
            reason = f"{fault} at sample {k}"
            self.meta["fault"] = fault
        c["resent"] = resent
        c["answered_again"] = answered_again
        c.update(cmd_received=c["cmd_received"] + cmd_rx, stale=c["stale"] + stale,
                 pos_sent=int(np.count_nonzero(A_sent >= 0)), on_time=k)
        self.meta["n_run"] = k
        self.meta["n_valid"] = k
        if stop and reason is None and k < n and not self.meta["diverged"]:
            reason = f"stopped by RunControl STOP at sample {k}"
            self.meta["stopped_by"] = "RunControl"
        self._record_excitation()
        return reason
