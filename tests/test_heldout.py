"""Held-out evaluation: a trained policy frozen on turbulence it never saw (issue 9)."""

from __future__ import annotations

import json

import pytest
import torch

from po4ao.jobs.evaluate import block_means, evaluate
from po4ao.jobs.main import RunConfig, RunSpec, run_job
from po4ao.learning.config import get_preset
from po4ao.sim import get_scenario


def test_block_means():
    x = torch.arange(10.0)
    assert block_means(x, 4) == [1.5, 5.5]  # the partial last block is dropped
    assert block_means(x, 20) == []


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("heldout") / "run"
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=3, heldout_frames=900),
        po4ao=get_preset("quick", ["rl.episodes=10"]),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    run_job(cfg, out, progress=False, log=lambda m: None)
    return out


def test_a_frozen_policy_holds_its_gain_on_unseen_seeds(tiny_run):
    """On tiny (+1 frame) the frozen final policy stays >= 1.4x below the integrator in every
    300-frame block of 3000 frames on two unseen seeds, on ||o||^2 and on the true residual."""
    out = evaluate(tiny_run, seeds=[100, 101], frames=3000, block=300)
    assert out["mode"] == "frozen" and out["training_seed"] == 3
    for r in out["per_seed"]:
        assert len(r["block_ratios"]) == 10
        assert min(r["block_ratios"]) >= 1.4, r["block_ratios"]  # no decay back to the integrator
        assert r["rms_ratio"] > 1.1, r  # the true residual improves too, not only what the WFS sees
    saved = json.loads(open(out["result_file"]).read())
    assert saved["seeds"] == [100, 101] and saved["ratio_mean"] == pytest.approx(out["ratio_mean"])


def test_a_misregistered_dm_costs_both_controllers(tiny_run):
    """The DM shifted by 0.4 pitch after calibration and training: both controllers' true
    residual grows against the centred evaluation on the same seed and frames, and the result
    file names the shift."""
    centred = evaluate(tiny_run, seeds=[102], frames=900, block=300)
    shifted = evaluate(tiny_run, seeds=[102], frames=900, block=300, misregistration=0.4)
    assert shifted["misregistration_pitch"] == 0.4 and centred["misregistration_pitch"] == 0.0
    c, s = centred["per_seed"][0], shifted["per_seed"][0]
    for k in ("integrator_residual_rms_nm", "po4ao_residual_rms_nm"):
        assert s[k] > c[k], (k, c[k], s[k])
    # the per-block true residual averages (in variance) to the whole run's
    assert len(s["po4ao_rms_blocks"]) == 3
    assert sum(v * v for v in s["po4ao_rms_blocks"]) / 3 == pytest.approx(s["po4ao_residual_rms_nm"] ** 2)
    assert shifted["result_file"].endswith("-shift0.4.json")
    assert json.loads(open(shifted["result_file"]).read())["misregistration_pitch"] == 0.4
    with pytest.raises(ValueError, match="misregistration"):
        evaluate(tiny_run, seeds=[102], frames=300, misregistration=float("inf"))


def test_the_main_job_reports_the_frozen_held_out_ratio(tiny_run):
    s = json.loads((tiny_run / "summary.json").read_text())
    assert s["heldout_seeds"] == [1003, 1004] and s["heldout_frames"] == 900
    assert s["heldout_ratio"] >= 1.4 and s["heldout_min_block_ratio"] >= 1.3, s
    assert s["rms_ratio"] == pytest.approx((s["integrator_residual_rms_nm"] / s["po4ao_residual_rms_nm"]) ** 2)
    assert s["mode"] == "sync" and s["guard_trips"] == 0
    assert s["first_episode_ratio"] >= 1.0, s["first_episode_ratio"]  # issue 9: the first PO4AO episode no worse
    assert "held-out" in (tiny_run / "summary.md").read_text()
    # every episode's worst 10-frame stretch, and the summary's worst one over the PO4AO episodes
    rows = [json.loads(line) for line in (tiny_run / "metrics.jsonl").read_text().splitlines()]
    assert all(r["peak_obs_sq"] >= r["mean_obs_sq"] for r in rows)
    po = [r["peak_obs_sq"] / r["guard_reference"] for r in rows if r["phase"] == "po4ao"]
    assert s["peak_ratio_max"] == pytest.approx(max(po))
    assert len(s["divergent_peak_ratios"]) == len(s["divergent_episodes"])
    # the preallocated buffers: (4 warm-up + 12 replay episodes of the quick preset) x (2T + 1) float32 8x8 images
    q = get_preset("quick", ["rl.episodes=10"])
    n_buf = q.replay.warmup_buffer_episodes + q.replay.replay_episodes
    images = n_buf * (2 * q.rl.episode_length + 1) * 64 * 4
    assert images / 2**20 <= s["replay_buffers_mb"] < images / 2**20 * 1.01, s["replay_buffers_mb"]


