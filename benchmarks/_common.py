"""What the benchmark scripts share; imported by ``speed/*.py`` and ``studies/*.py`` (no script imports another).

Two groups:

- running po4ao and reporting (studies): :func:`commit`, :func:`child_json`, :func:`po4ao`
  (``po4ao ARGS --json`` in a subprocess), :func:`ms` (mean ± sample std), and
  :func:`machine_summary` (CPU model and its vector flags, for the records run_all writes);
- the timed control step (``speed/forward_backends.py``, ``speed/latency_history.py``): the
  ghost-like grid and a policy on it, :class:`ControlStep`, percentiles, and :func:`machine`.

torch and numpy are imported inside the functions that need them, so the studies (which run
po4ao in subprocesses) do not pay for them.  A script finds this module with::

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/
    import _common
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

HERE = Path(__file__).resolve().parent


def commit() -> str:
    """The repository's short HEAD commit (for the tables' stamps)."""
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
    ).stdout.strip()


def child_json(cmd: list[str]) -> dict:
    """Run ``cmd`` (one thread); its last stdout line, parsed, or exit with the end of its stderr."""
    p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def po4ao(*args) -> dict:
    """``po4ao ARGS --json`` in a subprocess (one thread); its last stdout line, parsed."""
    return child_json([sys.executable, "-m", "po4ao.cli", *map(str, args), "--json"])


def ms(values) -> str:
    """``"mean ± sample std"`` of the finite values (``"n/a"`` without any)."""
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "n/a"
    m = sum(v) / len(v)
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return f"{m:.3f} ± {sd:.3f}"


def machine_summary() -> str:
    """``"<CPU model>, N cores, <vector flags>"`` from /proc/cpuinfo (``platform`` elsewhere)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            if key.strip() == "model name":
                model = val.strip()
            elif key.strip() == "flags":
                flags = set(val.split())
    except OSError:
        pass
    wanted = ["avx2", "avx512f", "avx512_bf16", "amx_bf16"]
    have = [f for f in wanted if f in flags]
    return f"{model}, {os.cpu_count()} cores, " + ("+".join(have) if have else "no AVX2")


# ------------------------------------------------------------------------------ the timed control step
def grid_and_projector(scenario: str):
    """The scenario's actuator grid and its modal projector (embedded simulator's calibration)."""
    from po4ao.sim import AOSystem, get_scenario

    sc = get_scenario(scenario)
    grid = AOSystem(sc).grid
    return grid, grid.projector(sc.control.n_modes)


def make_policy(grid, projector, k: int, filters: int, seed: int = 0, init: str = "last"):
    """A policy with realistic scales whose last layer is not zero (the untrained one's is).

    Parameters
    ----------
    init : {"last", "all"}
        ``"last"``: only the last layer's weights drawn, N(0, 0.01); ``"all"``: every layer
        uniform in +-1/sqrt(fan-in), biases N(0, 0.01), the last layer's weights then x 0.1.
    """
    import torch

    from po4ao.learning.models import Policy

    pol = Policy(grid.mask, k, projector, filters, 0.2, 0.3)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if init == "all":
            for conv in (pol.conv1, pol.conv2, pol.conv3):
                bound = 1.0 / (conv.in_channels * 9) ** 0.5
                conv.weight.uniform_(-bound, bound, generator=g)
                conv.bias.normal_(0, 0.01, generator=g)
            pol.conv3.weight.mul_(0.1)
        elif init == "last":
            pol.conv3.weight.normal_(0, 0.01, generator=g)
        else:
            raise ValueError(f"init {init!r}: expected 'last' or 'all'")
    pol.set_scales(0.05, 0.02)
    return pol


class ControlStep:
    """One controller with its own history, command integrator and host command buffer, timed.

    :meth:`frame` runs one frame in the order of :class:`po4ao.loop.ControlLoop` and records
    ``ns[i] = (critical path, after-write)`` in ns::

        measurement o_t available                                   ─┐
        history.push_action(a_{t-1}); history.push_obs(o_t)          │ critical path
        a_t = controller.act(history)                                │
        v_t = clip(l v_{t-1} + a_t); copy to a host command buffer  ─┘
        controller.after_write(history, a_t)                        ── after-write

    Parameters
    ----------
    ctrl : PolicyController
    grid : the actuator grid
    k : int
        History length.
    first_obs : torch.Tensor
        The observation the history starts from.
    frames : int
        Frames recorded.
    after_write : bool
        False: never call ``ctrl.after_write`` (the loop before the precompute).
    name : str
        The variant's name in a side-by-side comparison.
    """

    def __init__(
        self, ctrl, grid, k: int, first_obs: torch.Tensor, frames: int, after_write: bool = True, name: str = ""
    ):
        import numpy as np
        import torch

        from po4ao.control.history import CommandIntegrator, History

        self.name, self.ctrl = name, ctrl
        self.after_write = ctrl.after_write if after_write else (lambda history, action: None)
        self.hist = History(1, grid.shape, k)
        self.hist.reset(first_obs)
        self.cmd = CommandIntegrator(grid.mask, 1, 0.99)
        self.host = torch.zeros((1,) + tuple(grid.shape))
        self.a = None
        self.ns = np.zeros((frames, 2), dtype=np.int64)  # critical path, after-write

    def frame(self, i: int, obs: torch.Tensor, record: bool) -> torch.Tensor:
        """Frame ``i`` with measurement ``obs``; its times are kept if ``record``; returns a_t."""
        pc = time.perf_counter_ns
        t0 = pc()  # the measurement o_t is available
        if self.a is not None:
            self.hist.push_action(self.a)
            self.hist.push_obs(obs)
        a = self.ctrl.act(self.hist)
        self.host.copy_(self.cmd.update(a))
        t1 = pc()  # the command is written
        self.after_write(self.hist, a)
        t2 = pc()
        self.a = a.clone()  # what the loop keeps (the controller's buffer is reused)
        if record:
            self.ns[i] = (t1 - t0, t2 - t1)
        return self.a


def percentiles_us(x_ns) -> dict:
    """p50, p99, p99.9 and mean of durations in ns, in µs."""
    import numpy as np

    x = np.asarray(x_ns, dtype=np.float64) / 1e3
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "p999": float(np.percentile(x, 99.9)),
        "mean": float(x.mean()),
    }


def machine(load_before, t0: float) -> dict:
    """The run's conditions for the JSON line: threads, load average before and now, wall time since
    ``t0`` (``time.perf_counter()``), processor, cores, torch version, date."""
    import torch

    return {
        "threads": torch.get_num_threads(),
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "wall_s": time.perf_counter() - t0,
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
