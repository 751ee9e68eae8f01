"""Preallocated telemetry history and the DM command integrator."""

from __future__ import annotations

import torch

from .state import StateLayout

__all__ = ["History", "CommandIntegrator"]


class History:
    """The MDP state s_t = (o_t ... o_{t-k}, a_{t-1} ... a_{t-k}) as a CNN input image.

    Observations and actions are kept in "double-written" ring buffers: each new frame
    is written at ``p`` and ``p + L`` so that the last ``L`` frames are always one
    contiguous slice, oldest first.  :meth:`state` assembles them into one preallocated
    tensor with one copy; nothing is allocated per frame.

    The channel layout of the state, ``(batch, 2k + 1, n_act, n_act)``, is
    :class:`~po4ao.control.state.StateLayout`'s (``self.layout``).

    Parameters
    ----------
    batch : int
        Independent systems.
    shape : tuple of int
        Actuator image shape ``(n_act, n_act)``.
    k : int
        History length (number of past actions; k + 1 observations).
    device, dtype
        Where the history lives (the inference device).
    """

    def __init__(self, batch: int, shape: tuple[int, int], k: int, device="cpu", dtype=torch.float32):
        self.layout = StateLayout(k)
        self.k = int(k)
        self.batch = int(batch)
        self.shape = tuple(shape)
        no, na = k + 1, k
        self._obs = torch.zeros((batch, 2 * no) + self.shape, device=device, dtype=dtype)
        self._act = torch.zeros((batch, 2 * na) + self.shape, device=device, dtype=dtype)
        self._state = torch.zeros((batch, no + na) + self.shape, device=device, dtype=dtype)
        self._po = 0
        self._pa = 0
        self.command: torch.Tensor | None = None
        """``(batch, n_act, n_act)`` the DM command the loop holds (v_{t-1} while a_t is
        computed): :class:`po4ao.loop.ControlLoop` sets it to its integrator's buffer; None
        for a history used alone.  Read by controllers that need the command level (the
        policy's linear path with ``nn.linear_path_levels``)."""

    @property
    def channels(self) -> int:
        """Number of state channels, ``2k + 1``."""
        return self.layout.channels

    def reset(self, obs0: torch.Tensor | None = None) -> None:
        """Clear the history (zeros) and optionally push a first observation."""
        self._obs.zero_()
        self._act.zero_()
        self._po = self._pa = 0
        if obs0 is not None:
            self.push_obs(obs0)

    def push_obs(self, obs: torch.Tensor) -> None:
        """Append observation ``(batch, n_act, n_act)``."""
        no = self.k + 1
        self._obs[:, self._po].copy_(obs)
        self._obs[:, self._po + no].copy_(obs)
        self._po = (self._po + 1) % no

    def push_action(self, act: torch.Tensor) -> None:
        """Append action ``(batch, n_act, n_act)``."""
        na = self.k
        self._act[:, self._pa].copy_(act)
        self._act[:, self._pa + na].copy_(act)
        self._pa = (self._pa + 1) % na

    @property
    def latest_obs(self) -> torch.Tensor:
        """o_t, ``(batch, n_act, n_act)`` (a view)."""
        no = self.k + 1
        return self._obs[:, (self._po - 1) % no]

    def obs_window(self) -> torch.Tensor:
        """``(batch, k + 1, n_act, n_act)`` view, oldest first."""
        return self._obs[:, self._po : self._po + self.k + 1]

    def act_window(self) -> torch.Tensor:
        """``(batch, k, n_act, n_act)`` view, oldest first."""
        return self._act[:, self._pa : self._pa + self.k]

    def get_state(self) -> dict:
        return {"obs": self._obs.cpu().clone(), "act": self._act.cpu().clone(), "po": self._po, "pa": self._pa}

    def set_state(self, d: dict) -> None:
        self._obs.copy_(d["obs"])
        self._act.copy_(d["act"])
        self._po, self._pa = int(d["po"]), int(d["pa"])

    def state(self) -> torch.Tensor:
        """The state image ``(batch, 2k + 1, n_act, n_act)`` (a reused buffer)."""
        return self.layout.assemble(self.obs_window(), self.act_window(), out=self._state, dim=1)


class CommandIntegrator:
    """DM command v_t = clip(l v_{t-1} + a_t) on the valid actuators.

    Parameters
    ----------
    mask : torch.Tensor
        ``(n_act, n_act)`` valid-actuator mask.
    batch : int
        Independent systems.
    leak : float
        Leak factor l (0 < l <= 1).
    clip : float
        Commands are clipped to ``[-clip, clip]`` (normalised units, 1 = full stroke).
    """

    def __init__(
        self, mask: torch.Tensor, batch: int, leak: float = 0.99, clip: float = 1.0, device="cpu", dtype=torch.float32
    ):
        if not 0 < leak <= 1:
            raise ValueError(f"leak must be in (0, 1], got {leak}")
        self.leak = float(leak)
        self.clip = float(clip)
        self.mask = mask.to(device=device, dtype=dtype)
        self.command = torch.zeros((batch,) + tuple(mask.shape), device=device, dtype=dtype)

    def reset(self) -> None:
        """Flat DM."""
        self.command.zero_()

    def update(self, action: torch.Tensor) -> torch.Tensor:
        """Apply action a_t; returns the new command v_t (the internal buffer)."""
        self.command.mul_(self.leak).add_(action)
        self.command.clamp_(-self.clip, self.clip).mul_(self.mask)
        return self.command