def test_evaluation_while_still_learning(tiny_run):
    out = evaluate(tiny_run, seeds=[100], frames=900, block=300, train=True)
    r = out["per_seed"][0]
    assert out["mode"] == "train" and r["frames"] == 900 and len(r["block_ratios"]) == 3
    assert r["ratio"] > 1.2, r


def test_hand_over_from_a_closed_loop(tiny_run):
    """``handover=n``: the integrator closes the loop for n frames, then the policy takes over;
    both controllers are scored on the same frames after it, so the loop closing from a flat DM
    is in neither first block."""
    from po4ao.backends import make_plant
    from po4ao.control.integrator import IntegratorController
    from po4ao.loop import ControlLoop

    n, frames = 150, 900
    flat = evaluate(tiny_run, seeds=[100], frames=frames, block=300)
    out = evaluate(tiny_run, seeds=[100], frames=frames, block=300, handover=n)
    r, r0 = out["per_seed"][0], flat["per_seed"][0]
    assert out["handover"] == n and r["handover"] == n and r["frames"] == frames
    # the integrator's scored frames are frames n..n+frames of one run from a flat DM
    cfg_gain = out["integrator_gain"]
    from po4ao.config import load_toml
    from po4ao.jobs.main import RunConfig as RC

    cfg = load_toml(RC, tiny_run / "config.toml")
    loop = ControlLoop(make_plant(cfg.scenario, "embedded"), leak=cfg.po4ao.integrator.leak)
    loop.reset(100)
    ref = loop.run(IntegratorController(cfg_gain), n + frames).obs_sq[n:, 0]
    assert r["integrator_blocks"] == pytest.approx(block_means(ref, 300), rel=1e-6)
    # no loop closing in the first block: the integrator's first block is lower than from a flat DM
    assert r["integrator_blocks"][0] < r0["integrator_blocks"][0]
    assert min(r["block_ratios"]) >= 1.4, r["block_ratios"]
    with pytest.raises(ValueError, match="handover"):
        evaluate(tiny_run, seeds=[100], frames=300, block=300, handover=-1)


def test_evaluate_cli_hand_over(tiny_run, capsys):
    from po4ao.cli import main

    assert (
        main(
            [
                "evaluate",
                str(tiny_run),
                "--seeds",
                "100",
                "--frames",
                "300",
                "--block",
                "300",
                "--handover",
                "100",
                "--json",
            ]
        )
        == 0
    )
    cap = capsys.readouterr()
    out = json.loads(cap.out.strip().splitlines()[-1])
    assert out["handover"] == 100 and out["per_seed"][0]["frames"] == 300
    assert "after 100 integrator frames" in cap.err
    with pytest.raises(SystemExit):
        main(["evaluate", str(tiny_run), "--seeds", "100", "--handover", "-5"])


def test_evaluate_fewer_frames_than_a_block_scores_one_block(tiny_run, capsys):
    from po4ao.cli import main

    assert main(["evaluate", str(tiny_run), "--seeds", "101", "--frames", "200", "--json"]) == 0  # --block 500
    cap = capsys.readouterr()
    out = json.loads(cap.out.strip().splitlines()[-1])
    assert out["block"] == 200 and len(out["per_seed"][0]["po4ao_blocks"]) == 1
    assert "one block of 200 frames" in cap.err
