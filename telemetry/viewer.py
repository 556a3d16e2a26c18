"""Rerun processes and servers, started the project's way: analytics off, 127.0.0.1 only.

What rerun (0.46) does by default, and what this module changes:

* **Usage analytics.**  The native viewer / CLI (``rerun``) and the SDK's native
  code read ``$XDG_CONFIG_HOME/rerun/analytics.json`` (``~/.config`` without
  XDG); analytics are off when its ``analytics_enabled`` is false (that is what
  ``rerun analytics disable`` writes; ``FORCE_RERUN_ANALYTICS`` overrides it).
  The project does not touch the user's own file: it keeps its own rerun home
  (:func:`rerun_home`, ``$HDD_HIL_RERUN_HOME`` or
  ``${XDG_CACHE_HOME:-~/.cache}/hdd-hil/rerun-home``) holding an
  ``analytics.json`` with analytics disabled, and points ``XDG_CONFIG_HOME`` /
  ``XDG_DATA_HOME`` at it for every rerun process it starts
  (:func:`rerun_env`) and, before rerun is imported, for its own processes that
  use the SDK (:func:`analytics_off_in_process`), with ``FORCE_RERUN_ANALYTICS``
  removed.  (``MPLCONFIGDIR`` is pinned to the user's matplotlib directory so
  the XDG change does not move matplotlib's configuration.)
* **The web viewer** (HTML + wasm served by ``rerun --serve-web``) runs in the
  user's browser, where no config file reaches it.  Measured with headless
  Chromium (``tools/viewer_requests.py``): opened directly, rerun 0.46.1's
  bundled viewer requests ``https://app.rerun.io/version/0.46.1/examples_manifest.json``
  and ``https://fonts.googleapis.com/css2...`` (web fonts); 0.41's also called
  ``https://tel.rerun.io/api/pog`` (analytics) and
  ``https://api.github.com/repos/rerun-io/rerun/releases/latest`` (update check).  The
  project therefore never hands out the rerun web server's address: it puts a
  small HTTP proxy on 127.0.0.1 in front of it (:class:`WebViewer`) that adds a
  ``Content-Security-Policy`` allowing only this origin and ``127.0.0.1`` /
  ``localhost`` and strips the page's external ``<link>`` tags, so the browser
  itself refuses every request off the host (measured on 0.46.1: none reaches the
  network, the console shows the policy's refusals; the viewer works without them).
* **Bind addresses.**  ``rr.serve_grpc``, ``rr.serve_web_viewer``,
  ``rr.GrpcServerSink()``, ``rr.server.Server()`` and the ``rerun`` CLI bind
  ``0.0.0.0`` by default; the project always passes ``127.0.0.1``
  (``GrpcServerSink(bind_ip=...)``, ``Server(host=...)``, ``rerun --bind``),
  and never calls ``rr.serve_grpc`` / ``rr.serve_web_viewer`` / ``rr.spawn``.
"""
from __future__ import annotations

import http.client
import http.server
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from hdd_core.errors import UserError

LOCALHOST = "127.0.0.1"
CSP = ("default-src 'self' blob: data: 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
       "connect-src 'self' blob: data: http://127.0.0.1:* ws://127.0.0.1:* http://localhost:* ws://localhost:*; "
       "img-src 'self' blob: data:; font-src 'self' data:; "
       "form-action 'self'; frame-src 'none'")
_EXTERNAL_LINK = re.compile(rb"<link\b[^>]*https?://[^>]*>", re.I | re.S)


# ------------------------------------------------------------------ analytics
def rerun_home() -> Path:
    env = os.environ.get("HDD_HIL_RERUN_HOME")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "hdd-hil" / "rerun-home"


