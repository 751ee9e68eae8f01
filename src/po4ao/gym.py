"""Gymnasium environments over any pipeline, for model-free RL comparisons (``pip install 'po4ao[gym]'``).

:class:`PO4AOEnv` is a ``gymnasium.Env`` over one plant (batch 1), :class:`PO4AOVectorEnv` a
``gymnasium.vector.VectorEnv`` over the batched embedded simulator (independent turbulence per
system).  Both use po4ao's own control loop, so the physics, the command integrator and the
delay are exactly those PO4AO and the integrator see:

observation
    The MDP state image ``s_t`` (``2k + 1`` channels on the actuator grid, the layout of
    :class:`~po4ao.control.state.StateLayout`), float32, normalised DM units.
action
    The command increment ``a_t`` ``(n_act, n_act)``, bounded by ``action_bound`` and zeroed
    outside the valid mask; the loop applies ``v_t = clip(l v_{t-1} + a_t)``.
reward
    ``-‖o_{t+1}‖² - α‖a_t‖²`` (the paper's reward, normalised units²).
episodes
    ``episode_length`` frames, then ``truncated``; nothing terminates.

Ids ``po4ao/Tiny-v0`` and ``po4ao/GhostLike-v0`` (each with one extra frame of delay, 2
frames in total): call :func:`register_envs` once (importing this module registers nothing),
then ``gymnasium.make("po4ao/Tiny-v0")``.
"""

from __future__ import annotations

import numpy as np
import torch

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - the optional extra is missing
    raise ImportError("po4ao.gym needs the optional extra: pip install 'po4ao[gym]'") from e

from .backends import make_plant
from .control.history import History
from .loop import ControlLoop
from .sim.scenarios import get_scenario

__all__ = ["PO4AOEnv", "PO4AOVectorEnv", "register_envs", "ENV_IDS"]

ENV_IDS = {
    "po4ao/Tiny-v0": {"scenario": "tiny", "overrides": ("loop.extra_delay_frames=1",), "episode_length": 300},
    "po4ao/GhostLike-v0": {
        "scenario": "ghost-like",
        "overrides": ("loop.extra_delay_frames=1",),
        "episode_length": 500,
    },
}
"""Registered environment ids and their keyword arguments."""


class _Action:
    """A controller that returns the action it was given (the agent is outside the loop)."""

    def __init__(self, shape):
        self.a = torch.zeros(shape)

    def act(self, history: History) -> torch.Tensor:
        return self.a


def _spaces(grid, k: int, bound: float):
    h, w = grid.shape
    obs = spaces.Box(-np.inf, np.inf, shape=(2 * k + 1, h, w), dtype=np.float32)
    act = spaces.Box(-bound, bound, shape=(h, w), dtype=np.float32)
    return obs, act


