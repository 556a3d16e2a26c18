"""``hdd-hil review FILE.rrd [--vs OTHER.rrd] [--json] [--out-dir DIR]``.

Reads a recording back with rerun's own API (``rr.server.Server`` on 127.0.0.1
-> dataset -> ``reader(index="sample")`` -> Arrow; no hand-written .rrd
parsing), rebuilds the run's arrays on the sample index and recomputes:

* the performance indices and PES statistics with ``rt_controller.simulate.summarize``
  when the recording's metadata names a scenario that can be loaded (the same
  code, PES window and settle-time rule as ``hdd-hil simulate``), otherwise with
  ``rt_controller.indices.performance_indices`` / ``pes_statistics`` over the whole
  record (``"analysis": "whole record"``);
* timing statistics and histograms of tick lateness, round trip and compute time;
* completeness: samples received per signal (non-null rows in the recording) vs
  expected (the recorder's report), and the gaps the recorder wrote.

JSON document (keys stable, see docs/telemetry.md): the ``simulate --json`` keys
``controller, scenario, stable, seed, rate_hz, clamps, indices{L2_e, e_M, e_F,
L2_u, L2_du, c_u}, pes{...}, settle_time_s, units`` (``diverged_at_s`` when
unstable) with ``samples`` replaced by a per-signal dictionary
``{"<node>/<group>/<channel>": {"received", "expected"}}``, plus
``samples_analysed``, ``gaps`` (list), ``timing``, ``events``, ``analysis``,
``recording``, ``rig``.  With ``--vs``: ``{"a": doc, "b": doc, "b_minus_a":
{"indices": ..., "pes": ...}}``.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hdd_core.errors import UserError
from hdd_core.output import readable_log_axis

from . import layout

INDEX_KEYS = ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")
PES_KEYS = ("mean_um", "sigma_um", "three_sigma_um", "three_sigma_pct_track", "guideline_met",
            "rro_three_sigma_um", "nrro_three_sigma_um", "revolutions", "samples", "rro_note")
TIMING_CHANNELS = ("tick_lateness", "round_trip", "compute_time")
TIMING_EDGES_US = np.append(np.arange(0.0, 510.0, 10.0), np.inf)
_SIGNAL_COL = re.compile(r"^/hdd/([^/]+)/([^/]+)/([^/]+)/([^/:]+):Scalars:scalars$")
_META_COL = re.compile(r"^/hdd/([^/]+)/meta/([^/]+)/([^/:]+):TextDocument:text$")
_RECORDER_COL = re.compile(r"^/hdd/([^/]+)/meta/recorder:TextDocument:text$")


@dataclass
class StreamData:
    node: str
    group: str
    k: np.ndarray                                    # sample indices with any value, sorted
    x: dict = field(default_factory=dict)            # channel -> float array aligned with k (nan = missing)
    valid: dict = field(default_factory=dict)        # channel -> bool mask
    doc: dict = field(default_factory=dict)          # the START document (+ period_s)

    @property
    def period(self) -> float | None:
        p = self.doc.get("period_s")
        return float(p) if p else None


@dataclass
class RigData:
    rig: str
    streams: dict = field(default_factory=dict)      # (node, group) -> StreamData
    recorder: dict | None = None
    events: list = field(default_factory=list)       # (k, level, text)


# ----------------------------------------------------------------------------- reading
def _first_text(table, name):
    if name not in table.column_names:
        return None
    for v in table.column(name).to_pylist():
        if v:
            return v[0] if isinstance(v, list) else v
    return None


def _list_values(col):
    """``list<double>`` column (one scalar per row) -> (float array, valid mask)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    lengths = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False)
    ok = valid & (lengths > 0)
    vals = np.full(len(col), np.nan)
    if ok.any():
        elem = pc.list_element(col.filter(pa.array(ok)), 0).to_numpy(zero_copy_only=False)
        vals[ok] = elem
    return vals, ok


