"""The one place where the project opens zenoh sessions.

Rules (docs/platform-facts.md, docs/telemetry.md):

* multicast scouting is **always** off (``scouting/multicast/enabled: false``):
  out of the box zenoh announces itself by UDP multicast on the LAN;
* default endpoints are on loopback: the *hub* session (the recorder, or a
  router) listens on ``tcp/127.0.0.1:PORT`` (:data:`DEFAULT_PORT`), every other
  session listens on ``tcp/127.0.0.1:0`` (an ephemeral port, so gossip over the
  established unicast links can make a full mesh) and connects to
  ``tcp/127.0.0.1:PORT``;
* endpoints the user names (``--zenoh-connect`` / ``--zenoh-listen``) replace the
  defaults; a non-loopback endpoint (another host, ``0.0.0.0``, ``[::]``, a
  hostname other than ``localhost``) is refused unless ``allow_remote=True``,
  which the CLI passes only when the user named endpoints;
* ``mode="router"`` gives a zenoh router (a Python session in router mode is a
  router): the "many machines" topology where every node and the recorder
  connect to it;
* zenoh's shared-memory transport is off: the telemetry goes over loopback TCP, and
  with it on every session left a ``/dev/shm/<n>.zenoh`` file behind after it closed;
* ``auth``: ``(user, password, dictionary_file)`` turns on zenoh's user/password
  authentication (``transport/auth/usrpwd``): a session that cannot present a
  pair from the hub's dictionary file is refused, so other local users can neither
  read a run's telemetry from the hub nor inject a rig into its recording.  Without it
  (the default) any process on this host that can reach the loopback port can
  subscribe to ``hdd/**`` and publish into it (docs/telemetry.md, "What the default
  exposes").

A node whose connect endpoint has no listener yet still opens (zenoh retries in
the background), so a run never fails because no recorder is up; its blocks
then go nowhere.
"""
from __future__ import annotations

import ipaddress
import json

from hdd_core.errors import UserError

DEFAULT_PORT = 7447 + 3      # 7450: the project's local hub port (zenohd's default 7447 + 3)
#: zenoh's own variable naming a configuration file (``zenoh.Config.DEFAULT_CONFIG_PATH_ENV``)
CONFIG_ENV = "ZENOH_CONFIG"
MODES = ("peer", "router", "client")
ROLES = ("hub", "node")
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")