def ensure_analytics_config(home: Path | None = None) -> Path:
    """Write ``<home>/config/rerun/analytics.json`` with analytics disabled; return it."""
    home = rerun_home() if home is None else Path(home)
    cfg_file = home / "config" / "rerun" / "analytics.json"
    doc = {"analytics_enabled": False, "analytics_id": "hdd-hil-analytics-disabled", "metadata": {},
           "config_file_path": str(cfg_file), "data_dir_path": str(home / "data" / "rerun" / "analytics")}
    try:
        if json.loads(cfg_file.read_text()).get("analytics_enabled") is False:
            return cfg_file
    except (OSError, ValueError):
        pass
    cfg_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = cfg_file.with_name(f".analytics.json.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, cfg_file)
    return cfg_file


def _analytics_env(env: dict) -> dict:
    home = rerun_home()
    ensure_analytics_config(home)
    if "MPLCONFIGDIR" not in env:
        base = env.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
        env["MPLCONFIGDIR"] = os.path.join(base, "matplotlib")
    env["XDG_CONFIG_HOME"] = str(home / "config")
    env["XDG_DATA_HOME"] = str(home / "data")
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def rerun_env(base: dict | None = None) -> dict:
    """Environment for a rerun subprocess: analytics off (see module doc)."""
    return _analytics_env(dict(os.environ if base is None else base))


def analytics_off_in_process() -> None:
    """Call before this process first uses rerun (the recorder and review do)."""
    if os.environ.get("XDG_CONFIG_HOME") == str(rerun_home() / "config"):
        ensure_analytics_config()
        return
    new = _analytics_env(dict(os.environ))
    for k in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_DATA_HOME"):
        os.environ[k] = new[k]
    os.environ.pop("FORCE_RERUN_ANALYTICS", None)


def analytics_state(env: dict | None = None) -> dict:
    """What a rerun process started with ``env`` would read (for tests and ``--json``)."""
    env = rerun_env() if env is None else env
    cfg = Path(env.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")) / "rerun" / "analytics.json"
    try:
        enabled = json.loads(cfg.read_text()).get("analytics_enabled", True)
    except (OSError, ValueError):
        enabled = True
    forced = env.get("FORCE_RERUN_ANALYTICS", "").lower() in ("1", "true", "yes", "on")
    return {"config_file": str(cfg), "analytics_enabled": bool(enabled) or forced}


# ------------------------------------------------------------------ processes
def rerun_executable() -> str:
    """The ``rerun`` binary shipped in the rerun-sdk wheel (``rerun_cli``)."""
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    cand = Path(sys.executable).parent / "rerun"
    if cand.exists():
        return str(cand)
    raise UserError("the rerun viewer binary was not found (install rerun-sdk)")


def free_port(host: str = LOCALHOST) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = 20.0, host: str = LOCALHOST, proc=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _check_bind(bind: str) -> str:
    if bind not in (LOCALHOST, "localhost", "::1"):
        raise UserError(f"viewer bind address {bind!r}: the project serves on 127.0.0.1 only")
    return bind


def spawn_native_viewer(port: int | None = None, *, bind: str = LOCALHOST, memory_limit: str = "25%",
                        log=None) -> tuple[subprocess.Popen, str]:
    """Start the native viewer with its gRPC server on ``bind:port``.

    Returns ``(process, grpc_url)``; the recorder streams to ``grpc_url`` with a
    ``GrpcSink``.  The viewer needs a display; without one it exits and the
    recording goes on (the recorder reports it)."""
    port = port or free_port()
    cmd = [rerun_executable(), "--bind", _check_bind(bind), "--port", str(port), "--expect-data-soon",
           "--memory-limit", memory_limit]
    proc = subprocess.Popen(cmd, env=rerun_env(), stdin=subprocess.DEVNULL,
                            stdout=log or subprocess.DEVNULL, stderr=log or subprocess.DEVNULL)
    return proc, f"rerun+http://{bind}:{port}/proxy"


class _ProxyHandler(http.server.BaseHTTPRequestHandler):
    upstream: tuple[str, int] = (LOCALHOST, 0)
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):          # quiet
        pass

    def _forward(self, head_only: bool) -> None:
        try:
            conn = http.client.HTTPConnection(*self.upstream, timeout=30)
            conn.request("HEAD" if head_only else "GET", self.path, headers={"Accept-Encoding": "identity"})
            resp = conn.getresponse()
            body = b"" if head_only else resp.read()
        except OSError as exc:
            self.send_error(502, f"rerun web viewer not reachable: {exc}")
            return
        ctype = resp.getheader("Content-Type", "")
        if "text/html" in ctype and body:
            body = _EXTERNAL_LINK.sub(b"", body)
        self.send_response(resp.status)
        for k, v in resp.getheaders():
            if k.lower() in ("content-length", "transfer-encoding", "connection", "content-security-policy",
                             "rerun-final-length"):
                continue
            self.send_header(k, v)
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("Content-Length", str(len(body)) if not head_only else resp.getheader("Content-Length", "0"))
        self.end_headers()
        if not head_only:
            self.wfile.write(body)
        conn.close()

    def do_GET(self):
        self._forward(False)

    def do_HEAD(self):
        self._forward(True)


class WebViewer:
    """The rerun web viewer for ``grpc_url``, served on ``http://127.0.0.1:<port>``.

    ``rerun --serve-web --bind 127.0.0.1`` on an internal port serves the assets;
    a proxy on ``port`` (the address users open) adds the Content-Security-Policy
    that keeps the page on this host (module doc).  ``url`` is the address to
    open: it makes the viewer connect to ``grpc_url``."""

    def __init__(self, grpc_url: str, port: int | None = None, *, bind: str = LOCALHOST, log=None,
                 timeout_s: float = 30.0):
        _check_bind(bind)
        self.grpc_url = grpc_url
        self.internal_port = free_port()
        cmd = [rerun_executable(), "--serve-web", "--bind", bind, "--web-viewer-port", str(self.internal_port),
               grpc_url]
        self.proc = subprocess.Popen(cmd, env=rerun_env(), stdin=subprocess.DEVNULL,
                                     stdout=log or subprocess.DEVNULL, stderr=log or subprocess.DEVNULL)
        if not wait_port(self.internal_port, timeout_s, proc=self.proc):
            self.close()
            raise UserError("the rerun web viewer did not start (rerun --serve-web)")
        handler = type("Handler", (_ProxyHandler,), {"upstream": (LOCALHOST, self.internal_port)})
        try:
            self.httpd = http.server.ThreadingHTTPServer((bind, port or 0), handler)
        except OSError as exc:
            self.close()
            raise UserError(f"cannot serve the web viewer on {bind}:{port}: {exc.strerror or exc}") from None
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="web-viewer-proxy", daemon=True)
        self._thread.start()
        from urllib.parse import quote
        self.url = f"http://{bind}:{self.port}/?url={quote(grpc_url, safe='')}"

    def close(self) -> None:
        httpd = getattr(self, "httpd", None)
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