def load_recording(path, rig: str | None = None) -> dict[str, RigData]:
    """The telemetry of ``path`` per rig, read through ``rr.server.Server``."""
    from .viewer import analytics_off_in_process

    from hdd_core.files import regular_file

    if not os.path.exists(path):
        raise UserError(f"{path}: no such recording")
    p = regular_file(path)                             # a FIFO or a device: one line, never a blocked read
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(head) < 4 or not head.startswith(b"RRF"):    # rerun's RRD stream header ("RRF2" for 0.2x .. 0.46)
        raise UserError(f"{path}: not a rerun recording (no RRD header: {'empty' if not head else repr(head)})")
    os.environ.setdefault("RUST_LOG", "error")         # rerun's own warnings about a damaged file: our one line
    # rerun's and pyarrow's allocator (mimalloc) reserves address space in 1 GiB arenas: under a
    # 4 GB address-space limit (ulimit -v) the server could start no thread and its client waited
    # forever; 64 MiB arenas keep a review within 2 GB (read before the libraries load)
    os.environ.setdefault("MIMALLOC_ARENA_RESERVE", "64MiB")
    analytics_off_in_process()
    from hdd_core.waits import bounded

    rigs: dict[str, RigData] = {}
    # every wait on the server is bounded and says what it waited for: a minute, and a
    # second more per MB of recording
    with bounded(f"{path}: reading it through rerun's recording server (in this process, on 127.0.0.1)",
                 60.0 + p.stat().st_size / 1e6):
        import rerun as rr

        try:
            server = rr.server.Server(host="127.0.0.1", datasets={"recording": [str(p)]})
        except Exception as exc:             # not an .rrd, or an unreadable one
            raise UserError(f"{path}: not a readable rerun recording: {exc}") from None
        _read_with(server, path, rig, rigs)
    if rig is not None and rig not in rigs:
        raise UserError(f"{path}: no rig {rig!r} in this recording")
    if not rigs:
        raise UserError(f"{path}: no hdd-hil telemetry in this recording")
    return rigs


def _read_with(server, path, rig, rigs) -> None:
    try:
        with server:
            _read_rigs(server, rig, rigs)
    except UserError:
        raise
    except Exception as exc:             # an empty, random or damaged file: rerun's readers raise what they meet
        text = " ".join(str(exc).split())[:160]
        raise UserError(f"{path}: no hdd-hil telemetry readable in this recording ({type(exc).__name__}: {text})") \
            from None


def _read_rigs(server, rig: str | None, rigs: dict) -> None:
    """The reading part of :func:`load_recording`, into ``rigs``."""
    if True:
        ds = server.client().get_dataset("recording")
        static = ds.reader(index=None).to_arrow_table()
        for name in static.column_names:
            m = _META_COL.match(name)
            if m and (rig is None or m.group(1) == rig):
                rd = rigs.setdefault(m.group(1), RigData(m.group(1)))
                txt = _first_text(static, name)
                try:
                    doc = json.loads(txt) if txt else {}
                except ValueError:
                    doc = {}
                rd.streams[(m.group(2), m.group(3))] = StreamData(m.group(2), m.group(3), np.zeros(0, np.int64),
                                                                   doc=doc)
            m = _RECORDER_COL.match(name)
            if m and (rig is None or m.group(1) == rig):
                rd = rigs.setdefault(m.group(1), RigData(m.group(1)))
                try:
                    rd.recorder = json.loads(_first_text(static, name) or "null")
                except ValueError:
                    rd.recorder = None
        names = ds.reader(index="sample").schema().names
        cols: dict[tuple, list] = {}
        for name in names:
            m = _SIGNAL_COL.match(name)
            if m and m.group(2) not in ("derived", "meta") and (rig is None or m.group(1) == rig):
                cols.setdefault((m.group(1), m.group(2), m.group(3)), []).append((m.group(4), name))
        for (r, node, group), chans in cols.items():
            rd = rigs.setdefault(r, RigData(r))
            sel = ds.filter_contents([f"/hdd/{r}/{node}/{group}/**"])
            t = sel.reader(index="sample").select("sample", *[f'"{c}"' for _, c in chans]).to_arrow_table()
            k = t.column("sample").to_numpy(zero_copy_only=False).astype(np.int64)
            order = np.argsort(k, kind="stable")
            sd = rd.streams.get((node, group)) or StreamData(node, group, k)
            sd.k = k[order]
            for ch, cname in chans:
                v, ok = _list_values(t.column(cname))
                sd.x[ch], sd.valid[ch] = v[order], ok[order]
            keep = np.zeros(len(sd.k), bool)
            for ok in sd.valid.values():
                keep |= ok
            if not keep.all():
                sd.k = sd.k[keep]
                sd.x = {c: v[keep] for c, v in sd.x.items()}
                sd.valid = {c: v[keep] for c, v in sd.valid.items()}
            rd.streams[(node, group)] = sd
        for r, rd in rigs.items():
            ev_col = f"/hdd/{r}/events"
            if f"{ev_col}:TextLog:text" not in names:
                continue
            t = ds.filter_contents([ev_col]).reader(index="sample").select(
                "sample", f'"{ev_col}:TextLog:level"', f'"{ev_col}:TextLog:text"').to_arrow_table()
            for kk, lv, tx in zip(t.column("sample").to_pylist(), t.column(f"{ev_col}:TextLog:level").to_pylist(),
                                  t.column(f"{ev_col}:TextLog:text").to_pylist()):
                for i, text in enumerate(tx or []):
                    rd.events.append((kk, (lv or ["INFO"])[min(i, len(lv or [""]) - 1)] if lv else "INFO", text))