def endpoint_host(endpoint: str) -> tuple[str, str]:
    """``("tcp", "127.0.0.1")`` from ``"tcp/127.0.0.1:7450#iface=lo"``."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise UserError(f"zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7450")
    proto, rest = endpoint.split("/", 1)
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    if proto in _LOCAL_PROTOCOLS:
        return proto, "local"
    if addr.startswith("["):
        host = addr[1:addr.find("]")] if "]" in addr else addr[1:]
    elif addr.count(":") > 1:            # bare IPv6 without port
        host = addr
    else:
        host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    if not host:
        raise UserError(f"zenoh endpoint {endpoint!r}: no host")
    return proto, host


def is_loopback(endpoint: str) -> bool:
    proto, host = endpoint_host(endpoint)
    if host == "local":
        return True
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False                     # a hostname: may resolve anywhere


def check_endpoints(endpoints, allow_remote: bool, what: str) -> list[str]:
    eps = [str(e) for e in (endpoints or [])]
    for e in eps:
        endpoint_host(e)                 # syntax
        if not allow_remote and not is_loopback(e):
            raise UserError(f"zenoh {what} endpoint {e!r} is not on loopback; telemetry stays on this host "
                            f"unless you name endpoints yourself (--zenoh-{what})")
    return eps


def read_auth_file(path: str) -> tuple[str, str, str]:
    """``(user, password, path)`` from a zenoh user/password dictionary file (lines
    ``user:password``; the first line is this process's own pair); :class:`UserError`."""
    import os
    import stat

    from hdd_core.files import open_regular

    try:
        st = os.stat(path)
        with open_regular(path, "--zenoh-auth") as f:
            lines = [ln.strip() for ln in f.read(1 << 16).decode("utf-8").splitlines()
                     if ln.strip() and not ln.startswith("#")]
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--zenoh-auth {path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise UserError(f"--zenoh-auth {path}: readable by other users (chmod 600 it)")
    if not lines or ":" not in lines[0]:
        raise UserError(f"--zenoh-auth {path}: expected lines user:password")
    user, _, password = lines[0].partition(":")
    if not user or not password:
        raise UserError(f"--zenoh-auth {path}: the first line has an empty user or password")
    return user, password, os.path.abspath(path)


def _file_endpoints(cfg, key: str, mode: str):
    """The endpoints a configuration file names for ``key`` (None: it names none, i.e. the
    value is zenoh's default); a per-mode dictionary gives this mode's list."""
    import zenoh

    got, default = json.loads(cfg.get_json(key)), json.loads(zenoh.Config().get_json(key))
    if got == default:
        return None
    if isinstance(got, dict):
        got = got.get(mode, [])
    return [str(e) for e in got or []]


def load_config_file(path: str, mode: str = "peer"):
    """``(zenoh.Config, listen, connect)`` from a zenoh configuration file (json5, zenoh's
    own format); the endpoints it names (None where it names none).  :class:`UserError`."""
    import zenoh

    from hdd_core.files import regular_file

    regular_file(path, "zenoh config")         # a FIFO would block zenoh's reader forever
    try:
        cfg = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        msg = " ".join(str(exc).split(" at /", 1)[0].split())
        raise UserError(f"zenoh config {path}: {msg}") from None
    return cfg, _file_endpoints(cfg, "listen/endpoints", mode), _file_endpoints(cfg, "connect/endpoints", mode)


def make_config(*, mode: str = "peer", role: str = "node", listen=None, connect=None,
                allow_remote: bool = False, port: int = DEFAULT_PORT, auth: tuple | None = None,
                config_file: str | None = None):
    """The :class:`zenoh.Config` for a session (not opened).

    ``listen`` / ``connect``: endpoint lists replacing the defaults (``None``:
    the loopback defaults above; ``[]``: none).  ``role="hub"`` listens on
    ``tcp/127.0.0.1:port`` (and fails if the port is taken); ``role="node"``
    listens on an ephemeral loopback port and connects to the hub.  A router
    (``mode="router"``) is always a hub.

    ``config_file`` (else the file ``$ZENOH_CONFIG`` names, zenoh's own variable): a zenoh
    configuration file the session starts from, for whatever it sets (timeouts, queues,
    TLS, ...).  Endpoints it names count as named by the user (remote allowed) where
    ``listen`` / ``connect`` are not given (its listen endpoints only for a hub: a node
    keeps its ephemeral loopback listener); the rules above still win over it: multicast
    scouting off, shared memory off, admin space off, ``mode`` and ``auth`` as given.
    """
    import os

    import zenoh

    path = config_file or os.environ.get(CONFIG_ENV) or None
    c = None
    if path:
        c, f_listen, f_connect = load_config_file(path, mode)
        if listen is None and f_listen is not None and (role == "hub" or mode == "router"):
            listen = check_endpoints(f_listen, True, "listen")     # the hub's: a node keeps its own
        if connect is None and f_connect is not None:
            connect = check_endpoints(f_connect, True, "connect")

    if mode not in MODES:
        raise UserError(f"zenoh mode {mode!r}: choose one of {', '.join(MODES)}")
    if role not in ROLES:
        raise ValueError(f"role {role!r}: choose one of {ROLES}")
    if not (isinstance(port, int) and 0 < port < 65536):
        raise UserError(f"zenoh port {port!r}: expected 1..65535")
    hub = role == "hub" or mode == "router"
    local = f"tcp/127.0.0.1:{port}"
    if listen is None:
        listen = [local] if hub else ([] if mode == "client" else ["tcp/127.0.0.1:0"])
    if connect is None:
        connect = [] if hub else [local]
    listen = check_endpoints(listen, allow_remote or bool(path), "listen")
    connect = check_endpoints(connect, allow_remote or bool(path), "connect")

    if c is None:
        c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/multicast/listen", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    # A hub must own its port; a node must run even when nobody listens yet.
    c.insert_json5("listen/exit_on_failure", json.dumps(bool(listen)))
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5("adminspace/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    if auth:
        user, password, dictionary = auth
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(dictionary))
    # Preallocate the transmission batches: with the default lazy allocation the
    # first put after an idle period (one block every few ms) costs tens of us more.
    c.insert_json5("transport/link/tx/queue/allocation/mode", '"init"')
    # Telemetry blocks go out at the DATA priority: 16 batches of up to 64 KB queue
    # about a second of a 20 kHz node's blocks before congestion control drops any.
    c.insert_json5("transport/link/tx/queue/size/data", "16")
    return c


def open_session(*, mode: str = "peer", role: str = "node", listen=None, connect=None,
                 allow_remote: bool = False, port: int = DEFAULT_PORT, auth: tuple | None = None,
                 config_file: str | None = None):
    """Open a zenoh session with :func:`make_config` (see there)."""
    import zenoh

    cfg = make_config(mode=mode, role=role, listen=listen, connect=connect, allow_remote=allow_remote, port=port,
                      auth=auth, config_file=config_file)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        msg = str(exc).split(" at /", 1)[0]
        if "Address already in use" in msg:
            msg += " (another recorder or router on this port? choose one with --zenoh-port)"
        raise UserError(f"zenoh: cannot open a {mode} session: {msg}") from None


def close_session(session, linger_s: float = 0.2) -> None:
    """Close ``session`` after ``linger_s`` seconds, so that the last blocks and the
    end-of-stream markers queued by :meth:`Publisher.close` leave first."""
    import time

    if session is None:
        return
    time.sleep(linger_s)
    session.close()


def add_cli_options(parser) -> None:
    """``--zenoh-connect``, ``--zenoh-listen``, ``--zenoh-port``, ``--zenoh-mode``."""
    from hdd_core.limits import Range, option

    g = parser.add_argument_group("zenoh (telemetry network; loopback only unless you name endpoints)")
    g.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append",
                   help="connect to this endpoint (repeatable), e.g. tcp/192.0.2.7:7447; replaces the default "
                        f"tcp/127.0.0.1:{DEFAULT_PORT}")
    g.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append",
                   help="listen on this endpoint (repeatable); replaces the loopback default")
    g.add_argument("--zenoh-port", metavar="PORT", type=option(Range(1, 65535, "", "a TCP port", integer=True)),
                   default=DEFAULT_PORT,
                   help=f"the local hub port of the loopback defaults (default {DEFAULT_PORT})")
    g.add_argument("--zenoh-mode", choices=MODES, default="peer", help="zenoh session mode (default peer)")
    g.add_argument("--zenoh-auth", metavar="FILE", default=None,
                   help="zenoh user/password authentication: FILE holds user:password lines (mode 600); this "
                        "session presents the first, a hub accepts any (default: none, see docs/telemetry.md)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help=f"a zenoh configuration file to start from (default: ${CONFIG_ENV} if set); scouting "
                        "stays off, its endpoints count as named (docs/telemetry.md)")


