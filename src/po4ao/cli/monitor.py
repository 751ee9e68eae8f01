"""``po4ao monitor RUN_DIR``: the live monitor of a run (a local, read-only web page)."""

from __future__ import annotations

import sys

from . import nonneg_int

__all__ = ["add_parser", "cmd_monitor"]


def cmd_monitor(args) -> int:
    from ..monitor.server import MonitorError, check_bind, is_loopback, new_token, serve

    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        print("po4ao: error: the monitor needs starlette and uvicorn: pip install 'po4ao[monitor]'", file=sys.stderr)
        return 2
    token = args.token
    if token is None and not is_loopback(args.host) and not args.no_token:
        token = new_token()
    try:
        check_bind(args.host, token)
    except MonitorError as e:
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 2

    def announce(url: str) -> None:
        print(f"po4ao monitor: {args.run_dir} at {url}", flush=True)
        if token:
            print("po4ao monitor: the token in this URL is required by every request; share it only with "
                  "who may watch this run", flush=True)

    try:
        serve(args.run_dir, host=args.host, port=args.port, token=token, announce=announce)
    except MonitorError as e:
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


def add_parser(sub, bench) -> None:
    from ..monitor import DEFAULT_PORT

    p = sub.add_parser("monitor", help="live web page of a run directory (local, read-only; also replays a finished run)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run directory (it may not exist yet)")
    p.add_argument("--port", type=nonneg_int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0 = any free)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1, this computer only); another interface needs a token, "
                        "made and printed unless --token gives one")
    p.add_argument("--token", default=None, help="the access token to require (default: a random one off loopback, "
                                                 "none on loopback)")
    p.add_argument("--no-token", action="store_true", help=argparse_suppress())
    p.set_defaults(func=cmd_monitor)


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS
