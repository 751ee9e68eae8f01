"""Training of the dynamics ensemble and of the policy (Algorithm 3 of the paper)."""

from __future__ import annotations

import time

import torch
from torch import nn

from .config import PO4AOConfig
from .models import EnsembleDynamics, Policy
from .replay import Batch, EpisodeBuffer

__all__ = ["Trainer"]


class Trainer:
    """Owns the networks and their Adam optimisers on the training device.

    Parameters
    ----------
    cfg : PO4AOConfig
    mask : ``(H, W)`` valid-actuator mask.
    projector : ``(n_valid, n_valid)`` modal projector P_m.
    skip_gain : float
        Initial integrator skip of the policy (used when ``cfg.nn.policy_skip``).
    seed : int
        Seeds network initialisation and minibatch sampling.
    """

    def __init__(self, cfg: PO4AOConfig, mask: torch.Tensor, projector: torch.Tensor, skip_gain: float = 0.0,
                 seed: int = 0):
        self.cfg = cfg
        self.device = torch.device(cfg.device.training)
        k = cfg.mdp.n_history
        nn_cfg = cfg.nn
        with torch.random.fork_rng(devices=[]):  # seeded initialisation, the caller's global RNG untouched
            torch.manual_seed(seed)
            self.dynamics = EnsembleDynamics(mask, k, nn_cfg.ensemble_size, nn_cfg.filters, nn_cfg.leaky_slope,
                                             nn_cfg.predict_delta).to(self.device)
            self.policy = Policy(mask, k, projector, nn_cfg.filters, nn_cfg.policy_bound,
                                 skip_gain if nn_cfg.policy_skip else None, nn_cfg.leaky_slope,
                                 nn_cfg.policy_head).to(self.device)
        self.layout = self.policy.layout
        self.mask = mask
        self.opt_dynamics = torch.optim.Adam(self.dynamics.parameters(), lr=cfg.training.lr_dynamics)
        self.opt_policy = torch.optim.Adam(self.policy.parameters(), lr=cfg.training.lr_policy)
        self.generator = torch.Generator().manual_seed(seed + 104729)
        self.n_valid = float(mask.sum())
        self.steps = {"dynamics": 0, "policy": 0}

    # ------------------------------------------------------------------ steps
    def set_scales(self, obs_scale: float, act_scale: float) -> None:
        """Input normalisation of both networks (from warm-up data)."""
        self.dynamics.set_scales(obs_scale, act_scale)
        self.policy.set_scales(obs_scale, act_scale)

    def fit_scales(self, warmup: EpisodeBuffer) -> None:
        """Input scales from the complete episodes of the warm-up buffer (RMS per valid actuator)."""
        if not self.cfg.nn.input_scaling:  # raw inputs, as the reference implementation
            self.set_scales(1.0, 1.0)
            return
        n = warmup.n_complete
        obs = warmup.obs[:n][..., self.mask]
        act = warmup.act[:n][..., self.mask]
        self.set_scales(float(obs.pow(2).mean().sqrt()), float(act.pow(2).mean().sqrt()))

    def pretrain(self, warmup: EpisodeBuffer, data, should_stop=None) -> dict:
        """The end of the warm-up (Algorithm 1): fix the input scales, then the warm-up round.

        ``cfg.training.warmup_dynamics_steps`` dynamics and ``warmup_policy_steps`` policy
        steps on ``data`` (the warm-up buffer alone at this point).
        """
        self.fit_scales(warmup)
        t = self.cfg.training
        return self.train_round(data, t.warmup_dynamics_steps, t.warmup_policy_steps, should_stop)

    def episode_round(self, data, should_stop=None) -> dict:
        """One training round between episodes: K_d dynamics then K_p policy steps."""
        t = self.cfg.training
        return self.train_round(data, t.dynamics_steps, t.policy_steps, should_stop)

    def _clip(self, params) -> None:
        if self.cfg.training.grad_clip > 0:
            nn.utils.clip_grad_norm_(params, self.cfg.training.grad_clip)

    def dynamics_step(self, batch: Batch) -> float:
        """One Adam step on the masked MSE of o_{t+1} (each member its own slice of the batch).

        ``batch`` holds ``B * M`` windows; member ``m`` trains on windows ``m::M``
        (independent minibatches keep the members diverse).
        """
        m = self.dynamics.members
        states, actions, target = (x.to(self.device) for x in batch)
        b = states.shape[0] // m
        states = states[: b * m].view(b, m, *states.shape[1:])
        actions = actions[: b * m].view(b, m, *actions.shape[1:])
        target = target[: b * m].view(b, m, *target.shape[1:])
        pred = self.dynamics(states, actions)
        scale = self.dynamics.obs_scale
        loss = ((pred - target) / scale).pow(2).sum(dim=(-2, -1)).mean() / self.n_valid
        self.opt_dynamics.zero_grad(set_to_none=True)
        loss.backward()
        self._clip(self.dynamics.parameters())
        self.opt_dynamics.step()
        self.steps["dynamics"] += 1
        return float(loss.detach())

    def rollout_loss(self, states: torch.Tensor) -> torch.Tensor:
        """Negative H-step model return from ``states`` (B, 2k+1, H, W), normalised per actuator.

        Loss = mean over the batch of Σ_h (‖ô_{h+1}‖² + α‖a_h‖²) / (n_valid obs_scale²).
        """
        cfg = self.cfg
        alpha, mode = cfg.rl.reward_alpha, cfg.nn.rollout
        m = self.dynamics.members
        s = states
        if mode == "members":
            s = s.unsqueeze(1).expand(-1, m, -1, -1, -1)
        total = s.new_zeros(())
        for _ in range(cfg.mdp.horizon):
            a = self.policy(s)
            pred = self.dynamics(s, a)  # (B, M, H, W)
            if mode == "members":
                o_next = scored = pred  # member m follows its own trajectory
            else:
                o_next = pred.mean(1)
                scored = pred[:, 0] if mode == "member0" else o_next
            total = total + scored.pow(2).sum(dim=(-2, -1)).mean() + alpha * a.pow(2).sum(dim=(-2, -1)).mean()
            s = self.layout.shift(s, o_next, a)
        return total / (self.n_valid * self.dynamics.obs_scale**2)

    def policy_step(self, states: torch.Tensor) -> float:
        """One Adam step of the policy through the (frozen) dynamics ensemble."""
        states = states.to(self.device)
        self.dynamics.requires_grad_(False)
        try:
            loss = self.rollout_loss(states)
            self.opt_policy.zero_grad(set_to_none=True)
            loss.backward()
        finally:
            self.dynamics.requires_grad_(True)
        self._clip(self.policy.parameters())
        self.opt_policy.step()
        self.steps["policy"] += 1
        return float(loss.detach())

    def train_round(self, data, n_dynamics: int, n_policy: int, should_stop=None) -> dict:
        """``n_dynamics`` dynamics steps then ``n_policy`` policy steps on windows from ``data``.

        Returns mean losses and timings.  ``should_stop()`` is polled between steps.
        """
        bs = self.cfg.training.batch_size
        t0 = time.perf_counter()
        d_losses, p_losses = [], []
        for _ in range(n_dynamics):
            if should_stop is not None and should_stop():
                break
            d_losses.append(self.dynamics_step(data.sample(bs * self.dynamics.members, self.generator)))
        t1 = time.perf_counter()
        for _ in range(n_policy):
            if should_stop is not None and should_stop():
                break
            p_losses.append(self.policy_step(data.sample(bs, self.generator).states))
        t2 = time.perf_counter()
        return {
            "dynamics_loss": sum(d_losses) / len(d_losses) if d_losses else None,
            "policy_loss": sum(p_losses) / len(p_losses) if p_losses else None,
            "dynamics_s": t1 - t0, "policy_s": t2 - t1, "train_s": t2 - t0,
            "dynamics_steps": len(d_losses), "policy_steps": len(p_losses),
        }

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "dynamics": self.dynamics.state_dict(), "policy": self.policy.state_dict(),
            "opt_dynamics": self.opt_dynamics.state_dict(), "opt_policy": self.opt_policy.state_dict(),
            "generator": self.generator.get_state(), "steps": dict(self.steps),
        }

    def load_state_dict(self, d: dict) -> None:
        self.dynamics.load_state_dict(d["dynamics"])
        self.policy.load_state_dict(d["policy"])
        self.opt_dynamics.load_state_dict(d["opt_dynamics"])
        self.opt_policy.load_state_dict(d["opt_policy"])
        self.generator.set_state(d["generator"])
        self.steps = dict(d["steps"])
