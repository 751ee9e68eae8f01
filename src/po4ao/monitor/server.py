"""The monitor's web server: a starlette app (GET only) served by uvicorn, in its own process.

Safety model (docs/monitor.md):

* **loopback by default**: :func:`serve` binds 127.0.0.1 unless told otherwise; on loopback the
  ``Host`` header must name the loopback too (a web page elsewhere cannot reach the monitor by
  DNS rebinding).
* **a token off loopback**: binding any other interface needs a token (:func:`check_bind`
  refuses without one; ``po4ao monitor --host H`` makes one and prints the URL carrying it).
  Every request then shows it: ``?token=`` (the page's first load, which also sets a
  same-site cookie), the cookie, or ``Authorization: Bearer``.
* **read-only**: the app has GET routes only and answers every other method 405 before any
  route sees it; the data layer (:mod:`po4ao.monitor.data`) never opens a file for writing.
* **no CDN**: the page, its script, style and plotting library (uPlot, vendored under
  ``static/vendor`` with its licence) are files of this package; the Content-Security-Policy
  forbids loading anything from elsewhere.
* **nothing blocks the loop**: the monitor is another process that reads what the loop wrote;
  a dead or slow browser holds one asyncio connection of this process (uvicorn), never the loop
  or another browser's answers; panels are computed in a worker thread and cached.
"""

from __future__ import annotations

import ipaddress
import json
import secrets
import socket
import time
from http.cookies import SimpleCookie
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs

from .data import RunData

__all__ = [
    "make_app",
    "serve",
    "build",
    "in_thread",
    "check_bind",
    "is_loopback",
    "new_token",
    "MonitorError",
    "STATIC",
]

STATIC = Path(str(resources.files("po4ao.monitor") / "static"))
COOKIE = "po4ao_monitor_token"
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1", "[::1]")
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


class MonitorError(ValueError):
    """A refused server configuration (bad input: the CLI exits 2)."""


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    return secrets.token_urlsafe(18)


def check_bind(host: str, token: str | None) -> None:
    """Refuse to serve a non-loopback interface without a token (at least 16 characters)."""
    if is_loopback(host):
        return
    if not token:
        raise MonitorError(
            f"--host {host}: serving another interface than the loopback needs a token "
            "(po4ao monitor makes one and prints it; do not pass --no-token)"
        )
    if len(token) < 16:
        raise MonitorError("the monitor's token must be at least 16 characters")


def _host_of(scope) -> str:
    for k, v in scope.get("headers", []):
        if k == b"host":
            h = v.decode("latin-1")
            if h.startswith("["):
                return h[: h.find("]") + 1]
            return h.rsplit(":", 1)[0] if h.count(":") == 1 else h
    return ""


class _Guard:
    """ASGI middleware: GET/HEAD only, the loopback ``Host`` rule, the token, security headers."""

    def __init__(self, app, token: str | None, loopback: bool):
        self.app, self.token, self.loopback = app, token, loopback

    def _token_ok(self, scope) -> tuple[bool, bool]:
        """(authorised, came in the query string)."""
        if not self.token:
            return True, False
        q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if any(secrets.compare_digest(t, self.token) for t in q.get("token", [])):
            return True, True
        for k, v in scope.get("headers", []):
            if k == b"authorization" and secrets.compare_digest(v.decode("latin-1"), f"Bearer {self.token}"):
                return True, False
            if k == b"cookie":
                c = SimpleCookie()
                try:
                    c.load(v.decode("latin-1"))
                except Exception:
                    continue
                if COOKIE in c and secrets.compare_digest(c[COOKIE].value, self.token):
                    return True, False
        return False, False

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if scope["method"] not in ("GET", "HEAD"):
            return await _plain(send, 405, "the monitor is read-only: GET only", [(b"allow", b"GET, HEAD")])
        if self.loopback and _host_of(scope) not in LOOPBACK_NAMES:
            return await _plain(send, 403, "Host header is not the loopback (the monitor serves 127.0.0.1 only)")
        ok, via_query = self._token_ok(scope)
        if not ok:
            return await _plain(send, 401, "token required: open the URL that po4ao monitor printed")

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                h = list(message.get("headers", []))
                h += [
                    (b"content-security-policy", CSP.encode()),
                    (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"no-referrer"),
                    (b"cache-control", b"no-store"),
                ]
                if via_query:
                    h.append((b"set-cookie", f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode()))
                message = {**message, "headers": h}
            await send(message)

        return await self.app(scope, receive, send_with_headers)


