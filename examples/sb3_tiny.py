"""A Stable-Baselines3 agent on ``po4ao/Tiny-v0``, next to the integrator and zero action.

A harness for model-free RL comparisons on po4ao's plants (``pip install 'po4ao[sb3]'``)::

    python examples/sb3_tiny.py --algo ppo --steps 3000 --seed 0

It trains an SB3 agent (PPO, SAC or TD3, ``MlpPolicy``, SB3's default hyper-parameters but
for the replay buffer / rollout size) for ``--steps`` frames on the training seed (PPO: a few
seconds per thousand frames on one CPU core; SAC and TD3 take a gradient step per frame, tens
of ms each), then runs, on held-out plant seeds (``--eval-seed`` on, checked to be no
training episode's seed) and the same frames, through the same wrapped environment:

- the trained agent (deterministic actions),
- the same agent before training (same initialisation seed),
- the integrator ``a_t = g o_t`` (``g`` scanned by :func:`po4ao.jobs.gain_scan.gain_scan`
  on the training seed unless ``--gain`` is given; clipped by the env's action bound),
- the zero action (the command stays flat: open loop),

and prints mean reward and mean ‖o‖² per frame for each (``--json``: one JSON object as
the last line of stdout).

What it shows: that an SB3 agent runs on the env, how it scores against the baselines on
frames it did not see, and the wall time of its training.  What it does not show: how
model-free RL compares with PO4AO or the integrator.  A few thousand frames are far too few
for an SB3 agent to learn a controller: the action is a command *increment*, so any bias of
the policy is integrated by the loop, and at 3000 frames the agents we ran (PPO, SAC)
scored worse than the zero action.  The numbers are a harness for comparisons, not a result.

The agent sees flat spaces, the form SB3's ``MlpPolicy`` is built for: the state image
``(2k + 1, n_act, n_act)`` flattened by ``gymnasium.wrappers.FlattenObservation``, and a flat
action in ``[-1, 1]`` (a normalised box, which SB3's action squashing and clipping assume)
that :class:`FlatUnitAction` reshapes and scales to the env's bounded ``(n_act, n_act)``
command increment.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium
import numpy as np
import torch
from gymnasium.wrappers import FlattenObservation

from po4ao.gym import ENV_IDS, register_envs

ENV_ID = "po4ao/Tiny-v0"


class FlatUnitAction(gymnasium.ActionWrapper):
    """Flat actions in ``[-1, 1]^(n_act²)``, mapped to the env's ``(n_act, n_act)`` increment.

    Also records the plant seed of every reset (``plant_seeds``), to check that evaluation
    episodes are held out from training.
    """

    def __init__(self, env):
        super().__init__(env)
        box = env.action_space
        self._shape, self._high = box.shape, box.high.astype(np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (int(np.prod(box.shape)),), np.float32)
        self.plant_seeds = []

    def action(self, action):
        return np.clip(np.asarray(action, np.float32), -1, 1).reshape(self._shape) * self._high

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.plant_seeds.append(info["plant_seed"])
        return obs, info


def make_env() -> FlattenObservation:
    """``po4ao/Tiny-v0`` with flat observations and flat unit actions."""
    register_envs()
    return FlattenObservation(FlatUnitAction(gymnasium.make(ENV_ID)))


def integrator(env, gain: float):
    """The integrator ``a_t = g o_t`` as a function of the flat observation (flat unit action)."""
    base = env.unwrapped
    c, (h, w) = 2 * base.k + 1, base.grid.shape
    return lambda obs: np.clip(gain * obs.reshape(c, h, w)[base.k] / base.bound, -1, 1).ravel()


def evaluate(env, act, seeds) -> dict:
    """Run ``act(obs) -> action`` for one episode per seed: mean reward and ‖o‖² per frame."""
    rewards, obs_sq = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(act(obs))
            rewards.append(r)
            obs_sq.append(info["obs_sq"])
            done = term or trunc
    return {"reward": float(np.mean(rewards)), "obs_sq": float(np.mean(obs_sq))}


def scan_gain(seed: int) -> float:
    """The best integrator gain of the env's scenario (po4ao's gain scan, training seed)."""
    from po4ao.backends import make_plant
    from po4ao.jobs.gain_scan import gain_scan
    from po4ao.sim import get_scenario

    kw = ENV_IDS[ENV_ID]
    sc = get_scenario(kw["scenario"], list(kw["overrides"]))
    return gain_scan(lambda b: make_plant(sc, batch=b, identical_batch=True), frames=1000, seed=seed).best_gain


def build_model(algo: str, env, steps: int, seed: int):
    """An SB3 model with defaults, except a replay buffer / rollout sized to ``steps``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import Logger

    if algo == "ppo":
        model = sb3.PPO("MlpPolicy", env, n_steps=min(512, steps), batch_size=64, seed=seed, verbose=0)
    else:
        cls = {"sac": sb3.SAC, "td3": sb3.TD3}[algo]
        model = cls(
            "MlpPolicy", env, buffer_size=max(steps, 1), learning_starts=min(100, steps // 2), seed=seed, verbose=0
        )
    # a logger with no outputs: SB3's default makes an empty SB3-<date> folder in the temp directory per run
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _policy_params(model) -> torch.Tensor:
    """The actor's parameters as one vector (the whole policy for PPO)."""
    net = getattr(model, "actor", None) or model.policy
    return torch.cat([p.detach().flatten() for p in net.parameters()]).clone()


def main(argv=None) -> dict:
    """Train, evaluate, print the table (and the JSON line); returns the JSON object."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", choices=("ppo", "sac", "td3"), default="ppo")
    ap.add_argument("--steps", type=int, default=3000, help="training frames (PPO: rounded up to whole rollouts)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (env and agent)")
    ap.add_argument("--eval-seed", type=int, default=1000, help="first held-out plant seed")
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--gain", type=float, default=None, help="integrator gain (default: scanned)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for this small env)")
    ap.add_argument("--save", default=None, help="save the trained model to this path (.zip)")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.eval_episodes < 1:
        ap.error("--steps and --eval-episodes must be >= 1")

    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        eval_seeds = [args.eval_seed + i for i in range(args.eval_episodes)]
        train_env, eval_env = make_env(), make_env()
        model = build_model(args.algo, train_env, args.steps, args.seed)
        agent = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
        before = _policy_params(model)
        untrained = evaluate(eval_env, agent, eval_seeds)
        t0 = time.perf_counter()
        model.learn(total_timesteps=args.steps)
        train_s = time.perf_counter() - t0
        train_seeds = train_env.env.plant_seeds  # FlattenObservation -> FlatUnitAction
        if set(train_seeds) & set(eval_seeds):
            raise RuntimeError(f"evaluation seeds {eval_seeds} overlap the training plant seeds {train_seeds}")
        after = _policy_params(model)
        trained = evaluate(eval_env, agent, eval_seeds)
        if args.save:
            model.save(args.save)
        gain = args.gain if args.gain is not None else scan_gain(args.seed)
        integ = evaluate(eval_env, integrator(eval_env, gain), eval_seeds)
        zero_action = np.zeros(eval_env.action_space.shape, np.float32)
        zero = evaluate(eval_env, lambda obs: zero_action, eval_seeds)
    finally:
        torch.set_num_threads(threads)

    frames = int(model.num_timesteps)
    print(
        f"{args.algo.upper()} on {ENV_ID}: {frames} training frames (seed {args.seed}, {train_s:.1f} s); "
        f"evaluation seeds {eval_seeds}"
    )
    print(f"{'controller':<24}{'reward/frame':>14}{'‖o‖²/frame':>14}")
    rows = {"agent": trained, "untrained": untrained, "integrator": integ, "zero": zero}
    names = (f"{args.algo} trained", f"{args.algo} untrained", f"integrator g={gain:.2f}", "zero action")
    for name, r in zip(names, rows.values()):
        print(f"{name:<24}{r['reward']:>14.5f}{r['obs_sq']:>14.5f}")
    out = {
        "algo": args.algo,
        "steps": args.steps,
        "trained_frames": frames,
        "train_seed": args.seed,
        "eval_seed": args.eval_seed,
        "eval_seeds": eval_seeds,
        "gain": gain,
    }
    for key, r in rows.items():
        out.update({f"{key}_obs_sq": r["obs_sq"], f"{key}_reward": r["reward"]})
    out.update(
        {
            "param_change": float((after - before).norm() / before.norm()),
            "train_episodes": len(train_seeds),
            "train_s": train_s,
        }
    )
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
