"""A synthetic telemetry source: the closed-loop simulation published as the two nodes would.

``python -m telemetry.synthetic --node plant|controller|both --rig rig0
--scenario runout --controller idcarc [--speed 1] [zenoh options]`` runs
``rt_controller.simulate.run_closed_loop`` (deterministic: every node process
computes the same record) and publishes its arrays through
:class:`telemetry.Publisher`: the plant node the ``plant`` and ``timing``
groups, the controller node the ``controller`` and ``timing`` groups, paced at
``speed`` x real time (0: as fast as zenoh takes them).  The timing channels
are pseudo-random but seeded.  At the end it prints one JSON line: the run's own
``summarize`` document and the publisher statistics, so tests can compare the
review of the recording with what the "processes computed".

Used by the telemetry tests, the benchmarks and docs/telemetry.md (a live demo
without the real-time runner).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from . import layout
from .publisher import Publisher, default_block


def simulate(scenario: str, controller: str, duration_s=None, rate_hz=None, seed=None):
    from hdd_scenario.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop, summarize

    scn = load_scenario(scenario, rate_hz=rate_hz, duration_s=duration_s)
    rec = run_closed_loop(scn, controller, seed=seed)
    return scn, rec, summarize(scn, rec)


def node_arrays(scn, rec, node: str, timing_seed: int = 7) -> dict:
    """``{group: (n, n_channels) array}`` of one node, in the layout's channel order."""
    n = rec.n_valid
    rng = np.random.default_rng(timing_seed + (0 if node == "plant" else 1))
    lat = np.abs(rng.normal(3e-6, 2e-6, n)) + (rng.random(n) < 0.002) * 80e-6
    misses = np.cumsum(rng.random(n) < 0.0005).astype(float)
    if node == "plant":
        pes = rec.target - rec.y_m
        g = np.column_stack([rec.y, rec.y_m, pes, rec.rro, rec.nrro, rec.f_d, rec.y_d, rec.target, rec.u,
                             np.zeros(n)])
        t = np.column_stack([lat, np.abs(rng.normal(60e-6, 15e-6, n)), np.abs(rng.normal(4e-6, 1e-6, n)), misses,
                             np.zeros(n)])
        return {"plant": g, "timing": t}
    th = np.asarray(rec.theta).reshape(n, 4)
    g = np.column_stack([rec.u, th[:, 0], th[:, 1], th[:, 2], th[:, 3], rec.p, rec.e, rec.mode])
    t = np.column_stack([lat, np.zeros(n), np.abs(rng.normal(25e-6, 5e-6, n)), misses, np.zeros(n)])
    return {"controller": g, "timing": t}


def run_meta(scn, rec, doc: dict) -> dict:
    return {"controller": rec.meta["controller"], "scenario": scn.name, "seed": rec.meta["seed"],
            "rate_hz": scn.rate_hz, "duration_s": scn.duration_s, "plant": scn.plant.name,
            "track_pitch_m": scn.plant.track_pitch_m, "samples_per_rev": scn.rate_hz / scn.plant.spindle_hz,
            "source": "telemetry.synthetic"}


def publish(session, rig: str, node: str, arrays: dict, period: float, *, meta: dict, block: int | None = None,
            speed: float = 1.0, per_sample: bool = False, drop: dict | None = None, wait_s: float = 5.0) -> Publisher:
    """Publish ``arrays`` (from :func:`node_arrays`) as node ``node``; returns the closed publisher.

    ``per_sample``: call ``record(k, ...)`` per sample as a servo loop would
    (default: ``record_array`` per block).  ``drop``: ``{group: [block numbers]}``
    to build but not send (gap tests)."""
    pub = Publisher(session, rig, node, {g: None for g in arrays}, block=block, period=period, meta=meta,
                    wait_s=wait_s)
    n = min(len(a) for a in arrays.values())
    blk = pub.block
    writers = {g: pub.writer(g) for g in arrays}
    drop = {g: set(v) for g, v in (drop or {}).items()}
    t0 = time.monotonic()
    for b, k0 in enumerate(range(0, n, blk)):
        k1 = min(n, k0 + blk)
        for g, w in writers.items():
            if b in drop.get(g, ()):
                w.drop_next_blocks(1)
            a = arrays[g]
            if per_sample:
                rec = w.record
                for k in range(k0, k1):
                    rec(k, *a[k])
            else:
                w.record_array(k0, a[k0:k1])
        if speed > 0:
            wait = t0 + k1 * period / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    pub.close()
    pub.publish_s = time.monotonic() - t0
    return pub


def main(argv=None) -> int:
    from hdd_core.errors import UserError

    from .zenoh_session import add_cli_options, open_session, session_kwargs_from_args

    ap = argparse.ArgumentParser(prog="python -m telemetry.synthetic", description=__doc__.splitlines()[0])
    ap.add_argument("--node", choices=("plant", "controller", "both"), default="both")
    ap.add_argument("--rig", default="rig0")
    ap.add_argument("--scenario", default="runout")
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    ap.add_argument("--rate", type=float, default=None, help="override the sample rate [Hz]")
    ap.add_argument("--speed", type=float, default=1.0, help="x real time (0: as fast as possible)")
    ap.add_argument("--block", type=int, default=None)
    ap.add_argument("--per-sample", action="store_true", help="record sample by sample (as a servo loop)")
    ap.add_argument("--drop", action="append", default=[], metavar="GROUP:BLOCK",
                    help="do not send this block of this group (repeatable)")
    ap.add_argument("--wait", type=float, default=5.0, help="wait this long for the recorder's subscription")
    add_cli_options(ap)
    args = ap.parse_args(argv)
    try:
        layout.check_name("rig", args.rig)
        scn, rec, doc = simulate(args.scenario, args.controller, args.duration, args.rate)
        meta = run_meta(scn, rec, doc)
        drop: dict = {}
        for d in args.drop:
            g, _, b = d.partition(":")
            drop.setdefault(g, []).append(int(b))
        session = open_session(**session_kwargs_from_args(args, role="node"))
        nodes = ("plant", "controller") if args.node == "both" else (args.node,)
        stats = {}
        try:
            for node in nodes:
                arrays = node_arrays(scn, rec, node)
                pub = publish(session, args.rig, node, arrays, scn.dt, meta=meta, block=args.block or
                              default_block(scn.rate_hz), speed=args.speed, per_sample=args.per_sample,
                              drop={g: v for g, v in drop.items() if g in arrays}, wait_s=args.wait)
                stats[node] = pub.stats()
                stats[node]["matched"] = pub.matched
                stats[node]["publish_s"] = pub.publish_s
        finally:
            time.sleep(0.2)                  # let zenoh drain the last messages before closing
            session.close()
    except UserError as exc:
        print(f"hdd-hil: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"summary": doc, "meta": meta, "publishers": stats, "n": int(rec.n_valid)},
                     default=lambda o: o.item() if hasattr(o, "item") else None, allow_nan=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
