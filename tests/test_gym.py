"""The Gymnasium environments: gymnasium's own checker, the reward, and the same physics as the loop."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from po4ao.control.integrator import IntegratorController  # noqa: E402
from po4ao.gym import PO4AOEnv, PO4AOVectorEnv, register_envs  # noqa: E402
from po4ao.loop import ControlLoop  # noqa: E402
from po4ao.sim import AOSystem, get_scenario  # noqa: E402


def test_env_passes_gymnasium_check_env():
    env = PO4AOEnv(scenario="tiny", k=2, episode_length=20)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (5, 8, 8) and env.action_space.shape == (8, 8)


def test_integrator_through_the_env_equals_the_loop():
    """a_t = g o_t fed through the env gives exactly the loop's integrator run, and the reward."""
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    env = PO4AOEnv(plant=AOSystem(sc), k=2, episode_length=200, alpha=0.1, action_bound=10.0)
    obs, _ = env.reset(seed=5)
    rewards, truncated = [], False
    while not truncated:
        a = 0.4 * obs[2]  # channel k = 2 is o_t
        obs, r, term, truncated, info = env.step(a)
        assert not term
        rewards.append((r, info["obs_sq"], float((a * a).sum())))
    loop = ControlLoop(AOSystem(sc), k=2)
    loop.reset(5)
    ref = loop.run(IntegratorController(0.4), 200)
    np.testing.assert_allclose([o for _, o, _ in rewards], ref.obs_sq[:, 0].numpy(), rtol=1e-5, atol=1e-9)
    for r, o, a2 in rewards:
        assert r == pytest.approx(-(o + 0.1 * a2), rel=1e-6)
    assert len(rewards) == 200


def test_same_seed_same_episode_and_registered_ids():
    register_envs()
    e1, e2 = gymnasium.make("po4ao/Tiny-v0"), gymnasium.make("po4ao/Tiny-v0")
    o1, _ = e1.reset(seed=3)
    o2, _ = e2.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    a = e1.action_space.sample() * 0
    assert e1.step(a)[1] == e2.step(a)[1]
    o3, _ = e1.reset(seed=4)
    assert not np.array_equal(o1, o3)
    assert e1.spec.max_episode_steps == 300 and gymnasium.make("po4ao/GhostLike-v0").spec.max_episode_steps == 500


def test_vector_env_steps_independent_systems_and_autoresets():
    env = PO4AOVectorEnv(num_envs=3, scenario="tiny", k=2, episode_length=5)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 5, 8, 8)
    acts = np.zeros((3, 8, 8), np.float32)
    for i in range(5):
        obs, rew, term, trunc, info = env.step(acts)
    assert rew.shape == (3,) and trunc.all() and not term.any()
    assert len(set(np.round(rew, 12))) == 3  # independent turbulence per system
    obs, rew, term, trunc, info = env.step(acts)  # the autoreset step
    assert (rew == 0).all() and not trunc.any() and np.isnan(info["obs_sq"]).all()  # same keys, no frame run
