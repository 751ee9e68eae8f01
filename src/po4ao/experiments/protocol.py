"""The protocol every experiment implements, its registry, and the planning they share.

An experiment is one module with one :class:`Experiment` subclass: its name, default scenario,
the options it takes, the paper's quotes as data (:attr:`Experiment.section`,
:attr:`Experiment.quotes`), :meth:`Experiment.plan` (cells of a :class:`Plan`),
:meth:`Experiment.report` (tables and figures) and :meth:`Experiment.claims` (its lines of
``po4ao experiment all``'s report).  :mod:`po4ao.experiments.registry` maps names to
instances (a new experiment: a new module and one line there);
:func:`po4ao.experiments.planning.plan_experiment` checks the shared options and hands the
experiment a :class:`Plan`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

from ..config import ConfigError
from .cells import Cell
from .rows import Claims

__all__ = ["Experiment", "ExperimentOptions", "Plan", "OPTIONAL", "check", "flag", "SMOKE_OVERRIDES"]

SMOKE_OVERRIDES = (
    "rl.episode_length=100",
    "rl.warmup_episodes=2",
    "replay.warmup_buffer_episodes=2",
    "replay.replay_episodes=10",
    "training.warmup_dynamics_steps=20",
    "training.warmup_policy_steps=10",
    "training.dynamics_steps=5",
    "training.policy_steps=3",
    "integrator.scan_frames=100",
)
"""``--smoke``: the ``quick`` preset cut to a smoke budget (on ``tiny`` each experiment takes well under a minute;
it checks that every piece runs and says nothing about the method)."""
SMOKE_HELDOUT = 100
QUICK_HELDOUT = 1000
"""Frames per held-out seed under ``--smoke`` / ``--quick``."""
SMALL_CAMERA_EVERY = 2
"""``--smoke`` and ``--quick`` image one frame in 2."""

OPTIONAL = (
    "delays",
    "history",
    "shifts_um",
    "pitch_um",
    "pretrain_episodes",
    "extra_delay",
    "late_episodes",
    "camera_every",
    "heldout_frames",
)
"""The options only some experiments take (:attr:`Experiment.takes`); the others apply to every one."""


@dataclass
class ExperimentOptions:
    """Options of one experiment (each field is the ``po4ao experiment`` flag of the same name)."""

    scenario: str | None = None
    """Scenario preset (default: the experiment's :attr:`Experiment.scenario`)."""
    preset: str = "cpu"
    """PO4AO hyper-parameters (learning preset)."""
    quick: bool = False
    """The ``quick`` preset as it is (4 warm-up + 12 episodes of 300 frames): minutes, and each claim's direction."""
    smoke: bool = False
    """Smoke budget (:data:`SMOKE_OVERRIDES`, a few 100-frame episodes): checks the pieces, not the method."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """Training seeds: turbulence, noise and networks; learning curves, PSFs and PSDs are on-line on them."""
    episodes: int | None = None
    """PO4AO episodes after the warm-up (misregistration: the whole schedule)."""
    warmup: int | None = None
    episode_length: int | None = None
    extra_delay: int | None = None
    delays: list[int] | None = None
    history: list[int] | None = None
    shifts_um: list[float] | None = None
    pitch_um: float | None = None
    pretrain_episodes: int | None = None
    late_episodes: tuple[int, int] | None = None
    """1-based run episodes (warm-up included), inclusive: the science camera's exposure / the PSD's frames."""
    heldout_frames: int | None = None
    camera_every: int | None = None
    overrides: list[str] = field(default_factory=list)
    device: str = "cpu"
    threads: int = 1


def flag(name: str) -> str:
    """The command-line flag of option ``name`` (``late_episodes`` -> ``--late-episodes``)."""
    return "--" + name.replace("_", "-")


def check(cond: bool, name: str, msg: str) -> None:
    """Raise :class:`~po4ao.config.ConfigError` keyed by option ``name``'s flag unless ``cond``."""
    if not cond:
        raise ConfigError(flag(name), msg)


class Experiment:
    """One experiment of the paper (or a standing study): subclass it in a module of its own.

    Class attributes say what it is; :meth:`plan` and :meth:`report` are what it does.
    """

    name: str = ""
    """``po4ao experiment NAME``."""
    scenario: str = "ghost-like"
    """The scenario it runs on unless ``--scenario`` says otherwise."""
    takes: tuple[str, ...] = ()
    """Which of :data:`OPTIONAL` it takes (another one given to it is an error naming the option)."""
    quick_episodes: int | None = None
    """PO4AO episodes under ``--quick`` (None: the ``quick`` preset's)."""
    smoke_episodes: int = 3
    """PO4AO episodes under ``--smoke``."""
    heldout: bool = False
    """Whether its PO4AO cells run the held-out frozen evaluation (``--heldout-frames``)."""
    section: str = ""
    """Where the paper describes it."""
    quotes: tuple = ()
    """The paper's statements: ``(key, quote, value)``, ``key`` the entry of :meth:`report`'s ``ours``."""

    def episodes(self, pc, warmup: int) -> int:
        """PO4AO episodes unless ``--episodes``, ``--quick`` or ``--smoke`` say otherwise (default: the preset's)."""
        return pc.rl.episodes

    def plan(self, p: Plan) -> None:
        """Add the cells (:meth:`Plan.cell`) and the experiment's entries of ``p.meta``; check its options."""
        raise NotImplementedError

    def report(self, meta: dict, cells: list[Cell], results: dict, out: Path) -> dict:
        """Figures and table of the finished cells (``results``: name -> :class:`~po4ao.experiments.rows.CellResult`).

        Returns ``{"rows": [table rows], "figures": {name: png}, "ours": {quote key: text},
        "markdown": [lines], "over_seeds": [...], ...}`` (the rest goes into results.json).
        """
        raise NotImplementedError

    def entries(self, meta: dict, cells: list[Cell], results: dict, entries: list[dict]) -> list[dict]:
        """``--json``'s ``cells``: one entry per cell (:func:`po4ao.experiments.driver.cell_entries` made them);
        an experiment whose cells score otherwise rewrites them here."""
        return entries

    def claims(self, summary: dict) -> Claims:
        """Its lines of ``po4ao experiment all``'s report (``summary``: its results.json); none by default."""
        return Claims()


@dataclass
class Plan:
    """What :meth:`Experiment.plan` works with: the resolved budget and the cells so far."""

    exp: Experiment
    opts: ExperimentOptions
    pc: object
    """The PO4AO config (:class:`~po4ao.learning.config.PO4AOConfig`), episodes resolved."""
    scen_over: list[str]
    W: int
    """Warm-up episodes."""
    E: int
    """PO4AO episodes (misregistration: the whole schedule)."""
    scen_name: str
    out: Path
    heldout: int
    """Frames per held-out seed (0: none)."""
    every: int
    """The science camera images one frame in ``every``."""
    meta: dict
    cells: list[Cell] = field(default_factory=list)

    @property
    def T(self) -> int:
        return self.pc.rl.episode_length

    @property
    def camera(self) -> dict:
        return {"coronagraph": "lyot", "every": self.every}

    def scenario(self, extra_delay: int | None, more=()):
        """The experiment's scenario with the ``--set`` scenario overrides, ``more`` and an extra delay (frames)."""
        from ..sim.scenarios import get_scenario

        items = list(self.scen_over) + list(more)
        if extra_delay is not None:
            items.append(f"loop.extra_delay_frames={extra_delay}")
        return get_scenario(self.scen_name, items)

    def run_config(self, scenario, seed: int, heldout_frames: int = 0, pc=None):
        """A cell's :class:`~po4ao.jobs.rundir.RunConfig` (its own copies of ``pc`` and ``scenario``)."""
        from ..jobs.rundir import RunConfig, RunSpec

        spec = RunSpec(scenario=scenario.name, seed=seed, heldout_frames=heldout_frames, checkpoint_every=10**6)
        return RunConfig(run=spec, po4ao=copy.deepcopy(self.pc if pc is None else pc), scenario=copy.deepcopy(scenario))

    def late(self, default_n: int) -> tuple[int, int]:
        """The late episode range: ``--late-episodes`` or the last ``default_n`` PO4AO episodes (never the warm-up)."""
        total, o = self.W + self.E, self.opts
        if o.late_episodes is None:
            n = min(default_n, self.E)
            return (total - n + 1, total)
        a, b = (int(x) for x in o.late_episodes)
        check(
            1 <= a <= b <= total,
            "late_episodes",
            f"{a}:{b} is not a range of the run's episodes 1..{total} (warm-up included; FIRST:LAST, inclusive)",
        )
        return (a, b)

    def cell(self, kind: str, name: str, cfg, seed: int, params: dict, **settings) -> Cell:
        """Add a cell named ``name`` (its directory ``cells/<name>``); ``settings``: :class:`Cell`'s fields."""
        c = Cell(
            kind=kind,
            name=name,
            dir=str(self.out / "cells" / name),
            psf_dir=str(self.out / "psf"),
            cfg=cfg,
            seed=seed,
            experiment=self.exp.name,
            params=params,
            **settings,
        )
        self.cells.append(c)
        return c
