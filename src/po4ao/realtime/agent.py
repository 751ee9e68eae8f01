"""PO4AO with training in parallel with control (:class:`RealtimeAgent`).

The warm-up is the synchronous one of :class:`~po4ao.learning.agent.PO4AOAgent` (the
paper suspends the loop for the first training).  After it, in ``thread`` or
``process`` mode, a :class:`~po4ao.realtime.worker.TrainingWorker` trains while the loop
runs; at every episode boundary the agent

1. takes the newest *complete* weight version from the slot (if any), checks it
   (:func:`~po4ao.realtime.safety.check_weights`) and copies it in place into the
   inference policy, re-arming the divergence guard;
2. runs the episode (policy behind the guard, optional pacing and latency stamps);
3. marks the episode complete in the shared buffer, tells the worker, reads the
   worker's small messages, and checks that the worker is alive (respawning it from its
   last snapshot if it died).

In ``sync`` mode the same agent trains between episodes exactly like the base agent but
with the guard, pacing, latency and weight checks.
"""

from __future__ import annotations

import signal
import threading
import time

import torch

from ..control.integrator import IntegratorController
from ..learning.agent import PO4AOAgent
from ..runs import load_checkpoint_file
from .inference import FastPolicyController
from .safety import DivergenceGuard, GuardedController, check_weights
from .slot import WeightSlot
from .timing import LatencyRecorder, Pacer, chain_hooks, latency_stats
from .worker import EPISODES, TrainingWorker, WorkerSpec, deserialise, serialise

__all__ = ["RealtimeAgent"]

LATENCY_KEYS = ("p50_us", "p99_us", "p999_us", "max_us", "jitter_us", "inference_us", "state_us", "save_us")


