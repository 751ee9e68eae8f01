"""The main job: best-gain integrator, then PO4AO, on the same plant, seed and frames.

:func:`run_job` is what ``po4ao run`` executes; :func:`po4ao.jobs.run_api.run` is the same
job on a plant object the user built (``po4ao.run(plant, ...)``).  Both are library functions, so tests
and experiments call them directly.  The job is :class:`MainJob`'s named steps, which
:meth:`MainJob.run` calls top to bottom; every step's plant comes from one
:class:`~po4ao.jobs.plant_factory.PlantFactory`.  The integrator's steps (the gain scan, the
reference) are :mod:`po4ao.jobs.job_reference`'s, those after training (the summary, the
held-out evaluation, the record) :mod:`po4ao.jobs.job_record`'s; this module holds the
directory, the agent, training and how the job ends.

The run directory's schema (:class:`RunConfig`, :class:`RunSpec`) is
:mod:`po4ao.jobs.rundir`'s and the summary's functions :mod:`po4ao.jobs.summary`'s; both are
re-exported here.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from ..agent import PO4AOAgent
from ..config import ConfigError, device_problem, to_toml
from ..loop import LoopBridge, plant_clock
from ..runs import CheckpointError, RunDir, RunDirError
from .job_record import RecordSteps
from .job_reference import ReferenceSteps
from .job_telemetry import start_run_telemetry
from .plant_factory import PlantFactory, check_plant_request, release_plants, sigterm_interrupts
from .resources import check_memory, freeze_heap, progress_bar
from .rundir import (
    CONFIG_HEADER,
    MAX_SEED,
    RunConfig,
    RunSpec,
    first_missing,
    leave_as_found,
    open_run,
    resumable_episode,
    split_overrides,
)
from .summary import LATE_WARN, frame_accounting, headline, summarise

__all__ = [
    "RunSpec",
    "RunConfig",
    "MainJob",
    "run_job",
    "summarise",
    "headline",
    "frame_accounting",
    "split_overrides",
    "check_plant_request",
    "device_problem",
    "MAX_SEED",
    "LATE_WARN",
]


def run_job(
    cfg: RunConfig | None,
    out: str | Path,
    resume: bool = False,
    pretrained: str | Path | None = None,
    progress: bool = True,
    log=None,
    plant=None,
    n_modes: int | None = None,
    overwrite: bool = False,
    plant_wrapper=None,
    resume_hint: str | None = None,
) -> dict:
    """Run (or resume) the main job in run directory ``out``; returns the summary.

    Parameters
    ----------
    cfg : RunConfig or None
        Configuration of a new run; None with ``resume=True`` reads ``out/config.toml``
        (with ``resume``, only ``rl.episodes`` and the ``realtime`` section of ``cfg`` are
        taken: extending a run and changing how it runs are allowed).
    out : path
        Run directory.  A new run refuses a directory that already holds one, unless
        ``overwrite`` (which removes po4ao's files there first).
    resume : bool
        Continue the run in ``out`` from its last checkpoint (bit-identical on the
        embedded simulator).  Nothing in the directory changes until the checkpoint has
        loaded and matches.
    pretrained : path, optional
        Run directory whose trained models and buffers start this run; no warm-up.
    plant : Pipeline, optional
        A plant object to control instead of building one from ``cfg.scenario`` and
        ``cfg.run.backend`` (batch 1; the gain scan, the integrator reference, PO4AO and
        the held-out evaluation all run on it, each after ``reset(seed)``).
    n_modes : int, optional
        With ``plant``: the policy's controlled modes (default all of ``plant.grid``'s).
    overwrite : bool
        Replace the run in ``out`` (new runs only).
    plant_wrapper : callable, optional
        ``plant_wrapper(plant, role) -> plant`` applied to every plant the job uses, ``role``
        one of ``"gain scan"``, ``"po4ao"``, ``"integrator"`` (the reference) and ``"held-out"``:
        experiments (:mod:`po4ao.experiments`) instrument them (a science camera, a
        misregistration schedule) without another copy of the job.
    resume_hint : str, optional
        What an interrupt tells the user to run instead of ``po4ao run --resume DIR`` (an
        experiment's cell: the experiment's own command).

    Returns
    -------
    dict
        The summary; ``{"interrupted": True, "resumable": ..., ...}`` after a Ctrl-C (the
        directory is resumable with ``resume=True`` unless the interrupt came before the first
        plant was built: then nothing was written and ``resumable`` is False).

    Notes
    -----
    Steps (:meth:`MainJob.run`): (1) the best integrator gain for this exact case (a gain
    scan unless ``po4ao.integrator.gain`` is set, or was scanned for another seed or case);
    (2) the integrator on the same turbulence (same seed, same frames) as the reference;
    (3) PO4AO (:class:`~po4ao.agent.PO4AOAgent`); (4) the summary and the learning-curve
    figure; (5) the frozen final policy on held-out seeds.  The directory is locked for the
    duration (a second process on it gets an error naming the holder).
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if resume and overwrite:
        raise ConfigError("overwrite", "--overwrite and --resume exclude each other")
    if resume and not Path(out).is_dir():
        what = "is not a directory" if Path(out).exists() else "no such directory"
        raise CheckpointError(f"{out}: {what}, so not a run directory to resume")
    # a new run refused before its first plant is built (bad input, a raising factory, a bench file it
    # cannot read, a budget that does not fit) leaves ``out`` as it found it
    out_path = Path(out)
    created = None if resume else first_missing(out_path)
    before = set() if resume or not out_path.is_dir() else {f.name for f in out_path.iterdir()}
    rd = RunDir(out, create=not resume)
    job = MainJob(rd, log, progress, resume_hint)
    error = None
    try:
        rd.lock("po4ao run --resume" if resume else "po4ao run")
        try:
            with sigterm_interrupts():
                gone = rd.clean_temporaries()
                if gone:
                    log(f"removed {len(gone)} temporary file(s) left by an interrupted write in {rd.path}")
                return job.run(
                    cfg,
                    resume=resume,
                    pretrained=pretrained,
                    plant=plant,
                    n_modes=n_modes,
                    overwrite=overwrite,
                    plant_wrapper=plant_wrapper,
                )
        except BaseException as e:
            error = e
            raise
        finally:
            try:
                job.release(error)
            finally:
                rd.unlock()
    finally:
        if not resume and not job.committed:
            leave_as_found(out_path, before, created)


