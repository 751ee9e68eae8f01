"""The path supervisor: a linear path whose law is wrong hands over to the CNN-only policy, and a
refit on what followed the change brings the path back."""

import json
import math

import pytest
import torch

from po4ao.config import ConfigError
from po4ao.control import state_linear
from po4ao.sim.scenarios import get_scenario


def _run(tmp_path, monkeypatch, wrong_fits, episodes=9, extra=()):
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.learning.config import get_preset

    real = state_linear.fit_state_linear
    calls = []

    def sabotaged(*args, **kwargs):  # the first fits' laws are made wrong: an unstable loop
        fit = real(*args, **kwargs)
        calls.append(fit)
        if len(calls) <= wrong_fits:
            fit.weight = -2.0 * fit.weight
        return fit

    monkeypatch.setattr(state_linear, "fit_state_linear", sabotaged)
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=2, heldout_frames=0),
        po4ao=get_preset(
            "quick", [f"rl.episodes={episodes}", "nn.linear_path=true", "nn.linear_path_fit_episodes=2", *extra]
        ),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    out = run_job(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    return out, [r for r in rows if r.get("phase") == "po4ao"], calls


FALLBACKS = pytest.mark.parametrize("fallback", ["snapshot", "trained"])


@FALLBACKS
def test_a_wrong_law_hands_over_to_the_cnn_only_policy_and_a_refit_brings_the_path_back(
    tmp_path, monkeypatch, fallback
):
    out, rows, calls = _run(tmp_path, monkeypatch, wrong_fits=1, extra=(f"nn.linear_path_fallback={fallback}",))
    assert all(math.isfinite(r["mean_obs_sq"]) for r in rows)
    on = next(i for i, r in enumerate(rows) if "path_guard_level" in r)  # the first fit's law came
    assert rows[on]["path_guard_tripped"], rows[on]
    trip = rows[on]["path_guard_trip_frames"][0]
    level = rows[on]["path_guard_level"]
    # the wrong law (loop gain -3) explodes within frames: the rule acts within its 10-frame window,
    # and the CNN-only policy recovers the loop without the integrator's guard
    start = rows[on - 1]["frames_total"]  # the episode's first loop frame
    assert start < trip <= start + 20, "tripped within the episode's first frames"
    assert not rows[on].get("guard_tripped"), "the integrator's guard was not needed"
    assert rows[on + 1]["mean_obs_sq"] < 1.5 * level
    # until the refit, the trainer trains the CNN-only policy on (the path taken off), and it controls
    reset = [i for i, r in enumerate(rows) if r.get("path_reset")]
    assert reset and reset[0] > on and any(r.get("path_reset_from") for r in rows[on:])
    back = [i for i, r in enumerate(rows) if r.get("path_fit") == 1 and i > reset[0]]
    assert back, "the refit brought the path back"
    # meanwhile nothing supervises a path (there is none); the divergence guard still watches
    assert all(r.get("path_off") and not r.get("path_guard_tripped") for r in rows[reset[0] : back[0]])
    assert "path_guard_tripped" in rows[back[0]] and not rows[back[0]]["path_guard_tripped"]
    assert len(calls) >= 2
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ck["trainer"]["linear_fit"]["fit_from"] > 0  # the refit used the data after the trip only
    assert ck["realtime"]["path_guard"]["level"] == pytest.approx(level)


@FALLBACKS
def test_a_right_law_is_left_alone(tmp_path, monkeypatch, fallback):
    out, rows, calls = _run(
        tmp_path, monkeypatch, wrong_fits=0, episodes=4, extra=(f"nn.linear_path_fallback={fallback}",)
    )
    on = [r for r in rows if "path_guard_tripped" in r]
    assert on and not any(r["path_guard_tripped"] for r in on)
    assert len(calls) == 1


@FALLBACKS
def test_frozen_evaluation_runs_the_jobs_guards(tmp_path, monkeypatch, fallback):
    """po4ao evaluate: a wrong path law hands over to the CNN-only fallback, a wrong policy to the
    integrator; both are reported and the scored loop stays finite."""
    from po4ao.jobs.evaluate import evaluate

    _run(tmp_path, monkeypatch, wrong_fits=0, episodes=4, extra=(f"nn.linear_path_fallback={fallback}",))
    run = tmp_path / "run"
    ck_path = run / "checkpoint.pt"
    ck = torch.load(ck_path, weights_only=False)
    assert ck["realtime"]["path_guard"]["flat"] is not None
    ok = evaluate(run, seeds=[1234], frames=300, block=100)
    assert ok["per_seed"][0]["guard_trip_frames"] == [] and ok["per_seed"][0]["path_guard_trip_frames"] == []
    if fallback == "snapshot":  # the guards' settings for one evaluation (po4ao evaluate --guard)
        floor = ["realtime.guard_min_gain=1000", "realtime.guard_min_gain_frames=50"]
        hard = evaluate(run, seeds=[1234], frames=300, block=100, guard=floor)
        assert hard["guard_overrides"] == floor
        trips = hard["per_seed"][0]["guard_trip_frames"]
        assert trips and trips[0] <= 50 + 50  # a gain of 1000 is out of reach: the first full window trips
        with pytest.raises(ConfigError, match="realtime.guard"):
            evaluate(run, seeds=[1234], frames=300, block=100, guard=["rl.episodes=3"])
        assert "guard_overrides" not in ok
    ck["trainer"]["policy"]["lin_weight"] *= -2.0  # the law turned wrong after the run
    torch.save(ck, ck_path)
    wrong_law = evaluate(run, seeds=[1234], frames=300, block=100)["per_seed"][0]
    assert wrong_law["path_guard_trip_frames"] and wrong_law["path_guard_trip_frames"][0] <= 20
    if fallback == "snapshot":
        assert not wrong_law["guard_trip_frames"]
    # else: on tiny the fallback trained two more rounds pulled the loop back from the wrong law's blow-up
    # (1000x its level) more slowly, and the integrator's guard took over at frame 50: safe either way
    # the law (loop gain -3) explodes within the rule's window; the CNN-only policy then holds the loop
    assert math.isfinite(wrong_law["po4ao_residual"])
    assert wrong_law["po4ao_blocks"][-1] < 2.0 * ck["realtime"]["path_guard"]["level"]  # the CNN-only level


def test_a_trained_fallback_trains_on_and_the_control_side_follows_it(tmp_path, monkeypatch):
    """``nn.linear_path_fallback = "trained"``: from the first fit on, every round also trains the
    policy's CNN-only fallback; its weights reach the control side's fallback at each swap and the
    checkpoint, and a frozen evaluation falls back to the weights trained to the end."""
    from po4ao.agent.inference import PolicyController
    from po4ao.agent.path_guard import PathSupervisor
    from po4ao.jobs.export import policy_from_run

    out, rows, _ = _run(tmp_path, monkeypatch, wrong_fits=0, episodes=5, extra=("nn.linear_path_fallback=trained",))
    on = next(i for i, r in enumerate(rows) if "path_guard_level" in r)
    assert all("fallback_loss" not in r for r in rows[: on - 1])  # nothing to train before the first fit
    assert all(math.isfinite(r["fallback_loss"]) for r in rows[on:])
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    pol = ck["trainer"]["policy"]
    fb_trainer = {n[len("cnn_fallback.") :]: v for n, v in pol.items() if n.startswith("cnn_fallback.")}
    snapshot = ck["trainer"]["cnn_state"]
    # trained on: the fallback's last layer is no longer the CNN of the first fit (the path's CNN restarted)
    assert not torch.equal(fb_trainer["conv3.weight"], snapshot["conv3.weight"])
    # the control side's fallback (the checkpoint's supervisor) holds the fallback of the last swap, in its own layout
    sup_flat = ck["realtime"]["path_guard"]["flat"]
    assert sup_flat.numel() == sum(v.numel() for v in fb_trainer.values())
    assert not torch.equal(sup_flat, torch.cat([snapshot[n].reshape(-1) for n in fb_trainer]))
    # evaluation: the supervisor refreshed from the evaluated policy is exactly the trainer's fallback
    policy, _ = policy_from_run(tmp_path / "run")
    ctrl = PolicyController(policy, "cpu")
    sup = PathSupervisor(ctrl, 3.0, 10)
    sup.load_state_dict(ck["realtime"]["path_guard"])
    sup.refresh(ctrl.flat, ctrl.version)
    got = sup.fallback.layout.unflatten(sup.fallback.flat)
    assert all(torch.equal(got[n], fb_trainer[n].float()) for n in fb_trainer)


def test_a_loop_closing_from_a_flat_dm_is_not_a_changed_system():
    """The supervisor's guard during the settle frames after a reset: a loop that closes from the
    open-loop level (far above 3x the CNN level for longer than the rule's 10 frames) is left alone;
    a law that grows from that level trips within the rule's frames.  Without ``settle_growth`` (the
    guard as it was) the closing loop trips at frame 10: what cost a held-out seed of a cpu-path run
    32 % of its ratio on 2026-12-25."""
    from po4ao.agent.safety import DivergenceGuard

    level, settle = 0.2, 50

    def frames(kind):
        for t in range(1, 200):
            if kind == "closing":  # open loop ~40, decaying to the level within ~30 frames
                sq = level + 40.0 * 0.8**t
            else:  # an unstable law: grows x1.5 per frame from the open-loop level
                sq = 40.0 * 1.5**t
            yield t, torch.full((1, 1), sq**0.5)

    def first_trip(kind, growth):
        g = DivergenceGuard(level, 3.0, 10, fast_factor=3.0, fast_frames=10, settle=settle, settle_growth=growth)
        for t, o in frames(kind):
            g.frame_hook(t, o)
            if g.tripped:
                return t
        return None

    assert first_trip("closing", growth=False) == 10  # the false trip
    assert first_trip("closing", growth=True) is None
    assert first_trip("growing", growth=True) is not None and first_trip("growing", growth=True) <= 15
    # a second reset (t back to 1) measures its own open-loop level
    g = DivergenceGuard(level, 3.0, 10, fast_factor=3.0, fast_frames=10, settle=settle, settle_growth=True)
    for _ in range(2):
        for t, o in frames("closing"):
            g.frame_hook(t, o)
    assert not g.tripped