# ----------------------------------------------------------------------------- analysis
def _nan_doc():
    from rt_controller.simulate import NAN_PES
    return ({k: math.nan for k in INDEX_KEYS}, dict(NAN_PES))


def _aligned(rd: RigData):
    """Plant and controller arrays on their common sample indices."""
    plant = rd.streams.get(("plant", "plant"))
    ctrl = rd.streams.get(("controller", "controller"))
    if plant is None or ctrl is None or not len(plant.k) or not len(ctrl.k):
        return None
    need_p = [c for c in ("measured_position", "reference") if c in plant.x]
    if len(need_p) < 2 or "current" not in ctrl.x:
        return None
    okp = plant.valid["measured_position"] & plant.valid["reference"]
    if "applied_current" in plant.valid:
        okp = okp & plant.valid["applied_current"]
    okc = ctrl.valid["current"]
    k, ip, ic = np.intersect1d(plant.k[okp], ctrl.k[okc], assume_unique=True, return_indices=True)
    P = {c: v[okp][ip] for c, v in plant.x.items()}
    C = {c: v[okc][ic] for c, v in ctrl.x.items()}
    return k, P, C


def _meta(rd: RigData) -> dict:
    meta: dict = {}
    for key in (("plant", "timing"), ("controller", "timing"), ("plant", "plant"), ("controller", "controller")):
        sd = rd.streams.get(key)
        if sd is not None:
            meta.update(sd.doc.get("meta") or {})
    return meta


def _period(rd: RigData, meta: dict) -> float | None:
    for sd in rd.streams.values():
        if sd.period:
            return sd.period
    for st in (rd.recorder or {}).get("streams", []):
        if st.get("period_s"):
            return float(st["period_s"])
    if meta.get("rate_hz"):
        return 1.0 / float(meta["rate_hz"])
    return None


def timing_stats(rd: RigData) -> dict:
    out: dict = {}
    for (node, group), sd in sorted(rd.streams.items()):
        if group != "timing":
            continue
        d: dict = {}
        for ch in TIMING_CHANNELS:
            if ch not in sd.x:
                continue
            v = sd.x[ch][sd.valid[ch]] * 1e6
            v = v[np.isfinite(v)]
            if not len(v):
                continue
            counts = np.histogram(np.clip(v, 0.0, 505.0), bins=TIMING_EDGES_US)[0]
            d[ch] = {"n": int(len(v)), "mean_us": float(np.mean(v)), "p50_us": float(np.percentile(v, 50)),
                     "p90_us": float(np.percentile(v, 90)), "p99_us": float(np.percentile(v, 99)),
                     "p999_us": float(np.percentile(v, 99.9)), "max_us": float(np.max(v)),
                     "hist": {"edges_us": [float(e) for e in TIMING_EDGES_US[:-1]] + ["inf"],
                              "counts": [int(c) for c in counts]}}
        if "deadline_misses" in sd.x:
            # NaN where the node does not measure it (the controller's timing: the plant's to count)
            dm = sd.x["deadline_misses"][sd.valid["deadline_misses"]]
            dm = dm[np.isfinite(dm)]
            if dm.size:
                d["deadline_misses"] = int(dm.max())
        out[node] = d
    return out


def _samples(rd: RigData) -> dict:
    exp = {}
    for s in (rd.recorder or {}).get("streams", []):
        exp[(s["node"], s["group"])] = s.get("expected_samples")
    out = {}
    for (node, group), sd in sorted(rd.streams.items()):
        for ch in sd.doc.get("channels") or list(sd.x):
            out[f"{node}/{group}/{ch}"] = {"received": int(sd.valid[ch].sum()) if ch in sd.valid else 0,
                                           "expected": exp.get((node, group))}
    return out


def _gaps(rd: RigData) -> list:
    if rd.recorder is not None:
        gaps = []
        for s in rd.recorder.get("streams", []):
            for g in s.get("gaps", []):
                gaps.append({"stream": f"{s['node']}/{s['group']}", **g})
        return gaps
    gaps = []                            # no recorder report (recording cut short): holes in the index
    for (node, group), sd in sorted(rd.streams.items()):
        if len(sd.k) > 1:
            d = np.diff(sd.k)
            for i in np.flatnonzero(d > 1):
                gaps.append({"stream": f"{node}/{group}", "from_sample": int(sd.k[i] + 1),
                             "to_sample": int(sd.k[i + 1]), "missing_samples": int(d[i] - 1),
                             "missing_blocks": None, "source": "index holes"})
    return gaps