def session_kwargs_from_args(args, role: str = "node") -> dict:
    """``open_session`` keyword arguments from :func:`add_cli_options`'s options.

    Naming endpoints is the user's explicit request to leave loopback, so it
    sets ``allow_remote``; the defaults never do."""
    listen = getattr(args, "zenoh_listen", None)
    connect = getattr(args, "zenoh_connect", None)
    named = bool(listen) or bool(connect)
    if connect and listen is None and role == "hub":
        listen = []                      # a recorder joining a router needs no listener of its own
    auth_file = getattr(args, "zenoh_auth", None)
    return dict(mode=getattr(args, "zenoh_mode", "peer") or "peer", role=role, listen=listen, connect=connect,
                allow_remote=named, port=getattr(args, "zenoh_port", DEFAULT_PORT) or DEFAULT_PORT,
                auth=read_auth_file(auth_file) if auth_file else None,
                config_file=getattr(args, "zenoh_config", None))


def router_main(argv=None) -> int:
    """``python -m telemetry.zenoh_session --listen tcp/127.0.0.1:7447``: a zenoh router
    (the many-machines hub: every node and the recorder connect to it).  Runs until
    SIGINT / SIGTERM; prints ``router: ready <endpoints>`` when listening."""
    import argparse
    import signal
    import sys
    import threading

    ap = argparse.ArgumentParser(prog="python -m telemetry.zenoh_session", description=router_main.__doc__.split("\n")[0])
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"listen endpoint (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT})")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="other routers to connect to")
    ap.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    args = ap.parse_args(argv)
    try:
        s = open_session(mode="router", role="hub", listen=args.listen, connect=args.connect or [],
                         allow_remote=args.allow_remote)
    except UserError as exc:
        print(f"hdd-hil: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router: ready {' '.join(args.listen or [f'tcp/127.0.0.1:{DEFAULT_PORT}'])}", flush=True)
    stop.wait()
    s.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(router_main())
