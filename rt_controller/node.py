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

The sample index k is the plant's 16-bit sequence number unwrapped: a sample whose
sequence number is not newer than the last one (modulo 2**16) is stale (counted,
ignored); a jump of more than one counts the samples in between as lost.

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
from bridge.codec import (CC_CLAMPED, DLC, ID_POSITION_SAMPLE, ID_RUN_CONTROL, NODE_CONTROLLER, RUN_START,
                          RUN_STOP, STATE_FAULT, STATE_RUNNING, STATE_STOPPED, decode_position_sample,
                          encode_current_command)
from hdd_hil import rtnode
from hdd_hil.rt import clock_ns, gc_frozen
from hdd_hil.rtnode import NodeFailure, filled, say
from rt_controller.scenario import load_scenario
from rt_controller.gains import controller_setup
from rt_controller.simulate import make_controller

NODE = "controller"
CONSUMES = frozenset({ID_RUN_CONTROL, ID_POSITION_SAMPLE})


@dataclass
class ControllerOptions(rtnode.NodeOptions):
    controller: str = "idcarc"
    gains: str | None = None      # a gains file overriding the design (rt_controller/gains.py)


class ControllerRecords:
    """Per-sample columns of the controller, preallocated, index k.

    ``rx_ns``  when ``recv`` returned sample k   ``enc_ns`` when the command was encoded
    ``tx_ns``  when ``send`` returned            (compute = enc - rx, send = tx - enc)
    ``pub_ns`` telemetry publisher cost after sample k (0: none)
    ``stall_ns`` time this process lost the CPU (gaps over half a period between two
    clock reads) while it waited for sample k: the machine's floor, measured in the run
    ``u`` command as computed [A] (before the bus quantization); ``p``, ``mode``,
    ``theta0`` .. ``theta3`` the controller's telemetry after the step; ``y_m`` the
    position it received; ``flags`` the sample's flags.  -1 / NaN: sample never seen.
    """

    INT_COLUMNS = ("rx_ns", "enc_ns", "tx_ns", "pub_ns", "stall_ns", "mode", "flags")
    FLOAT_COLUMNS = ("u", "p", "y_m", "theta0", "theta1", "theta2", "theta3")

    def __init__(self, n: int):
        self.n = n
        for name in self.INT_COLUMNS:
            setattr(self, name, filled(n, np.int64, 0 if name in ("pub_ns", "stall_ns") else -1))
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
        self.counts = {"pos_received": 0, "cmd_sent": 0, "stale": 0, "lost": 0, "bad": 0, "other": 0}
        self.meta: dict = {"node": NODE, "controller": self.ctrl.name, "scenario": scn.name,
                           "rate_hz": scn.rate_hz, "n_steps": self.n, "status": "booting", "reason": "",
                           "last_k": -1, "clamps": 0, "end": ""}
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
                first = rtnode.wait_for_start(self.bus, NODE, NODE_CONTROLLER, rt=self.sleeper.rt,
                                              t_boot_ns=self.t_boot, timeout_s=o.ready_timeout_s,
                                              counts=self.counts, consumes=CONSUMES)
                self.meta["status"] = "running"
                reason = self._loop(first)
                state = STATE_STOPPED if reason is None else STATE_FAULT
                self.bus.send(rtnode.heartbeat_frame(NODE_CONTROLLER, state, self.sleeper.rt, 0, self.t_boot))
            if reason:
                raise NodeFailure(reason)
            self.meta["status"] = "done"
            status = rtnode.EXIT_OK
        except NodeFailure as exc:
            self.meta["status"] = "failed"
            self.meta["reason"] = str(exc)
        finally:
            self.meta["clamps"] = int(self.ctrl.clamps)     # before the publisher's END markers carry it
            if self.publisher is not None and hasattr(self.publisher, "close"):
                self.publisher.close()
            if o.records:
                self.meta["counts"] = dict(self.counts)
                rtnode.save_records(o.records, self.rec.columns, self.meta)
            if self.bus is not None:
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
        for k in range(min(256, self.n)):
            y = at(k * scn.dt)[0]
            u = scratch.step(y, k)
            payload = encode_current_command(k, u, scratch.mode, 0)
            decode_position_sample(payload)
        for _ in range(200):
            self.bus.recv(0)
            clock_ns()

    def _loop(self, first: can.Message | None) -> str | None:
        n = self.n
        rec = self.rec
        A_rx, A_enc, A_tx, A_pub, A_mode, A_flags = rec.rx_ns, rec.enc_ns, rec.tx_ns, rec.pub_ns, rec.mode, rec.flags
        A_u, A_p, A_ym, A_t0, A_t1, A_t2, A_t3 = (rec.u, rec.p, rec.y_m, rec.theta0, rec.theta1, rec.theta2,
                                                   rec.theta3)
        ctrl = self.ctrl
        step = ctrl.step
        bus = self.bus
        recv, send = bus.recv, bus.send
        out = rtnode.frame(codec.ID_CURRENT_COMMAND, bytes(DLC))
        enc, dec = encode_current_command, decode_position_sample
        clock = clock_ns
        pub = self.publisher
        POS, RUN, DLC8, CLAMPED = ID_POSITION_SAMPLE, ID_RUN_CONTROL, DLC, CC_CLAMPED
        silence_ns = int(self.opts.timeout_s * 1e9)
        T_ns = int(1e9 / self.scn.rate_hz)
        spin_ns = int(self.opts.spin_us * 1000)
        sleep_until = self.sleeper.wait_until
        may_sleep = T_ns > spin_ns
        hb_every = max(1, int(self.scn.rate_hz * rtnode.HEARTBEAT_PERIOD_S))
        hb_next = hb_every
        classify = rtnode.classify
        c = self.counts

        stall_thr = T_ns // 2
        stall = stalls = 0
        A_stall = rec.stall_ns
        clamps = ctrl.clamps
        last_k = -1
        last16 = 0xFFFF
        rx = stale = lost = skipped = 0
        carry = first
        t_last = t_p = t_sent = clock()
        wake = 0
        reason = None
        while True:
            if carry is None:
                if may_sleep and wake > clock():
                    sleep_until(wake)
                    t_p = clock()
                msg = recv(0)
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
                            reason = (f"no position sample for {self.opts.timeout_s:g} s after sample {last_k}; "
                                      "is the plant alive?")
                        break
                    continue
            else:
                msg, carry = carry, None
                t = clock()
            if msg.arbitration_id == POS and msg.dlc == DLC8 and not msg.is_extended_id:
                t_rx = t
                seq, ym, flags, _ctr = dec(msg.data)
                d = (seq - last16) & 0xFFFF
                if d == 0 or d >= 0x8000 or last_k + d >= n:
                    stale += 1
                    t_last = t_rx
                    continue
                k = last_k + d
                u = step(ym, k)
                cl = ctrl.clamps
                superseded = False
                if t_rx - t_sent > T_ns:
                    # late (more than a period since the last command went out): if a newer
                    # sample is already queued, this command is superseded before it is sent
                    # (the plant would only discard it): catch up without sending it
                    carry = recv(0)
                    superseded = (carry is not None and carry.arbitration_id == POS and carry.dlc == DLC8
                                  and not carry.is_extended_id
                                  and 0 < ((dec(carry.data)[0] - seq) & 0xFFFF) < 0x8000)
                if superseded:
                    t_c = clock()
                    skipped += 1
                    t_tx = -1
                else:
                    out.data = enc(seq, u, ctrl.mode, CLAMPED if cl != clamps else 0)
                    t_c = clock()
                    send(out)
                    t_tx = t_sent = clock()
                # ---- after the send: records ----
                clamps = cl
                rx += 1
                if d != 1:
                    lost += d - 1
                last_k = k
                last16 = seq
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
                th = ctrl.theta_hat
                A_t0[k] = th[0]
                A_t1[k] = th[1]
                A_t2[k] = th[2]
                A_t3[k] = th[3]
                A_stall[k] = stall
                stall = 0
                if rx >= hb_next:
                    hb_next += hb_every
                    send(rtnode.heartbeat_frame(NODE_CONTROLLER, STATE_RUNNING, self.sleeper.rt, 0, self.t_boot))
                # ---- TELEMETRY HOOK: sample k is complete in self.rec ----
                if pub is not None:
                    tp = clock()
                    pub(k)
                    A_pub[k] = clock() - tp
                t_p = clock()
            elif msg.arbitration_id == RUN and msg.dlc == DLC8 and not msg.is_extended_id:
                cmd = codec.decode_run_control(msg.data)[0]
                if cmd == RUN_STOP:
                    self.meta["end"] = "RunControl STOP"
                    break
                if cmd != RUN_START:
                    c["other"] += 1
            else:
                c[classify(msg, CONSUMES)] += 1
        c.update(pos_received=c["stale"] + stale + rx, cmd_sent=rx - skipped, skipped=skipped,
                 stale=c["stale"] + stale, lost=lost,
                 stalls=stalls, stalled_us=float(A_stall.sum()) / 1000)
        self.meta["stall_threshold_us"] = stall_thr / 1000
        self.meta["last_k"] = last_k
        self.meta["answered"] = rx
        return reason