def _truncated(rd: RigData, meta: dict) -> list:
    """A recording cut short: per stream the samples missing at its end, against what the
    recorder's report says it wrote (``last_sample``), else the stream's end marker's count,
    else the run's length (``duration_s`` x ``rate_hz`` of the metadata); [] when nothing is
    missing. The report is written last, but the file's layout need not follow the time it was
    written in: a file cut short can keep its report and lose samples it lists."""
    if rd.recorder is not None:
        out = []
        for st in rd.recorder.get("streams", []):
            if st.get("rig") != rd.rig or st.get("last_sample") is None:
                continue
            sd = rd.streams.get((st["node"], st["group"]))
            have = int(sd.k[-1]) + 1 if sd is not None and len(sd.k) else 0
            want = int(st["last_sample"]) + 1
            if have < want:
                out.append({"stream": f"{st['node']}/{st['group']}", "from_sample": have, "to_sample": want,
                            "missing_samples": want - have, "missing_blocks": None, "at_end": True,
                            "source": "truncated"})
        return out
    n_run = None
    if meta.get("duration_s") and meta.get("rate_hz"):
        n_run = int(round(float(meta["duration_s"]) * float(meta["rate_hz"])))
    out = []
    for (node, group), sd in sorted(rd.streams.items()):
        expected = sd.doc.get("samples") if "samples" in sd.doc else n_run
        have = int(sd.k[-1]) + 1 if len(sd.k) else 0
        if expected is not None and have < int(expected):
            out.append({"stream": f"{node}/{group}", "from_sample": have, "to_sample": int(expected),
                        "missing_samples": int(expected) - have, "missing_blocks": None, "at_end": True,
                        "source": "truncated"})
    # a node with no stream at all: cut before its first block (an external controller records none)
    nodes = {"plant"} if str(meta.get("controller") or "").lower() == "external" else {"plant", "controller"}
    for node in sorted(nodes - {nd for nd, _ in rd.streams}):
        out.append({"stream": f"{node}/*", "from_sample": 0, "to_sample": n_run, "missing_samples": n_run,
                    "missing_blocks": None, "at_end": True, "source": "truncated"})
    if not out and any("samples" not in sd.doc for sd in rd.streams.values()) and n_run is None:
        out.append({"stream": "?", "from_sample": None, "to_sample": None, "missing_samples": None,
                    "missing_blocks": None, "at_end": True, "source": "truncated"})
    return out


def _scenario(meta: dict):
    """The run's scenario: the TOML files it loaded (``scenario_source``, ``plant_source``)
    when they are still there, else the shipped scenario of that name."""
    name = meta.get("scenario")
    src = meta.get("scenario_source")
    if src and not os.path.exists(src):
        src = None
    if not (name or src):
        return None, "no scenario in the recording's metadata"
    plant = meta.get("plant_source")
    if plant and not os.path.exists(plant):
        return None, f"the run's plant file {plant} is gone"
    from hdd_scenario.scenario import load_scenario
    try:
        return load_scenario(str(src or name), plant=plant or None, rate_hz=meta.get("rate_hz") or None,
                             duration_s=meta.get("duration_s") or None), None
    except UserError as exc:
        return None, str(exc)


