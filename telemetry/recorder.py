"""The recorder process: zenoh ``hdd/**`` -> rerun (.rrd file, native viewer, web viewer).

``hdd-hil record --out run.rrd [--serve | --spawn]`` (or ``python -m telemetry``)
subscribes to ``hdd/**`` (``--rig R``: ``hdd/R/**``), decodes the blocks of
:mod:`telemetry.layout` and logs every channel with ``rr.send_columns`` on two
timelines, ``servo_time`` (``k * period`` s) and ``sample`` (``k``).  Blocks are
batched per stream (``flush_samples`` samples or ``flush_s`` seconds, whichever
first) so one ``send_columns`` call carries thousands of samples.

Completeness: every stream's block sequence numbers are checked; each gap (lost
blocks) is written into the recording as a WARN text log on ``/hdd/<rig>/events``
and listed in the report, and at the end the recorder prints received vs
expected samples per stream (expected from the END marker, which carries the
number of samples the publisher recorded).  The report is also stored in the
recording (static ``/hdd/<rig>/meta/recorder`` document) for ``hdd-hil review``.

Stopping: when every stream that started has sent its END marker and nothing new
arrived for ``linger_s`` (and at least ``expect_streams`` streams ended, when
given); or after ``duration_s``; or when nothing arrived for ``timeout_s``; or on
SIGINT / SIGTERM, after draining what the run sent (issue 23: Ctrl-C reaches the whole
process group, the recorder with the nodes, and the nodes still publish their last blocks
and end markers while they stop): the recorder goes on until every stream that started
has ended, or nothing arrived for :data:`DRAIN_IDLE_S`, at most :data:`DRAIN_MAX_S`; a
second SIGINT stops it at once.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from . import blueprint as bp
from . import layout
from .viewer import LOCALHOST, WebViewer, analytics_off_in_process, free_port, spawn_native_viewer, wait_port

HIST_EDGES_US = np.append(np.arange(0.0, 505.0, 5.0), np.inf)   # 5 us bins to 500 us, then overflow
HIST_CENTERS_US = np.append(HIST_EDGES_US[:-2] + 2.5, 502.5)
MAX_EVENTS_PER_FLUSH = 20
FIFO_CAPACITY = 1 << 16          # messages (blocks) buffered between zenoh and the recorder
#: after a signal: stop once nothing arrived for this long (or every stream ended) ...
DRAIN_IDLE_S = 1.0
#: ... and at the latest this long after it
DRAIN_MAX_S = 10.0


@dataclass
class Stream:
    rig: str
    node: str
    group: str
    channels: tuple = ()
    units: tuple = ()
    period: float = 0.0
    meta: dict = field(default_factory=dict)
    started: bool = False
    end: dict | None = None
    end_seq: int | None = None
    next_seq: int | None = None
    next_k: int | None = None
    first_k: int | None = None
    last_k: int | None = None
    samples: int = 0
    blocks: int = 0
    gaps: list = field(default_factory=list)
    discontinuities: int = 0
    out_of_order: int = 0
    pending_k: list = field(default_factory=list)
    pending_x: list = field(default_factory=list)
    pending_n: int = 0
    last_flush: float = 0.0
    last_mode: float | None = None
    last_misses: float | None = None
    hist: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"hdd/{self.rig}/{self.node}/{self.group}"

    @property
    def expected_samples(self) -> int | None:
        return int(self.end["samples"]) if self.end and "samples" in self.end else None

    @property
    def expected_blocks(self) -> int | None:
        return self.end_seq

    def report(self) -> dict:
        exp = self.expected_samples
        lost_blocks = sum(g["missing_blocks"] for g in self.gaps)
        return {
            "key": self.key, "rig": self.rig, "node": self.node, "group": self.group,
            "channels": list(self.channels), "period_s": self.period,
            "received_samples": self.samples, "expected_samples": exp,
            "received_blocks": self.blocks, "expected_blocks": self.expected_blocks,
            "lost_blocks": lost_blocks, "gaps": list(self.gaps),
            "first_sample": self.first_k, "last_sample": self.last_k,
            "index_discontinuities": self.discontinuities, "out_of_order": self.out_of_order,
            "started": self.started, "ended": self.end is not None,
            "complete": bool(self.end is not None and exp == self.samples and not self.gaps),
        }


class Recorder:
    """Subscribe, decode, log to rerun.  ``run()`` returns the report dict.

    ``session``: an open zenoh session (:func:`telemetry.open_session`, role
    "hub" for the default loopback topology).  ``out``: .rrd path;
    ``serve``: host a web viewer on 127.0.0.1 (``web_port``; the recording's
    gRPC server on ``grpc_port``); ``spawn``: start the native viewer.
    """

    def __init__(self, session, *, out=None, rig: str | None = None, serve: bool = False, spawn: bool = False,
                 web_port: int | None = None, grpc_port: int | None = None, flush_samples: int = 16384,
                 flush_s: float = 0.1, recording_id: str | None = None, application_id: str = "hdd-hil",
                 log=None, viewer_log=None):
        analytics_off_in_process()
        import rerun as rr

        self.rr = rr
        self.session = session
        self.rig_filter = layout.check_name("rig", rig) if rig else None
        self.out = str(out) if out else None
        self.flush_samples = int(flush_samples)
        self.flush_s = float(flush_s)
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.streams: dict[tuple, Stream] = {}
        self.events_logged = 0
        self.bad_messages = 0
        self.rigs: list[str] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._drain_since: float | None = None    # a signal arrived: drain, then stop
        self._drain_said = False
        self._last_rx = None
        self._last_change = None
        self.web = None
        self.viewer_proc = None
        self.grpc_url = None
        self.messages = 0
        self.sink_errors: list[str] = []

        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
        sinks = []
        if self.out:
            sinks.append(rr.FileSink(self.out))
        if serve:
            gport = grpc_port or free_port()
            server = rr.GrpcServerSink(bind_ip=LOCALHOST, port=gport)
            sinks.append(server)
            self.grpc_url = server.uri
        if spawn:
            self.viewer_proc, url = spawn_native_viewer(log=viewer_log)
            port = int(url.rsplit(":", 1)[1].split("/")[0])
            if wait_port(port, 20.0, proc=self.viewer_proc):
                sinks.append(rr.GrpcSink(url))
            else:
                if self.out or serve:
                    self.log("recorder: the native viewer did not start (no display?); recording goes on without it")
                if self.viewer_proc.poll() is None:
                    self.viewer_proc.terminate()
                self.viewer_proc = None
        if not sinks:
            from hdd_core.errors import UserError
            if spawn:
                raise UserError("record --spawn: the native viewer did not start (no display?); "
                                "use --serve for the web viewer or --out FILE.rrd")
            raise UserError("record: nothing to do: give --out FILE.rrd, --serve or --spawn")
        self.rec.set_sinks(*sinks, default_blueprint=bp.make_blueprint([self.rig_filter] if self.rig_filter else []))
        if serve:
            self.web = WebViewer(self.grpc_url, web_port, log=viewer_log)
        self.selector = layout.rig_selector(self.rig_filter)
        # A FIFO channel on the Rust side: zenoh's receiving thread never waits for
        # the GIL (a Python callback would, while this thread logs to rerun), so the
        # TCP links drain at once and the publishers' queues never fill.
        self._sub = None
        if session is not None:
            import zenoh
            self._sub = session.declare_subscriber(self.selector, zenoh.handlers.FifoChannel(FIFO_CAPACITY))

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def stop_after_drain(self) -> None:
        """Stop once what the run sent has arrived (module doc); at once if asked twice."""
        if self._drain_since is None:
            self._drain_since = time.monotonic()
            self._wake.set()
        else:
            self.stop()

    # ------------------------------------------------------------ main loop
    def run(self, *, duration_s: float | None = None, timeout_s: float | None = 10.0,
            expect_streams: int | None = None, linger_s: float = 0.5, ready=None) -> dict:
        t_start = time.monotonic()
        self._last_change = t_start
        if ready is not None:
            ready(self)
        reason = "stopped"
        while True:
            if not self._drain():
                self._wake.wait(0.005)
                self._wake.clear()
            now = time.monotonic()
            for st in self.streams.values():
                if st.pending_n and (st.pending_n >= self.flush_samples or now - st.last_flush >= self.flush_s):
                    self._flush(st)
            if self._stop.is_set():
                reason = "signal"
                break
            if self._drain_since is not None:
                if not self._drain_said:
                    self._drain_said = True
                    self.log("recorder: signal: recording what the run still sends, then stopping "
                             "(SIGINT again: stop now)")
                ended_all = bool(self.streams) and all(s.end is not None for s in self.streams.values())
                quiet = now - max(self._drain_since, self._last_rx or 0.0) >= DRAIN_IDLE_S
                if ended_all or quiet or now - self._drain_since >= DRAIN_MAX_S:
                    reason = "signal"
                    break
            if duration_s is not None and now - t_start >= duration_s:
                reason = "duration"
                break
            last = self._last_rx if self._last_rx is not None else t_start
            if timeout_s is not None and now - last >= timeout_s:
                reason = "timeout (no data)" if self._last_rx is None else "timeout (idle)"
                break
            ended = [s for s in self.streams.values() if s.end is not None]
            if (self.streams and len(ended) == len(self.streams)
                    and (expect_streams is None or len(ended) >= expect_streams)
                    and now - self._last_change >= linger_s):
                reason = "end of stream"
                break
        while self._drain():
            pass
        try:
            if self._sub is not None:
                self._sub.undeclare()
        except Exception:
            pass
        for st in self.streams.values():
            self._flush(st)
        report = self._finish(reason, time.monotonic() - t_start)
        return report

    def _drain(self, max_messages: int = 2000) -> int:
        """Decode what has arrived (at most ``max_messages``, then let the caller
        flush); returns the number of messages handled."""
        if self._sub is None:
            return 0
        try_recv = self._sub.try_recv
        done = 0
        while done < max_messages:
            sample = try_recv()
            if sample is None:
                break
            done += 1
            self.feed(str(sample.key_expr), sample.payload.to_bytes())
        return done

    def feed(self, key: str, msg: bytes) -> None:
        """Handle one message as if it had arrived on ``key`` (offline ingest, benchmarks)."""
        self.messages += 1
        self._last_rx = time.monotonic()
        try:
            self._process(key, msg)
        except layout.LayoutError as exc:
            self.bad_messages += 1
            if self.bad_messages <= 5:
                self.log(f"recorder: {key}: not a telemetry block: {exc}")
        if self.flush_samples:
            for st in self.streams.values():
                if st.pending_n >= self.flush_samples:
                    self._flush(st)

    def finish(self, reason: str = "offline") -> dict:
        """Flush everything and write the report (for :meth:`feed` users; :meth:`run` does it itself)."""
        for st in self.streams.values():
            self._flush(st)
        return self._finish(reason, 0.0)

    # ------------------------------------------------------------ decoding
    def _stream(self, key: str, h: layout.Header) -> Stream:
        parts = key.split("/")
        group = parts[3] if len(parts) >= 4 else f"group{h.group_id}"
        sk = (h.rig, h.node, group)
        st = self.streams.get(sk)
        if st is None:
            st = Stream(h.rig, h.node, group, period=h.period, last_flush=time.monotonic())
            if group in layout.GROUPS and h.n_channels == len(layout.GROUPS[group][1]):
                st.channels, st.units = layout.channels_of(group), layout.units_of(group)
            elif h.n_channels:
                st.channels = tuple(f"ch{i}" for i in range(h.n_channels))
                st.units = ("",) * h.n_channels
            self.streams[sk] = st
            self._last_change = time.monotonic()
            if h.rig not in self.rigs:
                self.rigs.append(h.rig)
                if self.rig_filter is None:
                    self.rec.send_blueprint(bp.make_blueprint(self.rigs), make_active=True, make_default=True)
        return st

    def _describe(self, st: Stream, doc: dict) -> None:
        chans = doc.get("channels")
        if chans:
            st.channels = tuple(chans)
            st.units = tuple(doc.get("units") or ("",) * len(chans))
        if doc.get("meta"):
            st.meta = dict(doc["meta"])
        rr = self.rr
        doc = {**doc, "key": st.key, "period_s": st.period, "channels": list(st.channels), "units": list(st.units)}
        self.rec.log(bp.meta_path(st.rig, st.node, st.group), rr.TextDocument(json.dumps(doc, indent=1)),
                     static=True)
        for ch in st.channels:
            name, color = bp.STYLE.get(ch, (ch, None))
            unit = dict(zip(st.channels, st.units)).get(ch, "")
            label = f"{st.node}: {name} [{unit}]" if st.group == "timing" else (f"{name} [{unit}]" if unit else name)
            self.rec.log(bp.signal_path(st.rig, st.node, st.group, ch),
                         rr.SeriesLines(names=label, colors=color) if color else rr.SeriesLines(names=label),
                         static=True)
        if st.group == "plant":
            for which in ("upper", "lower"):
                self.rec.log(bp.band_path(st.rig, which),
                             rr.SeriesLines(names=f"{'+' if which == 'upper' else '-'}10 % track pitch [nm]",
                                            colors=bp.BAND_COLOR, widths=1.0), static=True)
            for ch in bp.NM_CHANNELS:
                name, color = bp.STYLE[ch]
                self.rec.log(bp.nm_path(st.rig, ch), rr.SeriesLines(names=f"{name} [nm]", colors=color,
                                                                    widths=1.5), static=True)

    def _event(self, rig: str, k: int | None, period: float, text: str, level: str = "INFO") -> None:
        rr = self.rr
        if k is not None:
            self.rec.set_time("sample", sequence=int(k))
            self.rec.set_time("servo_time", duration=float(k) * period)
        self.rec.log(bp.events_path(rig), rr.TextLog(text, level=getattr(rr.TextLogLevel, level, level)))
        self.rec.reset_time()
        self.events_logged += 1

    def _process(self, key: str, msg: bytes) -> None:
        h, body = layout.unpack(msg)
        if h.kind == layout.KIND_EVENT:
            st_period = h.period
            self._event(h.rig, h.first, st_period, f"{h.node}: {body.get('text', '')}",
                        str(body.get("level", "INFO")).upper())
            return
        st = self._stream(key, h)
        if h.kind == layout.KIND_START:
            st.started = True
            st.period = h.period
            self._describe(st, body)
            self._last_change = time.monotonic()
            self._event(h.rig, None, h.period, f"stream {st.key} started ({len(st.channels)} channels, "
                                               f"period {h.period * 1e6:.2f} us)")
            return
        if h.kind == layout.KIND_END:
            if not st.started or (body.get("meta") or {}) != st.meta:
                self._describe(st, body)
            st.end = dict(body)
            st.end_seq = h.seq
            if st.next_seq is not None and h.seq != st.next_seq:
                self._gap(st, st.next_seq, h.seq, st.next_k, h.first, at_end=True)
            elif st.next_seq is None and h.seq > 0:
                self._gap(st, 0, h.seq, None, h.first, at_end=True)
            self._last_change = time.monotonic()
            exp = st.expected_samples
            self._flush(st)
            self._event(h.rig, h.first, st.period,
                        f"stream {st.key} ended: {st.samples}/{exp} samples received",
                        "INFO" if exp == st.samples and not st.gaps else "WARN")
            return
        if h.kind != layout.KIND_DATA:
            return
        # --- DATA
        if st.next_seq is None:
            if h.seq != 0:
                self._gap(st, 0, h.seq, None, h.first)
        elif h.seq != st.next_seq:
            if (h.seq - st.next_seq) & 0xFFFFFFFF < 0x80000000:
                self._gap(st, st.next_seq, h.seq, st.next_k, h.first)
            else:
                st.out_of_order += 1
        elif st.next_k is not None and h.first != st.next_k:
            st.discontinuities += 1
        st.next_seq = (h.seq + 1) & 0xFFFFFFFF
        st.next_k = h.first + h.n_samples
        if st.first_k is None:
            st.first_k = h.first
        st.last_k = h.first + h.n_samples - 1 if st.last_k is None else max(st.last_k, h.first + h.n_samples - 1)
        st.samples += h.n_samples
        st.blocks += 1
        if h.n_samples:
            st.pending_k.append(np.arange(h.first, h.first + h.n_samples, dtype=np.int64))
            st.pending_x.append(body)
            st.pending_n += h.n_samples

    def _gap(self, st: Stream, seq_from: int, seq_to: int, k_from, k_to, at_end: bool = False) -> None:
        nb = (seq_to - seq_from) & 0xFFFFFFFF
        ns = (k_to - k_from) if (k_from is not None and k_to is not None) else None
        g = {"after_seq": (seq_from - 1) if seq_from else None, "missing_blocks": nb,
             "first_missing_seq": seq_from, "from_sample": k_from, "to_sample": k_to,
             "missing_samples": ns, "at_end": at_end}
        st.gaps.append(g)
        span = f"samples {k_from}..{k_to - 1}" if ns is not None else f"before sample {k_to}"
        text = f"GAP in {st.key}: {nb} block(s) lost (seq {seq_from}..{seq_to - 1}), {span}"
        self.log(f"recorder: {text}")
        self._event(st.rig, k_from if k_from is not None else k_to, st.period or 1.0, text, "WARN")

    # ------------------------------------------------------------ logging
    def _flush(self, st: Stream) -> None:
        st.last_flush = time.monotonic()
        if not st.pending_n:
            return
        rr = self.rr
        k = np.concatenate(st.pending_k) if len(st.pending_k) > 1 else st.pending_k[0]
        x = np.concatenate(st.pending_x) if len(st.pending_x) > 1 else st.pending_x[0]
        st.pending_k, st.pending_x, st.pending_n = [], [], 0
        period = st.period or 1.0
        idx = [rr.TimeColumn("sample", sequence=k), rr.TimeColumn("servo_time", duration=k * period)]
        for j, ch in enumerate(st.channels[:x.shape[1]]):
            self.rec.send_columns(bp.signal_path(st.rig, st.node, st.group, ch), indexes=idx,
                                  columns=rr.Scalars.columns(scalars=np.ascontiguousarray(x[:, j])))
        if st.group == "plant":
            for ch in bp.NM_CHANNELS:
                if ch in st.channels:
                    self.rec.send_columns(bp.nm_path(st.rig, ch), indexes=idx,
                                          columns=rr.Scalars.columns(scalars=x[:, st.channels.index(ch)] * 1e9))
            pitch_nm = 1e9 * float(st.meta.get("track_pitch_m") or 1e-6)
            kk = np.array([k[0], k[-1]], dtype=np.int64)
            bidx = [rr.TimeColumn("sample", sequence=kk), rr.TimeColumn("servo_time", duration=kk * period)]
            for which, v in (("upper", 0.1 * pitch_nm), ("lower", -0.1 * pitch_nm)):
                self.rec.send_columns(bp.band_path(st.rig, which), indexes=bidx,
                                      columns=rr.Scalars.columns(scalars=np.array([v, v])))
        self._derive_events(st, k, x, period)

    def _derive_events(self, st: Stream, k: np.ndarray, x: np.ndarray, period: float) -> None:
        chans = st.channels
        if st.group == "controller" and "mode" in chans:
            m = x[:, chans.index("mode")]
            prev = np.concatenate(([st.last_mode if st.last_mode is not None else m[0]], m[:-1]))
            sw = np.flatnonzero((m != prev) & np.isfinite(m) & np.isfinite(prev))
            for n_ev, i in enumerate(sw):
                if n_ev == MAX_EVENTS_PER_FLUSH:
                    self._event(st.rig, int(k[i]), period, f"{len(sw) - n_ev} more mode switches "
                                                           f"until sample {int(k[-1])}", "WARN")
                    break
                a, b = layout.MODE_NAMES.get(int(prev[i]), str(prev[i])), layout.MODE_NAMES.get(int(m[i]), str(m[i]))
                self._event(st.rig, int(k[i]), period, f"mode switch: {a} -> {b}")
            st.last_mode = float(m[-1])
        if st.group == "timing":
            if "deadline_misses" in chans:
                dm = x[:, chans.index("deadline_misses")]
                prev = st.last_misses if st.last_misses is not None else float(dm[0])
                last = float(dm[-1])
                if math.isfinite(last) and last > prev:
                    d = np.diff(np.concatenate(([prev], dm)))
                    i0 = int(np.flatnonzero(d > 0)[0])
                    level = "WARN" if last - prev >= 3 else "INFO"
                    self._event(st.rig, int(k[i0]), period,
                                f"{st.node}: {int(last - prev)} deadline miss(es) in samples "
                                f"{int(k[i0])}..{int(k[-1])} (total {int(last)})", level)
                st.last_misses = last
            rr = self.rr
            for ch in bp.TIMING_HIST_CHANNELS:
                if ch not in chans:
                    continue
                v = x[:, chans.index(ch)] * 1e6
                v = v[np.isfinite(v)]
                h = st.hist.setdefault(ch, np.zeros(len(HIST_CENTERS_US)))
                h += np.histogram(np.clip(v, 0.0, 502.0), bins=HIST_EDGES_US)[0]
                self.rec.set_time("sample", sequence=int(k[-1]))
                self.rec.set_time("servo_time", duration=float(k[-1]) * period)
                self.rec.log(bp.hist_path(st.rig, st.node, ch),
                             rr.BarChart(h.copy(), abscissa=HIST_CENTERS_US))
                self.rec.reset_time()

    # ------------------------------------------------------------ end
    def _finish(self, reason: str, elapsed: float) -> dict:
        rr = self.rr
        streams = [st.report() for st in sorted(self.streams.values(), key=lambda s: (s.rig, s.node, s.group))]
        total_rx = sum(s["received_samples"] for s in streams)
        report = {
            "reason": reason, "elapsed_s": elapsed, "selector": self.selector, "out": self.out,
            "messages": self.messages, "bad_messages": self.bad_messages,
            "streams": streams, "received_samples": total_rx,
            "expected_samples": (sum(s["expected_samples"] for s in streams)
                                 if streams and all(s["expected_samples"] is not None for s in streams) else None),
            "gaps": sum(len(s["gaps"]) for s in streams),
            "complete": bool(streams) and all(s["complete"] for s in streams),
            "web_url": self.web.url if self.web else None,
            "sink_errors": self.sink_errors,
        }
        for rig in self.rigs:
            mine = [s for s in streams if s["rig"] == rig]
            doc = {**report, "streams": mine}
            self.rec.log(f"{bp.ROOT}/{rig}/meta/recorder", rr.TextDocument(json.dumps(doc, indent=1)), static=True)
            self._event(rig, None, 1.0, "recording closed: " + "; ".join(
                f"{s['node']}/{s['group']} {s['received_samples']}/{s['expected_samples']}" for s in mine),
                "INFO" if all(s["complete"] for s in mine) else "WARN")
        self._safe_flush()
        report["sink_errors"] = self.sink_errors
        return report

    def _safe_flush(self, timeout_s: float = 60.0) -> None:
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:      # e.g. a viewer that went away; the other sinks are flushed
            self.sink_errors.append(str(exc))
            self.log(f"recorder: {exc}")

    def close(self) -> None:
        """Close the sinks (finishes the .rrd) and stop the viewers this recorder started."""
        try:
            self._safe_flush()
        finally:
            self.rec.disconnect()
            if self.web is not None:
                self.web.close()
                self.web = None
            if self.viewer_proc is not None and self.viewer_proc.poll() is None:
                self.viewer_proc.terminate()


def format_report(report: dict) -> str:
    lines = [f"recorder: stopped ({report['reason']}) after {report['elapsed_s']:.1f} s, "
             f"{report['messages']} messages"]
    lines.append(f"  {'stream':<36} {'received':>10} {'expected':>10} {'blocks':>13} {'gaps':>5}")
    for s in report["streams"]:
        exp = "?" if s["expected_samples"] is None else str(s["expected_samples"])
        eb = "?" if s["expected_blocks"] is None else str(s["expected_blocks"])
        flag = "" if s["complete"] else "  INCOMPLETE" if s["ended"] else "  (no end marker)"
        lines.append(f"  {s['key']:<36} {s['received_samples']:>10} {exp:>10} "
                     f"{str(s['received_blocks']) + '/' + eb:>13} {len(s['gaps']):>5}{flag}")
    if not report["streams"]:
        lines.append("  (no telemetry received)")
    lines.append(f"  total {report['received_samples']} samples received"
                 + (f" of {report['expected_samples']} expected" if report["expected_samples"] is not None else "")
                 + f"; {report['gaps']} gap(s); " + ("complete" if report["complete"] else "NOT complete"))
    return "\n".join(lines)


def install_signal_handlers(recorder: Recorder) -> None:
    """SIGINT / SIGTERM: drain, then stop (module doc); a second SIGINT: stop at once."""
    def _h(signum, frame):
        if signum == signal.SIGTERM and recorder._drain_since is not None:
            return                      # already draining (the launcher's SIGTERM after Ctrl-C)
        recorder.stop_after_drain()
    for s in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(s, _h)
        except ValueError:          # not the main thread
            pass


# ---------------------------------------------------------------- recorder as a child process
class RecorderProcess:
    """``python -m telemetry`` as a child process, for the launcher (``hdd-hil run --record``).

    Start it before the nodes, :meth:`wait_ready`, run the nodes (their
    :class:`~telemetry.Publisher` with ``wait_s`` > 0 then also waits for the
    subscription), then :meth:`wait` for the report: the recorder stops by itself
    when every stream sent its end marker (``expect_streams`` of them, if given).
    Its ready and report files live in a temporary directory (in ``workdir``, else the
    system's), removed once the report is read (:meth:`wait`, :meth:`stop`).
    """

    def __init__(self, out=None, *, serve: bool = False, spawn: bool = False, rig: str | None = None,
                 expect_streams: int | None = None, timeout_s: float = 10.0, duration_s: float | None = None,
                 web_port: int | None = None, zenoh_args=(), extra_args=(), workdir=None, stdout=None,
                 stderr=None, env=None):
        import os
        import subprocess
        import tempfile

        self._tmp = tempfile.mkdtemp(prefix="hdd-hil-rec-", dir=workdir)
        self.ready_file = os.path.join(self._tmp, "ready")
        self.report_file = os.path.join(self._tmp, "report.json")
        cmd = [sys.executable, "-m", "telemetry", "--ready-file", self.ready_file, "--report", self.report_file,
               "--timeout", str(timeout_s)]
        if out:
            cmd += ["--out", str(out)]
        if serve:
            cmd.append("--serve")
        if web_port:
            cmd += ["--web-port", str(web_port)]
        if spawn:
            cmd.append("--spawn")
        if rig:
            cmd += ["--rig", rig]
        if expect_streams:
            cmd += ["--expect", str(expect_streams)]
        if duration_s:
            cmd += ["--duration", str(duration_s)]
        cmd += list(zenoh_args) + list(extra_args)
        self.cmd = cmd
        self._report: dict | None = None
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, env=env)
        except BaseException:
            self._cleanup()
            raise

    def wait_ready(self, timeout_s: float = 30.0) -> dict:
        """Wait until the recorder is subscribed; returns its ready document
        (``selector``, ``web_url``, ``grpc_url``, ``pid``).  Raises RuntimeError."""
        import os

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if os.path.exists(self.ready_file):
                with open(self.ready_file) as f:
                    return json.load(f)
            if self.proc.poll() is not None:
                raise RuntimeError(f"the recorder exited with status {self.proc.returncode} before it was ready")
            time.sleep(0.02)
        raise RuntimeError(f"the recorder was not ready after {timeout_s:g} s")

    def wait(self, timeout_s: float | None = 60.0) -> dict:
        """Wait for the recorder to finish; returns its report (see :meth:`Recorder.run`)."""
        import subprocess

        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return self.stop()
        return self._final_report()

    def stop(self, timeout_s: float = 20.0) -> dict | None:
        """SIGTERM: the recorder flushes, closes the .rrd, writes the report."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self._final_report()

    def report(self) -> dict | None:
        if self._report is not None:
            return self._report
        try:
            with open(self.report_file) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    def _final_report(self) -> dict | None:
        """The report of the finished recorder; its temporary directory removed."""
        self._report = self.report()
        self._cleanup()
        return self._report

    def _cleanup(self) -> None:
        import shutil

        shutil.rmtree(self._tmp, ignore_errors=True)
