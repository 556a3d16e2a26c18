"""The controller process: woken by each position sample, steps the controller, answers.

Per PositionSample (docs/realtime.md):

    recv -> decode -> controller.step(y_m, k) -> encode -> send      (nothing else)

then, after the send, the records of sample k (the kernel's receive time of the sample, the
read, encode and send times, the command, p, mode, theta^) and the telemetry hook.  The
controller object is the one :func:`rt_controller.simulate.make_controller` builds for
``simulate``.  The frame of the process (open, start, records, errors) is
:class:`bridge.servonode.ServoNode`'s.

Waiting (``--wait sleep``, the default; docs/decisions.md D28): the plant's samples come on
its tick grid, so the next one is due a period after the last one *arrived* (the kernel's
receive time, not when this process read it).  The controller sleeps until ``spin_us``
before that, under SCHED_FIFO where permitted, then polls the bus; when the sample is
``spin_us`` late it blocks on the bus instead (woken by the frame), so a plant that slipped
or stopped costs no CPU.  ``--wait spin``: poll all the time, at normal priority.

Catch-up: a sample read more than one period after it arrived means this process lost
the CPU (or was busy with an earlier sample); then, after the step, the bus is read once
more and if a newer sample is already queued the command just computed is not sent (it
is superseded; recorded, ``tx_ns = -1``, counted as ``skipped``).  Every sample is still
stepped, in order, as offline.

The sample index k is the plant's 16-bit sequence number unwrapped (nearest the last
one), and every sample is checked end to end with the run's data ID (CRC over the data
ID, the id, the epoch k >> 16 and the payload: :class:`bridge.codec.ServoCodec`) before
it is used.  A sample not newer than the last one is stale (counted, ignored); the next
one (k + 1) is taken; one further ahead is a ``sequence`` rejection, unless the sample
after it follows it (k + 1 again): then the controller resynchronises there and counts
the samples in between as lost.  So a frame with a forged sequence number that happens
to pass the CRC cannot desynchronise the loop.  A plant heartbeat reporting FAULT ends
the run (failed, with that reason); so does a non-finite command (never sent).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge import codec
from bridge.codec import (CC_CLAMPED, ID_HEARTBEAT_CONTROLLER, ID_HEARTBEAT_PLANT, ID_POSITION_SAMPLE,
                          ID_RUN_CONTROL, NODE_CONTROLLER, REJ_SEQUENCE, STATE_RUNNING, STATE_STOPPED)
from bridge.bus import flagged_id
from bridge import rtnode
from bridge.servonode import Records, ServoNode
from hdd_core.law import LawFailed
from hdd_core.rt import clock_ns
from hdd_scenario.scenario import load_scenario
from rt_controller.laws import setup as controller_setup
from rt_controller.simulate import make_controller

NODE = "controller"
CONSUMES = frozenset({ID_RUN_CONTROL, ID_POSITION_SAMPLE})
#: how long one blocking wait on the bus lasts before the loop looks at the clock again (s)
BLOCK_S = 0.02


@dataclass
class ControllerOptions(rtnode.NodeOptions):
    controller: str = "idcarc"
    gains: str | None = None      # a gains file overriding the design (rt_controller/gains.py)
    #: injected latency (rt_controller/inject.py), e.g. "uniform:0:20" (us); None: none
    inject_delay: str | None = None
    #: the run's mode (the controller behaves the same in both; in lockstep it holds no SCHED_FIFO)
    mode: str = "realtime"


class ControllerRecords(Records):
    """Per-sample columns of the controller, preallocated, index k.

    ``rx_kernel_ns`` the kernel's receive time of sample k (its arrival at this node)
    ``rx_ns``  when this process read it (wake-up = rx - rx_kernel)
    ``enc_ns`` when the command was encoded (compute = enc - rx)
    ``tx_ns``  when ``send`` returned (send = tx - enc; -1: superseded, not sent)
    ``pub_ns`` telemetry publisher cost after sample k (0: none)
    ``rejected`` frames rejected so far (all causes) when sample k was answered
    ``u`` command as computed [A] (before the bus quantization); ``p``, ``mode``,
    ``theta0`` .. ``theta3`` the controller's telemetry after the step; ``y_m`` the
    position it received; ``flags`` the sample's flags.  -1 / NaN: sample never seen.
    """

    INT_COLUMNS = ("rx_kernel_ns", "rx_ns", "enc_ns", "tx_ns", "pub_ns", "mode", "flags", "rejected", "inject_ns")
    FLOAT_COLUMNS = ("u", "p", "y_m", "theta0", "theta1", "theta2", "theta3")
    ZERO_COLUMNS = ("pub_ns", "rejected", "inject_ns")


def wake_stalls(rx_kernel: np.ndarray, rx: np.ndarray, threshold_ns: int) -> tuple[int, float]:
    """``(stalls, stalled_us)``: episodes of consecutive samples that waited in the socket longer
    than ``threshold_ns`` before the controller read them (it was not running, or still busy), and
    the sum of each episode's longest wait."""
    ok = (rx_kernel >= 0) & (rx >= 0)
    wait = np.where(ok, rx - rx_kernel, 0)
    over = wait > threshold_ns
    if not over.any():
        return 0, 0.0
    edges = np.diff(np.concatenate(([0], over.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int(starts.size), float(sum(int(wait[a:b].max()) for a, b in zip(starts, ends))) / 1000


def frame_step(ctrl):
    """``step(y_m, k) -> (u, mode, clamps)``: what a command frame carries, in one call. A compiled
    or user law answers ``step_mc`` (each property read from Python costs ~0.2 us); the readable
    class (no compiler: NUMBA_DISABLE_JIT) is read after its step."""
    step_mc = getattr(ctrl, "step_mc", None)
    if step_mc is not None:
        return step_mc
    return lambda y, k: (ctrl.step(y, k), ctrl.mode, ctrl.clamps)


class ControllerNode(ServoNode):
    NODE = NODE
    NODE_ID = NODE_CONTROLLER
    CONSUMES = CONSUMES

    def __init__(self, opts: ControllerOptions):
        super().__init__(opts)
        scn = load_scenario(opts.scenario, plant=opts.plant, rate_hz=opts.rate_hz, duration_s=opts.duration_s,
                            delay_fraction=opts.delay_fraction)
        self.scn = scn
        self.n = scn.n_steps
        self.setup = controller_setup(opts.controller, scn, opts.gains)
        self.ctrl = make_controller(opts.controller, scn, scn.trajectory(), setup=self.setup)
        self.rec = ControllerRecords(self.n)
        self.counts = {"pos_received": 0, "cmd_sent": 0, "stale": 0, "lost": 0, "bad": 0, "other": 0,
                       "resyncs": 0, "safe_samples": 0, "reanswered": 0}
        self.meta = {"node": NODE, "controller": self.ctrl.name, "scenario": scn.name,
                     "rate_hz": scn.rate_hz, "n_steps": self.n, "status": "booting", "reason": "",
                     "last_k": -1, "clamps": 0, "end": "", "fault": "",
                     # a user's law: the names of its telemetry() values in theta0..3 (hdd_core.law)
                     "telemetry_names": list(getattr(self.ctrl, "telemetry_names", ()))}
        self.inject_ns = None
        if opts.inject_delay:
            from rt_controller.inject import parse_delay
            dist = parse_delay(opts.inject_delay)
            self.inject_ns = [int(v) for v in dist.draw_ns(self.n, scn.seed)]     # plain ints for the loop
            self.meta["inject_delay"] = {"spec": dist.spec, "description": dist.describe(), "seed": scn.seed}
        self._wired = None

    # ------------------------------------------------------------------ the node's part of the frame
    @property
    def sleeper(self):              # the name the tests and older callers use
        return self.waiter

    @sleeper.setter
    def sleeper(self, w) -> None:
        self.waiter = w

    def _start_line(self) -> str:
        return self.ctrl.name

    def _holds_fifo(self) -> bool:
        return self.opts.mode == "realtime"     # lockstep samples come as fast as the exchange goes

    def _rows(self) -> int:
        return self.meta["last_k"] + 1

    def _after_loop(self, reason: str | None) -> None:
        if reason is None:
            self.bus.send(rtnode.heartbeat_frame(self.codec, NODE_CONTROLLER, STATE_STOPPED, self.waiter.rt, 0,
                                                 self.t_boot))
        else:
            rtnode.send_fault(self.bus, self.codec, NODE_CONTROLLER, self.waiter.rt, 0, self.t_boot)

    def _before_save(self) -> None:
        self.meta["clamps"] = int(self.ctrl.clamps)     # before the publisher's END markers carry it

    def _done_line(self) -> str:
        c = self.counts
        return (f"done: {c['pos_received']} samples, {c['stale']} stale, {c['lost']} lost, "
                f"{c['bad']} bad frames ({self.meta['end']})"
                + (f"; loop CPU duty {100 * self.meta['cpu_duty']:.0f} %" if self.meta.get("cpu_duty") else ""))

    def _warm_up(self) -> None:
        """Run the loop's paths once before the start on a scratch controller (first calls
        are slow: adaptive specialization, lazy imports, first-touch page faults)."""
        scn = self.scn
        scratch = make_controller(self.opts.controller, scn, scn.trajectory(), setup=self.setup)
        scratch_step = frame_step(scratch)
        at = scn.trajectory().at
        cdc = codec.ServoCodec(self.codec.data_id)
        for k in range(min(256, self.n)):
            y = at(k * scn.dt)[0]
            try:
                u, _, _ = scratch_step(y, k)
            except LawFailed:               # a user's law that fails: the run will say where
                break
            cdc.encode_current_command(k, u, scratch.mode, 0)
            cdc.read_position_sample_data(cdc.encode_position_sample(k, y, 0), k - 1)
        io = rtnode.fast_io(self.bus, self.opts, clock_ns, {})[0]
        for _ in range(200):
            io.recv()
            clock_ns()
        io.wait(0)
        self.waiter.sleep_until(clock_ns() + 20_000)

    # ------------------------------------------------------------------ the loop
    def _loop(self, first) -> str | None:
        n = self.n
        rec = self.rec
        A_rxk, A_rx, A_enc, A_tx, A_pub = rec.rx_kernel_ns, rec.rx_ns, rec.enc_ns, rec.tx_ns, rec.pub_ns
        A_mode, A_flags = rec.mode, rec.flags
        A_u, A_p, A_ym, A_t0, A_t1, A_t2, A_t3 = (rec.u, rec.p, rec.y_m, rec.theta0, rec.theta1, rec.theta2,
                                                   rec.theta3)
        A_rej = rec.rejected
        ctrl = self.ctrl
        step_mc = frame_step(ctrl)
        # the fast path: (flagged id, data, kernel receive time); through the modelled wire with --wire
        io, self._wired = rtnode.fast_io(self.bus, self.opts, clock_ns, self.meta)
        recv, send, wait = io.recv, io.send, io.wait
        offset = io.offset
        inj = self.inject_ns                # --inject-delay: each command held back d[k] after its sample
        A_inj = rec.inject_ns
        cdc = self.codec
        CMD, HB = codec.ID_CURRENT_COMMAND, ID_HEARTBEAT_CONTROLLER
        enc, readp = cdc.encode_current_command, cdc.read_position_sample_data
        clock = clock_ns
        pub = self.publisher
        POS, CLAMPED = ID_POSITION_SAMPLE, CC_CLAMPED
        SAFE = codec.PS_SAFE_STATE
        silence_ns = int(self.opts.timeout_s * 1e9)
        T_ns = int(1e9 / self.scn.rate_hz)
        spin = self.waiter.spin_ns
        idle, rest = self.waiter.pacer(T_ns)    # the sleep after a send, its guaranteed share
        t_tx_w = clock()               # when the last command went out (the sleep starts there)
        # a blocked process at normal priority is woken late on a VM (0.4-4 ms measured here): only a
        # loop holding SCHED_FIFO blocks; the others poll until the silence timeout
        never_block = 0 if self.waiter.held else 1 << 62
        hb_every = max(1, int(self.scn.rate_hz * rtnode.HEARTBEAT_PERIOD_S))
        hb_next = hb_every
        rej = self.rej
        nrej = sum(rej)
        R_SEQ = REJ_SEQUENCE
        c = self.counts
        control = rtnode.ControlFrames(cdc, NODE_CONTROLLER, ID_HEARTBEAT_PLANT, rej, c)
        REJECTED, STOP, PEER_FAULT = rtnode.REJECTED, rtnode.STOP, rtnode.PEER_FAULT

        clamps = ctrl.clamps
        last_k = -1
        ahead = -2                 # a sample beyond last_k + 1 seen just before (resync candidate)
        rx = stale = lost = skipped = resyncs = safe_samples = reanswered = 0
        PS_RT = codec.PS_REALTIME
        t_tx = -1
        payload = b""
        t_last = clock()
        carry = None if first is None else (flagged_id(first), bytes(first.data), t_last)
        wake = block_at = 0        # when to poll for the next sample; when to block for it instead
        slept = 0                  # the wake of the sleep already done in this period
        reason = None
        k = -1
        try:
            while True:
                if carry is None:
                    if wake > slept:
                        # sleep a share of the period after the send (SCHED_FIFO must leave the core
                        # now and then), never closer to the next sample than the spin window
                        rest(t_tx_w, wake if wake < t_tx_w + idle else t_tx_w + idle)
                        slept = wake
                    f = recv()
                    if f is None:
                        t = clock()
                        if t < block_at:
                            continue              # poll: the sample is due
                        if t - t_last > silence_ns:
                            if last_k == n - 1:
                                self.meta["end"] = "no STOP seen; the last sample was answered"
                            else:
                                reason = (f"no position sample for {self.opts.timeout_s:g} s after sample "
                                          f"{last_k}; is the plant alive?")
                            break
                        wait(BLOCK_S)             # late: block until a frame comes (no CPU spent)
                        continue
                else:
                    f, carry = carry, None
                t = clock()
                aid, data, t_k = f
                if aid == POS:
                    t_rx = t
                    cause, k, ym, flags = readp(data, last_k)
                    d = k - last_k
                    if cause:
                        rej[cause] += 1
                        nrej += 1
                    elif d <= 0 or k >= n:
                        if d == 0 and not flags & PS_RT and t_tx >= 0:
                            # lockstep: the plant sent the sample again for want of an answer (a
                            # frame lost): the command already computed for it, again
                            send(CMD, payload)
                            reanswered += 1
                        else:
                            stale += 1
                        t_last = t_rx
                    elif d != 1 and k != ahead + 1:     # not (yet) a sequence to resynchronise on
                        ahead = k
                        rej[R_SEQ] += 1
                        nrej += 1
                    else:
                        if d != 1:
                            resyncs += 1
                        ahead = -2
                        u, mode, cl = step_mc(ym, k)
                        superseded = False
                        if t_rx - t_k > T_ns or t_rx - t_tx_w > T_ns:
                            # read more than a period after it arrived (this process lost the CPU or
                            # was busy), or more than a period after the last command went out (the
                            # samples came in a burst): if a newer sample is already queued, this
                            # command is superseded before it is sent (the plant would only discard it)
                            carry = recv()
                            if carry is not None and carry[0] == POS:
                                ck = readp(carry[1], k)
                                superseded = ck[0] == 0 and ck[1] == k + 1
                        if superseded:
                            t_c = clock()
                            skipped += 1
                            t_tx = -1
                        else:
                            payload = enc(k, u, mode, CLAMPED if cl != clamps else 0)
                            t_c = clock()
                            if inj is not None:    # injected latency: spin until t_rx + d[k]
                                t_hold = t_rx + inj[k]
                                while clock() < t_hold:
                                    pass
                            send(CMD, payload)
                            t_tx = clock()
                        t_tx_w = t_tx if t_tx >= 0 else clock()
                        # ---- after the send: records ----
                        clamps = cl
                        rx += 1
                        if d != 1:
                            lost += d - 1
                        if flags & SAFE:
                            safe_samples += 1
                        last_k = k
                        t_last = t_rx if t_tx < 0 else t_tx
                        if flags & PS_RT:           # the next sample is due a period after this one arrived
                            wake = t_k + T_ns - spin
                        else:                       # lockstep: as soon as the plant has our command
                            wake = 0
                        block_at = t_k + T_ns + spin + never_block
                        A_rxk[k] = t_k
                        A_rx[k] = t_rx
                        A_enc[k] = t_c
                        A_tx[k] = t_tx
                        A_u[k] = u
                        A_ym[k] = ym
                        A_flags[k] = flags
                        A_p[k] = ctrl.p
                        A_mode[k] = mode
                        A_rej[k] = nrej
                        th = ctrl.theta_hat
                        A_t0[k] = th[0]
                        A_t1[k] = th[1]
                        A_t2[k] = th[2]
                        A_t3[k] = th[3]
                        if inj is not None:
                            A_inj[k] = inj[k]
                        if rx >= hb_next:
                            hb_next += hb_every
                            send(HB, self.beat(STATE_RUNNING))
                            offset.refresh()      # kernel receive times: CLOCK_REALTIME, which NTP slews
                        # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
                        if pub is not None:
                            tp = clock()
                            pub(k)
                            A_pub[k] = clock() - tp
                        continue                   # accepted: t_last is fresh
                else:                           # not a sample: RunControl, heartbeats, the rest
                    act = control(aid, data)
                    if act == REJECTED:
                        nrej += 1
                    elif act == STOP:
                        self.meta["end"] = "RunControl STOP"
                        break
                    elif act == PEER_FAULT:
                        self.meta["fault"] = "the plant reported FAULT (its heartbeats)"
                        reason = f"{self.meta['fault']} after sample {last_k}"
                        break
                if t - t_last > silence_ns:        # not after an accepted sample: a flood cannot starve it
                    if last_k == n - 1:
                        self.meta["end"] = "no STOP seen; the last sample was answered"
                    else:
                        reason = (f"no position sample for {self.opts.timeout_s:g} s after sample {last_k} "
                                  "(other frames came); is the plant alive?")
                    break
        except LawFailed as exc:           # a user's law raised or computed a non-finite command: never sent
            self.meta["fault"] = str(exc)
            reason = f"{exc}; not sent, the plant to its safe state"
        except ValueError as exc:          # a non-finite command cannot be encoded: never sent
            self.meta["fault"] = f"non-finite command at sample {k}"
            reason = f"the controller computed a non-finite command at sample {k} ({exc}); not sent"
        except rtnode.Interrupted as exc:
            reason = self.loop_failed(exc, last_k, "after")
        stall_thr = T_ns // 2
        stalls, stalled_us = wake_stalls(A_rxk[:last_k + 1], A_rx[:last_k + 1], stall_thr)
        c.update(pos_received=c["stale"] + stale + rx + reanswered, cmd_sent=rx - skipped + reanswered, skipped=skipped,
                 stale=c["stale"] + stale, lost=lost, resyncs=resyncs, safe_samples=safe_samples, reanswered=reanswered,
                 stalls=stalls, stalled_us=stalled_us, clock_steps=offset.steps)
        self.meta["stall_threshold_us"] = stall_thr / 1000
        if self._wired is not None:
            self.meta["wire"].update(self._wired.stats())
        self.meta["last_k"] = last_k
        self.meta["answered"] = rx
        return reason
