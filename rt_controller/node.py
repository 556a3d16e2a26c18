"""The controller process: waits for position samples, steps the controller, answers.

Per PositionSample (docs/realtime.md):

    recv -> decode -> controller.step(y_m, k) -> encode -> send      (nothing else)

then, after the send, the records of sample k (receive, encode and send times, the
command, p, mode, theta^) and the telemetry hook.  The controller object is the one
:func:`rt_controller.simulate.make_controller` builds for ``simulate``.

Catch-up: a sample received more than one period after the last send means this
process (or the plant) lost the CPU; then, after the step, the bus is read once more and
if a newer sample is already queued the command just computed is not sent (it is
superseded; recorded, ``tx_ns = -1``, counted as ``skipped``).  Every sample is still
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

Waiting: the controller polls the bus (``recv(0)``) at normal priority.  When the
next sample is expected more than ``spin_us`` away (one period after the last
one), it first sleeps until ``spin_us`` before it (under SCHED_FIFO with ``--rt``);
at servo rates with the default 200 us it never sleeps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np

from bridge import codec
from bridge.codec import (CC_CLAMPED, ID_HEARTBEAT_PLANT, ID_POSITION_SAMPLE, ID_RUN_CONTROL, NODE_CONTROLLER,
                          REJ_SEQUENCE, STATE_RUNNING, STATE_STOPPED)
from bridge.bus import flagged_id, raw_io
from bridge import rtnode
from hdd_core.rt import clock_ns, gc_frozen
from bridge.rtnode import NodeFailure, filled, say
from rt_controller.scenario import load_scenario
from rt_controller.gains import controller_setup
from rt_controller.simulate import make_controller

NODE = "controller"
CONSUMES = frozenset({ID_RUN_CONTROL, ID_POSITION_SAMPLE})


@dataclass
class ControllerOptions(rtnode.NodeOptions):
    controller: str = "idcarc"
    gains: str | None = None      # a gains file overriding the design (rt_controller/gains.py)
    #: injected latency (rt_controller/inject.py), e.g. "uniform:0:20" (us); None: none
    inject_delay: str | None = None


class ControllerRecords:
    """Per-sample columns of the controller, preallocated, index k.

    ``rx_ns``  when ``recv`` returned sample k   ``enc_ns`` when the command was encoded
    ``tx_ns``  when ``send`` returned            (compute = enc - rx, send = tx - enc)
    ``pub_ns`` telemetry publisher cost after sample k (0: none)
    ``stall_ns`` time this process lost the CPU (gaps over half a period between two
    clock reads) while it waited for sample k: the machine's floor, measured in the run
    ``rejected`` frames rejected so far (all causes) when sample k was answered
    ``u`` command as computed [A] (before the bus quantization); ``p``, ``mode``,
    ``theta0`` .. ``theta3`` the controller's telemetry after the step; ``y_m`` the
    position it received; ``flags`` the sample's flags.  -1 / NaN: sample never seen.
    """

    INT_COLUMNS = ("rx_ns", "enc_ns", "tx_ns", "pub_ns", "stall_ns", "mode", "flags", "rejected", "inject_ns")
    FLOAT_COLUMNS = ("u", "p", "y_m", "theta0", "theta1", "theta2", "theta3")

    ZERO_COLUMNS = ("pub_ns", "stall_ns", "rejected", "inject_ns")

    @classmethod
    def fill_values(cls) -> dict:
        """What a row the controller never reached holds, per column."""
        return {**{c: 0 if c in cls.ZERO_COLUMNS else -1 for c in cls.INT_COLUMNS},
                **{c: math.nan for c in cls.FLOAT_COLUMNS}}

    def __init__(self, n: int):
        self.n = n
        for name in self.INT_COLUMNS:
            setattr(self, name, filled(n, np.int64, 0 if name in self.ZERO_COLUMNS else -1))
        for name in self.FLOAT_COLUMNS:
            setattr(self, name, filled(n, np.float64, math.nan))

    @property
    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in self.INT_COLUMNS + self.FLOAT_COLUMNS}


class ControllerNode:
    def __init__(self, opts: ControllerOptions):
        self.opts = opts
        self.t_boot = clock_ns()
        scn = load_scenario(opts.scenario, plant=opts.plant, rate_hz=opts.rate_hz, duration_s=opts.duration_s)
        self.scn = scn
        self.n = scn.n_steps
        self.setup = controller_setup(opts.controller, scn, opts.gains)
        self.ctrl = make_controller(opts.controller, scn, scn.trajectory(), setup=self.setup)
        self.rec = ControllerRecords(self.n)
        self.counts = {"pos_received": 0, "cmd_sent": 0, "stale": 0, "lost": 0, "bad": 0, "other": 0,
                       "resyncs": 0, "safe_samples": 0, "reanswered": 0}
        self.rej = rtnode.new_rejected()
        self.codec = codec.ServoCodec(opts.data_id)
        self.meta: dict = {"node": NODE, "controller": self.ctrl.name, "scenario": scn.name,
                           "rate_hz": scn.rate_hz, "n_steps": self.n, "status": "booting", "reason": "",
                           "last_k": -1, "clamps": 0, "end": "", "fault": ""}
        self.inject_ns = None
        if opts.inject_delay:
            from rt_controller.inject import parse_delay
            dist = parse_delay(opts.inject_delay)
            self.inject_ns = [int(v) for v in dist.draw_ns(self.n, scn.seed)]     # plain ints for the loop
            self.meta["inject_delay"] = {"spec": dist.spec, "description": dist.describe(), "seed": scn.seed}
        self.bus = None
        self.publisher = None

    def run(self) -> int:
        o = self.opts
        status = rtnode.EXIT_FAILED
        try:
            self.bus, choice, self.sleeper = rtnode.open_node(NODE, o, self.meta, spin_ns=0)
            say(NODE, f"{choice.spec}; {self.meta['core']}; {self.sleeper.rt_message}; {self.ctrl.name}")
            if o.publisher_factory is not None:
                self.publisher = o.publisher_factory(self.rec, self.meta)
            self._warm_up()
            with gc_frozen():
                first = rtnode.wait_for_start(self.bus, NODE, NODE_CONTROLLER, cdc=self.codec, rt=self.sleeper.rt,
                                              t_boot_ns=self.t_boot, timeout_s=o.ready_timeout_s,
                                              counts=self.counts, rej=self.rej, consumes=CONSUMES)
                self.meta["status"] = "running"
                reason = self._loop(first)
                if reason is None:
                    self.bus.send(rtnode.heartbeat_frame(self.codec, NODE_CONTROLLER, STATE_STOPPED, self.sleeper.rt,
                                                         0, self.t_boot))
                else:
                    rtnode.send_fault(self.bus, self.codec, NODE_CONTROLLER, self.sleeper.rt, 0, self.t_boot)
            if reason:
                raise NodeFailure(reason)
            self.meta["status"] = "done"
            status = rtnode.EXIT_OK
        except (NodeFailure, rtnode.Interrupted) as exc:
            self.meta["status"] = "failed"
            self.meta["reason"] = str(exc)
        finally:
            rtnode.quiet_signals()           # a signal now would cut the records short
            self.meta["clamps"] = int(self.ctrl.clamps)     # before the publisher's END markers carry it
            try:
                if self.publisher is not None:
                    rtnode.close_publisher(self.publisher, {"rejected": rtnode.rejected_dict(self.rej),
                                          "status": self.meta["status"], "reason": self.meta["reason"]})
            finally:
                self.counts["bus_rx_drops"] = rtnode.bus_rx_drops(self.bus)
                self.counts["bad"] = rtnode.bad_count(self.rej)
                self.counts["rejected"] = rtnode.rejected_dict(self.rej)
                if o.records:
                    self.meta["counts"] = dict(self.counts)
                    rtnode.save_records(o.records, self.rec.columns, self.meta, rows=self.meta["last_k"] + 1)
                if self.bus is not None:
                    if status != rtnode.EXIT_OK:
                        rtnode.send_fault(self.bus, self.codec, NODE_CONTROLLER, False, 0, self.t_boot)
                    self.bus.shutdown()
        c = self.counts
        if status == rtnode.EXIT_OK:
            say(NODE, f"done: {c['pos_received']} samples, {c['stale']} stale, {c['lost']} lost, "
                      f"{c['bad']} bad frames ({self.meta['end']})")
        else:
            say(NODE, f"error: {self.meta['reason']}")
        return status

    def _warm_up(self) -> None:
        """Run the loop's paths once before the start on a scratch controller (first calls
        are slow: adaptive specialization, lazy imports, first-touch page faults)."""
        scn = self.scn
        scratch = make_controller(self.opts.controller, scn, scn.trajectory(), setup=self.setup)
        at = scn.trajectory().at
        cdc = codec.ServoCodec(self.codec.data_id)
        for k in range(min(256, self.n)):
            y = at(k * scn.dt)[0]
            u = scratch.step(y, k)
            cdc.encode_current_command(k, u, scratch.mode, 0)
            cdc.read_position_sample_data(cdc.encode_position_sample(k, y, 0), k - 1)
        recv_raw = raw_io(self.bus)[0]
        for _ in range(200):
            recv_raw()
            clock_ns()

    def _loop(self, first: can.Message | None) -> str | None:
        n = self.n
        rec = self.rec
        A_rx, A_enc, A_tx, A_pub, A_mode, A_flags = rec.rx_ns, rec.enc_ns, rec.tx_ns, rec.pub_ns, rec.mode, rec.flags
        A_u, A_p, A_ym, A_t0, A_t1, A_t2, A_t3 = (rec.u, rec.p, rec.y_m, rec.theta0, rec.theta1, rec.theta2,
                                                   rec.theta3)
        A_rej = rec.rejected
        ctrl = self.ctrl
        step = ctrl.step
        bus = self.bus
        # the fast path: (flagged id, data), no can.Message; through the modelled wire with --wire
        recv, send_raw, wired = rtnode.fast_io(bus, self.opts, clock_ns, self.meta)
        inj = self.inject_ns                # --inject-delay: each command held back d[k] after its sample
        A_inj = rec.inject_ns
        cdc = self.codec
        CMD = codec.ID_CURRENT_COMMAND
        enc, readp = cdc.encode_current_command, cdc.read_position_sample_data
        clock = clock_ns
        pub = self.publisher
        POS, CLAMPED = ID_POSITION_SAMPLE, CC_CLAMPED
        SAFE = codec.PS_SAFE_STATE
        silence_ns = int(self.opts.timeout_s * 1e9)
        T_ns = int(1e9 / self.scn.rate_hz)
        spin_ns = int(self.opts.spin_us * 1000)
        sleep_until = self.sleeper.wait_until
        may_sleep = T_ns > spin_ns
        hb_every = max(1, int(self.scn.rate_hz * rtnode.HEARTBEAT_PERIOD_S))
        hb_next = hb_every
        rej = self.rej
        nrej = sum(rej)
        R_SEQ = REJ_SEQUENCE
        c = self.counts
        control = rtnode.ControlFrames(cdc, NODE_CONTROLLER, ID_HEARTBEAT_PLANT, rej, c)
        REJECTED, STOP, PEER_FAULT = rtnode.REJECTED, rtnode.STOP, rtnode.PEER_FAULT

        stall_thr = T_ns // 2
        stall = stalls = 0
        A_stall = rec.stall_ns
        clamps = ctrl.clamps
        last_k = -1
        ahead = -2                 # a sample beyond last_k + 1 seen just before (resync candidate)
        rx = stale = lost = skipped = resyncs = safe_samples = reanswered = 0
        PS_RT = codec.PS_REALTIME
        t_tx = -1
        payload = b""
        carry = None if first is None else (flagged_id(first), bytes(first.data))
        t_last = t_p = t_sent = clock()
        wake = 0
        reason = None
        k = -1
        try:
            while True:
                if carry is None:
                    if may_sleep and wake > clock():
                        sleep_until(wake)
                        t_p = clock()
                    msg = recv()
                    t = clock()
                    g = t - t_p
                    t_p = t
                    if g > stall_thr:          # this process lost the CPU while waiting
                        stall += g
                        stalls += 1
                    if msg is None:
                        if t - t_last > silence_ns:
                            if last_k == n - 1:
                                self.meta["end"] = "no STOP seen; the last sample was answered"
                            else:
                                reason = (f"no position sample for {self.opts.timeout_s:g} s after sample "
                                          f"{last_k}; is the plant alive?")
                            break
                        continue
                else:
                    msg, carry = carry, None
                    t = clock()
                aid, data = msg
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
                            send_raw(CMD, payload)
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
                        u = step(ym, k)
                        cl = ctrl.clamps
                        superseded = False
                        if t_rx - t_sent > T_ns:
                            # late (more than a period since the last command went out): if a newer
                            # sample is already queued, this command is superseded before it is sent
                            # (the plant would only discard it): catch up without sending it
                            carry = recv()
                            if carry is not None and carry[0] == POS:
                                ck = readp(carry[1], k)
                                superseded = ck[0] == 0 and ck[1] == k + 1
                        if superseded:
                            t_c = clock()
                            skipped += 1
                            t_tx = -1
                        else:
                            payload = enc(k, u, ctrl.mode, CLAMPED if cl != clamps else 0)
                            t_c = clock()
                            if inj is not None:    # injected latency: spin until t_rx + d[k]
                                t_hold = t_rx + inj[k]
                                while clock() < t_hold:
                                    pass
                            send_raw(CMD, payload)
                            t_tx = t_sent = clock()
                        # ---- after the send: records ----
                        clamps = cl
                        rx += 1
                        if d != 1:
                            lost += d - 1
                        if flags & SAFE:
                            safe_samples += 1
                        last_k = k
                        t_last = t_rx if t_tx < 0 else t_tx
                        wake = t_rx + T_ns - spin_ns
                        A_rx[k] = t_rx
                        A_enc[k] = t_c
                        A_tx[k] = t_tx
                        A_u[k] = u
                        A_ym[k] = ym
                        A_flags[k] = flags
                        A_p[k] = ctrl.p
                        A_mode[k] = ctrl.mode
                        A_rej[k] = nrej
                        th = ctrl.theta_hat
                        A_t0[k] = th[0]
                        A_t1[k] = th[1]
                        A_t2[k] = th[2]
                        A_t3[k] = th[3]
                        A_stall[k] = stall
                        stall = 0
                        if inj is not None:
                            A_inj[k] = inj[k]
                        if rx >= hb_next:
                            hb_next += hb_every
                            hb = rtnode.heartbeat_frame(cdc, NODE_CONTROLLER, STATE_RUNNING, self.sleeper.rt, 0,
                                                        self.t_boot)
                            send_raw(hb.arbitration_id, bytes(hb.data))
                        # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
                        if pub is not None:
                            tp = clock()
                            pub(k)
                            A_pub[k] = clock() - tp
                        t_p = clock()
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
        except ValueError as exc:          # a non-finite command cannot be encoded: never sent
            self.meta["fault"] = f"non-finite command at sample {k}"
            reason = f"the controller computed a non-finite command at sample {k} ({exc}); not sent"
        except rtnode.Interrupted as exc:
            reason = f"{exc} after sample {last_k}"
        c.update(pos_received=c["stale"] + stale + rx + reanswered, cmd_sent=rx - skipped + reanswered, skipped=skipped,
                 stale=c["stale"] + stale, lost=lost, resyncs=resyncs, safe_samples=safe_samples, reanswered=reanswered,
                 stalls=stalls, stalled_us=float(A_stall.sum()) / 1000)
        self.meta["stall_threshold_us"] = stall_thr / 1000
        if wired is not None:
            self.meta["wire"].update(wired.stats())
        self.meta["last_k"] = last_k
        self.meta["answered"] = rx
        return reason
