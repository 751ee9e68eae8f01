"""``po4ao`` command line: one module tree, argument parsing and printing only.

Each group of sub-commands lives in a module of this package with
``add_parser(sub, bench)`` (the top-level and the ``bench`` sub-parsers); each parser
sets ``func(args) -> int`` and calls the jobs layer (:mod:`po4ao.jobs`).  With ``--json``
the last line on stdout is one JSON object; progress bars and logs go to stderr.
Adding a command means one module here and one entry in :data:`COMMAND_MODULES`.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys

from ..config import ConfigError
from ..runs import json_safe

__all__ = ["main", "build_parser", "emit_json", "progress_bar", "scenario_from_args", "add_scenario_args"]

COMMAND_MODULES = (
    "po4ao.cli.integrator",  # integrator, bench sim
    "po4ao.cli.run",  # run, bench train
    "po4ao.cli.validate",  # validate-sim
    "po4ao.cli.realtime",  # bench latency, export-onnx
    "po4ao.cli.rtc",  # bench-emulator, rtc selftest, rtc check
    "po4ao.cli.evaluate",  # evaluate
    "po4ao.cli.linear",
    "po4ao.cli.experiment",  # experiment delay|flux|history|misregistration
    "po4ao.cli.monitor",  # monitor (the live web page)
    "po4ao.cli.telemetry",  # telemetry info|export
)


def emit_json(obj: dict) -> None:
    """Print ``obj`` as the last stdout line (non-finite floats become null)."""

    sys.stdout.write(json.dumps(json_safe(obj)) + "\n")
    sys.stdout.flush()


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (shown on terminals only), or None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None, leave=False)


def _typed(name: str, conv, ok, what: str):
    def parse(text: str):
        try:
            v = conv(text)
        except (TypeError, ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return v

    parse.__name__ = name
    return parse


MAX_FRAMES = 100_000_000
"""Largest frame count a command accepts (the per-frame metrics are preallocated)."""
MAX_SEED = 2**62
"""Seeds are offset for the noise and sampling generators; this keeps every offset in range."""

nonneg_int = _typed("nonneg_int", int, lambda v: v >= 0, "an integer >= 0")
pos_int = _typed("pos_int", int, lambda v: v >= 1, "an integer >= 1")
frames_int = _typed("frames", int, lambda v: 1 <= v <= MAX_FRAMES, f"a frame count in 1..{MAX_FRAMES}")
frames0_int = _typed("frames", int, lambda v: 0 <= v <= MAX_FRAMES, f"a frame count in 0..{MAX_FRAMES}")
seed_int = _typed("seed", int, lambda v: 0 <= v <= MAX_SEED, "a seed in 0..2**62")
seed32_int = _typed("seed", int, lambda v: 0 <= v < 2**32, "a seed in 0..2**32-1")
nonneg_float = _typed("nonneg_float", float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
pos_float = _typed("pos_float", float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
pitch_float = _typed(
    "pitch", float, lambda v: math.isfinite(v) and abs(v) <= 2, "a fraction of the actuator pitch within ±2"
)


def device_arg(text: str) -> str:
    """A torch device that exists here: ``cpu``, ``cuda``, ``cuda:N``, ``mps`` (checked at parse time)."""
    import argparse

    from ..config import device_problem

    problem = device_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


device_arg.__name__ = "device"


def check_backend_arg(backend: str, scenario=None, flag: str = "--backend") -> None:
    """Bad input before any work: an unknown or uninstalled ``--backend``, or a scenario it cannot simulate."""
    from ..jobs.plant_factory import check_plant_request

    check_plant_request(scenario, backend, flag)


def add_scenario_args(p: argparse.ArgumentParser, backend: bool = True, typed_device: bool = True) -> None:
    """Arguments shared by every command that builds a plant.

    ``typed_device``: ``--device`` is checked when parsed (False for ``po4ao run``, whose
    configuration names the device keys in its own error).
    """
    p.add_argument("--scenario", default="ghost-like", help="scenario preset (default: ghost-like)")
    p.add_argument(
        "--extra-delay", type=nonneg_int, default=None, help="extra loop delay in frames (unknown to the controller)"
    )
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (turbulence, noise, networks)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set atmosphere.wind_scale=0.5 (repeatable)",
    )
    if backend:
        p.add_argument(
            "--backend",
            default="embedded",
            help="plant backend: embedded (default), oopao, package.module:Factory, or an entry point "
            "of group po4ao.backends",
        )
        p.add_argument(
            "--bench",
            default=None,
            metavar="FILE",
            help="bench description file for backends that take one (a real RTC)",
        )
        p.add_argument(
            "--backend-arg",
            dest="backend_args",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="keyword argument for the backend's factory, the value a TOML literal (3, 0.5, true, "
            '"text"; anything else is a string), e.g. --backend-arg n_act=16 (repeatable)',
        )
    p.add_argument(
        "--device",
        default="cpu",
        type=device_arg if typed_device else str,
        help="torch device of the simulator and controller",
    )
    p.add_argument(
        "--threads",
        type=nonneg_int,
        default=1,
        help="torch CPU threads (default 1: the loop's tensors are small, and a thread pool "
        "competing with other processes for the cores slows it down by orders of magnitude; 0 = torch default)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last stdout line")


def scenario_from_args(args):
    """Scenario preset + ``--set`` overrides + ``--extra-delay``."""
    from ..sim.scenarios import get_scenario

    overrides = list(getattr(args, "overrides", []) or [])
    if getattr(args, "extra_delay", None) is not None:
        overrides.append(f"loop.extra_delay_frames={args.extra_delay}")
    return get_scenario(args.scenario, overrides)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="po4ao", description="Policy Optimization for Adaptive Optics")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks (sim, train, latency)").add_subparsers(dest="bench", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub, bench)
    return parser


_PLANT_METHODS = ("reset", "step", "write_command", "read_observation", "metrics")


def _plant_origin(e: BaseException, args) -> str | None:
    """Where in a plant ``e`` was raised, from its traceback: ``"backend 'rtc': RTCPlant.step()"``, or None.

    A plant's factory (the call of :func:`po4ao.backends.make_plant` into it) or one of a
    plant's methods (``step``, ``reset``, ... of an object with ``grid`` and ``batch``):
    its exceptions are the plant's, not bad input of po4ao's, whatever their type.
    """
    frames = []
    tb = e.__traceback__
    while tb is not None:
        frames.append(tb.tb_frame)
        tb = tb.tb_next
    backend = getattr(args, "backend", None)
    for i, f in enumerate(frames[:-1]):
        if f.f_code.co_name == "make_plant" and f.f_globals.get("__name__") == "po4ao.backends":
            factory = f.f_locals.get("factory")
            codes = {getattr(getattr(factory, a, None), "__code__", None) for a in ("__init__", "__new__", "__call__")}
            codes.add(getattr(factory, "__code__", None))
            if frames[i + 1].f_code in codes - {None}:
                name = getattr(factory, "__qualname__", type(factory).__name__)
                return f"backend {f.f_locals.get('backend', backend)!r}: its factory {name}"
    for f in frames:
        me = f.f_locals.get("self") if f.f_code.co_name in _PLANT_METHODS else None
        if me is not None and hasattr(me, "grid") and hasattr(me, "batch"):
            where = f"{type(me).__name__}.{f.f_code.co_name}()"
            return f"backend {backend!r}: {where}" if backend else where
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the ``po4ao`` command line; returns the exit status.

    0 success; 2 bad input (configuration, arguments, files, run directories, checkpoints),
    with one line naming what is wrong; 1 a failure while running (a plant or a loop that
    broke); 130 interrupted (Ctrl-C), the run directory resumable.  An exception raised by a
    plant's method (``step``, ``reset``, ...) or by a backend's factory is reported with the
    backend, where it was raised and its type; from a running plant it is a failure (1)
    whatever its type (a ``ConnectionError`` from the bench link included), from a factory
    bad input (2) unless it is a ``ConnectionError`` or not a ValueError/OSError.
    """
    from ..pipeline import PipelineError
    from ..runs import CheckpointError, RunDirError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "threads", 0):
            import torch

            torch.set_num_threads(args.threads)
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"po4ao: configuration error: {e}", file=sys.stderr)
        return 2
    except (RunDirError, CheckpointError) as e:
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 2
    except TimeoutError as e:  # e.g. an RTC stream that went silent while running: a failure, not bad input
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # FileNotFoundError, PermissionError, IsADirectoryError, a full disk, ...
        origin = _plant_origin(e, args)
        if origin is not None:  # a plant's link to its hardware (ConnectionError, EIO, ...): a failure, named
            # a factory that cannot find its files is bad input (2); one that cannot connect, a failure (1)
            code = 2 if "factory" in origin and not isinstance(e, ConnectionError) else 1
            print(
                f"po4ao: {'plant error' if code == 1 else 'error'}: {origin} raised {type(e).__name__}: "
                f"{str(e) or e.strerror or ''}",
                file=sys.stderr,
            )
            return code
        if getattr(e, "filename", None) and e.strerror:  # "<file>: No such file or directory", not "[Errno 2] ..."
            print(f"po4ao: error: {e.filename}: {e.strerror}", file=sys.stderr)
        else:  # po4ao's own OSError(errno, "<file>: could not write ...") reads best without "[Errno N]"
            print(f"po4ao: error: {e.strerror or e}", file=sys.stderr)
        return 2
    except PipelineError as e:
        print(f"po4ao: plant error: {e}", file=sys.stderr)
        return 1
    except (ValueError, RuntimeError, MemoryError) as e:  # ValueError: bad input (2); the others: a failure (1)
        origin = _plant_origin(e, args)
        first = str(e).splitlines()[0] if str(e) else ""
        if origin is None:
            print(f"po4ao: error: {first or type(e).__name__}", file=sys.stderr)
            return 2 if isinstance(e, ValueError) else 1
        # a raising factory or plant: which backend, and what it raised; a ValueError is bad input only
        # from a factory (its options), from a running plant it is a failure
        code = 2 if isinstance(e, ValueError) and "factory" in origin else 1
        print(
            f"po4ao: {'plant error' if code == 1 else 'error'}: {origin} raised {type(e).__name__}"
            + (f": {first}" if first else ""),
            file=sys.stderr,
        )
        return code
    except KeyboardInterrupt:
        print("po4ao: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a plugin's own bug (TypeError, KeyError, ...): name the backend and where
        origin = _plant_origin(e, args)
        if origin is None:
            raise
        tb = e.__traceback__
        while tb.tb_next is not None:
            tb = tb.tb_next
        print(
            f"po4ao: plant error: {origin} raised {type(e).__name__}: {e} "
            f"(at {tb.tb_frame.f_code.co_filename}:{tb.tb_lineno})",
            file=sys.stderr,
        )
        return 1
