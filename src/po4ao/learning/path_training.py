"""The trainer's part for the policy's linear path: its fits, the reset after a change, the CNN-only fallback.

A mixin of :class:`po4ao.learning.trainer.Trainer` (it uses the trainer's configuration, policy,
optimisers and steps); kept apart so that the trainer's core (Algorithm 1's steps and rollouts)
reads on its own.
"""

from __future__ import annotations

import torch

from ..config import ConfigError

__all__ = ["PathTraining"]


class PathTraining:
    """Linear-path training (``nn.linear_path``): see :class:`po4ao.learning.trainer.Trainer`."""

    def _fallback_optimiser(self) -> torch.optim.Optimizer:
        """Adam for the CNN-only fallback, continuing the policy optimiser's moments of the same weights:
        the fallback trains on as the CNN would have without the path (a fresh Adam's first steps are
        lr-sized whatever the gradient, a jolt to a trained policy)."""
        pol = self.policy
        opt = torch.optim.Adam(pol.cnn_fallback.parameters(), lr=self.policy_lr(self.rounds))
        main = dict(pol.named_parameters())
        for n, p in pol.cnn_fallback.named_parameters():
            st = self.opt_policy.state.get(main[n])
            if st:
                opt.state[p] = {k: v.detach().clone() if torch.is_tensor(v) else v for k, v in st.items()}
        return opt

    @property
    def fallback_training(self) -> bool:
        """Whether the rounds train the CNN-only fallback: ``nn.linear_path_fallback = "trained"``
        and the path's law in the policy (its first fit done, not taken off after a change)."""
        pol = self.policy
        return pol.cnn_fallback is not None and self.opt_fallback is not None and float(pol.lin_fits) > 0

    def reset_path_after_change(self, data) -> int | None:
        """After the path supervisor's trip, train on as the CNN-only policy until the refit.

        When ``data.replay.fit_from`` marks a change that no refit has followed yet, the policy
        goes back to its state of before the first fit (the CNN only, the path zero: the
        control side's fallback, :mod:`po4ao.agent.path_guard`) and its optimiser restarts, so
        that what is published meanwhile is that policy learning the changed system.  Returns
        the change's replay episode when it resets, else None.
        """
        pol, last = self.policy, self.linear_fit
        if pol.lin_weight is None or self.cnn_state is None:
            return None
        since = int(data.replay.fit_from)
        if since <= max(0, self.path_reset_from):
            return None
        if last is not None and last.get("fit_from", 0) >= since:
            return None  # refit already on the changed system
        state = dict(self.cnn_state)
        if pol.cnn_fallback is not None:  # the CNN trained on to here, not the snapshot of the first fit
            for n, v in pol.cnn_fallback.state_dict().items():
                state[n] = state["cnn_fallback." + n] = v.detach().clone()
        pol.load_state_dict(state)
        self._path_grad()  # the path is zero until the refit: not trained meanwhile
        self.opt_policy = self._policy_optimiser()
        self.path_reset_from = since
        return since

    def fit_linear_path(self, data) -> dict | None:
        """Set the policy's linear path to the best state-space linear controller of the replay data.

        Done when ``nn.linear_path_fit_episodes > 0`` and ``data.replay`` has received that
        many episodes, then again every ``nn.linear_path_refit_episodes`` episodes (if > 0): the fit
        (:func:`po4ao.control.state_linear.fit_state_linear`) on every complete episode of
        ``data.warmup`` and ``data.replay``, with the plant's delay (:attr:`delay`) or, without
        one, the delay identified from the data.  The CNN's
        correction restarts from zero (last layer and skip), so the policy is then the fitted
        law, and the policy optimiser restarts (its moments belong to the old function).  In
        ``sync`` mode the fit runs on ``nn.linear_path_fit_threads`` torch threads.

        Returns
        -------
        dict or None
            The fit's summary (also kept in :attr:`linear_fit` and the checkpoint), or None
            when nothing was done.
        """
        from ..control.state_linear import fit_state_linear, modal_runs

        n, every = self.cfg.nn.linear_path_fit_episodes, self.cfg.nn.linear_path_refit_episodes
        pol = self.policy
        if pol.lin_weight is None or n <= 0:
            return None
        count = int(data.replay.count)
        if count < n:
            return None
        last = self.linear_fit
        since = int(data.replay.fit_from)  # > 0: the system changed there (the path supervisor's trip)
        if since > 0 and (last is None or since > last.get("fit_from", 0)):
            # refit on what followed the change, once enough of it is in the replay buffer
            if count < since + max(1, self.cfg.realtime.path_refit_episodes):
                return None
        elif last is not None and (every <= 0 or count < last.get("replay_episodes", count) + every):
            return None
        # past a change, only what followed it (not the warm-up); else every episode kept
        buffers, first = ([data.replay], [since]) if since > 0 else ([data.warmup, data.replay], None)
        runs = modal_runs(buffers, torch.linalg.pinv(self.modes.double()), self.mask, first_episode=first)
        threads, before = self.cfg.nn.linear_path_fit_threads, torch.get_num_threads()
        switch = bool(threads) and self.cfg.realtime.mode == "sync"  # process-wide: only where nothing else runs
        if switch:
            torch.set_num_threads(threads)
        try:
            fit = fit_state_linear(
                runs,
                self.layout.k,
                self.delay,
                levels=self.cfg.nn.linear_path_levels,
                leak=self.cfg.integrator.leak,
                consume=True,  # the modal runs go as their series are built (~0.2 GB at ghost-like's size)
            )
        except ConfigError as e:
            if since > 0 and e.key == "train_frames":  # too few post-change episodes yet: the next round
                return None
            raise
        finally:
            if switch:  # a parallel mode's trainer thread never touches the process-wide setting
                torch.set_num_threads(before)
        if self.cnn_state is None:  # the CNN-only policy the supervisor falls back to, kept to learn on
            self.cnn_state = {k: v.detach().clone() for k, v in pol.state_dict().items()}
        if pol.cnn_fallback is not None and float(pol.lin_fits) == 0:
            # the CNN controls alone up to here (the first fit, or a refit after a change): it becomes the
            # fallback, which trains on beside the path's policy from now on
            pol.cnn_fallback.load_state_dict(pol.cnn_state())
            self.opt_fallback = self._fallback_optimiser()
        with torch.no_grad():
            pol.lin_weight.copy_(fit.weight.to(pol.lin_weight.device))
            pol.conv3.weight.zero_()
            pol.conv3.bias.zero_()
            if pol.skip is not None:
                pol.skip.zero_()
            pol.lin_fits.add_(1)
        self._path_grad()  # nn.linear_path_trainable: the fitted law learns on from here
        self.opt_policy = self._policy_optimiser()
        self.linear_fit = {
            "delay": fit.delay,
            "delay_from": "plant" if self.delay is not None else "data",
            "fit_s": fit.fit_s,
            "episodes": fit.info["episodes"],
            "windows": fit.n_windows,
            "held_out_error": float(fit.val_error.sum()),
            "held_out_base_error": float(fit.base_error.sum()),
            "held_out_energy": float(fit.val_energy.sum()),
            "ridge_counts": fit.info["ridge_counts"],
            "levels": fit.levels,
            "at_round": self.rounds,
            "replay_episodes": count,
            "fits": 1 if last is None else int(last.get("fits", 1)) + 1,
            "fit_from": since,
        }
        return dict(self.linear_fit)

    def fallback_step(self, states: torch.Tensor) -> float:
        """One Adam step of the CNN-only fallback (:attr:`Policy.cnn_fallback`) on the same rollout loss."""
        return self._step(self.policy.cnn_fallback, self.opt_fallback, states, None, "fallback")
