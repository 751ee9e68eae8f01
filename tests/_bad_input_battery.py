"""Bad-input and fault battery (issue 10's target): every bad input one clear line, nothing lost, nothing silent.

Runs each case on the ``tiny`` scenario — a ``po4ao`` command line in a subprocess, or a
library call in a child process — and classifies it:

``clear``      the error expected: exit status as documented (2 bad input, 1 runtime failure,
               130 interrupted), exactly one ``po4ao...: error`` line naming the field, flag or
               file (the case's needles), no traceback; for library calls the documented
               exception type, its message naming what is wrong
``edge_ok``    a case whose correct behaviour is to work (``--overwrite``, a torn metrics line,
               a corrupt cache recomputed, Ctrl-C leaving a resumable directory, ...), checked
``traceback``  a raw traceback (or an internal exception type escaping a library call)
``unclear``    an error, but the wrong exit status, several lines, or not naming what is wrong
``silent``     a bad input accepted silently, a wrong result, or a hang
``data_lost``  a run directory changed by a command that failed (or lost what it held)

The test suite's slow tier runs every case as its own test
(``tests/test_acceptance_bad_input.py``, ``pytest -m slow -k resume`` for a subset); the
table of all of them::

    python tests/_bad_input_battery.py            # table + summary line
    python tests/_bad_input_battery.py --json     # ... and a JSON object as the last stdout line
    python tests/_bad_input_battery.py -k resume  # only cases whose name contains "resume"
    python tests/_bad_input_battery.py -j 2       # two cases at a time (default 2)

The exit status is 0 when every case is ``clear`` or ``edge_ok``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve()
CLASSES = ("clear", "edge_ok", "traceback", "unclear", "silent", "data_lost")
GOOD = ("clear", "edge_ok")

SMALL = [
    "rl.warmup_episodes=2",
    "replay.warmup_buffer_episodes=2",
    "rl.episode_length=60",
    "mdp.n_history=2",
    "nn.filters=8",
    "nn.ensemble_size=2",
    "training.batch_size=8",
    "training.warmup_dynamics_steps=10",
    "training.warmup_policy_steps=5",
    "training.dynamics_steps=3",
    "training.policy_steps=2",
    "integrator.scan_frames=100",
]
CLI_SMALL = [a for kv in SMALL for a in ("--set", kv)]
SMALL_KW = {
    kv.split("=")[0]: float(kv.split("=")[1]) if "." in kv.split("=")[1] else int(kv.split("=")[1]) for kv in SMALL
}

INT = ["integrator", "--scenario", "tiny", "--frames", "50"]
RUN = ["run", "--scenario", "tiny", "--out", "{tmp}/r", "--episodes", "1", "--checkpoint-every", "1", *CLI_SMALL]
RESUME = ["run", "--resume", "{run}", "--episodes", "2"]


# =============================================================================== cases
@dataclass
class Case:
    name: str
    group: str
    kind: str = "cli"  # cli | lib | signal
    args: list = field(default_factory=list)
    expect: str = "error"  # error | ok
    code: int = 2
    needles: tuple = ()
    setup: object = None  # setup(ctx)
    check: object = None  # check(ctx, proc) -> None or what is wrong (ok cases; error cases: extra checks)
    preserve: bool = False  # the run copy must not change
    run: bool = False  # the case needs a copy of the base run at ctx.run
    timeout: float = 120.0
    exc: tuple = ()  # lib: acceptable exception class names
    signal_at: str = ""  # signal: stderr text at which SIGINT is sent


CASES: list[Case] = []


def E(name, group, args, needles=(), code=2, **kw):
    """A bad input: a clear error expected."""
    CASES.append(Case(name, group, args=list(args), needles=tuple(needles), code=code, **kw))


def OK(name, group, args, check=None, code=0, **kw):
    """A correct edge behaviour expected."""
    CASES.append(Case(name, group, args=list(args), expect="ok", code=code, check=check, **kw))


def LIB(name, group, exc=("ValueError",), needles=(), expect="error"):
    CASES.append(
        Case(name, group, kind="lib", expect=expect, exc=tuple(exc), needles=tuple(needles), args=[name], code=0)
    )


# ------------------------------------------------------------------------- setup helpers
class Ctx:
    def __init__(self, tmp: Path, base: Path | None):
        self.tmp = tmp
        self.base = base
        self.run = tmp / "run"
        self.held = []

    def fmt(self, args):
        return [str(a).format(tmp=self.tmp, run=self.run, base=self.base) for a in args]


def _edit_config(old, new):
    def f(c):
        p = c.run / "config.toml"
        t = p.read_text()
        assert old in t, (old, "not in config.toml")
        p.write_text(t.replace(old, new, 1))

    return f


def _write(rel, data):
    def f(c):
        p = c.tmp / rel if not rel.startswith("run/") else c.run / rel[4:]
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())

    return f


def _truncate_ck(c):
    p = c.run / "checkpoint.pt"
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])


def _ck_edit(fn):
    def f(c):
        import torch

        p = c.run / "checkpoint.pt"
        d = torch.load(p, weights_only=True)
        d = fn(d)
        torch.save(d, p)

    return f


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(c):
    import torch

    torch.save({"version": 2, "payload": _Evil(c.tmp / "pwned")}, c.run / "checkpoint.pt")


def _not_pwned(c, p):
    return "code ran from the crafted checkpoint" if (c.tmp / "pwned").exists() else None


def _del_key(*path):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
        return d

    return fn


def _set_key(value, *path):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        return d

    return fn


def _nan_policy(d):
    w = d["trainer"]["policy"]
    k = next(k for k, v in w.items() if "weight" in k and v.is_floating_point())
    w[k] = w[k].clone().fill_(float("nan"))
    return d


def _lock(c):
    from po4ao.runs import RunDir

    rd = RunDir(c.run, create=False)
    rd.lock("the battery holding it")
    c.held.append(rd)


def _rows(c, d="run"):
    p = (c.run if d == "run" else c.tmp / d) / "metrics.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def _resumed_to(n):
    def check(c, p):
        eps = [r["episode"] for r in _rows(c)]
        return None if eps == list(range(n)) else f"metrics episodes {eps}, expected 0..{n - 1}"

    return check


def _last_json(p):
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except Exception:
        return None


def _not_created(*names):
    def check(c, p):
        made = [n for n in names if (c.tmp / n).exists()]
        return f"created {made}" if made else None

    return check


def _bench_file(c):
    import numpy as np

    from po4ao.rtc.bench import write_bench

    write_bench(
        c.tmp / "bench.toml",
        residual="absent_residual",
        dm="absent_dm",
        directory=str(c.tmp),
        mask=np.ones((4, 4), bool),
    )


# ------------------------------------------------------------------------- integrator
E("int-gain-negative", "integrator", INT + ["--gain", "-1"], ["--gain"])
E("int-gain-nan", "integrator", INT + ["--gain", "nan"], ["--gain"])
E("int-gain-inf", "integrator", INT + ["--gain", "inf"], ["--gain"])
E("int-gain-text", "integrator", INT + ["--gain", "abc"], ["--gain"])
E("int-leak-zero", "integrator", INT + ["--leak", "0"], ["--leak"])
E("int-leak-above-1", "integrator", INT + ["--leak", "1.5"], ["--leak"])
E("int-leak-nan", "integrator", INT + ["--leak", "nan"], ["--leak"])
E("int-frames-zero", "integrator", INT + ["--frames", "0"], ["--frames"])
E("int-frames-negative", "integrator", INT + ["--frames", "-5"], ["--frames"])
E("int-frames-1e12", "integrator", INT + ["--frames", "1e12"], ["--frames"])
E("int-frames-2**63", "integrator", INT + ["--frames", str(2**63)], ["--frames"])
E("int-frames-fraction", "integrator", INT + ["--frames", "3.5"], ["--frames"])
E("int-scan-frames-zero", "integrator", INT + ["--tune-gain", "--scan-frames", "0"], ["--scan-frames"])
E("int-gain-and-tune-gain", "integrator", INT + ["--gain", "0.3", "--tune-gain"], ["--tune-gain"])
E("int-scenario-unknown", "integrator", ["integrator", "--scenario", "nope", "--frames", "50"], ["scenario", "nope"])
E("int-extra-delay-negative", "integrator", INT + ["--extra-delay", "-1"], ["--extra-delay"])
E(
    "int-tune-gain-all-diverge",
    "integrator",
    INT + ["--tune-gain", "--extra-delay", "100", "--scan-frames", "200"],
    ["no gain", "closes"],
    code=1,
)
E("int-seed-negative", "integrator", INT + ["--seed", "-1"], ["--seed"])
E("int-seed-1e20", "integrator", INT + ["--seed", "1e20"], ["--seed"])
E("int-threads-negative", "integrator", INT + ["--threads", "-1"], ["--threads"])
E("int-device-cuda", "integrator", INT + ["--device", "cuda"], ["CUDA"])
E("int-device-bogus", "integrator", INT + ["--device", "tpu"], ["tpu"])
E("int-backend-unknown", "integrator", INT + ["--backend", "nope"], ["nope"])
E("int-backend-no-module", "integrator", INT + ["--backend", "no_such_module:Plant"], ["no_such_module"])
E("int-backend-no-attribute", "integrator", INT + ["--backend", "po4ao.sim.system:NoSuch"], ["NoSuch"])
E("int-bench-with-embedded", "integrator", INT + ["--bench", "{tmp}/bench.toml"], ["bench"])
E("int-rtc-without-bench", "integrator", INT + ["--backend", "rtc"], ["--bench"])
E("int-rtc-missing-bench", "integrator", INT + ["--backend", "rtc", "--bench", "{tmp}/nope.toml"], ["nope.toml"])
E("int-unknown-flag", "integrator", INT + ["--gian", "0.3"], ["--gian"])


def _not_closed(c, p):
    s = _last_json(p)
    if not s or s.get("loop_closed") is not False:
        return f"loop_closed is not false in the JSON summary: {s}"
    return None if "did not close" in p.stderr else "no warning that the loop did not close"


OK(
    "int-gain-1e9-reported-not-closed",
    "integrator",
    ["integrator", "--scenario", "tiny", "--frames", "300", "--gain", "1e9", "--json"],
    _not_closed,
)

# ------------------------------------------------------------------------- scenario --set, every section
for name, kv, needles in [
    ("set-telescope-wrong-type", 'telescope.diameter_m="big"', ["telescope.diameter_m"]),
    ("set-telescope-out-of-range", "telescope.obstruction=0.95", ["telescope.obstruction"]),
    ("set-atmosphere-nan", "atmosphere.r0_m=nan", ["atmosphere.r0_m"]),
    ("set-atmosphere-inf", "atmosphere.wind_scale=inf", ["atmosphere.wind_scale"]),
    ("set-atmosphere-1e400", "atmosphere.wind_scale=1e400", ["atmosphere.wind_scale"]),
    ("set-atmosphere-fractions-sum", "atmosphere.cn2_fractions=[0.5, 0.6]", ["atmosphere.cn2_fractions"]),
    ("set-atmosphere-layers-mismatch", "atmosphere.wind_speed_mps=[1.0]", ["atmosphere.wind_speed_mps"]),
    ("set-atmosphere-bool-as-int", "atmosphere.enabled=1", ["atmosphere.enabled"]),
    ("set-dm-fraction", "dm.n_act=8.5", ["dm.n_act"]),
    ("set-dm-too-small", "dm.n_act=2", ["dm.n_act"]),
    ("set-dm-coupling", "dm.coupling=1.5", ["dm.coupling"]),
    ("set-wfs-literal", 'wfs.kind="foo"', ["wfs.kind"]),
    ("set-wfs-pyramid-on-embedded", 'wfs.kind="pyramid"', ["wfs.kind"]),
    ("set-wfs-photons-zero", "wfs.photons_per_frame=0", ["wfs.photons_per_frame"]),
    ("set-loop-delay-zero", "loop.delay_frames=0", ["loop.delay_frames"]),
    ("set-loop-delay-1e9", "loop.extra_delay_frames=1000000000", ["loop.extra_delay_frames"]),
    ("set-loop-rate-bool", "loop.frame_rate_hz=true", ["loop.frame_rate_hz"]),
    ("set-control-modes-zero", "control.n_modes=0", ["control.n_modes"]),
    ("set-control-modes-too-many", "control.n_modes=100000", ["control.n_modes"]),
    ("set-science-negative", "science.wavelength_nm=-1", ["science.wavelength_nm"]),
    ("set-cascade-absent", "cascade.n_act=5", ["cascade", "not set"]),
    ("set-unknown-key", "dm.nope=1", ["dm.nope"]),
    ("set-unknown-section", "nosuch.x=1", ["nosuch", "valid sections: atmosphere"]),
    ("set-no-equals", "dm.n_act", ["dm.n_act"]),
    ("set-bad-toml-quoting", 'wfs.kind="shack-hartmann', ["wfs.kind"]),
    ("set-empty-value", "dm.n_act=", ["dm.n_act"]),
    ("set-po4ao-key-on-integrator", "integrator.gain=0.3", ["integrator", "valid sections"]),
    ("set-top-level-wrong-type", "name=5", ["name"]),
]:
    E(name, "set", INT + ["--set", kv], needles)

# ------------------------------------------------------------------------- run: flags and --set (PO4AO sections)
for name, extra, needles, code in [
    ("run-checkpoint-every-zero", ["--checkpoint-every", "0"], ["--checkpoint-every"], 2),
    ("run-checkpoint-every-negative", ["--checkpoint-every", "-3"], ["--checkpoint-every"], 2),
    ("run-threads-negative", ["--threads", "-1"], ["--threads"], 2),
    ("run-seed-1e20", ["--seed", "1e20"], ["--seed"], 2),
    ("run-seed-2**70", ["--seed", str(2**70)], ["--seed"], 2),
    ("run-episodes-negative", ["--episodes", "-1"], ["--episodes"], 2),
    ("run-episodes-text", ["--episodes", "ten"], ["--episodes"], 2),
    ("run-device-cuda", ["--device", "cuda"], ["device.inference", "CUDA"], 2),
    ("run-device-bogus", ["--device", "tpu"], ["device.inference", "tpu"], 2),
    ("run-train-device-cuda", ["--train-device", "cuda"], ["device.training", "CUDA"], 2),
    ("run-gain-nan", ["--set", "integrator.gain=nan"], ["integrator.gain"], 2),
    ("run-gain-negative", ["--set", "integrator.gain=-1"], ["integrator.gain"], 2),
    ("run-gain-1e400", ["--set", "integrator.gain=1e400"], ["integrator.gain"], 2),
    ("run-gain-1e9-no-baseline", ["--set", "integrator.gain=1e9"], ["does not close the loop"], 1),
    ("run-leak-zero", ["--set", "integrator.leak=0"], ["integrator.leak"], 2),
    ("run-scan-frames-small", ["--set", "integrator.scan_frames=10"], ["integrator.scan_frames"], 2),
    ("run-episode-length-short", ["--set", "rl.episode_length=5"], ["rl.episode_length"], 2),
    ("run-episode-length-1e9", ["--set", "rl.episode_length=1000000000"], ["rl.episode_length"], 2),
    ("run-warmup-zero", ["--set", "rl.warmup_episodes=0"], ["rl.warmup_episodes"], 2),
    ("run-episodes-fraction", ["--set", "rl.episodes=1.5"], ["rl.episodes"], 2),
    ("run-unknown-key", ["--set", "rl.nope=1"], ["rl.nope"], 2),
    ("run-history-too-long", ["--set", "mdp.n_history=100"], ["mdp.n_history"], 2),
    ("run-horizon-zero", ["--set", "mdp.horizon=0"], ["mdp.horizon"], 2),
    ("run-batch-size-zero", ["--set", "training.batch_size=0"], ["training.batch_size"], 2),
    ("run-lr-zero", ["--set", "training.lr_policy=0"], ["training.lr_policy"], 2),
    ("run-replay-fraction", ["--set", "replay.warmup_fraction=2"], ["replay.warmup_fraction"], 2),
    ("run-replay-1e8-episodes", ["--set", "replay.replay_episodes=100000000"], ["replay.replay_episodes"], 2),
    ("run-filters-text", ["--set", "nn.filters=abc"], ["nn.filters"], 2),
    ("run-rollout-literal", ["--set", 'nn.rollout="bad"'], ["nn.rollout"], 2),
    ("run-prefixed-po4ao", ["--set", "po4ao.nn.filters=0"], ["nn.filters"], 2),
    ("run-prefixed-scenario", ["--set", "scenario.dm.n_act=2"], ["dm.n_act"], 2),
    ("run-device-threads", ["--set", "device.threads=-1"], ["device.threads"], 2),
    ("run-realtime-mode", ["--set", 'realtime.mode="fast"'], ["realtime.mode"], 2),
    ("run-realtime-bad-quoting", ["--set", 'realtime.mode="thread'], ["realtime.mode"], 2),
    ("run-guard-factor", ["--set", "realtime.guard_factor=1"], ["realtime.guard_factor"], 2),
    ("run-unknown-section", ["--set", "no_section.key=1"], ["no_section", "valid sections: device"], 2),
    ("run-preset-and-config", ["--preset", "cpu", "--config", "{tmp}/x.toml"], ["--config"], 2),
    ("run-preset-bogus", ["--preset", "fast"], ["--preset"], 2),
    ("run-parallel-bogus", ["--parallel", "gpu"], ["--parallel"], 2),
    ("run-realtime-negative", ["--realtime", "-5"], ["--realtime"], 2),
    ("run-realtime-nan", ["--realtime", "nan"], ["--realtime"], 2),
    ("run-compile-bogus", ["--compile", "jit"], ["--compile"], 2),
    ("run-backend-unknown", ["--backend", "nope"], ["nope"], 2),
    ("run-backend-no-module", ["--backend", "no_such_module:Plant"], ["no_such_module"], 2),
    ("run-rtc-without-bench", ["--backend", "rtc"], ["bench"], 2),
    ("run-bench-with-embedded", ["--bench", "{tmp}/bench.toml"], ["bench"], 2),
    ("run-scenario-unknown", ["--scenario", "nope"], ["scenario", "nope"], 2),
    ("run-extra-delay-negative", ["--extra-delay", "-1"], ["--extra-delay"], 2),
]:
    E(
        name,
        "run",
        RUN + extra,
        needles,
        code=code,
        check=lambda c, p: "a checkpoint was written" if (c.tmp / "r" / "checkpoint.pt").exists() else None,
    )


# ------------------------------------------------------------------------- --config files
def _cfg_from_base(c, seed=None):
    t = (c.run / "config.toml").read_text()
    (c.tmp / "c.toml").write_text(t.replace("seed = 0", seed, 1) if seed else t)


CFG = ["run", "--config", "{tmp}/c.toml", "--out", "{tmp}/r"]
E("cfg-missing", "config", ["run", "--config", "{tmp}/nope.toml", "--out", "{tmp}/r"], ["nope.toml", "not found"])
E("cfg-directory", "config", ["run", "--config", "{tmp}", "--out", "{tmp}/r"], ["directory"])
E("cfg-not-utf8", "config", CFG, ["c.toml", "UTF-8"], setup=_write("c.toml", b"\xff\xfe[run]\n"))
E("cfg-invalid-toml", "config", CFG, ["c.toml", "TOML"], setup=_write("c.toml", "[run\nseed = 1\n"))
E("cfg-binary-garbage", "config", CFG, ["c.toml"], setup=_write("c.toml", bytes(range(256))))
E("cfg-unknown-section", "config", CFG, ["nope", "c.toml"], setup=_write("c.toml", "[nope]\nx = 1\n"))
E("cfg-unknown-key", "config", CFG, ["po4ao.rl.nope", "c.toml"], setup=_write("c.toml", "[po4ao.rl]\nnope = 1\n"))
E(
    "cfg-wrong-type",
    "config",
    CFG,
    ["po4ao.rl.episodes", "c.toml"],
    setup=_write("c.toml", '[po4ao.rl]\nepisodes = "ten"\n'),
)
E(
    "cfg-checkpoint-every-zero",
    "config",
    CFG,
    ["run.checkpoint_every", "c.toml"],
    setup=_write("c.toml", "[run]\ncheckpoint_every = 0\n"),
)
E(
    "cfg-scenario-wrong-type",
    "config",
    CFG,
    ["scenario.dm.n_act", "c.toml"],
    setup=_write("c.toml", '[scenario.dm]\nn_act = "8"\n'),
)
E(
    "cfg-gain-nan",
    "config",
    CFG,
    ["po4ao.integrator.gain", "c.toml"],
    setup=_write("c.toml", "[po4ao.integrator]\ngain = nan\n"),
)
E("cfg-seed-negative", "config", CFG, ["run.seed", "c.toml"], run=True, setup=lambda c: _cfg_from_base(c, "seed = -1"))
E(
    "cfg-seed-huge",
    "config",
    CFG,
    ["run.seed", "c.toml"],
    run=True,
    setup=lambda c: _cfg_from_base(c, "seed = 9223372036854775807"),
)
E("cfg-backend-empty", "config", CFG, ["run.backend", "c.toml"], setup=_write("c.toml", '[run]\nbackend = ""\n'))
E("cfg-section-not-table", "config", CFG, ["run", "c.toml"], setup=_write("c.toml", "run = 3\n"))


OK(
    "cfg-a-runs-config-toml",
    "config",
    CFG + ["--episodes", "1", "--json"],
    lambda c, p: None if (_last_json(p) or {}).get("episodes") == 3 else f"summary {_last_json(p)}",
    setup=_cfg_from_base,
    run=True,
)

# ------------------------------------------------------------------------- run directories
E(
    "dir-out-holds-a-run",
    "rundir",
    ["run", "--scenario", "tiny", "--out", "{run}", *CLI_SMALL, "--episodes", "1"],
    ["already holds a run", "--overwrite"],
    run=True,
    preserve=True,
)
E(
    "dir-out-is-a-file",
    "rundir",
    ["run", "--scenario", "tiny", "--out", "{tmp}/afile", *CLI_SMALL],
    ["afile", "not a directory"],
    setup=_write("afile", "keep me"),
)
E(
    "dir-out-under-a-file",
    "rundir",
    ["run", "--scenario", "tiny", "--out", "{tmp}/afile/sub", *CLI_SMALL],
    ["afile"],
    setup=_write("afile", "keep me"),
)


def _foreign_kept(c, p):
    if (c.tmp / "r" / "notes.txt").read_text() != "mine":
        return "notes.txt changed"
    return None if (c.tmp / "r" / "checkpoint.pt").exists() else "no checkpoint written"


OK("dir-out-with-foreign-files", "rundir", RUN, _foreign_kept, setup=_write("r/notes.txt", "mine"))


def _overwritten(c, p):
    if (c.run / "notes.txt").read_text() != "mine":
        return "notes.txt removed by --overwrite"
    s = _last_json(p) or {}
    return None if s.get("seed") == 3 and [r["episode"] for r in _rows(c)] == [0, 1, 2] else f"summary {s}"


OK(
    "dir-overwrite",
    "rundir",
    [
        "run",
        "--scenario",
        "tiny",
        "--out",
        "{run}",
        "--overwrite",
        "--seed",
        "3",
        *CLI_SMALL,
        "--episodes",
        "1",
        "--json",
    ],
    _overwritten,
    run=True,
    setup=_write("run/notes.txt", "mine"),
)
E("dir-resume-missing", "rundir", ["run", "--resume", "{tmp}/nope"], ["nope"], check=_not_created("nope"))
E(
    "dir-resume-a-file",
    "rundir",
    ["run", "--resume", "{tmp}/afile"],
    ["afile: is not a directory"],
    setup=_write("afile", "x"),
)
E(
    "dir-resume-empty-dir",
    "rundir",
    ["run", "--resume", "{tmp}/empty"],
    ["config.toml"],
    setup=lambda c: (c.tmp / "empty").mkdir(),
)
E("dir-resume-with-seed", "rundir", RESUME + ["--seed", "3"], ["--seed", "--resume"], run=True, preserve=True)
E(
    "dir-resume-with-set",
    "rundir",
    RESUME + ["--set", "atmosphere.wind_scale=2.0"],
    ["--set", "--resume"],
    run=True,
    preserve=True,
)
E("dir-resume-with-scenario", "rundir", RESUME + ["--scenario", "ghost-like"], ["--scenario"], run=True, preserve=True)
E("dir-resume-and-overwrite", "rundir", RESUME + ["--overwrite"], ["--overwrite"], run=True, preserve=True)
E(
    "dir-resume-below-done",
    "rundir",
    ["run", "--resume", "{run}", "--episodes", "0"],
    ["rl.episodes", "nothing was changed"],
    run=True,
    preserve=True,
)
E("dir-resume-locked", "rundir", RESUME, ["in use by PID", "battery"], run=True, preserve=True, setup=_lock)
E(
    "dir-resume-config-deleted",
    "rundir",
    RESUME,
    ["config.toml"],
    run=True,
    preserve=True,
    setup=lambda c: (c.run / "config.toml").unlink(),
)
E(
    "dir-resume-config-invalid-value",
    "rundir",
    RESUME,
    ["run.checkpoint_every", "config.toml"],
    run=True,
    preserve=True,
    setup=_edit_config("checkpoint_every = 1", "checkpoint_every = 0"),
)
E(
    "dir-resume-config-invalid-toml",
    "rundir",
    RESUME,
    ["config.toml", "TOML"],
    run=True,
    preserve=True,
    setup=_edit_config("[run]", "[run"),
)
E(
    "dir-resume-config-unknown-key",
    "rundir",
    RESUME,
    ["run.sede", "config.toml"],
    run=True,
    preserve=True,
    setup=_edit_config("seed = 0", "sede = 0"),
)
E(
    "dir-resume-config-not-utf8",
    "rundir",
    RESUME,
    ["config.toml", "UTF-8"],
    run=True,
    preserve=True,
    setup=_write("run/config.toml", b"\xff\xfe not utf-8"),
)
E(
    "dir-resume-config-history-changed",
    "rundir",
    RESUME,
    ["n_history", "checkpoint 2 vs run 3"],
    run=True,
    preserve=True,
    setup=_edit_config("n_history = 2", "n_history = 3"),
)
E(
    "dir-resume-config-delay-changed",
    "rundir",
    RESUME,
    ["plant_delay_frames"],
    run=True,
    preserve=True,
    setup=_edit_config("extra_delay_frames = 0", "extra_delay_frames = 2"),
)

# checkpoints
E("ck-truncated", "checkpoint", RESUME, ["checkpoint.pt", "corrupt"], run=True, preserve=True, setup=_truncate_ck)
E(
    "ck-garbage",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "corrupt"],
    run=True,
    preserve=True,
    setup=_write("run/checkpoint.pt", os.urandom(4096)),
)
E(
    "ck-empty-file",
    "checkpoint",
    RESUME,
    ["checkpoint.pt"],
    run=True,
    preserve=True,
    setup=_write("run/checkpoint.pt", b""),
)
E(
    "ck-crafted-pickle",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "unsafe"],
    run=True,
    preserve=True,
    setup=_crafted,
    check=_not_pwned,
)
E(
    "ck-missing-loop",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "'loop'"],
    run=True,
    preserve=True,
    setup=_ck_edit(_del_key("loop")),
)
E(
    "ck-missing-trainer",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "'trainer'"],
    run=True,
    preserve=True,
    setup=_ck_edit(_del_key("trainer")),
)
E(
    "ck-nan-weights",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "non-finite"],
    run=True,
    preserve=True,
    setup=_ck_edit(_nan_policy),
)
E(
    "ck-not-a-dict",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "not a po4ao checkpoint"],
    run=True,
    preserve=True,
    setup=_ck_edit(lambda d: [1, 2, 3]),
)
E(
    "ck-other-version",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "version"],
    run=True,
    preserve=True,
    setup=_ck_edit(_set_key(99, "version")),
)
E(
    "ck-episode-wrong-type",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "episode"],
    run=True,
    preserve=True,
    setup=_ck_edit(_set_key("three", "episode")),
)
E(
    "ck-episode-negative",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "episode"],
    run=True,
    preserve=True,
    setup=_ck_edit(_set_key(-4, "episode")),
)
E(
    "ck-buffer-wrong-shape",
    "checkpoint",
    RESUME,
    ["checkpoint.pt", "buffer"],
    run=True,
    preserve=True,
    setup=_ck_edit(lambda d: _set_key(d["replay_buffer"]["obs"][..., :3].clone(), "replay_buffer", "obs")(d)),
)
E(
    "ck-a-directory",
    "checkpoint",
    RESUME,
    ["checkpoint.pt"],
    run=True,
    preserve=True,
    setup=lambda c: ((c.run / "checkpoint.pt").unlink(), (c.run / "checkpoint.pt").mkdir()),
)

# metrics and caches
OK(
    "metrics-torn-last-line",
    "rundir",
    RESUME,
    _resumed_to(4),
    run=True,
    setup=lambda c: open(c.run / "metrics.jsonl", "a").write('{"episode": 3, "phase": "po4a'),
)
E(
    "metrics-corrupt-line",
    "rundir",
    RESUME,
    ["metrics.jsonl", "line 2"],
    run=True,
    preserve=True,
    setup=lambda c: _write("run/metrics.jsonl", (c.run / "metrics.jsonl").read_text().replace("\n", "\nnot json\n", 1))(
        c
    ),
)
E(
    "metrics-not-utf8",
    "rundir",
    RESUME,
    ["metrics.jsonl"],
    run=True,
    preserve=True,
    setup=lambda c: _write("run/metrics.jsonl", b"\xff\xfe\n" + (c.run / "metrics.jsonl").read_bytes())(c),
)
E(
    "metrics-deleted",
    "rundir",
    RESUME,
    ["metrics.jsonl"],
    run=True,
    preserve=True,
    setup=lambda c: (c.run / "metrics.jsonl").unlink(),
)
E(
    "metrics-rows-missing",
    "rundir",
    RESUME,
    ["metrics.jsonl"],
    run=True,
    preserve=True,
    setup=lambda c: _write("run/metrics.jsonl", (c.run / "metrics.jsonl").read_text().split("\n", 1)[0] + "\n")(c),
)
OK(
    "cache-integrator-json-corrupt",
    "rundir",
    RESUME,
    _resumed_to(4),
    run=True,
    setup=_write("run/integrator.json", "{not json"),
)
OK(
    "cache-integrator-json-a-list",
    "rundir",
    RESUME,
    _resumed_to(4),
    run=True,
    setup=_write("run/integrator.json", "[]"),
)
OK(
    "cache-integrator-json-not-utf8",
    "rundir",
    RESUME,
    _resumed_to(4),
    run=True,
    setup=_write("run/integrator.json", b"\xff\xfe"),
)


def _short_ref(c):
    p = c.run / "integrator.json"
    d = json.loads(p.read_text())
    d["mean_obs_sq"] = d["mean_obs_sq"][:1]
    p.write_text(json.dumps(d))


OK(
    "cache-integrator-json-right-key-short",
    "rundir",
    ["run", "--resume", "{run}", "--json"],
    lambda c, p: _resumed_to(3)(c, p) or (None if (_last_json(p) or {}).get("ratio") else f"summary {_last_json(p)}"),
    run=True,
    setup=_short_ref,
)
OK(
    "dir-resume-a-finished-run",
    "rundir",
    ["run", "--resume", "{run}", "--json"],
    lambda c, p: (
        _resumed_to(3)(c, p) or (None if (_last_json(p) or {}).get("episodes") == 3 else f"summary {_last_json(p)}")
    ),
    run=True,
)
OK(
    "cache-gain-scan-json-corrupt",
    "rundir",
    RESUME,
    _resumed_to(4),
    run=True,
    setup=_write("run/gain_scan.json", "{not json"),
)
OK(
    "cache-stale-temporary",
    "rundir",
    RESUME,
    lambda c, p: _resumed_to(4)(c, p) or ("temporary left" if list(c.run.glob(".*.tmp")) else None),
    run=True,
    setup=_write("run/.checkpoint.pt.abc.tmp", b"half"),
)

# --pretrained
PRE = ["run", "--scenario", "tiny", "--out", "{tmp}/p", *CLI_SMALL, "--episodes", "1"]
E(
    "pre-missing",
    "pretrained",
    PRE + ["--pretrained", "{tmp}/nope"],
    ["nope"],
    check=_not_created("nope", "p/checkpoint.pt"),
)
E("pre-a-file", "pretrained", PRE + ["--pretrained", "{tmp}/afile"], ["afile"], setup=_write("afile", "x"))
E(
    "pre-no-checkpoint",
    "pretrained",
    PRE + ["--pretrained", "{tmp}/empty"],
    ["checkpoint"],
    setup=lambda c: (c.tmp / "empty").mkdir(),
)
E("pre-crafted", "pretrained", PRE + ["--pretrained", "{run}"], ["unsafe"], run=True, setup=_crafted, check=_not_pwned)
E(
    "pre-delay-mismatch",
    "pretrained",
    PRE + ["--pretrained", "{run}", "--extra-delay", "2"],
    ["plant_delay_frames"],
    run=True,
    preserve=True,
)
E(
    "pre-nan-weights",
    "pretrained",
    PRE + ["--pretrained", "{run}"],
    ["non-finite"],
    run=True,
    setup=_ck_edit(_nan_policy),
)
E(
    "pre-not-trained",
    "pretrained",
    PRE + ["--pretrained", "{run}"],
    ["warm-up"],
    run=True,
    setup=_ck_edit(_set_key(False, "trained")),
)
E(
    "pre-into-itself",
    "pretrained",
    ["run", "--scenario", "tiny", "--out", "{run}", "--pretrained", "{run}", *CLI_SMALL],
    ["already holds a run"],
    run=True,
    preserve=True,
)
E("pre-with-resume", "pretrained", RESUME + ["--pretrained", "{run}"], ["--pretrained"], run=True, preserve=True)


def _pretrained_run(c):
    p = _cli(
        [
            "run",
            "--scenario",
            "tiny",
            "--pretrained",
            str(c.run),
            "--out",
            str(c.tmp / "p"),
            *CLI_SMALL,
            "--episodes",
            "1",
            "--checkpoint-every",
            "1",
            "--json",
        ],
        300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    c.first = _last_json(p)


def _pretrained_resumed(c, p):
    s = _last_json(p) or {}
    eps = [r["episode"] for r in _rows(c, "p")]
    if eps != [2, 3]:
        return f"metrics episodes {eps}, expected [2, 3]"
    if s.get("warmup_episodes") != 0 or s.get("first_episode_ratio") != c.first.get("first_episode_ratio"):
        return (
            f"the resumed summary compares other episodes: warm-up {s.get('warmup_episodes')}, first-episode "
            f"ratio {s.get('first_episode_ratio')} (before the resume {c.first.get('first_episode_ratio')})"
        )
    return None


OK(
    "pre-run-then-resume",
    "pretrained",
    ["run", "--resume", "{tmp}/p", "--episodes", "2", "--json"],
    _pretrained_resumed,
    run=True,
    setup=_pretrained_run,
    timeout=300,
)
E(
    "pre-overwrite-itself",
    "pretrained",
    ["run", "--scenario", "tiny", "--out", "{run}", "--overwrite", "--pretrained", "{run}", *CLI_SMALL],
    ["pretrained", "itself"],
    run=True,
    preserve=True,
)
E(
    "dir-overwrite-with-bad-input",
    "rundir",
    ["run", "--scenario", "tiny", "--out", "{run}", "--overwrite", "--device", "tpu", *CLI_SMALL],
    ["device.inference"],
    run=True,
    preserve=True,
)

# export-onnx
E("onnx-missing", "export-onnx", ["export-onnx", "{tmp}/nope"], ["nope"], check=_not_created("nope"))
E("onnx-a-file", "export-onnx", ["export-onnx", "{tmp}/afile"], ["afile"], setup=_write("afile", "x"))
E(
    "onnx-no-config",
    "export-onnx",
    ["export-onnx", "{tmp}/empty"],
    ["config.toml"],
    setup=lambda c: (c.tmp / "empty").mkdir(),
)
E(
    "onnx-no-checkpoint",
    "export-onnx",
    ["export-onnx", "{run}"],
    ["checkpoint"],
    run=True,
    setup=lambda c: (c.run / "checkpoint.pt").unlink(),
)
E("onnx-truncated", "export-onnx", ["export-onnx", "{run}"], ["checkpoint.pt", "corrupt"], run=True, setup=_truncate_ck)
E("onnx-crafted", "export-onnx", ["export-onnx", "{run}"], ["unsafe"], run=True, setup=_crafted, check=_not_pwned)
E(
    "onnx-config-mismatch",
    "export-onnx",
    ["export-onnx", "{run}"],
    ["does not match"],
    run=True,
    setup=_edit_config("filters = 8", "filters = 16"),
)
E("onnx-no-policy", "export-onnx", ["export-onnx", "{run}"], ["policy"], run=True, setup=_ck_edit(_del_key("trainer")))
E(
    "onnx-policy-without-mask",
    "export-onnx",
    ["export-onnx", "{run}"],
    ["mask"],
    run=True,
    setup=_ck_edit(_del_key("trainer", "policy", "mask")),
)
E(
    "onnx-out-dir-missing",
    "export-onnx",
    ["export-onnx", "{run}", "--out", "{tmp}/nodir/p.onnx"],
    ["nodir/p.onnx: No such file"],
    run=True,
)
E(
    "onnx-out-is-a-directory",
    "export-onnx",
    ["export-onnx", "{run}", "--out", "{tmp}"],
    ["{tmp}: Is a directory"],
    run=True,
)
OK(
    "onnx-writes-the-policy",
    "export-onnx",
    ["export-onnx", "{run}", "--out", "{tmp}/p.onnx", "--json"],
    lambda c, p: None if (c.tmp / "p.onnx").stat().st_size > 1000 else "empty ONNX file",
    run=True,
)

# ------------------------------------------------------------------------- bench sim / train / latency
BSIM = ["bench", "sim", "--scenario", "tiny", "--frames", "100", "--batch", "2"]
E("bsim-batch-zero", "bench", BSIM + ["--batch", "0"], ["--batch"])
E("bsim-frames-zero", "bench", BSIM + ["--frames", "0"], ["--frames"])
E("bsim-scenario-unknown", "bench", ["bench", "sim", "--scenario", "nope"], ["nope"])
E("bsim-device-cuda", "bench", BSIM + ["--device", "cuda"], ["CUDA"])
E("bsim-backend-unknown", "bench", BSIM + ["--backend", "nope"], ["nope"])
E("bsim-set-out-of-range", "bench", BSIM + ["--set", "dm.n_act=2"], ["dm.n_act"])
BTR = ["bench", "train", "--scenario", "tiny", "--preset", "quick", "--steps", "1"]
E("btrain-steps-zero", "bench", BTR + ["--steps", "0"], ["--steps"])
E("btrain-preset-bogus", "bench", ["bench", "train", "--scenario", "tiny", "--preset", "fast"], ["fast"])
E("btrain-scenario-unknown", "bench", ["bench", "train", "--scenario", "nope", "--preset", "quick"], ["nope"])
E("btrain-device-cuda", "bench", BTR + ["--device", "cuda"], ["CUDA"])
E("btrain-threads-negative", "bench", BTR + ["--threads", "-1"], ["--threads"])
BLAT = ["bench", "latency", "--frames", "50", "--history", "4", "--filters", "4", "--train-steps", "0"]
E("blat-frames-zero", "bench", BLAT + ["--frames", "0"], ["--frames"])
E("blat-frames-negative", "bench", BLAT + ["--frames", "-10"], ["--frames"])
E("blat-history-zero", "bench", BLAT + ["--history", "0"], ["--history"])
E("blat-filters-zero", "bench", BLAT + ["--filters", "0"], ["--filters"])
E("blat-train-steps-negative", "bench", BLAT + ["--train-steps", "-1"], ["--train-steps"])
E("blat-device-cuda", "bench", BLAT + ["--device", "cuda"], ["CUDA"])
E("blat-threads-negative", "bench", BLAT + ["--threads", "-1"], ["--threads"])
E("blat-compile-bogus", "bench", BLAT + ["--compile", "jit"], ["--compile"])

# ------------------------------------------------------------------------- validate-sim --reduced
VAL = ["validate-sim", "--reduced", "--wfs", "sh", "--case", "baseline", "--frames", "50", "--scan-frames", "50"]
E("val-case-unknown", "validate", ["validate-sim", "--reduced", "--case", "nope"], ["nope"])
E("val-frames-zero", "validate", VAL + ["--frames", "0"], ["--frames"])
E("val-scan-frames-negative", "validate", VAL + ["--scan-frames", "-1"], ["--scan-frames"])
E("val-seed-negative", "validate", VAL + ["--seed", "-1"], ["--seed"])
E("val-set-out-of-range", "validate", VAL + ["--set", "dm.n_act=2"], ["dm.n_act"])
E("val-scenario-unknown", "validate", VAL + ["--scenario", "nope"], ["nope"])

# ------------------------------------------------------------------------- rtc check / selftest / bench-emulator
E("rtcc-bench-missing", "rtc", ["rtc", "check", "--bench", "{tmp}/nope.toml"], ["nope.toml"])
E("rtcc-bench-a-directory", "rtc", ["rtc", "check", "--bench", "{tmp}"], ["{tmp}"])
E(
    "rtcc-bench-invalid-toml",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/b.toml"],
    ["b.toml", "TOML"],
    setup=_write("b.toml", "[streams\n"),
)
E(
    "rtcc-bench-unknown-section",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/b.toml"],
    ["nope", "b.toml"],
    setup=_write("b.toml", "[nope]\nx = 1\n"),
)
E(
    "rtcc-bench-not-utf8",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/b.toml"],
    ["b.toml"],
    setup=_write("b.toml", b"\xff\xfe"),
)
E("rtcc-streams-absent", "rtc", ["rtc", "check", "--bench", "{tmp}/bench.toml"], ["absent_residual"], setup=_bench_file)
E("rtcc-no-bench", "rtc", ["rtc", "check"], ["--bench"])
E(
    "rtcc-poke-nan",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/bench.toml", "--poke", "nan"],
    ["--poke"],
    setup=_bench_file,
)
E(
    "rtcc-max-delay-negative",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/bench.toml", "--max-delay", "-1"],
    ["--max-delay"],
    setup=_bench_file,
)
E(
    "rtcc-cycles-zero",
    "rtc",
    ["rtc", "check", "--bench", "{tmp}/bench.toml", "--cycles", "0"],
    ["--cycles"],
    setup=_bench_file,
)
SELF = ["rtc", "selftest", "--frames", "50"]
E("rtcs-frames-zero", "rtc", SELF + ["--frames", "0"], ["--frames"])
E("rtcs-frames-negative", "rtc", SELF + ["--frames", "-5"], ["--frames"])
E("rtcs-scenario-unknown", "rtc", SELF + ["--scenario", "nope"], ["nope"])
E("rtcs-gain-nan", "rtc", SELF + ["--gain", "nan"], ["--gain"])
E("rtcs-set-out-of-range", "rtc", SELF + ["--set", "dm.n_act=2"], ["dm.n_act"])
E("rtcs-seed-negative", "rtc", SELF + ["--seed", "-1"], ["--seed"])
E("rtcs-spin-negative", "rtc", SELF + ["--spin-us", "-1"], ["--spin-us"])
E("rtcs-threads-negative", "rtc", SELF + ["--threads", "-1"], ["--threads"])
EMU = ["bench-emulator", "--scenario", "tiny", "--dir", "{tmp}", "--idle-timeout", "2", "--frames", "5"]
E("emu-frames-negative", "rtc", EMU + ["--frames", "-1"], ["--frames"], timeout=40)
E("emu-hz-negative", "rtc", EMU + ["--hz", "-1"], ["--hz"], timeout=40)
E("emu-hz-nan", "rtc", EMU + ["--hz", "nan"], ["--hz"], timeout=40)
E("emu-idle-timeout-negative", "rtc", EMU + ["--idle-timeout", "-1"], ["--idle-timeout"], timeout=40)
E("emu-scenario-unknown", "rtc", EMU + ["--scenario", "nope"], ["nope"], timeout=40)
E("emu-dir-missing", "rtc", EMU + ["--dir", "{tmp}/nodir"], ["nodir"], timeout=40)
E("emu-prefix-with-slash", "rtc", EMU + ["--prefix", "a/b"], ["--prefix"], timeout=40)
E("emu-spin-negative", "rtc", EMU + ["--spin-us", "-1"], ["--spin-us"], timeout=40)
E("emu-format-bogus", "rtc", EMU + ["--format", "fits"], ["--format"], timeout=40)
E("emu-set-out-of-range", "rtc", EMU + ["--set", "dm.n_act=2"], ["dm.n_act"], timeout=40)
E(
    "emu-write-bench-under-a-file",
    "rtc",
    EMU + ["--write-bench", "{tmp}/afile/b.toml"],
    ["--write-bench", "afile"],
    timeout=40,
    setup=_write("afile", "x"),
)


# ------------------------------------------------------------------------- signals
def _sig_resumable(phase_done):
    def check(c, p):
        out = c.tmp / "r"
        if not (out / "config.toml").is_file():
            return "no config.toml after the interrupt"
        if phase_done:
            from po4ao.runs import load_checkpoint_file

            ck = load_checkpoint_file(out / "checkpoint.pt")
            n = len(_rows(c, "r"))
            if ck["episode"] != n or n < 1:
                return f"checkpoint at episode {ck['episode']} but {n} metrics rows"
        return None if "--resume" in p.stderr else "no resume hint"

    return check


def _sig_resumable_or_untouched(c, p):
    """An interrupt before the first plant is built leaves nothing (and says to run the command again, with no
    resume hint); after it, the directory is resumable (config.toml and the hint)."""
    out = c.tmp / "r"
    if "before this run wrote anything" in p.stderr:
        if out.exists() and any(out.iterdir()):
            return f"says it wrote nothing but {out} holds {sorted(f.name for f in out.iterdir())}"
        return "a resume hint for a directory that holds nothing" if "--resume" in p.stderr else None
    return _sig_resumable(False)(c, p)


SIG = ["run", "--scenario", "tiny", "--out", "{tmp}/r", "--checkpoint-every", "50", *CLI_SMALL]
CASES.append(
    Case(
        "sig-int-in-po4ao-episodes",
        "signal",
        kind="signal",
        expect="ok",
        code=130,
        args=SIG + ["--episodes", "40"],
        signal_at="episode 3/",
        check=_sig_resumable(True),
    )
)
CASES.append(
    Case(
        "sig-int-in-gain-scan",
        "signal",
        kind="signal",
        expect="ok",
        code=130,
        args=SIG + ["--set", "integrator.scan_frames=20000"],
        signal_at="gain scan on",
        check=_sig_resumable_or_untouched,
    )
)
CASES.append(
    Case(
        "sig-int-in-thread-mode",
        "signal",
        kind="signal",
        expect="ok",
        code=130,
        args=SIG + ["--episodes", "40", "--parallel", "thread"],
        signal_at="episode 3/",
        check=_sig_resumable(True),
    )
)


# =============================================================================== library cases
def _tiny(**kw):
    from po4ao.sim import AOSystem, get_scenario

    return AOSystem(get_scenario("tiny"), **kw)


class Wrap:
    """The tiny simulator; subclasses break one thing."""

    def __init__(self):
        self.p = _tiny()
        self.grid, self.batch, self.t = self.p.grid, 1, 0

    def reset(self, seed=0):
        self.t = 0
        return self.p.reset(seed)

    def step(self, v):
        self.t += 1
        return self.p.step(v)


class NoGrid(Wrap):
    def __init__(self):
        super().__init__()
        del self.grid


class WrongShape(Wrap):
    def step(self, v):
        return super().step(v)[..., :-1]


class NaNAfter(Wrap):
    n = 30

    def step(self, v):
        o = super().step(v)
        return o * float("nan") if self.t >= self.n else o


class LateNaN(NaNAfter):
    n = 150


class SignFlip(Wrap):
    def reset(self, seed=0):
        return -super().reset(seed)

    def step(self, v):
        return -super().step(v)


class NumpyObs(Wrap):
    def step(self, v):
        return super().step(v).numpy()


class IntObs(Wrap):
    def step(self, v):
        return (super().step(v) * 1000).to(__import__("torch").int32)


class OutsideMask(Wrap):
    def step(self, v):
        return super().step(v) + 1.0


class KeepsRef(Wrap):
    def __init__(self):
        super().__init__()
        self.prev = None

    def reset(self, seed=0):
        self.prev = None
        return super().reset(seed)

    def step(self, v):
        o = super().step(v if self.prev is None else self.prev)  # one frame of extra delay ...
        self.prev = v  # ... through a reference, not a copy
        return o


class ResetRaises(Wrap):
    def reset(self, seed=0):
        raise OSError("camera not found")


class StepRaises(Wrap):
    def step(self, v):
        raise ZeroDivisionError("inside the plant")


class IgnoresSeed(Wrap):
    def reset(self, seed=0):
        return super().reset(0)


class BadMetrics(Wrap):
    def metrics(self):
        import torch

        return {"strehl": torch.zeros(2)}


class Batch0(Wrap):
    def __init__(self):
        super().__init__()
        self.batch = 0


class GridWrongType(Wrap):
    def __init__(self):
        super().__init__()
        self.grid = "8x8"


def _run(plant, out, **kw):
    import po4ao

    over = dict(SMALL_KW, **{"rl.episodes": 1})
    over.update(kw.pop("over", {}))
    return po4ao.run(plant, out=out, progress=False, log=lambda m: None, **kw, **over)


def _lib_cases():
    import po4ao
    from po4ao.config import load_toml
    from po4ao.learning.config import get_preset
    from po4ao.sim import get_scenario

    def agent(n_modes, plant=None):
        from po4ao.agent import PO4AOAgent

        return PO4AOAgent(get_preset("cpu", SMALL), plant or _tiny(), n_modes, 0.4)

    def run_ok(t):
        s = _run(Wrap(), t / "ok")
        import math

        assert s["episodes"] == 3 and math.isfinite(s["ratio"]), s

    def warns_seed(t):
        import warnings

        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            po4ao.check_pipeline(IgnoresSeed())
        assert any("ignores its seed" in str(x.message) for x in w), [str(x.message) for x in w]

    def existing(t):
        _run(Wrap(), t / "e")
        _run(Wrap(), t / "e")

    def bad_toml(t):
        (t / "bad.toml").write_text("[po4ao.rl]\nepisodes = -1\n")
        from po4ao.jobs.main import RunConfig

        load_toml(RunConfig, t / "bad.toml")

    return {
        "lib-run-batch-2": lambda t: _run(_tiny(batch=2), t / "r"),
        "lib-run-no-grid": lambda t: _run(NoGrid(), t / "r"),
        "lib-run-wrong-shape": lambda t: _run(WrongShape(), t / "r"),
        "lib-run-nan-observations": lambda t: _run(NaNAfter(), t / "r"),
        "lib-run-nan-observations-unvalidated": lambda t: _run(NaNAfter(), t / "r", validate=False),
        "lib-run-sign-flipped": lambda t: _run(SignFlip(), t / "r"),
        "lib-run-sign-flipped-unvalidated": lambda t: _run(SignFlip(), t / "r", validate=False),
        "lib-run-n-modes-zero": lambda t: _run(Wrap(), t / "r", n_modes=0),
        "lib-run-n-modes-too-many": lambda t: _run(Wrap(), t / "r", n_modes=10**6),
        "lib-run-episodes-negative": lambda t: _run(Wrap(), t / "r", over={"rl.episodes": -1}),
        "lib-run-unknown-override": lambda t: _run(Wrap(), t / "r", over={"nope.x": 1}),
        "lib-run-preset-bogus": lambda t: _run(Wrap(), t / "r", preset="fast"),
        "lib-run-seed-negative": lambda t: _run(Wrap(), t / "r", seed=-1),
        "lib-run-seed-text": lambda t: _run(Wrap(), t / "r", seed="abc"),
        "lib-run-out-holds-a-run": existing,
        "lib-run-ok": run_ok,
        "lib-check-numpy-observation": lambda t: po4ao.check_pipeline(NumpyObs()),
        "lib-check-int-observation": lambda t: po4ao.check_pipeline(IntObs()),
        "lib-check-outside-mask": lambda t: po4ao.check_pipeline(OutsideMask()),
        "lib-check-keeps-a-reference": lambda t: po4ao.check_pipeline(KeepsRef()),
        "lib-check-reset-raises": lambda t: po4ao.check_pipeline(ResetRaises()),
        "lib-check-step-raises": lambda t: po4ao.check_pipeline(StepRaises()),
        "lib-check-late-nan": lambda t: po4ao.check_pipeline(LateNaN()),
        "lib-check-ignored-seed-warns": warns_seed,
        "lib-check-bad-metrics": lambda t: po4ao.check_pipeline(BadMetrics()),
        "lib-check-batch-zero": lambda t: po4ao.check_pipeline(Batch0()),
        "lib-check-grid-wrong-type": lambda t: po4ao.check_pipeline(GridWrongType()),
        "lib-check-sign-flipped": lambda t: po4ao.check_pipeline(SignFlip()),
        "lib-make-plant-bogus-backend": lambda t: po4ao.make_plant(get_scenario("tiny"), "bogus"),
        "lib-make-plant-batch-zero": lambda t: po4ao.make_plant(get_scenario("tiny"), batch=0),
        "lib-make-plant-cuda": lambda t: po4ao.make_plant(get_scenario("tiny"), device="cuda"),
        "lib-make-plant-bench-on-embedded": lambda t: po4ao.make_plant(get_scenario("tiny"), bench="b.toml"),
        "lib-make-plant-scenario-name": lambda t: po4ao.make_plant("tiny"),
        "lib-agent-n-modes-zero": lambda t: agent(0),
        "lib-agent-n-modes-too-many": lambda t: agent(10**6),
        "lib-agent-batch-2": lambda t: agent(10, _tiny(batch=2)),
        "lib-get-scenario-bogus": lambda t: get_scenario("nope"),
        "lib-get-preset-bogus": lambda t: get_preset("nope"),
        "lib-load-toml-invalid-value": bad_toml,
    }


LIB("lib-run-batch-2", "library", ("ValueError", "PipelineError"), ["batch"])
LIB("lib-run-no-grid", "library", ("PipelineError",), ["grid"])
LIB("lib-run-wrong-shape", "library", ("PipelineError",), ["shape"])
LIB("lib-run-nan-observations", "library", ("PipelineError",), ["NaN"])
LIB("lib-run-nan-observations-unvalidated", "library", ("PipelineError",), ["non-finite", "frame"])
LIB("lib-run-sign-flipped", "library", ("PipelineError",), ["sign"])
LIB("lib-run-sign-flipped-unvalidated", "library", ("RuntimeError",), ["close"])
LIB("lib-run-n-modes-zero", "library", ("ConfigError",), ["n_modes"])
LIB("lib-run-n-modes-too-many", "library", ("ConfigError",), ["n_modes"])
LIB("lib-run-episodes-negative", "library", ("ConfigError",), ["rl.episodes"])
LIB("lib-run-unknown-override", "library", ("ConfigError",), ["nope"])
LIB("lib-run-preset-bogus", "library", ("ConfigError",), ["fast"])
LIB("lib-run-seed-negative", "library", ("ConfigError",), ["seed"])
LIB("lib-run-seed-text", "library", ("ConfigError",), ["seed"])
LIB("lib-run-out-holds-a-run", "library", ("RunDirError",), ["already holds a run"])
LIB("lib-run-ok", "library", expect="ok")
LIB("lib-check-numpy-observation", "library", ("PipelineError",), ["torch.Tensor"])
LIB("lib-check-int-observation", "library", ("PipelineError",), ["dtype"])
LIB("lib-check-outside-mask", "library", ("PipelineError",), ["outside"])
LIB("lib-check-keeps-a-reference", "library", ("PipelineError",), ["reference"])
LIB("lib-check-reset-raises", "library", ("PipelineError",), ["OSError", "camera not found"])
LIB("lib-check-step-raises", "library", ("PipelineError",), ["ZeroDivisionError"])
LIB("lib-check-late-nan", "library", ("PipelineError",), ["NaN"])
LIB("lib-check-ignored-seed-warns", "library", expect="ok")
LIB("lib-check-bad-metrics", "library", ("PipelineError",), ["metrics()", "shape"])
LIB("lib-check-batch-zero", "library", ("PipelineError",), ["batch"])
LIB("lib-check-grid-wrong-type", "library", ("PipelineError",), ["grid"])
LIB("lib-check-sign-flipped", "library", ("PipelineError",), ["sign"])
LIB("lib-make-plant-bogus-backend", "library", ("ValueError",), ["bogus"])
LIB("lib-make-plant-batch-zero", "library", ("ValueError",), ["batch"])
LIB("lib-make-plant-cuda", "library", ("ValueError", "ConfigError", "RuntimeError"), ["CUDA"])
LIB("lib-make-plant-bench-on-embedded", "library", ("ValueError",), ["bench"])
LIB("lib-make-plant-scenario-name", "library", ("TypeError", "ValueError"), ["Scenario"])
LIB("lib-agent-n-modes-zero", "library", ("ConfigError",), ["control.n_modes"])
LIB("lib-agent-n-modes-too-many", "library", ("ConfigError",), ["control.n_modes"])
LIB("lib-agent-batch-2", "library", ("ValueError",), ["batch"])
LIB("lib-get-scenario-bogus", "library", ("ConfigError",), ["nope"])
LIB("lib-get-preset-bogus", "library", ("ConfigError",), ["nope"])
LIB("lib-load-toml-invalid-value", "library", ("ConfigError",), ["po4ao.rl.episodes", "bad.toml"])


def lib_child(name: str, tmp: str) -> None:
    """Run library case ``name`` (in a child process); print what it raised as the last stdout line."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    out = {"raised": None}
    try:
        _lib_cases()[name](Path(tmp))
    except BaseException as e:  # noqa: BLE001 - everything is classified by the parent
        out = {
            "raised": type(e).__name__,
            "mro": [k.__name__ for k in type(e).__mro__],
            "message": str(e),
            "traceback": traceback.format_exc()[-3000:],
        }
    print(json.dumps(out))


