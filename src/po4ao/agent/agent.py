"""PO4AO around any pipeline: Algorithm 1 of the paper, once, for every training mode.

:meth:`PO4AOAgent.run` reads top to bottom like Algorithm 1:

1. **warm-up**: ``W`` episodes of the integrator plus modal exploration noise (σ falling
   linearly from ``warmup_noise_initial_pct`` to ``warmup_noise_min_pct`` % of the
   stroke, or of the integrator's observation RMS: ``warmup_noise_reference``) fill the
   warm-up buffer;
2. **pre-training**: input scales from the warm-up data, then the warm-up round of
   dynamics and policy steps; the loop waits for it, as in the paper;
3. **episodes**: at each boundary the newest complete policy version is taken from the
   weight slot (checked, copied in place), ``T`` frames are controlled, and the episode
   is handed to the training (``sync``: one round now; ``thread``/``process``: the
   worker trains while the next episodes run).

Training sits behind one interface (:mod:`po4ao.agent.training`) and publishes through one
:class:`~po4ao.agent.slot.WeightSlot`.  The divergence guard, pacing and latency stamps
are hooks of the episode (``realtime.*`` settings); extra per-frame hooks can be passed
as ``frame_hooks``.  Sync mode is deterministic: the same seed gives bit-identical
metrics, and a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time

import torch

from ..control.integrator import IntegratorController, ModalNoise
from ..learning.config import PO4AOConfig
from ..learning.replay import EpisodeBuffer
from ..learning.trainer import Trainer
from ..loop import ControlLoop, LoopBridge, plant_clock
from ..pipeline import check_n_modes
from ..runs import RunDir
from .checkpoint import CHECKPOINT_VERSION, AgentCheckpoint
from .frames import frame_accounting, late_hook
from .inference import PolicyController
from .path_guard import PathSupervisor
from .safety import DivergenceGuard, GuardedController, check_weights
from .timing import LatencyRecorder, Pacer, chain_hooks, latency_stats
from .training import TrainingSpec, make_training
from .warmup import WarmupSchedule

__all__ = ["PO4AOAgent", "CHECKPOINT_VERSION"]


def _raise_interrupt(signum, frame):
    """A second SIGINT/SIGTERM: stop at once (``finally`` blocks still run: checkpoint, safe DM)."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


LATENCY_KEYS = ("p50_us", "p99_us", "p999_us", "max_us", "jitter_us", "inference_us", "state_us", "save_us")