def analyze(rd: RigData, recording: str = "") -> dict:
    """The review document of one rig (module doc)."""
    from rt_controller.indices import pes_statistics, performance_indices
    from rt_controller.simulate import DIVERGE_M, Record, summarize

    meta = _meta(rd)
    period = _period(rd, meta)
    units = {"L2_e": "m", "e_M": "m", "e_F": "m", "L2_u": "A", "L2_du": "A", "c_u": "1",
             "pes": "um and % of track pitch", "settle_time_s": "s (from seek start, within 10 % of track pitch)"}
    doc = {"controller": meta.get("controller"), "scenario": meta.get("scenario"), "plant": meta.get("plant"),
           "verdict": "fail", "stable": None, "reason": "no plant + controller data in the recording",
           "diverged_at_s": math.nan, "checks": {},
           "seed": meta.get("seed"), "rate_hz": (1.0 / period) if period else meta.get("rate_hz"),
           "clamps": meta.get("clamps")}
    idx_nan, pes_nan = _nan_doc()
    al = _aligned(rd)
    analysis = "no plant + controller data"
    if al is not None and len(al[0]) and period:
        k, P, C = al
        n = len(k)
        if k[0] != 0 or (n > 1 and np.any(np.diff(k) != 1)):
            analysis_note = f"; samples {int(k[0])}..{int(k[-1])} with {int(k[-1] - k[0] + 1 - n)} missing"
        else:
            analysis_note = ""
        y_m, y_d = P["measured_position"], P["reference"]
        target = P.get("target")
        if target is None and "pes" in P:
            target = P["pes"] + y_m
        e = y_m - y_d
        # the indices use the command as applied (the plant's view, as the launcher's summary
        # does); the controller's own command when the plant did not publish it
        u = P["applied_current"] if "applied_current" in P else C["current"]
        bad = ~(np.abs(e) <= DIVERGE_M)
        diverged = bool(bad.any())
        n_valid = int(np.argmax(bad)) + 1 if diverged else n
        scn, why = _scenario(meta)
        if scn is not None and target is not None:
            sl = slice(0, n_valid)
            z = np.zeros(n)
            theta = np.stack([C.get(f"theta_hat_{i}", z) for i in range(4)], axis=1)
            rec = Record(dt=period, t=(k * period)[sl], y=P.get("true_position", z)[sl], y_m=y_m[sl], y_d=y_d[sl],
                         target=target[sl], u=u[sl], theta=theta[sl], p=C.get("p", z)[sl],
                         mode=C.get("mode", z)[sl], rro=P.get("rro", z)[sl], nrro=P.get("nrro", z)[sl],
                         f_d=P.get("disturbance", z)[sl], n_valid=n_valid, diverged=diverged,
                         clamps=meta.get("clamps") or 0,
                         meta={"controller": meta.get("controller"), "scenario": scn.name, "seed": meta.get("seed"),
                               "rate_hz": 1.0 / period, "delay_fraction": scn.delay_fraction,
                               "trajectory_end_s": scn.trajectory().end_s})
            s = summarize(scn, rec)
            s.pop("samples", None)
            s["controller"] = meta.get("controller") or s.get("controller")
            s["clamps"] = meta.get("clamps")
            s["seed"] = meta.get("seed")
            doc.update(s)
            doc["rate_hz"] = 1.0 / period
            analysis = f"simulate.summarize with scenario {scn.name!r}" + analysis_note
        else:
            doc["stable"] = not diverged
            doc.update(verdict="pass" if not diverged else "fail", plant=meta.get("plant"), checks={},
                       reason="" if not diverged else "diverged: |e| > 10 mm or non-finite",
                       diverged_at_s=float(n_valid * period) if diverged else math.nan)
            if diverged:
                doc.update(indices=idx_nan, pes=pes_nan, settle_time_s=math.nan,
                           diverged_at_s=float(n_valid * period))
            else:
                idx = performance_indices(e, u, period)
                pes_nan_copy = dict(pes_nan)
                pes = pes_nan_copy
                spr = meta.get("samples_per_rev")
                pitch = meta.get("track_pitch_m")
                pes_sig = (target - y_m) if target is not None else None
                if pes_sig is not None and spr and pitch and n > 1:
                    ps = pes_statistics(pes_sig, float(spr), float(pitch))
                    pes.update({kk: ps[kk] for kk in PES_KEYS if kk in ps}, samples=int(n),
                               guideline_met=bool(ps["three_sigma_pct_track"] < 10.0),
                               rro_note="over the whole record (no scenario to find its track following)")
                doc.update(indices={kk: float(idx[kk]) for kk in INDEX_KEYS}, pes=pes, settle_time_s=math.nan)
            analysis = f"whole record ({why or 'no target channel'})" + analysis_note
        doc["samples_analysed"] = n_valid
    else:
        doc.update(indices=idx_nan, pes=pes_nan, settle_time_s=math.nan, samples_analysed=0)
    doc.setdefault("units", units)
    doc["samples"] = _samples(rd)
    doc["gaps"] = _gaps(rd)
    cut = _truncated(rd, meta)
    doc["truncated"] = bool(cut)
    if cut:                              # a recording cut short has no verdict: it says so (exit 3)
        doc["gaps"] += cut
        known = [g for g in cut if g["missing_samples"] is not None]
        doc["verdict"] = "incomplete"
        doc["reason"] = ("truncated: the recording ends before the run did"
                         + (" (no recorder report)" if rd.recorder is None else " (its recorder's report lists more)")
                         + (": " + ", ".join(f"{g['stream']} ends at sample {g['from_sample']} of {g['to_sample']}"
                                             for g in known) if known else ""))
    doc["timing"] = timing_stats(rd)
    levels: dict = {}
    for _, lv, _t in rd.events:
        levels[lv] = levels.get(lv, 0) + 1
    doc["events"] = {"count": len(rd.events), "by_level": levels,
                     "first": [{"sample": kk, "level": lv, "text": tx} for kk, lv, tx in rd.events[:50]]}
    doc["analysis"] = analysis
    doc["recording"] = str(recording)
    doc["rig"] = rd.rig
    if rd.recorder is not None:
        doc["complete"] = all(s.get("complete") for s in rd.recorder.get("streams", []) if s["rig"] == rd.rig)
    else:
        doc["complete"] = None
    return doc


