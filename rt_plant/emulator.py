"""The plant emulator process: the clock master of the two-process run.

Per period k (docs/realtime.md has the full timing model):

* **realtime**: tick k is at ``t_k = t0 + k T`` on a fixed grid (CLOCK_MONOTONIC).
  The plant waits for it (:class:`hdd_core.rt.Waiter`: sleep, then spin at normal
  priority), sends PositionSample k, then polls the bus (``recv(0)``) until
  ``t_{k+1}``.  CurrentCommand k arriving at ``t_a < t_{k+1}`` is applied at once,
  ``plant.step(u, tau)`` with ``tau = (t_a - t_k) / T`` (the split-period update),
  and the plant waits for the next tick.  No command k by ``t_{k+1}``: a **deadline
  miss**; the plant holds the last command, or applies a **late** command (one for an
  earlier sample, newer than the last applied) from its arrival inside this period
  (the newest such command wins; older ones are *superseded*).  Commands whose
  sequence number is not newer than the last one applied, or from the future
  (compared modulo 2**16) are **stale**: counted, ignored.
* **lockstep**: the plant sends sample k and waits for command k (``--timeout``),
  applying it with the scenario's fixed ``delay_fraction``: bit for bit
  :func:`rt_controller.simulate.run_closed_loop`.

The loop allocates nothing but the frames python-can hands over and the floats of
the arithmetic; every per-sample figure goes into preallocated numpy arrays
(:class:`PlantRecords`), statistics are computed after the run.

Telemetry hook: ``publisher(k)`` (when given) is called once per period after the
period's command has been applied and the records of sample k written, i.e. after
the time-critical part; its cost per call is recorded in ``pub_ns``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can
import numpy as np

from bridge import codec
from bridge.codec import (CURRENT_LSB_A, ID_CURRENT_COMMAND, ID_HEARTBEAT_CONTROLLER, ID_RUN_CONTROL,
                          NODE_CONTROLLER, NODE_PLANT, PS_LATE_COMMAND, PS_REALTIME, PS_SAFE_STATE, REJ_IMPLAUSIBLE,
                          REJ_SEQUENCE, RUN_STOP, STATE_FAULT, STATE_RUNNING, STATE_STOPPED,
                          quantize_position)
from bridge.bus import message_of, raw_io
from bridge import rtnode
from hdd_core.rt import clock_ns, gc_frozen
from bridge.rtnode import NodeFailure, filled, say
from rt_controller.scenario import Scenario, load_scenario
from rt_controller.simulate import DIVERGE_M
from rt_plant.plant import Plant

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
    #: a gap longer than this in the plant's own loop (it lost the CPU) pauses the
    #: virtual clock (the grid slips); None: half a period; math.inf: never (wall clock)
    slip_us: float | None = None
    #: consecutive periods without a command applied before the safe state (0 A); None: never
    watchdog_periods: int | None = 100
    extra: dict = field(default_factory=dict)


class PlantRecords:
    """Per-sample (= per-period) columns of the plant, preallocated, index k.

    Times are CLOCK_MONOTONIC ns (``-1``: never happened).

    ``grid_ns``      nominal tick t_k (realtime; lockstep: the send time)
    ``tick_ns``      when the wait for tick k returned (tick lateness = tick - grid)
    ``sent_ns``      when ``send`` of PositionSample k returned
    ``arrival_ns``   first arrival of CurrentCommand k (round trip = arrival - tick), -1 never
    ``arrival_period`` period in which command k first arrived (k: on time), -1 never
    ``applied_seq``  sample whose command was applied in period k (k on time, < k late, -1 held)
    ``tau``          arrival fraction of the switch applied in period k (NaN: held / lockstep)
    ``miss``         1 when command k was not there by tick k+1 (deadline miss)
    ``done_ns``      when period k's plant step was done
    ``pub_ns``       cost of the telemetry publisher call after period k (0: none)
    ``slip_ns``      how far the grid slipped in period k because the plant itself lost the
                     CPU (virtual time paused; 0 normally)
    ``u``            current in force in period k after its switch [A], as applied (decoded,
                     quantized; 0 in the safe state)
    ``safe``         1 when period k ran in the safe state (watchdog tripped)
    ``rejected``     frames rejected so far, all causes, at the end of period k
    ``y`` ``y_m_raw`` ``rro`` ``nrro`` ``f_d``  sample k: true and measured position before
                     quantization [m], runout parts [m], force disturbance [A]
    ``y_d`` ``target`` reference and target at sample k [m] (precomputed)
    """

    INT_COLUMNS = ("grid_ns", "tick_ns", "sent_ns", "arrival_ns", "arrival_period", "applied_seq", "done_ns",
                   "pub_ns", "slip_ns", "rejected")
    FLOAT_COLUMNS = ("tau", "u", "y", "y_m_raw", "rro", "nrro", "f_d", "y_d", "target")

    ZERO_COLUMNS = ("pub_ns", "slip_ns", "rejected", "miss", "safe")

    @classmethod
    def fill_values(cls) -> dict:
        """What a row the plant never reached holds, per column."""
        return {**{c: 0 if c in cls.ZERO_COLUMNS else -1 for c in cls.INT_COLUMNS},
                **{c: math.nan for c in cls.FLOAT_COLUMNS}, "miss": 0, "safe": 0}

    def __init__(self, n: int):
        self.n = n
        for name in self.INT_COLUMNS:
            setattr(self, name, filled(n, np.int64, 0 if name in self.ZERO_COLUMNS else -1))
        for name in self.FLOAT_COLUMNS:
            setattr(self, name, filled(n, np.float64, math.nan))
        self.miss = filled(n, np.uint8, 0)
        self.safe = filled(n, np.uint8, 0)

    @property
    def columns(self) -> dict[str, np.ndarray]:
        cols = {name: getattr(self, name) for name in self.INT_COLUMNS + self.FLOAT_COLUMNS}
        cols["miss"] = self.miss
        cols["safe"] = self.safe
        return cols


class PlantEmulator:
    """Build with :class:`PlantOptions`, then :meth:`run` (returns the exit status)."""

    def __init__(self, opts: PlantOptions):
        if opts.mode not in MODES:
            raise NodeFailure(f"mode {opts.mode!r}: choose one of {', '.join(MODES)}")
        self.opts = opts
        self.t_boot = clock_ns()
        scn = load_scenario(opts.scenario, plant=opts.plant, rate_hz=opts.rate_hz, duration_s=opts.duration_s)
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
        self.rej = rtnode.new_rejected()
        self._s0 = None                  # the sample at k = 0, once reset before READY (run)
        self.codec = codec.ServoCodec(opts.data_id)
        #: the amplifier limit, with one LSB for the quantization of a command clamped at it
        self.i_lim = float(scn.plant.current_limit) + CURRENT_LSB_A
        self.meta: dict = {"node": NODE, "mode": opts.mode, "scenario": scn.name, "seed": self.seed,
                           "rate_hz": scn.rate_hz, "n_steps": self.n, "delay_fraction": scn.delay_fraction,
                           "status": "booting", "reason": "", "n_run": 0, "n_valid": 0, "diverged": False,
                           "stopped_by": "", "fault": "",
                           "watchdog_periods": opts.watchdog_periods if opts.mode == "realtime" else None,
                           "current_limit_a": float(scn.plant.current_limit)}
        self.bus = None
        self.publisher = None
        self._carry = None
        #: the loops' clock (CLOCK_MONOTONIC ns); replaceable, with ``bus`` and ``waiter``,
        #: to drive a loop in simulated time (tests/test_runner.py)
        self.clock = clock_ns

    # ------------------------------------------------------------------ process
    def run(self) -> int:
        o = self.opts
        status = rtnode.EXIT_FAILED
        try:
            self.bus, choice, self.waiter = rtnode.open_node(NODE, o, self.meta, spin_ns=int(o.spin_us * 1000))
            say(NODE, f"{choice.spec}; {self.meta['core']}; {self.waiter.rt_message}; {self.n} samples "
                      f"at {self.scn.rate_hz:g} Hz, {o.mode}")
            if o.publisher_factory is not None:
                self.publisher = o.publisher_factory(self.rec, self.meta)
            self._warm_up()
            # the seed is known: reset now, before READY (it draws every noise stream and filters
            # the NRRO for the whole run: hundreds of ms for a long run, which after START would
            # keep sample 0 from the controller past its timeout)
            self._s0 = self.plant.reset(self.seed)
            with gc_frozen():
                rtnode.wait_for_start(self.bus, NODE, NODE_PLANT, cdc=self.codec, rt=self.waiter.rt,
                                      t_boot_ns=self.t_boot, timeout_s=o.ready_timeout_s, counts=self.counts,
                                      rej=self.rej, consumes=CONSUMES,
                                      autostart_peer=NODE_CONTROLLER if o.autostart else None,
                                      seed=self.seed)
                self.meta["status"] = "running"
                self.t_start = clock_ns()
                loop = self._loop_realtime if o.mode == "realtime" else self._loop_lockstep
                reason = loop()
                self._finish(reason)
            if reason:
                raise NodeFailure(reason)
            self.meta["status"] = "done"
            status = rtnode.EXIT_OK
        except (NodeFailure, rtnode.Interrupted) as exc:
            self.meta["status"] = "failed"
            self.meta["reason"] = str(exc)
        finally:
            rtnode.quiet_signals()           # a signal now would cut the records short
            try:
                if self.publisher is not None:
                    rtnode.close_publisher(self.publisher, {"rejected": rtnode.rejected_dict(self.rej),
                                          "safe_entries": self.counts["safe_entries"],
                                          "status": self.meta["status"], "reason": self.meta["reason"]})
            finally:
                self.counts["bus_rx_drops"] = rtnode.bus_rx_drops(self.bus)
                self._save()
                if self.bus is not None:
                    if status != rtnode.EXIT_OK:
                        rtnode.send_fault(self.bus, self.codec, NODE_PLANT, False, self.counts["misses"], self.t_boot)
                    self.bus.shutdown()
        c = self.counts
        if status == rtnode.EXIT_OK:
            say(NODE, f"done: {self.meta['n_run']} samples, {c['misses']} deadline misses, "
                      f"{c['stale']} stale, {c['bad']} bad frames, {c['safe_entries']} safe-state entries"
                      + (", diverged" if self.meta["diverged"] else ""))
        else:
            say(NODE, f"error: {self.meta['reason']}")
        return status

    def _send_quietly(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            pass

    def _save(self) -> None:
        wired = getattr(self, "_wired", None)
        if wired is not None:
            self.meta["wire"].update(wired.stats(self.meta.get("t_end_ns", 0) - self.meta.get("t0_ns", 0)))
        self.counts["bad"] = rtnode.bad_count(self.rej)
        self.counts["rejected"] = rtnode.rejected_dict(self.rej)
        if not self.opts.records:
            return
        self.meta["counts"] = dict(self.counts)
        rtnode.save_records(self.opts.records, self.rec.columns, self.meta, rows=self.meta["n_run"])

    def _finish(self, reason: str | None) -> None:
        """Tell the controller to stop, drain what is still on its way, STOPPED heartbeat."""
        bus = self.bus
        c = self.counts
        cdc = self.codec
        self.meta["t_end_ns"] = clock_ns()
        self._send_quietly(rtnode.run_control_frame(cdc, RUN_STOP))
        deadline = time.monotonic() + (0.5 if reason else 1.0)
        arr, n = self.rec.arrival_ns, self.n
        last = self.meta["n_run"] - 1
        carry, self._carry = self._carry, None
        if carry is not None:           # a raw frame of the fast path, kept from the loop
            carry = message_of(*carry)
        rej = self.rej
        while time.monotonic() < deadline:
            msg, carry = (carry, None) if carry is not None else (bus.recv(0.02), None)
            if msg is None:
                continue
            cause = rtnode.is_foreign(msg)
            if cause:
                rej[cause] += 1
                continue
            aid = msg.arbitration_id
            if aid == ID_CURRENT_COMMAND:
                cause, j, u, _mode, _st = cdc.read_current_command(msg, last)
                if cause:
                    rej[cause] += 1
                    continue
                c["cmd_received"] += 1
                c["after_end"] += 1
                if 0 <= j < n and arr[j] < 0:
                    arr[j] = clock_ns()
                    self.rec.arrival_period[j] = self.meta["n_run"]
            elif aid == ID_HEARTBEAT_CONTROLLER:
                cause, state, *_ = cdc.read_heartbeat(msg)      # STOPPED or FAULT: the drain may end
                if cause:
                    rej[cause] += 1
                elif state in (STATE_STOPPED, STATE_FAULT):
                    break
                else:
                    c["other"] += 1
            else:
                c["other"] += 1
        if reason:
            rtnode.send_fault(bus, cdc, NODE_PLANT, self.waiter.rt, c["misses"], self.t_boot,
                              bool(self.meta.get("safe_at_end")))
        else:
            self._send_quietly(rtnode.heartbeat_frame(cdc, NODE_PLANT, STATE_STOPPED, self.waiter.rt, c["misses"],
                                                      self.t_boot, safe_state=bool(self.meta.get("safe_at_end"))))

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
        recv_raw = raw_io(self.bus)[0]
        for _ in range(200):
            recv_raw()
            clock_ns()

    # ------------------------------------------------------------------ loops
    def _first_sample(self):
        """The sample at k = 0 of the plant reset before READY (:meth:`run`)."""
        rec = self.rec
        s, self._s0 = self._s0, None
        if s is None:                   # a loop run without run() (tests): reset here
            s = self.plant.reset(self.seed)
        rec.y[0], rec.y_m_raw[0], rec.rro[0], rec.nrro[0], rec.f_d[0] = s[0], s[1], s[2], s[3], s[4]
        diverged = not (abs(quantize_position(s[1]) - rec.y_d[0]) <= DIVERGE_M)
        return s[1], diverged

    def _loop_realtime(self) -> str | None:
        """The realtime loop; returns None when the run completed, else the reason it failed."""
        n = self.n
        rec = self.rec
        A_grid, A_tick, A_sent, A_arr, A_arrp = rec.grid_ns, rec.tick_ns, rec.sent_ns, rec.arrival_ns, rec.arrival_period
        A_app, A_tau, A_miss, A_done, A_pub, A_u = rec.applied_seq, rec.tau, rec.miss, rec.done_ns, rec.pub_ns, rec.u
        A_y, A_ym, A_rro, A_nrro, A_fd, A_yd = rec.y, rec.y_m_raw, rec.rro, rec.nrro, rec.f_d, rec.y_d
        A_safe, A_rej = rec.safe, rec.rejected
        bus = self.bus
        # the fast path: (flagged id, data), no can.Message; through the modelled wire with --wire
        recv, send_raw, wired = rtnode.fast_io(bus, self.opts, self.clock, self.meta)
        self._wired = wired
        cdc = self.codec
        POS = codec.ID_POSITION_SAMPLE
        enc, readc, quant = cdc.encode_position_sample, cdc.read_current_command_data, quantize_position
        step = self.plant.step
        wait = self.waiter.wait_until
        clock = self.clock
        pub = self.publisher
        CMD = ID_CURRENT_COMMAND
        LIM = DIVERGE_M
        ILIM = self.i_lim
        rate = self.scn.rate_hz
        Tf = 1e9 / rate
        inv_T = rate / 1e9
        max_held = max(1, int(math.ceil(self.opts.timeout_s * rate)))
        wd = self.opts.watchdog_periods
        wd = n + max_held + 1 if wd is None else max(1, int(wd))
        hb_every = max(1, int(rate * rtnode.HEARTBEAT_PERIOD_S))
        hb_next = hb_every
        rej = self.rej
        nrej = sum(rej)
        c = self.counts
        slip_us = self.opts.slip_us
        slip_ns = (1 << 62) if slip_us == math.inf else int((slip_us if slip_us is not None else 0.5e6 / rate) * 1000)
        self.meta["slip_us"] = None if slip_ns == (1 << 62) else slip_ns / 1000
        A_slip = rec.slip_ns
        slips = 0
        R_SEQ, R_IMP = REJ_SEQUENCE, REJ_IMPLAUSIBLE
        control = rtnode.ControlFrames(cdc, NODE_PLANT, ID_HEARTBEAT_CONTROLLER, rej, c)
        REJECTED, STOP, PEER_FAULT = rtnode.REJECTED, rtnode.STOP, rtnode.PEER_FAULT

        ym, div = self._first_sample()
        payload = enc(0, ym, PS_REALTIME)
        t0 = clock() + rtnode.START_LEAD_NS
        self.meta["t0_ns"] = t0
        carry = None
        t_c = 0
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
                nxt = t0 + int((k + 1) * Tf)
                now = wait(grid)
                send_raw(POS, payload)
                t_sent = clock()
                A_grid[k] = grid
                g = now - grid
                if g > slip_ns:      # the plant itself lost the CPU: its virtual clock pauses
                    t0 += g
                    grid += g
                    nxt += g
                    t_c += g
                    A_slip[k] = g
                    slips += 1
                t_p = now
                # ---- poll until the command for sample k, or the next tick ----
                stepped = pend = False
                while True:
                    if carry is None:
                        msg = recv()
                        t_a = clock()
                        g = t_a - t_p
                        t_p = t_a
                        if g > slip_ns:
                            t0 += g
                            grid += g
                            nxt += g
                            A_slip[k] += g
                            slips += 1
                        if msg is None:
                            if t_a >= nxt:
                                break
                            continue
                    else:
                        msg, t_a, carry = carry, t_c, None
                    if t_a >= nxt:              # arrived after this period: the next one's
                        carry, t_c = msg, t_a
                        break
                    aid, data = msg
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
                A_u[k] = u_hold
                A_tick[k] = now
                A_sent[k] = t_sent
                A_done[k] = t_d
                A_rej[k] = nrej
                if safe:
                    A_safe[k] = 1
                    safe_periods += 1
                k1 = k + 1
                ym = s[1]
                if k1 < n:
                    A_y[k1] = s[0]
                    A_ym[k1] = ym
                    A_rro[k1] = s[2]
                    A_nrro[k1] = s[3]
                    A_fd[k1] = s[4]
                    payload = enc(k1, ym, (PS_REALTIME if stepped else PS_REALTIME | PS_LATE_COMMAND)
                                  | (PS_SAFE_STATE if safe else 0))
                if k1 >= hb_next:
                    hb_next += hb_every
                    hb = rtnode.heartbeat_frame(cdc, NODE_PLANT, STATE_RUNNING, self.waiter.rt, misses, self.t_boot, safe)
                    send_raw(hb.arbitration_id, bytes(hb.data))
                # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
                if pub is not None:
                    tp = clock()
                    pub(k)
                    A_pub[k] = clock() - tp
                k = k1
                if div:          # sample k-1 was beyond DIVERGE_M of the reference: stop, as simulate does
                    self.meta["diverged"] = True
                    break
                if reason is not None or stop or fault:
                    break
                if k < n:
                    div = not (abs(quant(ym) - A_yd[k]) <= LIM)
        except ValueError as exc:      # a non-finite position cannot be encoded
            reason = f"sample {k}: {exc}"
        except rtnode.Interrupted as exc:
            reason = f"{exc} at sample {k}"
            self.meta["stopped_by"] = str(exc).split()[-1]
        if fault and reason is None:
            reason = f"{fault} at sample {k}"
            self.meta["fault"] = fault
        c.update(cmd_received=c["cmd_received"] + cmd_rx, misses=misses, late_applied=late,
                 superseded=superseded, stale=c["stale"] + stale, held=int(np.count_nonzero(A_app[:k] < 0)),
                 max_consecutive_held=max_run, pos_sent=int(np.count_nonzero(A_sent >= 0)),
                 on_time=int(np.count_nonzero(A_app[:k] == np.arange(k))), slips=slips,
                 slipped_us=float(A_slip[:k].sum()) / 1000, safe_entries=safe_entries, safe_periods=safe_periods)
        self.meta["safe_at_end"] = safe
        self.meta["n_run"] = k
        self.meta["n_valid"] = k
        self._carry = carry
        if stop and reason is None and k < n and not self.meta["diverged"]:
            reason = f"stopped by RunControl STOP at sample {k}"
            self.meta["stopped_by"] = "RunControl"
        return reason

    def _loop_lockstep(self) -> str | None:
        """Lockstep: wait for command k (``timeout_s``), apply it with the fixed delay."""
        n = self.n
        rec = self.rec
        A_grid, A_tick, A_sent, A_arr, A_arrp = rec.grid_ns, rec.tick_ns, rec.sent_ns, rec.arrival_ns, rec.arrival_period
        A_app, A_done, A_pub, A_u, A_rej = rec.applied_seq, rec.done_ns, rec.pub_ns, rec.u, rec.rejected
        A_y, A_ym, A_rro, A_nrro, A_fd, A_yd = rec.y, rec.y_m_raw, rec.rro, rec.nrro, rec.f_d, rec.y_d
        bus = self.bus
        # the fast path: (flagged id, data), no can.Message; through the modelled wire with --wire
        recv, send_raw, wired = rtnode.fast_io(bus, self.opts, self.clock, self.meta)
        self._wired = wired
        cdc = self.codec
        POS = codec.ID_POSITION_SAMPLE
        enc, readc, quant = cdc.encode_position_sample, cdc.read_current_command_data, quantize_position
        step = self.plant.step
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
                    aid, data = msg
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
                    A_y[k1] = s[0]
                    A_ym[k1] = ym
                    A_rro[k1] = s[2]
                    A_nrro[k1] = s[3]
                    A_fd[k1] = s[4]
                    payload = enc(k1, ym, 0)
                if t_d >= hb_next:
                    hb_next += hb_every_ns
                    hb = rtnode.heartbeat_frame(cdc, NODE_PLANT, STATE_RUNNING, self.waiter.rt, 0, self.t_boot)
                    send_raw(hb.arbitration_id, bytes(hb.data))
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
        except ValueError as exc:
            reason = f"sample {k}: {exc}"
        except rtnode.Interrupted as exc:
            reason = f"{exc} at sample {k}"
            self.meta["stopped_by"] = str(exc).split()[-1]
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
        return reason