class RealtimeAgent(PO4AOAgent):
    """PO4AO with a parallel trainer, hot-swapped weights, pacing, latency and safety.

    Parameters are those of :class:`PO4AOAgent`, plus ``guard_reference``: the
    integrator's mean ‖o‖² per frame (from the integrator reference / gain scan); when
    omitted the lowest warm-up episode level is used.
    """

    def __init__(self, cfg, plant, n_modes: int, integrator_gain: float, seed: int = 0, run_dir=None, log=None,
                 guard_reference: float | None = None):
        super().__init__(cfg, plant, n_modes, integrator_gain, seed=seed, run_dir=run_dir, log=log)
        rt = self.rt = cfg.realtime
        self.mode = rt.mode
        dev = cfg.device.inference
        self.projector = self.grid.projector(self.n_modes)
        self.controller = FastPolicyController(self.trainer.policy, dev, compile=rt.compile, cuda_graph=rt.cuda_graph)
        self.layout = self.controller.layout
        self.slot = WeightSlot(self.layout.numel, shared=self.mode == "process")
        self._cand = torch.empty(self.layout.numel, dtype=torch.float32)
        self.fallback = IntegratorController(self.gain)
        self.guard = None
        if rt.guard:
            ref = guard_reference if guard_reference and guard_reference > 0 else float("inf")
            self.guard = DivergenceGuard(ref, rt.guard_factor, rt.guard_frames, device=dev)
        self._guard_ref_given = bool(guard_reference and guard_reference > 0)
        self._warm_levels: list[float] = []
        self.pacer = Pacer(rt.hz) if rt.hz > 0 else None
        self.latency = LatencyRecorder(cfg.rl.episode_length) if rt.latency else None
        rate = rt.hz if rt.hz > 0 else float(getattr(self.grid, "frame_rate_hz", 0) or 0)
        self.episode_period_s = cfg.rl.episode_length / rate if rate > 0 else None
        self.extra_hook = None  # testing / instrumentation: frame_hook(t, obs) during every episode
        self.worker: TrainingWorker | None = None
        self.worker_faults: dict = {}  # testing: faults injected into the first worker
        self.trainer_failures = 0
        self.respawns = 0
        self._training_off = False
        self._shared = False
        self._snapshot: bytes | None = None
        self._last_round: dict | None = None
        self._last_error: str | None = None
        self._round_requested: int | None = None
        self._rejected_version = 0
        self._ep_info: dict = {}
        self._loop_end: float | None = None
        self.checkpoint_every = 1
        self.stop_requested = False
        self.interrupted = False
        self.swaps = {"accepted": 0, "rejected": 0}

    # ------------------------------------------------------------------ swaps
    def _try_swap(self, flat: torch.Tensor, version: int, source: str) -> bool:
        reason = check_weights(flat, self.controller.flat, self.layout.param_mask, self.rt.max_norm_factor)
        if reason is not None:
            self.swaps["rejected"] += 1
            self._rejected_version = max(self._rejected_version, int(version))
            self._ep_info.setdefault("swap_rejected", []).append(f"v{version}: {reason}")
            self.log(f"episode {self.episode}: rejected policy version {version} from {source}: {reason}; "
                     f"keeping version {self.controller.version}")
            return False
        self.controller.load_flat(flat, version)
        self.swaps["accepted"] += 1
        self._ep_info["swapped_to"] = int(version)
        if self.guard is not None:
            self.guard.sync()
            if self.guard.tripped:
                self._ep_info["guard_rearmed"] = True
                self.log(f"episode {self.episode}: divergence guard re-armed with policy version {version}")
            self.guard.rearm()
        return True

    def swap_policy(self) -> None:
        """Synchronous swap (warm-up end, sync mode): the trainer's policy, checked like any other."""
        self._try_swap(self.layout.flatten(self.trainer.policy), self.controller.version + 1, "the trainer")

    def _boundary_swap(self) -> None:
        newer = max(self.controller.version, self._rejected_version)
        v = self.slot.read(self._cand, newer_than=newer)
        if v is not None:
            self._try_swap(self._cand, v, "the worker")

    # ---------------------------------------------------------------- episodes
    def _episode(self, controller, buffer, progress=None):
        info = self._ep_info
        guarded = controller is self.controller and self.guard is not None
        if guarded:
            controller = GuardedController(self.controller, self.fallback, self.guard)
            n_trips = len(self.guard.trips)
        hook = chain_hooks(self.guard.frame_hook if guarded else None, self.extra_hook,
                           self.pacer.frame_hook if self.pacer is not None else None)
        if self.latency is not None:
            self.latency.clear()
        if self._loop_end is not None:
            info["boundary_s"] = time.perf_counter() - self._loop_end
        buffer.begin_episode(self.loop.history.latest_obs)
        if self.pacer is not None:
            self.pacer.start()
        res = self.loop.run(controller, self.cfg.rl.episode_length, recorder=buffer, progress=progress,
                            frame_hook=hook, latency=self.latency)
        buffer.end_episode()
        self._loop_end = time.perf_counter()
        if guarded:
            self.guard.sync()
            new = self.guard.trips[n_trips:]
            info["guard_tripped"] = self.guard.tripped
            if new:
                info["guard_trip_frames"] = new
                self.log(f"episode {self.episode}: divergence guard tripped at frame {new[0]} "
                         f"(|o|^2 > {self.guard.factor:g} x {self.guard.reference:.4g} for {self.guard.frames} frames); "
                         "integrator in control until the next accepted swap")
        if self.pacer is not None:
            info["pacing_hz"] = self.pacer.hz
            info["late_frames"] = self.pacer.late_frames
        if self.latency is not None:
            st = latency_stats(self.latency)
            info.update({f"latency_{k}": st[k] for k in LATENCY_KEYS})
        return res

    def episode_extras(self, row: dict) -> dict:
        info, self._ep_info = self._ep_info, {}
        info["realtime_mode"] = self.mode
        if row.get("phase") == "warmup":
            self._warm_levels.append(row["mean_obs_sq"])
            if (self.guard is not None and not self._guard_ref_given
                    and self.episode == self.cfg.rl.warmup_episodes - 1):
                self.guard.set_reference(min(self._warm_levels))
        if self.guard is not None:
            info["guard_reference"] = self.guard.reference
        if self.episode_period_s is not None:
            info["episode_period_s"] = self.episode_period_s
            if self.mode == "sync" and row.get("train_s") is not None:
                info["train_fit"] = row["train_s"] <= self.episode_period_s  # the paper's rule
        return info

    def step_episode(self, progress=None) -> dict:
        cfg = self.cfg
        e = self.episode
        self._ep_info = {}
        if self.mode == "sync" or e < cfg.rl.warmup_episodes:
            return super().step_episode(progress)
        t0 = time.perf_counter()
        self._ensure_worker()
        self._boundary_swap()
        row = {"episode": e}
        if cfg.integrator.integrator_mode:
            self.noise.sigma = 0.0
            ctrl, row["phase"] = self.integrator, "integrator"
        else:
            ctrl, row["phase"] = self.controller, "po4ao"
        row["policy_version"] = self.controller.version
        res = self._episode(ctrl, self.replay_buffer, progress)
        fit = None
        if self.worker is not None:
            self.worker.notify(e + 1)  # this episode's data is complete: train on it
            if self._round_requested is not None:
                fit = self.worker.round_episodes >= self._round_requested
            self._round_requested = e + 1
        self._collect()
        s = res.obs_sq[:, 0].double()
        row.update(frames_total=(e + 1) * cfg.rl.episode_length, cum_obs_sq=float(s.sum()),
                   mean_obs_sq=float(s.mean()), control_s=res.wall_s, control_fps=res.frames / res.wall_s)
        if res.residual_rms_nm is not None:
            row["residual_rms_nm"] = float(res.residual_rms_nm[:, 0].double().pow(2).mean().sqrt())
            row["strehl"] = float(res.strehl[:, 0].double().mean())
        lr, self._last_round = self._last_round, None  # only a round that finished during this episode
        if lr is not None:
            for k in ("dynamics_loss", "policy_loss", "dynamics_s", "policy_s", "train_s", "dynamics_steps",
                      "policy_steps"):
                row[k] = lr.get(k)
            row["train_version"] = lr["version"]
        row["train_fit"] = fit
        row["rounds_done"] = self.worker.rounds if self.worker is not None else None
        row["trainer_alive"] = self.worker is not None and not self.worker.failed
        row["trainer_failures"] = self.trainer_failures
        row["trainer_respawns"] = self.respawns
        return self._finish_episode(row, t0)

    # ----------------------------------------------------------------- worker
    def _ensure_worker(self) -> None:
        if self.mode == "sync" or self.worker is not None or self._training_off or not self.trained:
            return
        if self.mode == "process" and not self._shared:
            self.warmup_buffer.share_memory()  # one copy into shared memory, then in place forever
            self.replay_buffer.share_memory()
            self._shared = True
        state = self._snapshot if self._snapshot is not None else serialise(self.trainer.state_dict())
        spec = WorkerSpec(cfg=self.cfg, mask=self.grid.mask.clone(), projector=self.projector.clone(),
                          skip_gain=self.gain, seed=self.seed, trainer_state=state,
                          first_version=max(self.controller.version, self.slot.version, self._rejected_version),
                          start_episodes=self.episode, snapshot_every=self.checkpoint_every,
                          threads=self.rt.worker_threads, faults=self.worker_faults if self.respawns == 0 else {})
        self.worker = TrainingWorker(self.mode, spec, self.warmup_buffer, self.replay_buffer, self.slot).start()
        self._round_requested = None
        self._last_round = None

    def _handle(self, msgs) -> None:
        for m in msgs:
            kind = m.get("kind")
            if kind == "round":
                self._last_round = m
            elif kind == "snapshot":
                self._snapshot = m["trainer"]
            elif kind == "error":
                self._last_error = m["message"]
                self.log(f"training worker error: {m['message']}\n{m.get('traceback', '')}".rstrip())

    def _collect(self) -> None:
        w = self.worker
        if w is None:
            return
        self._handle(w.poll())
        if w.failed:
            self._handle(w.poll())
            code = getattr(w._handle, "exitcode", None)
            msg = self._last_error or f"worker exited (exit code {code})"
            self.trainer_failures += 1
            self._ep_info["trainer_failure"] = msg
            self.log(f"episode {self.episode}: training worker died ({msg}); control continues with policy "
                     f"version {self.controller.version}")
            self._handle(w.stop(timeout=2.0))
            self.worker = None
            self._last_error = None
            if self.rt.respawn and self.respawns < self.rt.max_respawns:
                self.respawns += 1
                self._ep_info["trainer_respawn"] = self.respawns
                self.log(f"respawning the training worker ({self.respawns}/{self.rt.max_respawns}) at the next boundary")
            else:
                self._training_off = True
                self.log("no more worker restarts: training is off, control continues")

    def _finish_worker(self) -> None:
        if self.worker is not None:
            self._handle(self.worker.stop())
            self.worker = None

    # -------------------------------------------------------------------- run
    def run(self, episodes: int | None = None, checkpoint_every: int = 1, progress=None, on_episode=None) -> list[dict]:
        """Run until ``episodes`` are done or SIGINT; always leaves a checkpoint of the last completed episode.

        The first Ctrl-C finishes the current episode (and, in sync mode, its training
        round), stops the worker and writes the checkpoint; a second one interrupts at once.
        """
        target = self.total_episodes if episodes is None else episodes
        self.checkpoint_every = max(1, int(checkpoint_every or 1))
        rows = []
        old = None
        if threading.current_thread() is threading.main_thread():
            def on_sigint(signum, frame):
                self.stop_requested = True
                self.log("SIGINT: stopping after this episode (Ctrl-C again to abort now)")
                signal.signal(signal.SIGINT, signal.default_int_handler)

            old = signal.signal(signal.SIGINT, on_sigint)
        try:
            while self.episode < target and not self.stop_requested:
                row = self.step_episode(progress)
                rows.append(row)
                if on_episode is not None:
                    on_episode(row)
                if (self.run_dir is not None and checkpoint_every and not self.stop_requested
                        and self.episode % self.checkpoint_every == 0 and self.episode < target):
                    self.save_checkpoint()
            self.interrupted = self.stop_requested and self.episode < target
        finally:
            self._finish_worker()
            if old is not None:
                signal.signal(signal.SIGINT, old)
        if self.run_dir is not None and (rows or self.interrupted):
            self.save_checkpoint()
        return rows

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        d = super().state_dict()
        if self._snapshot is not None:
            d["trainer"] = deserialise(self._snapshot)  # the worker's trainer, not the stale local copy
        d["realtime"] = {
            "mode": self.mode, "controller_flat": self.controller.flat.clone(),
            "guard": self.guard.state_dict() if self.guard is not None else None,
            "warm_levels": list(self._warm_levels), "trainer_failures": self.trainer_failures,
            "respawns": self.respawns, "swaps": dict(self.swaps),
        }
        return d

    def load_checkpoint(self, path, resume: bool = True) -> None:
        super().load_checkpoint(path, resume)
        self._snapshot = None
        rt = load_checkpoint_file(path).get("realtime")
        if rt is None:
            return
        self._warm_levels = list(rt.get("warm_levels", []))
        if resume:
            ver = self.controller.version
            self.controller.load_flat(rt["controller_flat"], version=ver)
            if self.guard is not None and rt.get("guard") is not None and not self._guard_ref_given:
                self.guard.load_state_dict(rt["guard"])
            self.trainer_failures = int(rt.get("trainer_failures", 0))
            self.respawns = int(rt.get("respawns", 0))
        self._rejected_version = self.controller.version

    @property
    def notified_episodes(self) -> int | None:
        return int(self.worker.ctrl[EPISODES]) if self.worker is not None else None
