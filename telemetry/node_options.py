"""The telemetry options of the node processes (``python -m rt_plant`` / ``python -m
rt_controller``) and the ``publisher_factory`` they choose: the sidecar
(:mod:`telemetry.sidecar`, the default) or the inline hooks (:mod:`telemetry.hooks`,
``--telemetry-inline``).  Above both, so that neither imports the other's user."""
from __future__ import annotations

from . import layout
from .hooks import node_factory, sources
from .sidecar import sidecar_factory

#: the rig name when --telemetry is given without --rig
DEFAULT_RIG = layout.DEFAULT_RIG


def add_node_options(ap) -> None:
    """``--telemetry``, ``--rig``, ``--telemetry-wait``, ``--telemetry-block`` and the zenoh
    options (:func:`telemetry.zenoh_session.add_cli_options`) of ``python -m rt_plant`` /
    ``python -m rt_controller``.  Nothing is opened unless ``--telemetry`` (or ``--rig``) is given."""
    from .zenoh_session import add_cli_options

    g = ap.add_argument_group("telemetry (docs/telemetry.md)")
    g.add_argument("--telemetry", action="store_true",
                   help="publish this node's signals through zenoh (hdd/<rig>/<node>/...); "
                        "without it no zenoh session is opened")
    g.add_argument("--rig", metavar="NAME", default=None,
                   help=f"rig name in the key expressions (default {DEFAULT_RIG}; implies --telemetry)")
    g.add_argument("--telemetry-wait", type=float, default=2.0, metavar="S",
                   help="before READY, wait up to S s for a recorder's subscription (default 2; 0: don't)")
    g.add_argument("--telemetry-block", type=int, default=None, metavar="N",
                   help="samples per published block (default: about 5 ms of samples)")
    g.add_argument("--telemetry-inline", action="store_true",
                   help="build and publish the blocks inside the servo loop (default: a sidecar process reads "
                        "the records from shared memory; the loop pays one store per sample)")
    add_cli_options(ap)


def telemetry_requested(args) -> bool:
    return bool(getattr(args, "telemetry", False) or getattr(args, "rig", None))


def _telemetry_cpus(own_core, allowed) -> set | None:
    """Where the node's zenoh threads may run: the cores this process was allowed before it
    pinned itself, minus the two servo cores (plant 0, controller 1 by default) when any
    remain, else minus its own core when any remains; None: leave the affinity alone."""
    if not allowed:
        return None
    allowed = set(allowed)
    servo = {c for c in (0, 1)} | ({own_core} if own_core is not None else set())
    for avoid in (servo, {own_core}):
        rest = allowed - avoid
        if rest:
            return rest
    return None


def factory_from_args(args, node: str, scenario, *, controller: str | None = None, meta: dict | None = None,
                      allowed_cpus=None):
    """The node's ``publisher_factory`` from :func:`add_node_options`'s options (None when
    telemetry was not asked for): :func:`telemetry.sidecar.sidecar_factory`, or
    :func:`node_factory` with ``--telemetry-inline``.  Validates the zenoh options at once
    (a mistake is a usage error before the node starts, not a failure inside the run)."""
    from hdd_core.errors import UserError

    from .zenoh_session import make_config, session_kwargs_from_args

    if not telemetry_requested(args):
        return None
    if getattr(args, "publisher", None):
        raise UserError("--telemetry and --publisher: choose one")
    rig = args.rig or DEFAULT_RIG
    try:
        layout.check_name("rig", rig)
    except ValueError as exc:
        raise UserError(f"--rig: {exc}") from None
    if args.telemetry_block is not None and not 1 <= args.telemetry_block <= 65536:
        raise UserError(f"--telemetry-block {args.telemetry_block}: expected 1 .. 65536 samples")
    if not (args.telemetry_wait >= 0):
        raise UserError(f"--telemetry-wait {args.telemetry_wait}: expected >= 0 s")
    kw = session_kwargs_from_args(args, role="node")
    make_config(**kw)                    # endpoint and mode checks (raises UserError)
    own = getattr(args, "core", None)
    cpus = _telemetry_cpus(own, allowed_cpus)
    m = dict(meta or {})
    m.update(sources(args.scenario, args.plant))
    if getattr(args, "telemetry_inline", False):
        return node_factory(node, rig=rig, scenario=scenario, session_kwargs=kw, controller=controller,
                            block=args.telemetry_block, meta=m, wait_s=args.telemetry_wait, cpus=cpus)
    if controller:
        m["controller"] = controller
    scenario_args = {"scenario": args.scenario, "plant": args.plant, "rate_hz": args.rate,
                     "duration_s": args.duration}
    return sidecar_factory(node, rig=rig, scenario_args=scenario_args, session_kwargs=kw,
                           block=args.telemetry_block, meta=m, wait_s=args.telemetry_wait,
                           cpus=_telemetry_cpus_sidecar(own, allowed_cpus))


def _telemetry_cpus_sidecar(own_core, allowed) -> set | None:
    """The sidecar's cores: those the two servo processes (cores 0 and 1 by default, and
    this node's own) leave free, when there are any; otherwise every core the node had
    before it pinned itself (the sidecar runs at nice +10)."""
    if not allowed:
        return None
    rest = set(allowed) - {0, 1} - ({own_core} if own_core is not None else set())
    return rest or set(allowed)          # not the node's own pinning, which it would inherit
