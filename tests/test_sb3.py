"""The Stable-Baselines3 example (examples/sb3_tiny.py): it trains, evaluates on held-out seeds, replays."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

sb3 = pytest.importorskip("stable_baselines3")


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "sb3_tiny.py"
    spec = importlib.util.spec_from_file_location("sb3_tiny_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sb3_example_trains_and_its_harness_is_deterministic(tmp_path, capsys):
    ex = _load_example()
    model_path = tmp_path / "ppo.zip"
    ret = ex.main(
        [
            "--algo",
            "ppo",
            "--steps",
            "512",
            "--seed",
            "0",
            "--eval-seed",
            "1000",
            "--eval-episodes",
            "2",
            "--save",
            str(model_path),
            "--json",
        ]
    )
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r == ret
    assert (r["algo"], r["steps"], r["train_seed"], r["eval_seeds"]) == ("ppo", 512, 0, [1000, 1001])
    assert r["trained_frames"] == 512 and r["train_episodes"] >= 2  # one rollout: 300-frame episodes
    numbers = [
        "agent_obs_sq",
        "agent_reward",
        "untrained_obs_sq",
        "integrator_obs_sq",
        "zero_obs_sq",
        "gain",
        "param_change",
        "train_s",
    ]
    assert all(math.isfinite(r[k]) for k in numbers), r
    # training happened: the policy moved and acts differently from its untrained self
    assert r["param_change"] > 1e-3
    assert abs(r["agent_obs_sq"] - r["untrained_obs_sq"]) > 1e-6
    # the saved model, reloaded and evaluated again on the same seeds, gives the same frames exactly
    model = sb3.PPO.load(model_path, device="cpu")
    again = ex.evaluate(ex.make_env(), lambda obs: model.predict(obs, deterministic=True)[0], r["eval_seeds"])
    assert again["obs_sq"] == r["agent_obs_sq"] and again["reward"] == r["agent_reward"]
    # physics sanity of the harness: the closed loop beats the flat command by far
    assert 0 < r["integrator_obs_sq"] < 0.2 * r["zero_obs_sq"]
    assert r["agent_reward"] <= -r["agent_obs_sq"] + 1e-12  # reward = -‖o‖² - α‖a‖²