class PO4AOAgent(WarmupSchedule, AgentCheckpoint):
    """PO4AO controlling one pipeline (``batch == 1``).

    Parameters
    ----------
    cfg : PO4AOConfig
        Hyper-parameters (Table 1), training mode and real-time settings.
    plant : Pipeline
        The plant; its ``grid.modes`` give the KL modal filter (zonal when None).
    n_modes : int
        Controlled KL modes m (P_m of the policy and of the warm-up noise).
    integrator_gain : float
        Gain of the warm-up integrator, of the guard's fallback and of the policy skip's start.
    seed : int
        Seeds networks, sampling and exploration noise (the plant is seeded by :meth:`reset`).
    run_dir : RunDir, optional
        Where metrics rows and checkpoints go.
    log : callable, optional
        ``log(message)`` for events (swaps, guard trips, worker failures).
    guard_reference : float, optional
        The integrator's mean ‖o‖² per frame; the guard trips at ``realtime.guard_factor``
        times it.  Default: the lowest warm-up episode level.
    trainer_factory : callable
        Builds the trainer (:class:`~po4ao.learning.trainer.Trainer` by default); in
        ``process`` mode it must be a module-level callable.
    frame_hooks : sequence of callables
        Extra ``hook(t, obs)`` called after every frame of every episode.
    plant_delay : int, optional
        The plant's total delay when known (recorded in checkpoints: a checkpoint of a
        plant with another delay is refused by name).
    telemetry : po4ao.telemetry.Telemetry, optional
        Records every frame of every episode (warm-up included) with its phase, episode,
        policy version and guard state (``[telemetry]``, docs/telemetry.md); also settable
        later as the ``telemetry`` attribute.
    """

    def __init__(
        self,
        cfg: PO4AOConfig,
        plant,
        n_modes: int,
        integrator_gain: float,
        seed: int = 0,
        run_dir: RunDir | None = None,
        log=None,
        guard_reference: float | None = None,
        trainer_factory=Trainer,
        frame_hooks=(),
        plant_delay: int | None = None,
        telemetry=None,
    ):
        if plant.batch != 1:
            raise ValueError(f"PO4AO controls one system; plant.batch is {plant.batch}")
        self.cfg = cfg
        self.rt = rt = cfg.realtime
        self.mode = rt.mode
        self.plant = plant
        self.grid = plant.grid
        self.seed = int(seed)
        self.run_dir = run_dir
        self.log = log or (lambda msg: None)
        self.n_modes = int(n_modes)
        self.gain = float(integrator_gain)
        self.plant_delay = plant_delay if plant_delay is not None else getattr(plant, "total_delay", None)
        # a plant on its own clock (a bench) does not wait: the loop is kept closed between episodes
        self.free_running = plant_clock(plant) == "free"
        self._counters = getattr(plant, "frame_counters", None)
        self._counters = self._counters if callable(self._counters) else None
        k, T, dev = cfg.mdp.n_history, cfg.rl.episode_length, cfg.device.inference
        check_n_modes(self.grid, self.n_modes)  # a clear error now, not deep in a worker
        if self.grid.modes is None:
            self.log("the plant's grid has no modal basis: zonal control (P_m = identity on the valid actuators)")
        projector = self.grid.projector(self.n_modes)
        self.loop = ControlLoop(plant, k=k, leak=cfg.integrator.leak, device=dev)
        rec_cmd = cfg.nn.linear_path_levels > 0  # the linear path's POL levels need the DM command
        self.warmup_buffer = EpisodeBuffer(cfg.replay.warmup_buffer_episodes, T, self.grid.shape, k, commands=rec_cmd)
        self.replay_buffer = EpisodeBuffer(cfg.replay.replay_episodes, T, self.grid.shape, k, commands=rec_cmd)
        self.noise = ModalNoise(self.grid, self.n_modes, 1, seed=self.seed + 15485863, device=dev)
        self.integrator = IntegratorController(self.gain, self.noise)
        modes = None
        if cfg.nn.modal_gain or cfg.nn.modal_arx or cfg.nn.linear_path:
            from ..control.linear import modal_basis

            modes = modal_basis(self.grid, self.n_modes)[0].to(torch.float32)
        spec = TrainingSpec(
            cfg=cfg,
            mask=self.grid.mask.clone(),
            projector=projector.clone(),
            skip_gain=self.gain,
            seed=self.seed,
            trainer_factory=trainer_factory,
            modes=modes,
            delay=self.plant_delay,
        )
        self.training = make_training(self.mode, spec, self.warmup_buffer, self.replay_buffer, self.log)
        self.slot = self.training.slot
        self.controller = PolicyController(
            self.training.policy_template, dev, compile=rt.compile, cuda_graph=rt.cuda_graph
        )
        self.layout = self.controller.layout
        self._cand = torch.empty(self.layout.numel, dtype=torch.float32)

        # hooks of the episode: guard, pacing, latency, extras
        self.fallback = IntegratorController(self.gain)
        self.guard = None
        self._guard_ref_given = bool(guard_reference and guard_reference > 0)
        self._integrator_level = float(guard_reference) if self._guard_ref_given else None
        if rt.guard:
            ref = guard_reference if self._guard_ref_given else float("inf")
            fast = rt.guard_fast_factor or (rt.guard_free_fast_factor if self.free_running else 0.0)
            self.guard = DivergenceGuard(
                ref,
                rt.guard_factor,
                rt.guard_frames,
                device=dev,
                fast_factor=fast,
                fast_frames=rt.guard_fast_frames,
                settle=rt.guard_settle,
                min_gain=rt.guard_min_gain,
                min_gain_frames=rt.guard_min_gain_frames,
            )
        self.path_guard = (
            PathSupervisor(
                self.controller, rt.path_guard_factor, rt.path_guard_frames, settle=rt.guard_settle, log=self.log
            )
            if cfg.nn.linear_path and rt.path_guard_factor > 0
            else None
        )
        self.pacer = Pacer(rt.hz) if rt.hz > 0 else None
        self.latency = LatencyRecorder(T) if rt.latency else None
        self.frame_hooks = list(frame_hooks)
        self.telemetry = telemetry
        rate = rt.hz if rt.hz > 0 else float(getattr(self.grid, "frame_rate_hz", 0) or 0)
        self.episode_period_s = T / rate if rate > 0 else None

        self.episode = 0  # episodes done, warm-up included
        self.trained = False
        self.rejected_version = 0
        self.swaps = {"accepted": 0, "rejected": 0}
        self._warm_levels: list[float] = []
        self._info: dict = {}
        self._loop_end: float | None = None
        self._live_bridge: LoopBridge | None = None  # closing a bench's loop between two episodes' frames
        self.stop_requested = False
        self.interrupted = False

    def set_guard_reference(self, level: float) -> None:
        """The integrator's mean ‖o‖² per frame, the divergence guard's reference (kept across resumes)."""
        self._guard_ref_given = bool(level and level > 0)
        self._integrator_level = float(level) if self._guard_ref_given else None
        if self.guard is not None:
            self.guard.set_reference(level)

    # --------------------------------------------------------------- schedule
    @property
    def total_episodes(self) -> int:
        return self.cfg.rl.warmup_episodes + self.cfg.rl.episodes

    def reset(self) -> None:
        """Reset the plant with the run seed (start of a run)."""
        self.loop.reset(self.seed)

    # -------------------------------------------------------------------- run
    def run(self, episodes: int | None = None, checkpoint_every: int = 1, progress=None, on_episode=None) -> list[dict]:
        """Run until ``episodes`` episodes (default warm-up + ``rl.episodes``) are done, or Ctrl-C.

        The first Ctrl-C finishes the current episode (and, in sync mode, its training
        round) and writes the checkpoint; a second one interrupts at once.  A checkpoint
        is written every ``checkpoint_every`` episodes and at the end.
        """
        target = self.total_episodes if episodes is None else int(episodes)
        W = self.cfg.rl.warmup_episodes
        every = max(1, int(checkpoint_every or 1))
        self.training.snapshot_every = every
        rows: list[dict] = []

        def done(row: dict) -> None:
            rows.append(self._finish(row))
            if on_episode is not None:
                on_episode(row)
            if (
                self.run_dir is not None
                and not self.stop_requested
                and self.episode % every == 0
                and self.episode < target
            ):
                self.save_checkpoint()

        try:
            with self._sigint_finishes_episode():
                try:
                    # 1. warm-up: the noisy integrator fills the warm-up buffer
                    while self.episode < min(W, target) and not self.stop_requested:
                        self.noise.sigma = self.warmup_sigma(self.episode)
                        row = self._control_episode(self.integrator, self.warmup_buffer, "warmup", progress)
                        row["noise_sigma"] = self.noise.sigma
                        if self.episode == W - 1:
                            # 2. pre-training on the warm-up data (dynamics, then policy); the loop waits
                            # (on a bench the integrator keeps it closed meanwhile)
                            row.update(self._pretrain())
                        done(row)
                    # 3. each episode: newest weights -> T frames of control -> training round
                    while self.episode < target and not self.stop_requested:
                        self.take_newest_weights()
                        controller, phase = self._episode_controller()
                        row = self._control_episode(controller, self.replay_buffer, phase, progress)
                        row.update(self.training.episode_done(self.episode + 1))
                        fit = row.get("linear_fit")
                        if fit:
                            self.log(
                                f"linear path fitted on {fit['episodes']} episodes ({fit['windows']} windows, "
                                f"delay {fit['delay']} from the {fit['delay_from']}) in {fit['fit_s']:.0f} s: "
                                f"held-out error {fit['held_out_error'] / fit['held_out_energy']:.3f} of the "
                                f"target's energy ({fit['held_out_base_error'] / fit['held_out_energy']:.3f} "
                                "without the predictor)"
                            )
                        done(row)
                    self.interrupted = self.stop_requested and self.episode < target
                finally:
                    self.training.stop()
            if self.run_dir is not None and (rows or self.interrupted):
                self.save_checkpoint()
        except BaseException:
            self.end_hold(raise_error=False)
            raise
        self.end_hold()
        return rows

    def end_hold(self, raise_error: bool = True) -> None:
        """Stop the integrator that keeps the loop closed since :meth:`hold_loop` or the last episode (if any);
        its stats go with the next row."""
        bridge, self._live_bridge = self._live_bridge, None
        if bridge is not None:
            bridge.stop(raise_error=raise_error)
            self._info.update(bridge.stats())

    def hold_loop(self, label: str) -> None:
        """Keep a free-running plant's loop closed from now until this agent's next episode (a no-op otherwise).

        The agent's integrator (:meth:`_bridge`) runs on the agent's own loop, so the next
        episode starts from its state and fresh frames; :meth:`_control_episode` stops it right
        before that episode's first frame.  Its frames are recorded as a ``bridge`` episode named
        ``label`` when telemetry is on, numbered after the main episode it follows (-1 before the
        first).  Used by the main job between the integrator reference and the first episode.
        """
        self.end_hold()
        bridge = self._bridge()
        if bridge.enabled and self.telemetry is not None:  # numbered after the main episode it follows (-1: none)
            bridge.record(self.telemetry, self.episode - 1, label, self.bridge_capacity())
        self._live_bridge = bridge.start()

    def bridge_capacity(self) -> int:
        """Frames of a bridge that telemetry records at most: 100 episodes' worth (a training round or a
        checkpoint takes far less; a longer bridge's ``frames_run`` still counts all of it)."""
        return 100 * self.cfg.rl.episode_length

    def _bridge(self) -> LoopBridge:
        """The integrator keeping a free-running plant's loop closed between two episodes (a no-op otherwise).

        It runs at least ``k + 1`` frames plus the plant's delay (2 when unknown), so the
        next episode's history holds only fresh frames.
        """
        k = self.cfg.mdp.n_history
        return LoopBridge(
            self.loop,
            self.fallback,
            min_frames=k + 1 + (self.plant_delay or 2),
            enabled=self.free_running and self.rt.keep_closed,
        )

    @contextlib.contextmanager
    def _sigint_finishes_episode(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def on_signal(signum, frame):
            self.stop_requested = True
            name = signal.Signals(signum).name
            self.log(
                f"{name}: stopping after this episode ({'Ctrl-C' if signum == signal.SIGINT else name} "
                "again to abort now)"
            )
            signal.signal(signum, _raise_interrupt)

        # SIGTERM (a service manager, kill) ends the run like Ctrl-C: the episode, a checkpoint, the DM safe.
        # A signal the run was started with ignored (``nohup po4ao run ... &``: a shell starts background jobs
        # with SIGINT ignored) stays ignored, as it is for the rest of the job
        old = {
            s: signal.signal(s, on_signal)
            for s in (signal.SIGINT, signal.SIGTERM)
            if signal.getsignal(s) is not signal.SIG_IGN
        }
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # ----------------------------------------------------------- the steps
    def _pretrain(self) -> dict:
        self.log("warm-up done: pre-training the dynamics and the policy on the warm-up data")
        stats = self.training.pretrain()
        self.trained = True
        if self.guard is not None and not self._guard_ref_given and self._warm_levels:
            self.guard.set_reference(min(self._warm_levels))
        return stats

    def _episode_controller(self):
        if self.cfg.integrator.integrator_mode:  # train while the integrator keeps control
            self.noise.sigma = 0.0
            return self.integrator, "integrator"
        policy = self.path_guard.wrap(self.controller) if self.path_guard is not None else self.controller
        if self.guard is not None:
            return GuardedController(policy, self.fallback, self.guard), "po4ao"
        return policy, "po4ao"

    def take_newest_weights(self) -> None:
        """The newest complete version in the slot, checked, copied in place (episode boundary)."""
        v = self.slot.read(self._cand, newer_than=max(self.controller.version, self.rejected_version))
        if v is None:
            return
        reason = check_weights(self._cand, self.controller.flat, self.layout.param_mask, self.rt.max_norm_factor)
        if reason is not None:
            self.swaps["rejected"] += 1
            self.rejected_version = max(self.rejected_version, int(v))
            self.training.min_version = self.rejected_version
            self._info.setdefault("swap_rejected", []).append(f"v{v}: {reason}")
            self.log(
                f"episode {self.episode}: rejected policy version {v}: {reason}; "
                f"keeping version {self.controller.version}"
            )
            return
        if self.path_guard is not None:
            self._info.update(self.path_guard.on_swap(self._cand, self.episode, int(v)))
        self.controller.load_flat(self._cand, v)
        self.swaps["accepted"] += 1
        self._info["swapped_to"] = int(v)
        if self.guard is not None:
            self.guard.sync()
            if self.guard.tripped:
                self._info["guard_rearmed"] = True
                self.log(f"episode {self.episode}: divergence guard re-armed with policy version {v}")
            self.guard.rearm()

    def _control_episode(self, controller, buffer: EpisodeBuffer, phase: str, progress=None) -> dict:
        """``T`` frames of ``controller`` recorded into ``buffer``; returns the episode's metrics row."""
        t0 = time.perf_counter()
        # on a bench the integrator has kept the loop closed since the last episode's frames (its
        # bookkeeping, the training round, the checkpoint): the loop is ours again from here
        bridged = self._live_bridge is not None and self._live_bridge.running
        self.end_hold()
        t_handover = time.perf_counter()
        info = self._info
        guarded = isinstance(controller, GuardedController)
        n_trips = len(self.guard.trips) if guarded else 0
        tripped_before = guarded and self.guard.tripped  # synced at the end of the previous episode
        t_begin = self.loop.t
        first_po4ao = guarded and self.episode == self.cfg.rl.warmup_episodes and self.rt.guard_first_factor > 0
        if first_po4ao:  # the first policy on the loop: any sign of doing worse than the integrator trips
            self.guard.factor = self.rt.guard_first_factor
        late_hook = self._late_rule() if guarded else None
        path_hook = self.path_guard.frame_hook() if self.path_guard is not None and phase == "po4ao" else None
        hook = chain_hooks(
            self.guard.frame_hook if guarded else None,
            path_hook,
            late_hook,
            *self.frame_hooks,
            self.pacer.frame_hook if self.pacer is not None else None,
        )
        if self.latency is not None:
            self.latency.clear()
        instrumented = self.pacer is not None or self.latency is not None or self.mode != "sync"
        if instrumented and self._loop_end is not None:
            info["boundary_s"] = t0 - self._loop_end  # time between two episodes' last and first frames
        buffer.begin_episode(self.loop.latest_obs, self.loop.command.command)
        if self.pacer is not None:
            self.pacer.start()
        c0 = self._counters() if self._counters is not None else None
        tel = self.telemetry
        if tel is not None:  # the warm-up's and the integrator mode's actions are no policy's: version -1
            tel.begin_episode(
                self.episode,
                phase,
                self.cfg.rl.episode_length,
                self.loop.t,
                policy_version=self.controller.version if phase == "po4ao" else -1,
                guard=self.guard if guarded else None,
            )
        if bridged:  # the only time the DM waits for po4ao between two episodes: the hand-over itself
            info["handover_s"] = time.perf_counter() - t_handover
        res = self.loop.run(
            controller,
            self.cfg.rl.episode_length,
            recorder=buffer,
            progress=progress,
            frame_hook=hook,
            stamper=self.latency,
            tap=tel.tap if tel is not None else None,
        )
        c1 = self._counters() if c0 is not None else None
        self._loop_end = time.perf_counter()
        # from the episode's last frame to the next one's first, the integrator keeps a bench's loop
        # closed (a no-op on a plant that waits): nothing below touches the loop
        bridge = self._bridge()
        if tel is not None:
            if bridge.enabled:  # its thread closes this episode, then records its own frames ("bridge" stream)
                bridge.record(tel, self.episode, "training", self.bridge_capacity(), close_first=True)
            else:
                tel.end_episode(complete=True)
        self._live_bridge = bridge.start()
        if c0 is not None:
            info.update(frame_accounting(c0, c1, res.frames))
        buffer.end_episode()
        if guarded:
            self.guard.sync()
            if first_po4ao:
                info["guard_factor"] = self.guard.factor
                self.guard.factor = self.rt.guard_factor
            new = self.guard.trips[n_trips:]
            info["guard_tripped"] = self.guard.tripped
            if new:
                info["guard_trip_frames"] = new
                info["guard_trip_reasons"] = [self.guard.reasons.get(t, "") for t in new]  # "" where unknown
                self.log(
                    f"episode {self.episode}: divergence guard tripped at frame {new[0]} "
                    f"({self.guard.explain(new[0])}); integrator in control until the next accepted swap"
                )
            if self.rt.guard_follow and self.guard.tripped:
                # the fallback's frames start the frame after the trip (frame_hook(t) follows frame t)
                self._follow_fallback_level(res.obs_sq[:, 0], 0 if tripped_before else new[0] - t_begin)
        row = {"episode": self.episode, "phase": phase}
        if phase != "warmup":
            row["policy_version"] = self.controller.version
        s = res.obs_sq[:, 0].double()
        row.update(
            frames_total=(self.episode + 1) * self.cfg.rl.episode_length,
            cum_obs_sq=float(s.sum()),
            mean_obs_sq=float(s.mean()),
            control_s=res.wall_s,
            control_fps=res.frames / res.wall_s,
        )
        w = min(self.rt.guard_fast_frames, s.numel())
        if w:  # the episode's worst short stretch: what a fast divergence guard would have seen
            row["peak_obs_sq"] = float(s.unfold(0, w, 1).mean(1).max())
        if res.residual_rms_nm is not None:
            row["residual_rms_nm"] = float(res.residual_rms_nm[:, 0].double().pow(2).mean().sqrt())
        if res.strehl is not None:
            row["strehl"] = float(res.strehl[:, 0].double().mean())
        if phase == "warmup":
            self._warm_levels.append(row["mean_obs_sq"])
        elif self.path_guard is not None and phase == "po4ao":  # before the round: a trip steers its refit
            info.update(self.path_guard.end_episode(row["mean_obs_sq"], buffer, self.episode, t_begin))
        if self.pacer is not None:
            info["pacing_hz"] = self.pacer.hz
            # the pacer's own deadlines; a plant's count of late frames (its clock) takes the key
            info["paced_late_frames" if "late_frames" in info else "late_frames"] = self.pacer.late_frames
        if self.latency is not None:
            st = latency_stats(self.latency)
            info.update({f"latency_{k}": st[k] for k in LATENCY_KEYS})
        row["_t0"] = t0
        return row

    def _late_rule(self):
        """The guard's late rule on a free-running plant (``realtime.guard_late_fraction``), or None."""
        rt = self.rt
        if not (self.free_running and self._counters is not None and rt.guard_late_fraction > 0):
            return None
        return late_hook(
            self._counters,
            self.guard,
            rt.guard_late_window,
            rt.guard_late_fraction,
            lambda t: self._info.__setitem__("guard_late_trip", t),
        )

    def _follow_fallback_level(self, obs_sq: torch.Tensor, first: int) -> None:
        """Set the guard's level to the fallback integrator's mean ‖o‖² over ``obs_sq[first + settle:]``."""
        settle = self.rt.guard_settle
        tail = obs_sq[first + settle :].double()
        if tail.numel() < max(settle, 10):
            return  # too few settled integrator frames in this episode; the next one measures it
        level = float(tail.mean())
        if not (math.isfinite(level) and level > 0):
            return
        old = self.guard.reference
        self.guard.set_reference(level)
        self._info["guard_reference_followed"] = level
        self.log(
            f"episode {self.episode}: the guard's level follows the fallback integrator: "
            f"{old:.4g} -> {level:.4g} (mean |o|^2 over its last {tail.numel()} frames)"
        )

    def _finish(self, row: dict) -> dict:
        """Add the episode's events and timing, count the episode, append the metrics row."""
        t0 = row.pop("_t0")
        info, self._info = self._info, {}
        row.update(info)
        row["realtime_mode"] = self.mode
        if self.guard is not None:
            row["guard_reference"] = self.guard.reference
        if self.episode_period_s is not None:
            row["episode_period_s"] = self.episode_period_s
            if self.mode == "sync" and self.pacer is not None and row.get("train_s") is not None:
                row["train_fit"] = row["train_s"] <= self.episode_period_s  # the paper's rule
        row["episode_s"] = time.perf_counter() - t0
        self.episode += 1
        if self.run_dir is not None:
            self.run_dir.append_metrics(row)
        return row
