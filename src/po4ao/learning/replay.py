"""Replay buffers of whole episodes and window sampling for training.

An episode of ``T`` frames is stored as ``obs[0..T]`` (o_0 and the observation after
each action) and ``act[0..T-1]``.  A training window ending at frame ``t`` holds the
state ``s_t`` (o_{t-k..t}, a_{t-k..t-1}), the action a_t and the target o_{t+1}: it
spans ``k + 2`` observations inside one episode, so windows never cross an episode
boundary (the policy, the misregistration or the plant may change there).

Buffers are preallocated tensors (bounded memory; ``share_memory()`` makes them
visible to a training process without copies).  There is one sampler,
:meth:`EpisodeBuffer.sample`: it keeps a gathered minibatch only if every episode it read
is still complete *after* the gather (the control side clears a slot's flag before it
starts overwriting it), so a trainer in another thread or process never mixes a recycled
slot's old and new episode; within one process the check always passes at once.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..control.state import StateLayout
from ..runs import atomic_torch_save, load_checkpoint_file

__all__ = ["EpisodeBuffer", "ReplayMixture", "Batch"]


class Batch(tuple):
    """``(states (n, 2k+1, H, W), actions (n, H, W), next_obs (n, H, W))``, and with a buffer
    that records the DM command a fourth ``commands (n, H, W)``: v_{t-1}, the command the
    loop held when it computed a_t."""

    @property
    def states(self):
        return self[0]

    @property
    def actions(self):
        return self[1]

    @property
    def next_obs(self):
        return self[2]

    @property
    def commands(self):
        """v_{t-1} per window, or None when the buffer does not record commands."""
        return self[3] if len(self) > 3 else None


class EpisodeBuffer:
    """Ring of the most recent ``capacity`` episodes.

    Parameters
    ----------
    capacity : int
        Episodes kept (the oldest is overwritten).
    episode_length : int
        Frames per episode T.
    shape : tuple
        Actuator image shape.
    k : int
        History length of the windows.
    commands : bool
        Also record the DM command: ``cmd[slot, i]`` is v_{i-1}, the command the loop held
        when it computed a_i (``cmd[slot, 0]``, the command at the episode's start, comes
        from :meth:`begin_episode`, the others from :meth:`append`).  Needed by the policy's
        linear path with ``nn.linear_path_levels``; off by default (it costs as much memory
        as the observations).
    """

    def __init__(self, capacity: int, episode_length: int, shape, k: int, dtype=torch.float32, commands: bool = False):
        if episode_length < k + 2:
            raise ValueError(f"episode_length {episode_length} is too short for windows of k={k}")
        self.capacity = int(capacity)
        self.T = int(episode_length)
        self.k = int(k)
        self.layout = StateLayout(k)
        self.shape = tuple(shape)
        self.obs = torch.zeros((capacity, self.T + 1) + self.shape, dtype=dtype)
        self.act = torch.zeros((capacity, self.T) + self.shape, dtype=dtype)
        self.cmd = torch.zeros((capacity, self.T + 1) + self.shape, dtype=dtype) if commands else None
        self.lengths = torch.zeros(capacity, dtype=torch.int64)  # frames stored per slot (T when complete)
        self.complete = torch.zeros(capacity, dtype=torch.bool)
        self.count = torch.zeros((), dtype=torch.int64)  # episodes ever started
        # the first episode a linear-path fit may use: set past a change of the system (the path
        # supervisor's trip, po4ao.agent.path_guard), so that the refit sees only what followed it
        self.fit_from = torch.zeros((), dtype=torch.int64)
        self._slot = -1
        self._t = 0

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        extra = () if self.cmd is None else (self.cmd,)
        return (self.obs, self.act, self.lengths, self.complete, self.count, self.fit_from) + extra

    @property
    def records_command(self) -> bool:
        """Whether :meth:`append` takes the command (:meth:`po4ao.loop.ControlLoop.run` passes it)."""
        return self.cmd is not None

    def share_memory(self) -> EpisodeBuffer:
        """Move storage to shared memory (for a training process)."""
        for t in self._tensors():
            t.share_memory_()
        return self

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated storage (observations, actions, commands, counters)."""
        return sum(t.numel() * t.element_size() for t in self._tensors())

    def episode_index(self, slot: int) -> int:
        """The episode number (0 = the first this buffer received) held in ``slot``."""
        c = int(self.count)
        return c - 1 - ((c - 1 - int(slot)) % self.capacity)

    @property
    def n_complete(self) -> int:
        return int(self.complete.sum())

    def begin_episode(self, obs0: torch.Tensor, command0: torch.Tensor | None = None) -> None:
        """Start a new episode at o_0 ``(H, W)`` or ``(1, H, W)``.

        ``command0`` (same shapes): the DM command at the start, needed when the buffer
        records commands.
        """
        if self.cmd is not None and command0 is None:
            raise ValueError("begin_episode: this buffer records commands; pass command0 (the DM command at o_0)")
        self._slot = int(self.count) % self.capacity
        self.complete[self._slot] = False
        self.lengths[self._slot] = 0
        self.obs[self._slot, 0].copy_(obs0.reshape(self.shape))
        if self.cmd is not None:
            self.cmd[self._slot, 0].copy_(command0.reshape(self.shape))
        self._t = 0
        self.count += 1

    def append(self, action: torch.Tensor, next_obs: torch.Tensor, command: torch.Tensor | None = None) -> None:
        """Record a_t, o_{t+1} and, when the buffer records commands, v_t (the command a_t
        produced); ``(H, W)`` or ``(1, H, W)``, any device."""
        if self._slot < 0:
            raise RuntimeError("begin_episode() must be called before append()")
        if self._t >= self.T:
            raise RuntimeError(f"episode is full ({self.T} frames)")
        if self.cmd is not None:
            if command is None:
                raise ValueError("append: this buffer records commands; pass command (v_t)")
            self.cmd[self._slot, self._t + 1].copy_(command.reshape(self.shape))
        self.act[self._slot, self._t].copy_(action.reshape(self.shape))
        self.obs[self._slot, self._t + 1].copy_(next_obs.reshape(self.shape))
        self._t += 1
        self.lengths[self._slot] = self._t

    def end_episode(self) -> None:
        """Mark the current episode complete (available for sampling)."""
        if self._slot >= 0 and self._t >= self.k + 1:
            self.complete[self._slot] = True
        self._slot = -1

    def sample(self, n: int, generator: torch.Generator, device="cpu", retries: int = 10) -> Batch:
        """``n`` windows drawn uniformly over all complete episodes and valid end frames.

        A draw whose episodes were recycled while it was gathered (possible only when the
        buffer is written by another thread or process) is redrawn, up to ``retries`` times.
        """
        for _ in range(retries):
            e, t = self.window_indices(n, generator)
            parts = self.windows(e, t)
            if self.cmd is not None:
                rows = e * (self.T + 1) + t  # v_{t-1} sits at cmd[e, t]
                parts = parts + (self.cmd.reshape((-1,) + self.shape).index_select(0, rows),)
            if bool(self.complete[e].all()):  # no slot was recycled while we read it
                return Batch(tuple(x.to(device) for x in parts))
        raise RuntimeError("could not sample a consistent minibatch (episodes recycled too fast)")

    def windows(self, e: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The windows ending at frames ``t`` of slots ``e``: ``StateLayout.windows`` of this buffer.

        The same tensors, gathered as rows of the flattened storage (one ``index_select`` per
        stored tensor: a window's k + 2 observations and k + 1 actions are consecutive rows)
        instead of by two-dimensional advanced indexing: a pure copy, bit-identical.
        """
        k, shape = self.k, self.shape
        n = e.numel()
        rows_o = (e * (self.T + 1) + t).unsqueeze(1) + torch.arange(-k, 2)  # o_{t-k} .. o_{t+1}
        rows_a = (e * self.T + t).unsqueeze(1) + torch.arange(-k, 1)  # a_{t-k} .. a_t
        o = self.obs.reshape((-1,) + shape).index_select(0, rows_o.flatten()).view((n, k + 2) + shape)
        a = self.act.reshape((-1,) + shape).index_select(0, rows_a.flatten()).view((n, k + 1) + shape)
        states = self.layout.assemble(o[:, : k + 1], a[:, :k], dim=1)
        return states, a[:, k].contiguous(), o[:, k + 1].contiguous()

    def window_indices(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(episode slot, end frame t) of ``n`` uniformly drawn windows.

        ``t`` lies in ``[k, length - 1]``: the window needs o_{t-k..t+1} and a_{t-k..t}.
        """
        slots = torch.nonzero(self.complete).squeeze(1)
        if slots.numel() == 0:
            raise RuntimeError("no complete episode to sample from")
        e = slots[torch.randint(slots.numel(), (n,), generator=generator)]
        u = torch.rand(n, generator=generator, dtype=torch.float64)
        t = self.k + (u * (self.lengths[e] - self.k).double()).long()
        return e, t

    def state_dict(self) -> dict:
        d = {
            "obs": self.obs,
            "act": self.act,
            "lengths": self.lengths,
            "complete": self.complete,
            "count": self.count,
            "fit_from": self.fit_from,
            "capacity": self.capacity,
            "T": self.T,
            "k": self.k,
            "shape": self.shape,
        }
        if self.cmd is not None:
            d["cmd"] = self.cmd
        return d

    def load_state_dict(self, d: dict, what: str = "buffer") -> None:
        for key in ("capacity", "T", "k"):
            if int(d[key]) != getattr(self, "T" if key == "T" else key):
                raise ValueError(f"{what}: checkpoint has {key}={d[key]}, this run has {getattr(self, key)}")
        if tuple(d["shape"]) != self.shape:
            raise ValueError(f"{what}: checkpoint actuator shape {tuple(d['shape'])} != {self.shape}")
        if (self.cmd is not None) != ("cmd" in d):
            raise ValueError(
                f"{what}: the checkpoint {'has' if 'cmd' in d else 'has no'} DM commands, this run "
                f"{'records' if self.cmd is not None else 'does not record'} them (nn.linear_path_levels)"
            )
        for key in ("obs", "act", "lengths", "complete", "count") + (("cmd",) if self.cmd is not None else ()):
            getattr(self, key).copy_(d[key])
        self.fit_from.fill_(int(d.get("fit_from", 0)))  # absent from checkpoints of before the path supervisor

    def save(self, path: str | Path) -> None:
        """Write the buffer atomically."""
        atomic_torch_save(self.state_dict(), path)

    def load(self, path: str | Path) -> None:
        """Read a buffer written by :meth:`save` (clear error if corrupt or mismatched)."""
        self.load_state_dict(load_checkpoint_file(path), what=str(path))


class ReplayMixture:
    """Minibatches from the warm-up buffer with probability ``p_warmup``, else the replay buffer."""

    def __init__(self, warmup: EpisodeBuffer, replay: EpisodeBuffer, p_warmup: float):
        self.warmup = warmup
        self.replay = replay
        self.p_warmup = float(p_warmup)

    def sample(self, n: int, generator: torch.Generator, device="cpu") -> Batch:
        """``n`` windows; the warm-up share is Binomial(n, p_warmup) (all of them while the replay is empty)."""
        if self.replay.n_complete == 0:
            return self.warmup.sample(n, generator, device)
        if self.warmup.n_complete == 0:
            return self.replay.sample(n, generator, device)
        n_w = int((torch.rand(n, generator=generator) < self.p_warmup).sum())
        parts = []
        if n_w:
            parts.append(self.warmup.sample(n_w, generator, device))
        if n - n_w:
            parts.append(self.replay.sample(n - n_w, generator, device))
        return Batch(tuple(torch.cat([p[i] for p in parts]) for i in range(len(parts[0]))))
