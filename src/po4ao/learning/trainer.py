"""Training of the dynamics ensemble and of the policy (Algorithm 3 of the paper)."""

from __future__ import annotations

import contextlib
import time
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from .config import PO4AOConfig
from .models import EnsembleDynamics, Policy
from .path_training import PathTraining
from .replay import Batch, EpisodeBuffer

__all__ = ["Trainer"]


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bfloat16 natively on this CPU (AVX512-BF16 or AMX); False if unknown."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _full(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 if autocast left it in a reduced precision, else unchanged."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


class Trainer(PathTraining):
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
    modes : ``(n_valid, m)`` controlled modes, or None; needed by ``cfg.nn.modal_gain``, ``modal_arx``
        and ``linear_path``.
    delay : int, optional
        The plant's total delay in frames, used by the linear path's fit
        (:meth:`fit_linear_path`); None identifies it from the replay data.
    """

    def __init__(
        self,
        cfg: PO4AOConfig,
        mask: torch.Tensor,
        projector: torch.Tensor,
        skip_gain: float = 0.0,
        seed: int = 0,
        fast_rollout: bool = True,
        precision: str | None = None,
        modes: torch.Tensor | None = None,
        delay: int | None = None,
    ):
        self.cfg = cfg
        self.delay = delay
        """The plant's total delay (frames) for the linear path's fit; None: identified from the data."""
        self.device = torch.device(cfg.device.training)
        k = cfg.mdp.n_history
        nn_cfg = cfg.nn
        modal = nn_cfg.modal_gain or nn_cfg.modal_arx or nn_cfg.linear_path
        if modal and modes is None:
            raise ValueError(
                "nn.modal_gain, nn.modal_arx and nn.linear_path need the controlled modes (Trainer(..., modes=...))"
            )
        self.modes = modes if modal else None
        with torch.random.fork_rng(devices=[]):  # seeded initialisation, the caller's global RNG untouched
            torch.manual_seed(seed)
            self.dynamics = EnsembleDynamics(
                mask, k, nn_cfg.ensemble_size, nn_cfg.filters, nn_cfg.leaky_slope, nn_cfg.predict_delta
            ).to(self.device)
            self.policy = Policy(
                mask,
                k,
                projector,
                nn_cfg.filters,
                nn_cfg.policy_bound,
                skip_gain if nn_cfg.policy_skip else None,
                nn_cfg.leaky_slope,
                nn_cfg.policy_head,
                modes if modal else None,
                mode_gain=nn_cfg.modal_gain,
                arx=nn_cfg.modal_arx,
                linear_path=nn_cfg.linear_path,
                linear_path_command=nn_cfg.linear_path_levels > 0,
                cnn_fallback=nn_cfg.linear_path_fallback == "trained",
            ).to(self.device)
        self._path_grad()
        self.layout = self.policy.layout
        self.mask = mask
        self.opt_dynamics = torch.optim.Adam(self.dynamics.parameters(), lr=cfg.training.lr_dynamics)
        self.opt_policy = self._policy_optimiser()
        self.opt_fallback: torch.optim.Optimizer | None = None  # the CNN-only fallback's, from the first fit
        self.generator = torch.Generator().manual_seed(seed + 104729)
        self.n_valid = float(mask.sum())
        self.steps = {"dynamics": 0, "policy": 0}
        self.rounds = 0  # episode rounds done (the policy learning-rate schedule's clock)
        self.linear_fit: dict | None = None
        self.cnn_state: dict | None = None
        """The policy as it was before the path's first fit (CNN only): restored after a change of
        the system (:meth:`reset_path_after_change`)."""
        self.path_reset_from = 0  # the replay episode of the last change the path was reset for
        """Summary of the linear path's fit (``nn.linear_path_fit_episodes``) once done."""
        self.fast_rollout = bool(fast_rollout)
        """Policy rollouts by :meth:`_rollout_loss_split` where it applies (False: the reference)."""
        precision = precision or cfg.training.precision
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision={precision!r}: must be 'fp32' or 'bf16'")
        self.precision = precision
        """``fp32`` (default) or ``bf16``: forward passes of both steps under bfloat16 autocast
        (weights, optimiser state and losses stay float32).  Changes the training trajectory
        beyond rounding, hence off by default (benchmarks/speed/train_round.py measures it)."""
        if precision == "bf16" and self.device.type == "cpu" and not cpu_has_native_bf16():
            warnings.warn(
                "training.precision = 'bf16' on a CPU without native bfloat16 (AVX512-BF16 or AMX): "
                "oneDNN emulates it, ~10x slower than fp32 (benchmarks/speed/train_round.py measured 20.4 s "
                "against 2.1 s per cpu-preset round on an AVX2 machine); use fp32 here",
                RuntimeWarning,
                stacklevel=2,
            )

    def _path_grad(self) -> None:
        """Whether the policy's steps move the linear path (``nn.linear_path_trainable``): from the start
        without a fit; with one, only once the fitted law is in the policy (the path trained from zero
        before its first fit drove a cpu-path run to divergence: docs/notes/2026-12-25-trainable-path.md)."""
        pol, nn_cfg = self.policy, self.cfg.nn
        if pol.lin_weight is None:
            return
        on = nn_cfg.linear_path_trainable and (nn_cfg.linear_path_fit_episodes <= 0 or float(pol.lin_fits) > 0)
        pol.lin_weight.requires_grad_(bool(on))

    def _policy_optimiser(self) -> torch.optim.Optimizer:
        # a fixed linear path stays out, and the CNN-only fallback has its own (:meth:`fallback_step`)
        params = [p for n, p in self.policy.named_parameters() if p.requires_grad and not n.startswith("cnn_fallback.")]
        return torch.optim.Adam(params, lr=self.cfg.training.lr_policy)

    def _autocast(self):
        """bfloat16 autocast for ``precision="bf16"``, else nothing."""
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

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

    def policy_lr(self, round_index: int) -> float:
        """Policy learning rate of episode round ``round_index`` (0-based; see ``training.lr_policy_final``)."""
        t = self.cfg.training
        if t.lr_policy_final <= 0:
            return t.lr_policy
        frac = min(1.0, round_index / max(1, self.cfg.rl.episodes - 1))
        return t.lr_policy + (t.lr_policy_final - t.lr_policy) * frac

    def episode_round(self, data, should_stop=None) -> dict:
        """One training round between episodes: K_d dynamics then K_p policy steps."""
        t = self.cfg.training
        reset = self.reset_path_after_change(data)
        fit = self.fit_linear_path(data)
        lr = self.policy_lr(self.rounds)
        for opt in (self.opt_policy, self.opt_fallback):
            for g in opt.param_groups if opt is not None else ():
                g["lr"] = lr
        out = self.train_round(data, t.dynamics_steps, t.policy_steps, should_stop)
        self.rounds += 1
        if fit is not None:
            out["linear_fit"] = fit
        if reset is not None:
            out["path_reset_from"] = reset
        return out

    def _clip(self, params) -> None:
        if self.cfg.training.grad_clip > 0:
            nn.utils.clip_grad_norm_(params, self.cfg.training.grad_clip)

    def dynamics_step(self, batch: Batch) -> float:
        """One Adam step on the masked MSE of o_{t+1} (each member its own slice of the batch).

        ``batch`` holds ``B * M`` windows; member ``m`` trains on windows ``m::M``
        (independent minibatches keep the members diverse).
        """
        dyn = self.dynamics
        m = dyn.members
        states, actions, target = (x.to(self.device) for x in batch[:3])
        b = states.shape[0] // m
        states = states[: b * m].view(b, m, *states.shape[1:])
        actions = actions[: b * m].view(b, m, *actions.shape[1:])
        target = target[: b * m].view(b, m, *target.shape[1:])
        with self._autocast():
            pred = dyn(states, actions)
        return self._dynamics_update(_full(pred), target)

    def _dynamics_update(self, pred: torch.Tensor, target: torch.Tensor) -> float:
        scale = self.dynamics.obs_scale
        loss = ((pred - target) / scale).pow(2).sum(dim=(-2, -1)).mean() / self.n_valid
        self.opt_dynamics.zero_grad(set_to_none=True)
        loss.backward()
        self._clip(self.dynamics.parameters())
        self.opt_dynamics.step()
        self.steps["dynamics"] += 1
        return float(loss.detach())

    def rollout_loss(
        self, states: torch.Tensor, commands: torch.Tensor | None = None, policy: Policy | None = None
    ) -> torch.Tensor:
        """Negative H-step model return from ``states`` (B, 2k+1, H, W), normalised per actuator.

        Loss = mean over the batch of Σ_h (‖ô_{h+1}‖² + α‖a_h‖²) / (n_valid obs_scale²).
        ``commands`` (B, H, W): the DM command v_{t-1} of each state, for a policy whose
        linear path reads it (``nn.linear_path_levels``); the rollout advances it as the
        loop does, ``v ← l v + a``.

        With ``self.fast_rollout`` (default) and the stock networks, the shared-state modes
        (``mean``, ``member0``) run :meth:`_rollout_loss_split`: the same function, equal
        within float rounding; otherwise :meth:`rollout_loss_reference`.  ``policy``: the policy
        rolled out (default :attr:`policy`; the trainer's CNN-only fallback too).
        """
        policy = self.policy if policy is None else policy
        if self.fast_rollout and self._split_applies(states, commands, policy):
            return self._rollout_loss_split(states, commands, policy)
        return self.rollout_loss_reference(states, commands, policy)

    def rollout_loss_reference(
        self, states: torch.Tensor, commands: torch.Tensor | None = None, policy: Policy | None = None
    ) -> torch.Tensor:
        """:meth:`rollout_loss` as written: the state is shifted and both networks re-evaluated per step."""
        policy = self.policy if policy is None else policy
        cfg = self.cfg
        alpha, mode = cfg.rl.reward_alpha, cfg.nn.rollout
        m = self.dynamics.members
        s, v = states, None
        if getattr(policy, "lin_command", False):
            if commands is None:
                raise ValueError(
                    "the policy's linear path reads the DM command: rollout_loss(states, commands) "
                    "(a replay buffer that records commands)"
                )
            v = commands
        if mode == "members":
            s = s.unsqueeze(1).expand(-1, m, -1, -1, -1)
            v = None if v is None else v.unsqueeze(1).expand(-1, m, -1, -1)
        leak = cfg.integrator.leak
        total = s.new_zeros(())
        for _ in range(cfg.mdp.horizon):
            if v is None:
                a = policy(s)
            else:
                a = policy(s, v)
                v = leak * v + a
            pred = self.dynamics(s, a)  # (B, M, H, W)
            if mode == "members":
                o_next = scored = pred  # member m follows its own trajectory
            else:
                o_next = pred.mean(1)
                scored = pred[:, 0] if mode == "member0" else o_next
            total = total + scored.pow(2).sum(dim=(-2, -1)).mean() + alpha * a.pow(2).sum(dim=(-2, -1)).mean()
            s = self.layout.shift(s, o_next, a)
        return total / (self.n_valid * self.dynamics.obs_scale**2)

    # ------------------------------------------------------- split rollout
    def _split_applies(
        self, states: torch.Tensor, commands: torch.Tensor | None = None, policy: Policy | None = None
    ) -> bool:
        """The split rollout needs the stock networks, a shared state and H <= k + 1 (and the
        DM commands for a linear path that reads them)."""
        pol, dyn = self.policy if policy is None else policy, self.dynamics
        return (
            type(pol) is Policy
            and type(dyn) is EnsembleDynamics
            and "forward" not in vars(pol)
            and "forward" not in vars(dyn)
            and pol.arx_weight is None
            and (not getattr(pol, "lin_command", False) or commands is not None)
            and self.cfg.nn.rollout in ("mean", "member0")
            and states.ndim == 4
            and self.cfg.mdp.horizon <= self.layout.k + 1
            and bool(torch.equal(pol.obs_scale, dyn.obs_scale))
            and bool(torch.equal(pol.act_scale, dyn.act_scale))
        )

    def _shifted_first_layer(self, w: torch.Tensor, h: int) -> torch.Tensor:
        """First-layer weights for the *data* channels of s_0 as they sit in s_h.

        After h shifts, channel ``i`` of s_0's observation group (and of its action group)
        occupies slot ``i - h``: its weight is ``w[:, i - h]``, and channels ``i < h`` have
        left the state (weight zero).  ``w``'s channels beyond ``2k + 1`` (the dynamics'
        action input) are dropped.
        """
        k = self.layout.k
        z = w.new_zeros((w.shape[0], h) + w.shape[2:])
        return torch.cat([z, w[:, : k + 1 - h], z, w[:, k + 1 : 2 * k + 1 - h]], dim=1)

    def _new_channel_weights(self, w: torch.Tensor, h: int) -> torch.Tensor:
        """First-layer weights of the ``2h`` rollout channels of s_h: ô_1..ô_h, then a_0..a_{h-1}."""
        k = self.layout.k
        return torch.cat([w[:, k + 1 - h : k + 1], w[:, 2 * k + 1 - h : 2 * k + 1]], dim=1)

    def _rollout_loss_split(
        self, states: torch.Tensor, commands: torch.Tensor | None = None, policy: Policy | None = None
    ) -> torch.Tensor:
        """:meth:`rollout_loss_reference` for a shared state, with the first layers split by channel.

        Both first convolutions are linear in their input channels, and the channels of s_h
        that still hold *data* (from ``states``) are s_0's channels shifted by h.  So
        (1) the data part of every step's first layer is one convolution of the normalised
        s_0 with the H shifted weight sets stacked (the policy's with gradients into its
        weights only; the frozen dynamics' without autograd); (2) each step adds the
        convolution of its few rollout channels (ô_1..ô_h, a_0..a_h) only, the sole path
        gradients take back through the first layers; (3) the ensemble's first layer on a
        shared state is one dense convolution with its stacked member weights (the grouped
        convolution of the input repeated M times, the same sums).  No state is shifted or
        re-normalised.  Equal to the reference within float rounding (summation order).

        A linear path (``nn.linear_path``) reads every channel's modal coefficients: those of
        s_0's channels are computed once and shifted like the channels, each step adds the
        coefficients of its rollout channels (and of the DM command, advanced ``v <- l v + a``,
        when the path reads it), and the path's output goes to :meth:`Policy.head` as ``lin``.
        """
        cfg = self.cfg
        alpha, mode, horizon = cfg.rl.reward_alpha, cfg.nn.rollout, cfg.mdp.horizon
        pol, dyn = self.policy if policy is None else policy, self.dynamics
        k, cl = self.layout.k, torch.channels_last
        f_p, f_d = pol.conv1.out_channels, dyn.conv1.out_channels
        obs_scale, act_scale = dyn.obs_scale, dyn.act_scale
        slope_d = dyn.leaky_slope
        x0 = self.layout.normalise(states, obs_scale, act_scale).contiguous(memory_format=cl)
        wp, bp = pol.conv1.weight, pol.conv1.bias
        wd, bd = dyn.conv1.weight.detach(), dyn.conv1.bias.detach()
        w_stack = torch.cat([self._shifted_first_layer(wp, h) for h in range(horizon)])
        # one output per step; split (not sliced) so that backward concatenates the steps' gradients
        data_p = F.conv2d(x0, w_stack.contiguous(memory_format=cl), None, 1, 1).split(f_p, dim=1)
        with torch.no_grad():
            wd_stack = torch.cat([self._shifted_first_layer(wd, h) for h in range(horizon)])
            data_d = F.conv2d(x0, wd_stack.contiguous(memory_format=cl), None, 1, 1).split(f_d, dim=1)
        bp4 = bp.view(1, -1, 1, 1)
        new_obs, new_act = [], []  # normalised rollout channels (B, 1, H, W): ô_1.., a_0..
        o_t = self.layout.latest_obs(states)
        lin_w = pol.lin_weight
        if lin_w is not None:  # the linear path's coefficients (command units), s_0's once
            scale = torch.cat([obs_scale.expand(k + 1), act_scale.expand(k)])
            c0 = (x0.flatten(2) @ pol.lin_in.T) * scale[:, None]  # (B, 2k+1, m)
            c_obs, c_act = [], []  # coefficients of the rollout channels, (B, 1, m) each
            v = commands if pol.lin_command else None
            leak = cfg.integrator.leak
        total = states.new_zeros(())
        for h in range(horizon):
            z = data_p[h]
            if h:
                new = torch.cat(new_obs + new_act, dim=1).contiguous(memory_format=cl)
                z = z + F.conv2d(new, self._new_channel_weights(wp, h).contiguous(memory_format=cl), None, 1, 1)
            lin = None
            if lin_w is not None:  # s_h's rows: s_0's shifted by h, then the rollout channels
                rows = [c0[:, h : k + 1], *c_obs, c0[:, k + 1 + h :], *c_act]
                if v is not None:
                    rows.append((v.reshape(v.shape[0], -1) @ pol.lin_in.T).unsqueeze(1))
                u = torch.cat(rows, dim=1).flatten(1) @ lin_w  # (B, m)
                lin = (u @ pol.lin_out.T).view(states.shape[0], *states.shape[-2:])
            a = pol.head(z + bp4, o_t, lin=lin)  # (B, H, W)
            a_n = (a / act_scale).unsqueeze(1)
            if lin_w is not None:
                c_act.append((a_n.flatten(1) @ pol.lin_in.T * act_scale).unsqueeze(1))
                if v is not None:
                    v = leak * v + a
            new = torch.cat(new_obs + new_act + [a_n], dim=1).contiguous(memory_format=cl)
            w_new = torch.cat([self._new_channel_weights(wd, h), wd[:, 2 * k + 1 :]], dim=1)
            zd = data_d[h] + F.conv2d(new, w_new.contiguous(memory_format=cl), bd, 1, 1)
            y = F.leaky_relu(zd, slope_d)
            y = F.leaky_relu(dyn.conv2(y), slope_d)
            y = dyn.conv3(y) * obs_scale  # (B, M, H, W)
            if dyn.predict_delta:
                y = y + o_t.unsqueeze(1)
            pred = y * dyn.mask
            o_next = pred.mean(1)
            scored = pred[:, 0] if mode == "member0" else o_next
            total = total + scored.pow(2).sum(dim=(-2, -1)).mean() + alpha * a.pow(2).sum(dim=(-2, -1)).mean()
            new_obs.append((o_next / obs_scale).unsqueeze(1))
            new_act.append(a_n)
            if lin_w is not None:
                c_obs.append((new_obs[-1].flatten(1) @ pol.lin_in.T * obs_scale).unsqueeze(1))
            o_t = o_next
        return total / (self.n_valid * obs_scale**2)

    def policy_step(self, states: torch.Tensor, commands: torch.Tensor | None = None) -> float:
        """One Adam step of the policy through the (frozen) dynamics ensemble.

        ``commands``: v_{t-1} per state, for a policy that reads the DM command.
        """
        return self._step(self.policy, self.opt_policy, states, commands, "policy")

    def _step(self, policy, opt, states, commands, count: str) -> float:
        states = states.to(self.device)
        commands = None if commands is None else commands.to(self.device)
        self.dynamics.requires_grad_(False)
        try:
            with self._autocast():
                loss = _full(self.rollout_loss(states, commands, policy=policy))
            opt.zero_grad(set_to_none=True)
            loss.backward()
        finally:
            self.dynamics.requires_grad_(True)
        self._clip(policy.parameters())
        opt.step()
        self.steps[count] = self.steps.get(count, 0) + 1
        return float(loss.detach())

    def train_round(self, data, n_dynamics: int, n_policy: int, should_stop=None) -> dict:
        """``n_dynamics`` dynamics steps then ``n_policy`` policy steps on windows from ``data``.

        Returns mean losses and timings.  ``should_stop()`` is polled between steps.
        """
        bs = self.cfg.training.batch_size
        t0 = time.perf_counter()
        d_losses, p_losses, f_losses = [], [], []
        fallback = self.fallback_training
        for _ in range(n_dynamics):
            if should_stop is not None and should_stop():
                break
            d_losses.append(self.dynamics_step(data.sample(bs * self.dynamics.members, self.generator)))
        t1 = time.perf_counter()
        for _ in range(n_policy):
            if should_stop is not None and should_stop():
                break
            batch = data.sample(bs, self.generator)
            reads = getattr(self.policy, "lin_command", False)
            p_losses.append(self.policy_step(batch.states, batch.commands if reads else None))
            if fallback:  # on the same windows: the main policy's batches stay what they were
                f_losses.append(self.fallback_step(batch.states))
        t2 = time.perf_counter()
        return {
            "dynamics_loss": sum(d_losses) / len(d_losses) if d_losses else None,
            "policy_loss": sum(p_losses) / len(p_losses) if p_losses else None,
            "dynamics_s": t1 - t0,
            "policy_s": t2 - t1,
            "train_s": t2 - t0,
            "dynamics_steps": len(d_losses),
            "policy_steps": len(p_losses),
            **({"fallback_loss": sum(f_losses) / len(f_losses)} if f_losses else {}),
        }

    # ------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "dynamics": self.dynamics.state_dict(),
            "policy": self.policy.state_dict(),
            "opt_dynamics": self.opt_dynamics.state_dict(),
            "opt_policy": self.opt_policy.state_dict(),
            "generator": self.generator.get_state(),
            "steps": dict(self.steps),
            "rounds": self.rounds,
            "linear_fit": self.linear_fit,
            "cnn_state": self.cnn_state,
            "path_reset_from": self.path_reset_from,
            "opt_fallback": None if self.opt_fallback is None else self.opt_fallback.state_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.dynamics.load_state_dict(d["dynamics"])
        self.policy.load_state_dict(d["policy"])
        self._path_grad()  # the optimiser's parameters as they were when its state was saved
        self.opt_policy = self._policy_optimiser()
        self.opt_dynamics.load_state_dict(d["opt_dynamics"])
        self.opt_policy.load_state_dict(d["opt_policy"])
        self.generator.set_state(d["generator"])
        self.steps = dict(d["steps"])
        self.rounds = int(d.get("rounds", 0))  # checkpoints before the schedule: a constant rate anyway
        self.linear_fit = d.get("linear_fit")
        self.cnn_state = d.get("cnn_state")
        self.path_reset_from = int(d.get("path_reset_from", 0))
        self.opt_fallback = None
        if d.get("opt_fallback") is not None and self.policy.cnn_fallback is not None:
            self.opt_fallback = self._fallback_optimiser()
            self.opt_fallback.load_state_dict(d["opt_fallback"])