class MainJob(ReferenceSteps, RecordSteps):
    """One run of the main job in a locked run directory, as named steps.

    :meth:`run` calls the steps in order; each reads what the previous ones left on the
    object (``cfg``, ``plants``, ``gain``, ``agent``, ``ref``, ``rows``).

    Parameters
    ----------
    rd : RunDir
        The run directory, locked by the caller.
    log : callable
        ``log(message)`` for progress and warnings.
    progress : bool
        Show progress bars.
    """

    def __init__(self, rd: RunDir, log, progress: bool, resume_hint: str | None = None):
        self.rd, self.log, self.progress = rd, log, progress
        self.resume_hint = resume_hint  # what an interrupt tells the user to run (None: po4ao run --resume DIR)
        self.t_start = time.perf_counter()
        self.cfg: RunConfig | None = None
        self.plants: PlantFactory | None = None
        self.resume = False
        self.pretrained: str | None = None
        self.ck_episode: int | None = None  # the checkpoint's episode on resume (None: start from the beginning)
        self.dm_on_exit = "zero"  # safety.dm_on_exit, once the configuration is read
        self.first_episode = 0  # the first episode PO4AO runs (the warm-up's length with pretrained models)
        self.n_ref = 0  # episodes of the integrator reference
        self.gain: float | None = None  # the integrator's, once best_gain has run
        self.agent: PO4AOAgent | None = None
        self.replayed = True  # the plant replays the turbulence of a seed (reproducible)
        self.ref: dict | None = None  # the integrator reference (integrator.json)
        self.rows: list[dict] = []  # metrics.jsonl, once trained
        self.figure = None  # the learning curve's path
        self.committed = False  # the directory holds this run (config.toml written): a failure leaves it resumable
        self._overwrite = False
        self.telemetry = None  # po4ao.telemetry.Telemetry when [telemetry] enabled
        self.pending_scan: str | None = None  # gain_scan.json of a resume, written once its checkpoint is accepted
        self.hold = None  # LoopBridge: the integrator closing a bench's loop between two steps of the job
        self.frozen = False  # the heap frozen for a bench (gc.freeze; undone when the job ends)

    def run(
        self,
        cfg: RunConfig | None,
        resume: bool = False,
        pretrained=None,
        plant=None,
        n_modes: int | None = None,
        overwrite: bool = False,
        plant_wrapper=None,
    ) -> dict:
        """All the steps, in order; returns the summary (see :func:`run_job`)."""
        self.resolve_config(cfg, resume, pretrained, overwrite)
        self.check_request(plant is not None)
        self.plants = PlantFactory(self.cfg, plant, n_modes, plant_wrapper)
        self.prepare_directory(overwrite)
        self.plants.on_built = self.commit_directory
        self.plants.on_plant = self._on_plant
        phase = "gain scan"
        # torch's optimisers import torch._dynamo on first use (2 s here, holding the GIL): done now, before
        # po4ao writes a bench's DM, it cannot starve the integrator that holds the loop while the agent is built
        import torch._dynamo  # noqa: F401

        try:
            self.best_gain()
            self.start_agent()
            if self.frozen:
                freeze_heap(collect=False)  # the agent's models and buffers live as long as the job
            phase = "integrator reference"
            self.integrator_reference()
        except KeyboardInterrupt:
            if not self.committed:  # before the first plant was built: nothing of this run was written
                self.log(
                    f"interrupted during the {phase}, before this run wrote anything: {self.rd.path} is as it "
                    "was; run the same command again"
                )
                return self._interrupted(phase, 0)
            self.log(
                f"interrupted during the {phase}; "
                + (self.resume_hint or f"{self.rd.path} is resumable: po4ao run --resume {self.rd.path}")
            )
            return self._interrupted(phase, 0)
        self.train()
        if self.agent.interrupted:
            self.log(
                f"interrupted: checkpoint of episode {self.agent.episode} in {self.rd.path}; "
                + (self.resume_hint or f"continue with --resume {self.rd.path}")
            )
            return self._interrupted("po4ao", self.agent.episode)
        summary = self.summarise()
        summary.update(self.evaluate_heldout())
        return self.write_summary(summary)

    # ------------------------------------------------------------------ 0. the configuration and the directory
    def resolve_config(self, cfg: RunConfig | None, resume: bool, pretrained, overwrite: bool) -> None:
        """The run's configuration: the directory's own on resume (checked against its checkpoint and
        metrics), else ``cfg``, refusing a directory that holds a run unless ``overwrite``."""
        rd = self.rd
        self.resume = resume
        if resume:
            _, saved = open_run(rd.path)
            if cfg is not None:
                saved.po4ao.rl.episodes = cfg.po4ao.rl.episodes  # extending a run is allowed
                saved.po4ao.realtime = cfg.po4ao.realtime  # so is changing how it runs (parallel, pacing)
                saved.po4ao.telemetry = cfg.po4ao.telemetry  # and what it records
            self.cfg = saved
            self.pretrained = saved.run.pretrained or None  # a run that started from another run's models stays one
            self.ck_episode = resumable_episode(rd, saved, bool(self.pretrained))
            return
        if cfg is None:
            raise ConfigError("config", "a new run needs a configuration")
        existing = rd.po4ao_files()
        if existing and not overwrite:
            raise RunDirError(
                f"{rd.path} already holds a run ({', '.join(f.name for f in existing)}); "
                f"continue it with --resume {rd.path}, replace it with --overwrite, or choose "
                "another --out"
            )
        pretrained = pretrained or cfg.run.pretrained or None
        if pretrained:
            src = RunDir(pretrained, create=False)  # a mistyped path is an error, not a new directory
            if not src.checkpoint_path.exists():
                raise CheckpointError(f"{src.checkpoint_path}: checkpoint not found (--pretrained {pretrained})")
            if src.path.resolve() == rd.path.resolve():
                raise ConfigError(
                    "pretrained",
                    f"{pretrained} is the run directory itself (--out): a run cannot "
                    "start from the models it would replace",
                )
            pretrained = str(src.path.resolve())
        cfg.run.pretrained = pretrained or ""
        self.cfg, self.pretrained = cfg, pretrained

    def check_request(self, user_plant: bool) -> None:
        """Bad input before any work: the configuration, the devices, the backend; then the torch threads."""
        from ..config import validate as validate_config

        cfg = self.cfg
        validate_config(cfg)
        for key, dev in (
            ("device.inference", cfg.po4ao.device.inference),
            ("device.training", cfg.po4ao.device.training),
        ):
            problem = device_problem(dev)
            if problem:
                raise ConfigError(key, problem)
        if not user_plant:  # an unknown or uninstalled backend is bad input: say so before any work
            check_plant_request(cfg.scenario, cfg.run.backend, "run.backend")
        if cfg.po4ao.device.threads:
            torch.set_num_threads(cfg.po4ao.device.threads)
        self.dm_on_exit = cfg.po4ao.safety.dm_on_exit

    def prepare_directory(self, overwrite: bool) -> None:
        """Refuse a budget that cannot fit in memory; the directory itself is written by
        :meth:`commit_directory` once the first plant is built."""
        pc = self.cfg.po4ao
        self.first_episode = pc.rl.warmup_episodes if self.pretrained else 0
        self.n_ref = pc.rl.warmup_episodes + pc.rl.episodes - self.first_episode
        check_memory(pc, self.plants.grid_shape, self.n_ref)
        # what ``po4ao evaluate --train`` rebuilds the policy with: a plant object's modes; the scenario's (0)
        # for a built-in plant, whatever a --config file said; a plugin's once built (start_agent)
        plants, spec = self.plants, self.cfg.run
        spec.n_modes = plants.n_modes if plants.user_plant else 0 if plants.builtin else spec.n_modes
        self._overwrite = overwrite

    def _on_plant(self, plant) -> None:
        """The first plant on its own clock (a bench): the heap collected and frozen before its first frame."""
        if not self.frozen and plant_clock(plant) == "free":
            freeze_heap(collect=True)
            self.frozen = True

    def commit_directory(self) -> None:
        """Once the first plant is built (a new run): clear an overwritten run and write config.toml, from which
        on the directory is resumable.  Only now that everything checked and the plant could be built:
        ``--overwrite`` never loses a run, and a refused run leaves ``--out`` as it was."""
        if self.committed:
            return
        self.committed = True
        if not self.resume:
            if self._overwrite and self.rd.po4ao_files():
                self.log(f"--overwrite: removing the run in {self.rd.path}")
                self.rd.clear()
            self._write_config()

    def _write_config(self) -> None:
        self.rd.write_config(to_toml(self.cfg, header=CONFIG_HEADER))

    # ------------------------------------------------------------------ PO4AO's agent
    def start_agent(self) -> None:
        """PO4AO's agent on its plant, and on resume its checkpoint, before anything else in the directory changes."""
        rd, pc, spec, plants = self.rd, self.cfg.po4ao, self.cfg.run, self.plants
        po_plant = plants("po4ao")
        plants.learn_from(po_plant)  # a plugin plant: the policy filters the modes its grid provides
        if not plants.builtin and not plants.user_plant and spec.n_modes != plants.n_modes:
            spec.n_modes = plants.n_modes
            if not self.resume:
                self._write_config()
        self.replayed = bool(getattr(po_plant, "reproducible", True))
        if not self.replayed:
            self.log(
                "the plant is not reproducible (reproducible = False): the integrator reference ran on other "
                "turbulence than PO4AO; compare A-B-A-B blocks on the live turbulence instead (docs/plants.md)"
            )
        agent = PO4AOAgent(
            pc, po_plant, plants.n_modes, self.gain, seed=spec.seed, run_dir=rd, log=self.log, plant_delay=plants.delay
        )
        if self.resume and self.ck_episode is not None:
            agent.load_checkpoint(rd.checkpoint_path, resume=True)
            self._write_config()  # the resume works: record what changed
            self.write_pending_scan()
            rd.truncate_metrics(agent.episode - self.first_episode if self.pretrained else agent.episode)
            self.log(f"resumed {rd.path} at episode {agent.episode}")
        else:
            if self.resume:
                self.log(f"{rd.path}: no checkpoint yet, starting from the beginning")
                self.write_pending_scan()
            if rd.metrics_path.exists():
                rd.metrics_path.unlink()
            agent.reset()
            if self.pretrained:
                agent.load_checkpoint(RunDir(self.pretrained, create=False).checkpoint_path, resume=False)
                self.log(f"starting from the models and buffers of {self.pretrained} (no warm-up)")
        self.agent = agent
        if self.telemetry is None:  # else started by the gain scan (a bench's scan, one gain at a time)
            self.start_telemetry(po_plant)
        agent.telemetry = self.telemetry

    def start_telemetry(self, plant):
        """The run's telemetry (``[telemetry]`` enabled, :func:`po4ao.jobs.job_telemetry.start_run_telemetry`),
        from ``plant`` (any of the run's, batch 1); returns it (None when off)."""
        self.telemetry = start_run_telemetry(
            self.cfg,
            self.rd,
            plant,
            self.plants,
            self.gain,
            self.ck_episode if self.resume else None,  # a resume's re-run episodes supersede theirs
            self.log,
        )
        return self.telemetry

    # ------------------------------------------------------------------ 3. PO4AO
    def train(self) -> None:
        """PO4AO's episodes (warm-up, pre-training, training), each logged beside the integrator's."""
        pc, agent, ref, first = self.cfg.po4ao, self.agent, self.ref, self.first_episode
        # the guard's reference: the integrator's ‖o‖² level over the warm-up's span (episode 0, the
        # loop closing from a flat DM, left out), the same however many episodes the run has
        span = ref["mean_obs_sq"][1 : pc.rl.warmup_episodes + 1] or ref["mean_obs_sq"]
        agent.set_guard_reference(sum(span) / len(span))
        rt = pc.realtime
        ignored = rt.not_in_effect(pc.device.inference)
        if ignored:
            self.log(
                f"warning: {', '.join(ignored)} set but not in effect with realtime.mode = {rt.mode!r} "
                f"and inference on {pc.device.inference} (recorded in config.toml, ignored)"
            )
        if rt.mode != "sync" or rt.hz > 0 or rt.latency:
            self.log(
                f"real-time: training {rt.mode}, pacing {rt.hz or 'off'} Hz, guard "
                f"{'on' if rt.guard else 'off'}, inference {pc.device.inference}, training {pc.device.training}"
            )
        if agent.episode < pc.rl.warmup_episodes:
            self._log_warmup_excess()
        T = pc.rl.episode_length
        bar = progress_bar(agent.total_episodes * T, "po4ao", self.progress)
        if bar is not None:
            bar.update(agent.episode * T)

        def on_episode(r):
            e = r["episode"]
            ir = ref["mean_obs_sq"][e - first]
            ratio = f"{ir / r['mean_obs_sq']:.2f}" if r["mean_obs_sq"] > 0 else "inf"
            head = ""
            if "residual_rms_nm" in r and "residual_rms_nm" in ref:  # the true residual leads where the plant has it
                rn = ref["residual_rms_nm"][e - first]
                head = f"residual {r['residual_rms_nm']:.1f} nm (integrator {rn:.1f} nm) "
            late = f" late {r['late_fraction']:.1%}" if "late_fraction" in r else ""
            self.log(
                f"episode {e + 1}/{agent.total_episodes} [{r['phase']}] {head}<|o|^2> {r['mean_obs_sq']:.4g} "
                f"(integrator {ir:.4g}, ratio {ratio}) "
                f"control {r['control_s']:.1f}s train {r.get('train_s') or 0.0:.1f}s{late}"
            )

        agent.run(checkpoint_every=self.cfg.run.checkpoint_every, progress=bar, on_episode=on_episode)
        if agent.free_running and rt.keep_closed and not agent.interrupted:
            # the summary, the figure and a held-out step take seconds: the integrator holds the bench's loop
            # (from the DM's state of now) until the next step writes the DM or the job sets its safe state
            self.hold = (
                LoopBridge(agent.loop, agent.fallback)
                .record(self.telemetry, agent.episode, "end of training", agent.bridge_capacity())
                .start()
            )
        if bar is not None:
            bar.close()

    def _log_warmup_excess(self) -> None:
        ex = self.agent.warmup_excess()
        if "ratio_first" in ex:
            bound = self.cfg.po4ao.safety.warmup_max_ratio
            self.log(
                f"warm-up: exploration noise {100 * ex['sigma_first']:.2g}% -> {100 * ex['sigma_last']:.2g}% of "
                f"the stroke (RMS per actuator); expected mean |o|^2 {ex['ratio_first']:.2f}x -> "
                f"{ex['ratio_last']:.2f}x the integrator's"
                + (" (2 frames of delay assumed)" if ex["delay_assumed"] else "")
                + (
                    f", bounded by safety.warmup_max_ratio = {bound:g}"
                    if bound > 0
                    else "; bound it with --set safety.warmup_max_ratio=R"
                )
            )

    # ------------------------------------------------------------------ however the job ends
    def _interrupted(self, phase: str, episodes_done: int) -> dict:
        return {
            "interrupted": True,
            "phase": phase,
            "run_dir": str(self.rd.path),
            "episodes_done": episodes_done,
            "resumable": self.committed,  # False: interrupted before the directory held this run (nothing written)
            "wall_s": time.perf_counter() - self.t_start,
        }

    def release(self, error: BaseException | None = None) -> None:
        """The bench's DM in ``safety.dm_on_exit`` through PO4AO's plant, however the job ended (``error``: how)."""
        self.end_hold(raise_error=False)  # nothing writes the DM after its safe state
        if self.agent is not None:
            self.agent.end_hold(raise_error=False)
        if self.frozen:  # what the job froze is collectable again (a process may run many jobs)
            import gc

            gc.unfreeze()
            self.frozen = False
        try:
            if self.plants is not None:
                release_plants(self.plants.built, self.dm_on_exit, error, self.log)
        finally:  # the DM first; then what the writer still holds goes to disk (a Ctrl-C loses at most a chunk)
            if self.telemetry is not None:
                st = self.telemetry.close()
                if st.get("telemetry_dropped_chunks"):
                    self.log(
                        f"telemetry: {st['telemetry_dropped_chunks']} chunk(s) ({st['telemetry_dropped_frames']} "
                        "frames) dropped: the writer did not keep up (telemetry.ring_chunks, a faster disk)"
                    )
