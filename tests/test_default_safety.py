"""The default preset stays stable when the system changes after training: the DM shifted by
0.27 pitch (the paper's misregistration experiment's 80 µm) under a frozen and a still-learning
policy, on a small budget (the `tiny` preset extends the default's method)."""

import math

import pytest

from po4ao.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.learning.config import get_preset

    out = tmp_path_factory.mktemp("default-safety") / "run"
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=5, heldout_frames=0),
        po4ao=get_preset("tiny", ["rl.episodes=6"]),
        scenario=get_scenario("tiny"),
    )
    run_job(cfg, out, progress=False, log=lambda m: None)
    return out


@pytest.mark.parametrize("train", [False, True], ids=["frozen", "learning"])
def test_the_default_is_stable_with_the_dm_shifted_after_training(trained, train):
    from po4ao.jobs.evaluate import evaluate

    out = evaluate(trained, seeds=[4321], frames=900, block=300, train=train, handover=100, misregistration=0.27)
    row = out["per_seed"][0]
    blocks = row["po4ao_blocks"]
    assert all(math.isfinite(b) for b in blocks)
    assert blocks[-1] <= 1.5 * blocks[0], f"the residual grows block by block: {blocks}"
    # no worse than the integrator on the same shifted DM; handed over to it, if at all, only by the gain
    # floor (PO4AO's gain below realtime.guard_min_gain over 500 frames), never by a divergence rule
    assert row["ratio"] > 0.9, row
    assert set(row.get("guard_trip_reasons", [])) <= {"gain floor"}, row
    assert len(row["guard_trip_reasons"]) == len(row["guard_trip_frames"])
    assert row["po4ao_residual_rms_nm"] < 1.1 * row["integrator_residual_rms_nm"]
