"""PO4AO as a controller of any pipeline: warm-up, episodes, training rounds, checkpoints.

This is Algorithms 1-3 of the paper run synchronously: an episode of ``T`` frames is
controlled by the current policy (or the integrator in warm-up / integrator mode),
then the trainer takes ``K_d`` dynamics and ``K_p`` policy steps and the new policy
weights are swapped in before the next episode.  The parallel real-time variant
(training in another process) reuses the same pieces.
"""

from __future__ import annotations

import copy
import time

import torch

from ..control.integrator import IntegratorController, ModalNoise
from ..loop import ControlLoop
from ..runs import CheckpointError, RunDir
from .config import PO4AOConfig
from .replay import EpisodeBuffer, ReplayMixture
from .trainer import Trainer

__all__ = ["PolicyController", "PO4AOAgent"]

CHECKPOINT_VERSION = 1


class PolicyController:
    """Runs a copy of the policy on the inference device; weights are swapped between episodes.

    ``version`` counts the weight sets taken; :meth:`load` only ever installs a complete
    state dict (the copy is built aside, then swapped by reference).
    """

    def __init__(self, policy: torch.nn.Module, device="cpu"):
        self.device = torch.device(device)
        self.policy = copy.deepcopy(policy).to(self.device).eval()
        self.policy.requires_grad_(False)
        self.version = 0

    def load(self, state_dict: dict, version: int | None = None) -> None:
        """Install a complete set of policy weights."""
        new = copy.deepcopy(self.policy)
        new.load_state_dict(state_dict)
        self.policy = new.to(self.device).eval()
        self.version = self.version + 1 if version is None else int(version)

    def act(self, history) -> torch.Tensor:
        return self.policy(history.state())


