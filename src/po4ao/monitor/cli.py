"""The ``po4ao monitor`` command, importable without torch (``python -m po4ao.monitor`` starts fast).

:mod:`po4ao.cli.monitor` registers the same parser in the ``po4ao`` command line.
"""

from __future__ import annotations

import argparse
import sys

from . import DEFAULT_PORT

__all__ = ["configure", "cmd_monitor", "main"]


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (0..65535)")
    return v


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run directory (it may not exist yet)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0 = any free)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (default 127.0.0.1: this computer only); another interface needs a "
        "token, made and printed unless --token gives one",
    )
    p.add_argument(
        "--token",
        default=None,
        help="the access token to require (default: a random one off loopback, none on loopback)",
    )
    p.add_argument("--no-token", action="store_true", help=argparse.SUPPRESS)  # to test the refusal
    p.set_defaults(func=cmd_monitor)
    return p


def cmd_monitor(args) -> int:
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        print("po4ao: error: the monitor needs starlette and uvicorn: pip install 'po4ao[monitor]'", file=sys.stderr)
        return 2
    _one_blas_thread()
    from .server import MonitorError, check_bind, is_loopback, new_token, serve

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
            print(
                "po4ao monitor: every request must carry the token in this URL; share it only with those who "
                "may watch this run",
                flush=True,
            )

    try:
        serve(args.run_dir, host=args.host, port=args.port, token=token, announce=announce)
    except MonitorError as e:
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


def _one_blas_thread() -> None:
    """One BLAS/OpenMP thread for the monitor's numpy (set before numpy is imported, as with
    ``python -m po4ao.monitor``): a BLAS pool would take every core for the PSD's few-ms products
    and spin on them after, the control core included (twice the CPU for the same answer)."""
    import os

    if "numpy" not in sys.modules:
        for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(k, "1")


def main(argv=None) -> int:
    p = configure(argparse.ArgumentParser(prog="po4ao monitor", description="live web page of a run directory"))
    args = p.parse_args(argv)
    return args.func(args)