def review_file(path, rig: str | None = None) -> tuple[dict, RigData]:
    rigs = load_recording(path, rig)
    if rig is None and len(rigs) > 1:
        raise UserError(f"{path}: the recording holds rigs {', '.join(sorted(rigs))}: choose one with --rig")
    rd = rigs[rig] if rig else next(iter(rigs.values()))
    return analyze(rd, str(path)), rd


def diff_docs(a: dict, b: dict) -> dict:
    def sub(x, y):
        try:
            return float(y) - float(x)
        except (TypeError, ValueError):
            return None
    return {"indices": {k: sub(a["indices"].get(k), b["indices"].get(k)) for k in INDEX_KEYS},
            "pes": {k: sub(a["pes"].get(k), b["pes"].get(k)) for k in PES_KEYS}}


# ----------------------------------------------------------------------------- report
def _fmt(v, spec=".4g"):
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "nan" if not math.isfinite(f) else format(f, spec)


def _label(doc: dict) -> str:
    return f"{doc.get('controller') or '?'} / {doc.get('scenario') or '?'} ({Path(doc['recording']).name})"


def plot_pes(rds: list, docs: list, path: Path) -> None:
    """PES (one panel per recording, the same scale: overlaid noise hides one under the
    other), position against the reference, and the current; nm, µm, mA, ms."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rds)
    fig, axes = plt.subplots(n + 2, 1, figsize=(10, 2.4 * (n + 2)), sharex=True)
    colors = ("C0", "C3", "C2", "C1")
    rd0 = rds[0]
    pitch = float(_meta(rd0).get("track_pitch_m") or 1e-6)
    for j, (rd, doc) in enumerate(zip(rds, docs)):
        lab = _label(doc)
        plant = rd.streams.get(("plant", "plant"))
        ctrl = rd.streams.get(("controller", "controller"))
        per = _period(rd, _meta(rd)) or 1.0
        c = colors[j % len(colors)]
        ax = axes[j]
        if plant is not None and "pes" in plant.x:
            ok = plant.valid["pes"]
            p3 = (doc.get("pes") or {}).get("three_sigma_um")
            ax.plot(plant.k[ok] * per * 1e3, plant.x["pes"][ok] * 1e9, lw=0.6, color=c,
                    label=lab + (f": 3σ {p3 * 1e3:.1f} nm" if p3 is not None and math.isfinite(p3) else ""))
            if "measured_position" in plant.x:
                axes[n].plot(plant.k * per * 1e3, plant.x["measured_position"] * 1e6, lw=0.7, color=c,
                             ls="-" if j == 0 else "--", label=f"position, {lab}")
        for sgn in (1, -1):
            ax.axhline(sgn * 0.1 * pitch * 1e9, color="0.5", ls="--", lw=0.8,
                       label="±10 % of the track pitch" if sgn > 0 else None)
        ax.set_ylabel("PES [nm]")
        if ctrl is not None and "current" in ctrl.x:
            ok = ctrl.valid["current"]
            axes[n + 1].plot(ctrl.k[ok] * per * 1e3, ctrl.x["current"][ok] * 1e3, lw=0.6, color=c,
                             alpha=1.0 if j == 0 else 0.7, label=lab)
    if n > 1:                            # the same PES scale in every panel
        lim = max(abs(v) for ax in axes[:n] for v in ax.get_ylim())
        for ax in axes[:n]:
            ax.set_ylim(-lim, lim)
    plant0 = rd0.streams.get(("plant", "plant"))
    if plant0 is not None and "reference" in plant0.x:
        per0 = _period(rd0, _meta(rd0)) or 1.0
        axes[n].plot(plant0.k * per0 * 1e3, plant0.x["reference"] * 1e6, "k:", lw=1.0, label="reference")
    axes[n].set_ylabel("position [µm]")
    axes[n + 1].set_ylabel("current [mA]")
    axes[n + 1].set_xlabel("servo time [ms]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_title("Position error (PES), position against the reference, coil current")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_timing(docs: list, path: Path) -> bool:
    """Histograms of tick lateness, round trip and compute time in 10 µs bins (the last one
    everything from 500 µs), counts on a log scale; empty bins are not drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(node, ch) for doc in docs for node, d in doc["timing"].items() for ch in TIMING_CHANNELS if ch in d]
    panels = sorted(set(panels))
    if not panels:
        return False
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.4 * len(panels)), squeeze=False)
    for ax, (node, ch) in zip(axes[:, 0], panels):
        for j, doc in enumerate(docs):
            d = doc["timing"].get(node, {}).get(ch)
            if not d:
                continue
            edges = np.array([float(e) for e in d["hist"]["edges_us"][:-1]] + [510.0])
            counts = np.asarray(d["hist"]["counts"], dtype=float)
            counts[counts <= 0] = np.nan          # no line at zero: an empty bin is a gap
            ax.stairs(counts, edges, lw=1.4 if j == 0 else 1.1, ls="-" if j == 0 else "--",
                      label=f"{_label(doc)}: p50 {d['p50_us']:.1f} µs, p99 {d['p99_us']:.1f} µs, "
                            f"max {d['max_us']:.0f} µs")
        ax.set_ylim(bottom=0.7)
        readable_log_axis(ax)
        ax.set_xlim(-5, 515)
        ax.set_ylabel("periods")
        ax.set_title(f"{node}: {ch.replace('_', ' ')} (last bin: 500 µs and more)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("µs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _num(v, scale=1.0, spec=".4g") -> str:
    try:
        f = float(v) * scale
    except (TypeError, ValueError):
        return "-"
    return format(f, spec) if math.isfinite(f) else "-"


def _settle_text(d: dict) -> str:
    stt = d.get("settle_time_s")
    if stt is not None and math.isfinite(float(stt)):
        return f"{float(stt) * 1e3:.2f} ms from the seek's start"
    if (d.get("checks") or {}).get("settle_times_s") == []:
        return "no seek (track following only)"
    return "not settled"


def _verdict_text(d: dict) -> str:
    if d.get("verdict") == "incomplete":
        return f"INCOMPLETE: {d.get('reason')}"
    return "pass" if d.get("verdict") == "pass" else f"FAIL: {d.get('reason') or 'not stable'}"


def _how(d: dict) -> str:
    a = d.get("analysis") or ""
    if a.startswith("simulate.summarize"):
        return f"judged as `hdd-hil simulate` judges scenario {d.get('scenario')!r}" + a.partition("'")[2].partition("'")[2]
    return a


#: (label, unit, key, scale) of the indices (Sec. IV.A) in the report
_INDEX_ROWS = (("L2[e]", "µm", "L2_e", 1e6), ("e_M", "µm", "e_M", 1e6), ("e_F (last 1 ms)", "µm", "e_F", 1e6),
               ("L2[u]", "mA", "L2_u", 1e3), ("L2[Δu]", "mA", "L2_du", 1e3), ("c_u = L2[Δu] / L2[u]", "-", "c_u", 1.0))


def markdown(docs: list, figures: list) -> str:
    cols = [_label(d) for d in docs]
    head = "| | " + " | ".join(cols) + " |"
    rule = "|---|" + "---|" * len(cols)

    def row(name, cells):
        return f"| {name} | " + " | ".join(cells) + " |"

    out = ["# Recording review", "", head, rule,
           row("verdict", [f"**{_verdict_text(d)}**" for d in docs]),
           row("settle time (\\|PES\\| within 10 % of the pitch for 1 ms)", [_settle_text(d) for d in docs]),
           row("controller, scenario", [f"{d.get('controller') or '?'}, {d.get('scenario') or '?'}" for d in docs]),
           row("samples analysed", [f"{d.get('samples_analysed')} ({_how(d)})" for d in docs]),
           row("recording", [("complete" if d.get("complete") else "NOT complete" if d.get("complete") is False
                              else "no recorder report") + f", {len(d['gaps'])} gap(s); rig {d['rig']}" for d in docs])]
    out += ["", "## Performance indices (the paper's Sec. IV.A, over the whole run)", "",
            "| index | unit | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, unit, k, sc in _INDEX_ROWS:
        out.append(f"| {name} | {unit} | " + " | ".join(_num(d["indices"].get(k), sc) for d in docs) + " |")

    out += ["", "## Position error in track following (the settled samples)", "",
            "| | unit | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    p = [d.get("pes") or {} for d in docs]
    out.append("| 3σ PES | nm | " + " | ".join(_num(x.get("three_sigma_um"), 1e3, ".1f") for x in p) + " |")
    out.append("| 3σ PES | % of track pitch | " + " | ".join(_num(x.get("three_sigma_pct_track"), 1, ".2f") for x in p) + " |")
    out.append("| 10 % guideline | | " + " | ".join("met" if x.get("guideline_met") else "not met"
                                                   if x.get("guideline_met") is not None else "-" for x in p) + " |")
    out.append("| mean | nm | " + " | ".join(_num(x.get("mean_um"), 1e3, ".2f") for x in p) + " |")
    for lab, k in (("RRO 3σ", "rro_three_sigma_um"), ("NRRO 3σ", "nrro_three_sigma_um")):
        cells = []
        for x in p:
            v = x.get(k)
            if v is not None and math.isfinite(float(v)):
                cells.append(f"{float(v) * 1e3:.1f} (over {x.get('revolutions')} revolutions)")
            else:
                cells.append("not split" + (f": {x['rro_note'].removeprefix('RRO/NRRO not split: ')}"
                                            if x.get("rro_note") else ""))
        out.append(f"| {lab} | nm | " + " | ".join(cells) + " |")
    out.append("| settled samples | | " + " | ".join(str(x.get("samples", "-")) for x in p) + " |")

    out += ["", "## Timing (µs; p50 / p99 / max)", "", "| node: signal | " + " | ".join(cols) + " |", rule]
    rows = sorted({(n, c) for d in docs for n, t in d["timing"].items() for c in t if c in TIMING_CHANNELS})
    for n, c in rows:
        cells = []
        for d in docs:
            s_ = d["timing"].get(n, {}).get(c)
            cells.append("-" if not s_ else f"{s_['p50_us']:.1f} / {s_['p99_us']:.1f} / {s_['max_us']:.1f}")
        out.append(f"| {n}: {c.replace('_', ' ')} | " + " | ".join(cells) + " |")
    misses = [d["timing"].get("plant", {}).get("deadline_misses") for d in docs]
    if any(m is not None for m in misses):
        out.append("| deadline misses (plant clock) | " + " | ".join("-" if m is None else str(m) for m in misses) + " |")
    out += ["", "## Completeness", ""]
    for d in docs:
        tot_rx = sum(v["received"] for v in d["samples"].values())
        exp = [v["expected"] for v in d["samples"].values()]
        tot_exp = sum(exp) if exp and all(e is not None for e in exp) else None
        out.append(f"- {_label(d)}: {tot_rx} channel-samples received"
                   + (f" of {tot_exp} expected" if tot_exp is not None else "") + f"; {len(d['gaps'])} gap(s)")
        for g in d["gaps"][:20]:
            what = ("the recording ends here" if g.get("source") == "truncated" else
                    f"{g.get('missing_blocks')} block(s)" if g.get("missing_blocks") is not None else "index hole")
            out.append(f"  - gap in {g['stream']}: samples {g.get('from_sample')}..{g.get('to_sample')}, "
                       f"{what}, {g.get('missing_samples')} sample(s)")
        if d["events"]["count"]:
            out.append(f"  - {d['events']['count']} event(s): "
                       + ", ".join(f"{k} {v}" for k, v in sorted(d["events"]["by_level"].items())))
    if figures:
        out += ["", "## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figures]
    return "\n".join(out) + "\n"


def write_report(docs: list, rds: list, out_dir) -> list:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = []
    suffix = "_vs" if len(docs) > 1 else ""
    p = out / f"pes{suffix}.png"
    plot_pes(rds, docs, p)
    figs.append(p)
    p = out / f"timing{suffix}.png"
    if plot_timing(docs, p):
        figs.append(p)
    md = out / "report.md"
    md.write_text(markdown(docs, figs))
    return [md] + figs


def review_main(args) -> int:
    import sys

    from hdd_core.files import output_dir, writing
    from hdd_core.output import print_json

    if args.out_dir:
        output_dir(args.out_dir, "--out-dir")          # before reading: a bad place loses nothing
    doc_a, rd_a = review_file(args.file, args.rig)
    docs, rds = [doc_a], [rd_a]
    if args.vs:
        doc_b, rd_b = review_file(args.vs, args.rig)
        docs.append(doc_b)
        rds.append(rd_b)
    verdicts = {d.get("verdict") for d in docs}
    # 4: a run that fails its verdict; 3: a recording cut short (no verdict: the run's end is missing)
    status = 0 if verdicts == {"pass"} else 3 if "incomplete" in verdicts else 4

    def write() -> list:                               # after the result is out (a failed write: one line)
        if not args.out_dir:
            return []
        sys.stdout.flush()
        with writing("--out-dir", args.out_dir):
            return write_report(docs, rds, args.out_dir)
    if args.json:
        print_json({"a": docs[0], "b": docs[1], "b_minus_a": diff_docs(docs[0], docs[1])} if args.vs else docs[0])
        write()
        return status
    print(markdown(docs, []).rstrip())
    for f in write():
        print(f"written: {f}")
    return status
