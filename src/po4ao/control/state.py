"""The MDP state image s_t, owned in one place.

PO4AO's state (paper Sect. 3) is ``s_t = (o_t ... o_{t-k}, a_{t-1} ... a_{t-k})``, fed to
both CNNs as one image of ``2k + 1`` channels on the actuator grid.  Its channel layout,
oldest first in each group::

    [o_{t-k}, ..., o_{t-1}, o_t, a_{t-k}, ..., a_{t-1}]
     0 ....................  k   k+1 ............. 2k

:class:`StateLayout` is the only code that knows it: the history ring
(:class:`po4ao.control.history.History`, below the learning layer), the replay sampler, the models and the
policy rollouts all go through it.
"""

from __future__ import annotations

import torch

__all__ = ["StateLayout"]


class StateLayout:
    """Channel layout of the state image for history length ``k``.

    Parameters
    ----------
    k : int
        History length: ``k`` past actions and ``k + 1`` observations.
    """

    def __init__(self, k: int):
        if int(k) < 1:
            raise ValueError(f"history length k must be >= 1, got {k}")
        self.k = int(k)

    def __repr__(self) -> str:
        return f"StateLayout(k={self.k})"

    def __eq__(self, other) -> bool:
        return isinstance(other, StateLayout) and other.k == self.k

    @property
    def channels(self) -> int:
        """State channels, ``2k + 1``."""
        return 2 * self.k + 1

    @property
    def n_obs(self) -> int:
        """Observation channels, ``k + 1``."""
        return self.k + 1

    @property
    def latest(self) -> int:
        """Channel of ``o_t``."""
        return self.k

    # ------------------------------------------------------------- views
    def observations(self, state: torch.Tensor) -> torch.Tensor:
        """``(..., k + 1, H, W)`` view of o_{t-k..t}."""
        return state[..., : self.k + 1, :, :]

    def actions(self, state: torch.Tensor) -> torch.Tensor:
        """``(..., k, H, W)`` view of a_{t-k..t-1}."""
        return state[..., self.k + 1 :, :, :]

    def latest_obs(self, state: torch.Tensor) -> torch.Tensor:
        """``(..., H, W)`` view of o_t."""
        return state[..., self.k, :, :]

    # ------------------------------------------------------------- building
    def assemble(
        self, obs: torch.Tensor, act: torch.Tensor, out: torch.Tensor | None = None, dim: int = -3
    ) -> torch.Tensor:
        """The state from ``obs`` (o_{t-k..t}, ``k + 1`` channels) and ``act`` (a_{t-k..t-1}).

        ``out`` (optional) receives the result without allocation (the history's buffer).
        """
        if out is None:
            return torch.cat([obs, act], dim=dim)
        return torch.cat([obs, act], dim=dim, out=out)

    def normalise(self, state: torch.Tensor, obs_scale: torch.Tensor, act_scale: torch.Tensor) -> torch.Tensor:
        """The state with observation channels divided by ``obs_scale`` and actions by ``act_scale``."""
        return torch.cat([self.observations(state) / obs_scale, self.actions(state) / act_scale], dim=-3)

    def shift(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """s_{t+1} from s_t, the new observation o_{t+1} and the action a_t (differentiable).

        Parameters
        ----------
        state : ``(..., 2k + 1, H, W)``
        obs, act : ``(..., H, W)``
        """
        o = self.observations(state)
        a = self.actions(state)
        return torch.cat([o[..., 1:, :, :], obs.unsqueeze(-3), a[..., 1:, :, :], act.unsqueeze(-3)], dim=-3)

    def windows(
        self, obs: torch.Tensor, act: torch.Tensor, episode: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Training windows ending at frame ``t`` of stored episodes.

        Parameters
        ----------
        obs : ``(E, T + 1, H, W)``
            Stored observations o_0..o_T per episode slot.
        act : ``(E, T, H, W)``
            Stored actions a_0..a_{T-1}.
        episode, t : ``(n,)`` int64
            Episode slot and end frame of each window (``k <= t <= T - 1``).

        Returns
        -------
        states : ``(n, 2k + 1, H, W)``
        actions : ``(n, H, W)``
            a_t.
        next_obs : ``(n, H, W)``
            o_{t+1}.
        """
        steps = torch.arange(-self.k, 1)
        idx = t[:, None] + steps[None, :]
        o = obs[episode[:, None], idx]  # (n, k+1, H, W)
        a = act[episode[:, None], idx]  # (n, k+1, H, W): a_{t-k..t}
        return self.assemble(o, a[:, :-1], dim=1), a[:, -1], obs[episode, t + 1]