# =============================================================================== runner
def _env():
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


def _cli(args, timeout):
    return subprocess.run(
        [sys.executable, "-m", "po4ao.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(),
        stdin=subprocess.DEVNULL,
    )


def _snapshot(d: Path) -> dict:
    if not d.is_dir():
        return {}
    return {str(f.relative_to(d)): f.read_bytes() for f in sorted(d.rglob("*")) if f.is_file() and f.name != ".lock"}


def _signal_run(args, at, timeout):
    p = subprocess.Popen(
        [sys.executable, "-m", "po4ao.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        stdin=subprocess.DEVNULL,
    )
    seen, sent = [], False
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            seen.append(line)
            if at in line:
                p.send_signal(signal.SIGINT)
                sent = True
                break
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(args, p.returncode, out, "".join(seen) + err), sent


ERROR_LINE = re.compile(r"^po4ao[\w -]*: (?:[\w-]+ )?error: ")
"""An error line: ``po4ao: error: ...``, ``po4ao: configuration error: ...``, ``po4ao run: error: ...`` (argparse)."""


def classify_cli(case: Case, ctx: Ctx, p, before) -> tuple[str, str]:
    err = p.stderr
    after = _snapshot(ctx.run) if case.preserve else None
    if case.preserve and after != before:
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
        return "data_lost", f"run directory changed: {', '.join(changed)} (exit {p.returncode})"
    extra = case.check(ctx, p) if case.check is not None else None
    if "Traceback" in err:
        tail = [ln for ln in err.strip().splitlines() if ln.strip()][-1:]
        return "traceback", (tail[0][:160] if tail else "traceback")
    if case.expect == "ok":
        if p.returncode != case.code:
            return (
                "silent",
                f"exit {p.returncode}, expected {case.code}: {err.strip().splitlines()[-1:] if err else ''}",
            )
        return ("silent", extra) if extra else ("edge_ok", "")
    if p.returncode == 0:
        return "silent", "accepted (exit 0)" + (f"; {extra}" if extra else "")
    lines = [ln for ln in err.splitlines() if ERROR_LINE.match(ln)]
    if extra:
        return "silent", extra
    missing = [n for n in ctx.fmt(case.needles) if n not in err]
    if p.returncode != case.code or len(lines) != 1 or missing:
        why = []
        if p.returncode != case.code:
            why.append(f"exit {p.returncode} (expected {case.code})")
        if len(lines) != 1:
            why.append(f"{len(lines)} error lines")
        if missing:
            why.append(f"does not name {missing}")
        last = (lines or err.strip().splitlines() or [""])[-1]
        return "unclear", "; ".join(why) + f": {last[:200]}"
    return "clear", lines[0][:200]


def classify_lib(case: Case, p) -> tuple[str, str]:
    try:
        out = json.loads(p.stdout.strip().splitlines()[-1])
    except Exception:
        return "traceback", f"child died (exit {p.returncode}): {p.stderr.strip()[-300:]}"
    raised = out.get("raised")
    if case.expect == "ok":
        if raised is None:
            return "edge_ok", ""
        if raised == "AssertionError":
            return "silent", out["message"][:200]
        return "traceback", f"{raised}: {out['message'][:200]}"
    if raised is None:
        return "silent", "no exception"
    msg = out["message"]
    if not any(k in out["mro"] for k in case.exc):
        return "traceback", f"{raised} escaped: {msg.splitlines()[0][:200] if msg else ''}"
    missing = [n for n in case.needles if n not in msg]
    if missing:
        return "unclear", f"{raised} does not name {missing}: {msg[:200]}"
    return "clear", f"{raised}: {msg.splitlines()[0][:200]}"


def run_case(case: Case, base: Path | None, root: Path) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=case.name[:40] + "-", dir=root))
    ctx = Ctx(tmp, base)
    t0 = time.perf_counter()
    try:
        if case.run:
            shutil.copytree(base, ctx.run, ignore=shutil.ignore_patterns(".lock"))
        if case.setup is not None:
            case.setup(ctx)
        before = _snapshot(ctx.run) if case.preserve else None
        if case.kind == "lib":
            p = subprocess.run(
                [sys.executable, str(HERE), "--lib", case.name, "--tmp", str(tmp)],
                capture_output=True,
                text=True,
                timeout=case.timeout,
                env=_env(),
                stdin=subprocess.DEVNULL,
            )
            cls, detail = classify_lib(case, p)
        elif case.kind == "signal":
            p, sent = _signal_run(ctx.fmt(case.args), case.signal_at, case.timeout)
            cls, detail = classify_cli(case, ctx, p, None)
            if not sent:
                cls, detail = "silent", f"never reached {case.signal_at!r} (exit {p.returncode})"
        else:
            p = _cli(ctx.fmt(case.args), case.timeout)
            cls, detail = classify_cli(case, ctx, p, before)
    except subprocess.TimeoutExpired:
        cls, detail = "silent", f"hung (no result after {case.timeout:.0f} s)"
    except Exception as e:  # a broken case is reported, never hidden
        cls, detail = "traceback", f"battery error in the case itself: {type(e).__name__}: {e}"
    finally:
        for rd in ctx.held:
            rd.unlock()
    return {
        "name": case.name,
        "group": case.group,
        "kind": case.kind,
        "class": cls,
        "detail": detail,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def make_base(root: Path) -> Path:
    """One finished tiny run (2 warm-up + 1 PO4AO episodes, checkpoint every episode) that cases copy."""
    base = root / "base"
    p = _cli(
        ["run", "--scenario", "tiny", "--out", str(base), "--episodes", "1", "--checkpoint-every", "1", *CLI_SMALL], 300
    )
    if p.returncode != 0:
        raise SystemExit(f"the base run failed:\n{p.stderr[-3000:]}")
    return base


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", dest="filter", action="append", default=None, help="only cases whose name contains this")
    ap.add_argument("-j", "--jobs", type=int, default=2, help="cases run at once (default 2)")
    ap.add_argument("--json", action="store_true", help="print the results as a JSON object, last stdout line")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directories")
    ap.add_argument("--lib", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tmp", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.lib:
        lib_child(a.lib, a.tmp)
        return 0
    names = [c.name for c in CASES]
    dup = {n for n in names if names.count(n) > 1}
    assert not dup, f"duplicate case names {dup}"
    missing = set(_lib_cases()) ^ {c.name for c in CASES if c.kind == "lib"}
    assert not missing, f"library cases without a spec or a function: {missing}"
    cases = [c for c in CASES if not a.filter or any(f in c.name for f in a.filter)]
    if a.list:
        for c in cases:
            print(f"{c.group:>12}  {c.name}")
        return 0
    t0 = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="po4ao-battery-"))
    try:
        base = make_base(root) if any(c.run for c in cases) else None
        with ThreadPoolExecutor(max(1, a.jobs)) as ex:
            results = list(ex.map(lambda c: run_case(c, base, root), cases))
    finally:
        if not a.keep:
            shutil.rmtree(root, ignore_errors=True)
    wall = time.perf_counter() - t0
    width = max(len(r["name"]) for r in results)
    for r in results:
        print(f"{r['group']:>11}  {r['name']:<{width}}  {r['class']:<9}  {r['wall_s']:6.1f}s  {r['detail']}")
    counts = {k: sum(r["class"] == k for r in results) for k in CLASSES}
    print(f"battery: {len(results)} cases in {wall:.0f} s: " + ", ".join(f"{counts[k]} {k}" for k in CLASSES))
    if a.json:
        print(json.dumps({"cases": len(results), "wall_s": wall, "counts": counts, "results": results}))
    return 0 if all(r["class"] in GOOD for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