async def _plain(send, status: int, text: str, headers=()):
    body = json.dumps({"error": text}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": body})


def make_app(run_dir, token: str | None = None, loopback: bool = True, ttl_s: float = 0.4):
    """The monitor's ASGI app for ``run_dir``.

    Routes (all GET): ``/`` the page, ``/static/...`` its files, ``/api/<panel>`` one panel's
    JSON (:data:`po4ao.monitor.data.RunData.PANELS`; ``?since=N`` where a panel takes a cursor),
    ``/healthz``.
    """
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    data = RunData(run_dir, ttl_s=ttl_s)

    def index(request):
        return FileResponse(STATIC / "index.html", media_type="text/html")

    def api(request):  # a sync endpoint: starlette runs it in a worker thread, the event loop stays free
        name = request.path_params["panel"]
        if name not in RunData.PANELS:
            return JSONResponse({"error": f"no panel {name!r} (panels: {', '.join(RunData.PANELS)})"}, 404)
        kw = {}
        if name in ("episodes", "frames") and "since" in request.query_params:
            try:
                kw["since"] = max(0, int(request.query_params["since"]))
            except ValueError:
                return JSONResponse({"error": "since must be an integer"}, 400)
        return Response(data.panel_json(name, **kw), media_type="application/json")

    def healthz(request):
        return JSONResponse({"ok": True, "run_dir": str(data.run_dir)})

    routes = [
        Route("/", index, methods=["GET"]),
        Route("/healthz", healthz, methods=["GET"]),
        Route("/api/{panel}", api, methods=["GET"]),
        Mount("/static", StaticFiles(directory=str(STATIC)), name="static"),
    ]
    app = Starlette(routes=routes)
    app.state.data = data
    return _Guard(app, token, loopback)


def _bind(host: str, port: int) -> socket.socket:
    fam = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    sock = socket.socket(fam, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), int(port)))
    except OSError as e:
        sock.close()
        raise MonitorError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    sock.listen(128)
    return sock


def build(run_dir, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, ttl_s: float = 0.4):
    """(uvicorn server, bound socket, URL) of the monitor of ``run_dir``; ``server.run(sockets=[sock])`` serves."""
    import uvicorn

    check_bind(host, token)
    sock = _bind(host, port)
    real_port = sock.getsockname()[1]
    app = make_app(run_dir, token=token, loopback=is_loopback(host), ttl_s=ttl_s)
    h = host.strip("[]")
    shown = "127.0.0.1" if h == "localhost" else f"[{h}]" if ":" in h else h
    url = f"http://{shown}:{real_port}/" + (f"?token={token}" if token else "")
    cfg = uvicorn.Config(
        app, log_level="warning", access_log=False, timeout_keep_alive=5, limit_concurrency=64, lifespan="off"
    )
    return uvicorn.Server(cfg), sock, url


def serve(
    run_dir, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, announce=print, ttl_s: float = 0.4
) -> None:
    """Serve the monitor of ``run_dir`` until interrupted (binds first, then announces the URL)."""
    server, sock, url = build(run_dir, host, port, token, ttl_s)
    _warm_imports()
    announce(url)
    server.run(sockets=[sock])


def _warm_imports() -> None:
    """Import what the heavy panels need in the background (scipy.signal, zarr: seconds on a loaded
    machine), so the first browser does not wait for it."""
    import threading

    def imports():
        try:
            import scipy.signal  # noqa: F401
            import zarr  # noqa: F401
        except ImportError:
            pass

    threading.Thread(target=imports, daemon=True).start()


def in_thread(run_dir, host: str = "127.0.0.1", port: int = 0, token: str | None = None, ttl_s: float = 0.4):
    """Start the monitor in a daemon thread (tests, benchmarks); returns ``(url, stop)``."""
    import threading

    server, sock, url = build(run_dir, host, port, token, ttl_s)
    server.config.install_signal_handlers = False  # not the main thread
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    deadline = time.monotonic() + 10
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)

    def stop():
        server.should_exit = True
        t.join(5)
        sock.close()

    return url, stop