class PO4AOEnv(gymnasium.Env):
    """One AO loop as a Gymnasium environment (see the module docstring).

    Parameters
    ----------
    plant : Pipeline, optional
        Any plant with ``batch == 1``; default: ``make_plant(get_scenario(scenario, overrides))``.
    scenario : str
        Scenario preset when ``plant`` is not given.
    overrides : sequence of str
        ``section.key=value`` scenario overrides.
    k : int
        History length of the state image.
    episode_length : int
        Frames per episode.
    action_bound : float
        Bound of each actuator's command increment (normalised DM units per frame).
    alpha : float
        Action penalty α of the reward.
    leak : float
        Leak of the command integrator.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        plant=None,
        scenario: str = "tiny",
        overrides=(),
        k: int = 4,
        episode_length: int = 300,
        action_bound: float = 0.1,
        alpha: float = 0.1,
        leak: float = 0.99,
    ):
        plant = plant if plant is not None else make_plant(get_scenario(scenario, list(overrides)))
        if plant.batch != 1:
            raise ValueError(f"PO4AOEnv runs one system; plant.batch is {plant.batch} (use PO4AOVectorEnv)")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.plant = plant
        self.loop = ControlLoop(plant, k=k, leak=leak)
        self.grid = plant.grid
        self.mask = self.grid.mask.to(torch.float32)
        self.k, self.T, self.bound, self.alpha = int(k), int(episode_length), float(action_bound), float(alpha)
        self.observation_space, self.action_space = _spaces(self.grid, self.k, self.bound)
        self._ctrl = _Action((1,) + tuple(self.grid.shape))
        self._t = 0

    def _obs(self) -> np.ndarray:
        return self.loop.history.state()[0].numpy().copy()

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        plant_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self.loop.reset(plant_seed)
        self._t = 0
        return self._obs(), {"plant_seed": plant_seed}

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(self.grid.shape)
        a = a.clamp(-self.bound, self.bound) * self.mask
        self._ctrl.a.copy_(a.unsqueeze(0))
        res = self.loop.run(self._ctrl, 1)
        self._t += 1
        reward = -(float(res.obs_sq[0, 0]) + self.alpha * float(torch.sum(a * a)))
        info = {"obs_sq": float(res.obs_sq[0, 0])}
        if res.residual_rms_nm is not None:
            info["residual_rms_nm"] = float(res.residual_rms_nm[0, 0])
        return self._obs(), reward, False, self._t >= self.T, info


class PO4AOVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` independent systems of the batched embedded simulator, stepped as one.

    Every sub-environment has the same episode length, so all truncate together; the next
    ``step`` after a truncation resets them all (``autoreset_mode`` ``NextStep``).
    """

    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 4,
        scenario: str = "tiny",
        overrides=(),
        k: int = 4,
        episode_length: int = 300,
        action_bound: float = 0.1,
        alpha: float = 0.1,
        leak: float = 0.99,
    ):
        plant = make_plant(get_scenario(scenario, list(overrides)), batch=int(num_envs))
        if plant.batch != num_envs:
            raise ValueError(f"the backend returned batch {plant.batch}, asked for {num_envs}")
        self.num_envs = int(num_envs)
        self.plant, self.grid = plant, plant.grid
        self.loop = ControlLoop(plant, k=k, leak=leak)
        self.mask = self.grid.mask.to(torch.float32)
        self.k, self.T, self.bound, self.alpha = int(k), int(episode_length), float(action_bound), float(alpha)
        self.single_observation_space, self.single_action_space = _spaces(self.grid, self.k, self.bound)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._ctrl = _Action((self.num_envs,) + tuple(self.grid.shape))
        self._t = 0
        self._needs_reset = False
        self._rng = np.random.default_rng()

    def _obs(self) -> np.ndarray:
        return self.loop.history.state().numpy().copy()

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        plant_seed = int(self._rng.integers(2**31 - 1)) if seed is None else int(seed)
        self.loop.reset(plant_seed)
        self._t = 0
        self._needs_reset = False
        return self._obs(), {}

    def step(self, actions):
        n = self.num_envs
        if self._needs_reset:  # autoreset (NextStep): this step only resets
            obs, _ = self.reset()
            zeros = np.zeros(n, dtype=np.float64)  # the same info keys as every step (no frame was run)
            return obs, zeros, np.zeros(n, bool), np.zeros(n, bool), {"obs_sq": np.full(n, np.nan)}
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32)).reshape((n,) + tuple(self.grid.shape))
        a = a.clamp(-self.bound, self.bound) * self.mask
        self._ctrl.a.copy_(a)
        res = self.loop.run(self._ctrl, 1)
        self._t += 1
        o2 = res.obs_sq[0].double().numpy()
        rewards = -(o2 + self.alpha * torch.sum(a * a, dim=(1, 2)).double().numpy())
        truncated = np.full(n, self._t >= self.T)
        self._needs_reset = bool(truncated[0])
        return self._obs(), rewards, np.zeros(n, bool), truncated, {"obs_sq": o2}


def register_envs() -> None:
    """Register :data:`ENV_IDS` with gymnasium (idempotent)."""
    for env_id, kwargs in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            # max_episode_steps: the env truncates itself there; tools read it from the spec
            gymnasium.register(
                id=env_id,
                entry_point="po4ao.gym:PO4AOEnv",
                kwargs=dict(kwargs),
                max_episode_steps=int(kwargs["episode_length"]),
            )