class PO4AOAgent:
    """PO4AO around one pipeline (``batch == 1``).

    Parameters
    ----------
    cfg : PO4AOConfig
    plant : Pipeline
        The plant; its ``grid.modes`` provide the KL modal filter.
    n_modes : int
        Controlled KL modes m (P_m of the policy and of the warm-up noise).
    integrator_gain : float
        Gain of the warm-up / integrator-mode integrator (and the policy skip's start).
    seed : int
        Seeds networks, sampling and exploration noise (the plant is seeded by ``reset``).
    run_dir : RunDir, optional
        Where metrics and checkpoints go.
    """

    def __init__(self, cfg: PO4AOConfig, plant, n_modes: int, integrator_gain: float, seed: int = 0,
                 run_dir: RunDir | None = None, log=None):
        if plant.batch != 1:
            raise ValueError(f"PO4AO controls one system; plant.batch is {plant.batch}")
        self.cfg = cfg
        self.plant = plant
        self.grid = plant.grid
        self.seed = int(seed)
        self.run_dir = run_dir
        self.log = log or (lambda msg: None)
        self.n_modes = int(n_modes)
        self.gain = float(integrator_gain)
        k, T = cfg.mdp.n_history, cfg.rl.episode_length
        self.loop = ControlLoop(plant, k=k, leak=cfg.integrator.leak, device=cfg.device.inference)
        projector = self.grid.projector(self.n_modes)
        self.trainer = Trainer(cfg, self.grid.mask, projector, skip_gain=self.gain, seed=self.seed)
        self.warmup_buffer = EpisodeBuffer(cfg.replay.warmup_buffer_episodes, T, self.grid.shape, k)
        self.replay_buffer = EpisodeBuffer(cfg.replay.replay_episodes, T, self.grid.shape, k)
        self.data = ReplayMixture(self.warmup_buffer, self.replay_buffer, cfg.replay.warmup_fraction)
        self.noise = ModalNoise(self.grid, self.n_modes, 1, seed=self.seed + 15485863, device=cfg.device.inference)
        self.integrator = IntegratorController(self.gain, self.noise)
        self.controller = PolicyController(self.trainer.policy, cfg.device.inference)
        self.episode = 0  # episodes done, warm-up included
        self.trained = False

    # --------------------------------------------------------------- schedule
    @property
    def total_episodes(self) -> int:
        return self.cfg.rl.warmup_episodes + self.cfg.rl.episodes

    def warmup_sigma(self, episode: int) -> float:
        """Noise RMS (normalised units) of warm-up episode ``episode``: linear from initial to minimum."""
        rl = self.cfg.rl
        w = rl.warmup_episodes
        frac = episode / (w - 1) if w > 1 else 1.0
        pct = rl.warmup_noise_initial_pct + (rl.warmup_noise_min_pct - rl.warmup_noise_initial_pct) * frac
        return pct / 100.0

    def reset(self) -> None:
        """Reset the plant with the run seed (start of a run)."""
        self.loop.reset(self.seed)

    # ---------------------------------------------------------------- episodes
    def _episode(self, controller, buffer: EpisodeBuffer, progress=None):
        buffer.begin_episode(self.loop.history.latest_obs)
        res = self.loop.run(controller, self.cfg.rl.episode_length, recorder=buffer, progress=progress)
        buffer.end_episode()
        return res

    def _fit_scales(self) -> None:
        b = self.warmup_buffer
        n = b.n_complete
        mask = self.grid.mask
        obs = b.obs[:n][..., mask]
        act = b.act[:n][..., mask]
        self.trainer.set_scales(float(obs.pow(2).mean().sqrt()), float(act.pow(2).mean().sqrt()))

    def swap_policy(self) -> None:
        """Give the controller the trainer's current policy weights (between episodes)."""
        self.controller.load(self.trainer.policy.state_dict())

    def step_episode(self, progress=None) -> dict:
        """Run the next episode (warm-up, policy or integrator mode) and its training round."""
        cfg = self.cfg
        e = self.episode
        t0 = time.perf_counter()
        row = {"episode": e}
        if e < cfg.rl.warmup_episodes:
            self.noise.sigma = self.warmup_sigma(e)
            res = self._episode(self.integrator, self.warmup_buffer, progress)
            row.update(phase="warmup", noise_sigma=self.noise.sigma)
            train = None
            if e == cfg.rl.warmup_episodes - 1:
                self._fit_scales()
                train = self.trainer.train_round(self.data, cfg.training.warmup_dynamics_steps,
                                                 cfg.training.warmup_policy_steps)
                self.trained = True
                self.swap_policy()
        else:
            if cfg.integrator.integrator_mode:
                self.noise.sigma = 0.0
                res = self._episode(self.integrator, self.replay_buffer, progress)
                row["phase"] = "integrator"
            else:
                res = self._episode(self.controller, self.replay_buffer, progress)
                row["phase"] = "po4ao"
            row["policy_version"] = self.controller.version
            train = self.trainer.train_round(self.data, cfg.training.dynamics_steps, cfg.training.policy_steps)
            self.swap_policy()
        s = res.obs_sq[:, 0].double()
        row.update(
            frames_total=(e + 1) * cfg.rl.episode_length,
            cum_obs_sq=float(s.sum()), mean_obs_sq=float(s.mean()),
            control_s=res.wall_s, control_fps=res.frames / res.wall_s,
        )
        if res.residual_rms_nm is not None:
            row["residual_rms_nm"] = float(res.residual_rms_nm[:, 0].double().pow(2).mean().sqrt())
            row["strehl"] = float(res.strehl[:, 0].double().mean())
        if train is not None:
            row.update({k: v for k, v in train.items()})
        return self._finish_episode(row, t0)

    def _finish_episode(self, row: dict, t0: float) -> dict:
        """Add extras and timing, count the episode, append the metrics row."""
        row.update(self.episode_extras(row))
        row["episode_s"] = time.perf_counter() - t0
        self.episode += 1
        if self.run_dir is not None:
            self.run_dir.append_metrics(row)
        return row

    def episode_extras(self, row: dict) -> dict:
        """Extra metrics of the episode just run (hook for subclasses, e.g. the real-time agent)."""
        return {}

    def run(self, episodes: int | None = None, checkpoint_every: int = 1, progress=None, on_episode=None) -> list[dict]:
        """Run until ``episodes`` episodes (default: warm-up + cfg.rl.episodes) are done."""
        target = self.total_episodes if episodes is None else episodes
        rows = []
        while self.episode < target:
            row = self.step_episode(progress)
            rows.append(row)
            if on_episode is not None:
                on_episode(row)
            if self.run_dir is not None and checkpoint_every and (
                self.episode % checkpoint_every == 0 or self.episode == target
            ):
                self.save_checkpoint()
        return rows

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "episode": self.episode, "trained": self.trained, "seed": self.seed,
            "gain": self.gain, "n_modes": self.n_modes,
            "arch": self._arch(),
            "trainer": self.trainer.state_dict(),
            "controller_version": self.controller.version,
            "warmup_buffer": self.warmup_buffer.state_dict(),
            "replay_buffer": self.replay_buffer.state_dict(),
            "noise_generator": self.noise._gen.get_state(),
            "loop": self.loop.get_state(),
        }

    def _arch(self) -> dict:
        c = self.cfg
        return {"n_history": c.mdp.n_history, "filters": c.nn.filters, "ensemble_size": c.nn.ensemble_size,
                "grid": list(self.grid.shape), "n_valid": self.grid.n_valid, "policy_skip": c.nn.policy_skip,
                "episode_length": c.rl.episode_length}

    def _check_arch(self, d: dict, path) -> None:
        if d.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(f"{path}: checkpoint version {d.get('version')} != {CHECKPOINT_VERSION}")
        mine, theirs = self._arch(), d.get("arch", {})
        diff = {k: (theirs.get(k), v) for k, v in mine.items() if theirs.get(k) != v}
        if diff:
            desc = ", ".join(f"{k}: checkpoint {a} vs run {b}" for k, (a, b) in diff.items())
            raise CheckpointError(f"{path}: checkpoint does not match this run ({desc})")

    def save_checkpoint(self) -> None:
        if self.run_dir is None:
            raise RuntimeError("no run directory to checkpoint into")
        self.run_dir.save_checkpoint(self.state_dict())

    def load_checkpoint(self, path, resume: bool = True) -> None:
        """Load a checkpoint.

        ``resume=True`` restores everything (continue the same run bit-identically on a
        plant that supports ``get_state``); ``resume=False`` takes only the trained
        models and the buffers (``--pretrained``): the warm-up is skipped.
        """
        from ..runs import load_checkpoint_file

        d = load_checkpoint_file(path)
        self._check_arch(d, path)
        try:
            self.trainer.load_state_dict(d["trainer"])
            self.warmup_buffer.load_state_dict(d["warmup_buffer"], "warm-up buffer")
            self.replay_buffer.load_state_dict(d["replay_buffer"], "replay buffer")
        except (KeyError, RuntimeError, ValueError) as e:
            raise CheckpointError(f"{path}: checkpoint content does not load ({type(e).__name__}: {e})") from None
        self.trained = bool(d["trained"])
        if resume:
            self.episode = int(d["episode"])
            self.noise._gen.set_state(d["noise_generator"])
            self.loop.set_state(d["loop"])
            self.controller.load(self.trainer.policy.state_dict(), version=d["controller_version"])
        else:
            if not self.trained:
                raise CheckpointError(f"{path}: the pretrained run has not finished its warm-up")
            self.episode = self.cfg.rl.warmup_episodes
            self.controller.load(self.trainer.policy.state_dict())
