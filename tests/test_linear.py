"""Linear predictive control and the modal-gain integrator (issue 11) on ``tiny``."""

from __future__ import annotations

import json
import math

import pytest
import torch

from po4ao.config import ConfigError
from po4ao.control.integrator import IntegratorController
from po4ao.control.linear import (
    LinearPredictiveController,
    LinearPredictor,
    PolRecorder,
    PseudoOpenLoop,
    fit_local_predictor,
    fit_predictor,
    identify_delay,
    modal_basis,
)
from po4ao.control.modal_gains import ModalIntegratorController, optimise_modal_gains
from po4ao.jobs.linear import LinearSpec, collect_pol, evaluate, run_linear
from po4ao.loop import ControlLoop
from po4ao.sim import AOSystem, get_scenario


def tiny(*overrides):
    return AOSystem(get_scenario("tiny", list(overrides)))


def _pol_run(plant, gain, frames, seed, delay, leak=0.99):
    return collect_pol(plant, IntegratorController(gain), frames, seed, plant.n_modes, delay, leak)[0]


# ---------------------------------------------------------------------- POL reconstruction
def test_pol_equals_the_open_loop_measurement_of_the_same_turbulence():
    """Closed loop (delay 2, noiseless): c_t = B o_t + z_{t-2} is what an open loop would have measured."""
    plant = tiny("loop.delay_frames=2", "wfs.noise=false")
    closed = _pol_run(plant, 0.5, 150, seed=3, delay=2)
    open_ = _pol_run(plant, 0.0, 150, seed=3, delay=2)  # no command: c_t = B o_t
    scale = float(open_.abs().max())
    assert float((closed - open_).abs().max()) < 1e-4 * scale
    # the loop really corrected (the POL is not trivially the observation)
    loop = ControlLoop(plant)
    loop.reset(3)
    res = loop.run(IntegratorController(0.5), 150)
    assert float(res.residual_rms_nm[50:].mean()) < 0.5 * float(res.open_loop_rms_nm[50:].mean())
    # a wrong delay breaks the identity
    wrong = _pol_run(plant, 0.5, 150, seed=3, delay=1)
    assert float((wrong - open_).abs().max()) > 0.05 * scale


def test_pol_matches_the_simulators_turbulence_phase():
    """M c_t on the DM reproduces the atmosphere's phase about as well as the best fit by the same modes."""
    # periodic screens: the test reads the atmosphere back at past times (extruded screens only run forward)
    plant = tiny("loop.delay_frames=2", "wfs.noise=false", "atmosphere.screens=periodic")
    c = _pol_run(plant, 0.5, 60, seed=4, delay=2).double()
    modes, _ = modal_basis(plant.grid, plant.n_modes)
    pupil = torch.from_numpy(plant.pupil.ravel())
    dm = torch.stack(
        [plant.dm_phase(plant.grid.to_image(modes[:, i].float())[None])[0].flatten() for i in range(modes.shape[1])], 1
    ).double()[pupil]  # (n_pupil, m) nm per coefficient

    def rms(x):
        return float((x - x.mean()).pow(2).mean().sqrt())

    for t in (20, 40, 59):
        atm = plant.atmosphere.phase(t / plant.frame_rate, plant.wind_scale)[0].flatten().double()[pupil]
        a = atm - atm.mean()
        best = torch.linalg.lstsq(torch.cat([dm, torch.ones(len(a), 1, dtype=a.dtype)], 1), a[:, None]).solution
        r_fit = rms(a - torch.cat([dm, torch.ones(len(a), 1, dtype=a.dtype)], 1) @ best[:, 0])
        r_pol = rms(a - dm @ c[t])
        assert r_pol < 1.3 * r_fit, (t, r_pol, r_fit)  # measured 1.10-1.22: WFS aliasing on top of the fitting
        assert r_pol < 0.35 * rms(a), (t, r_pol, rms(a))
        assert rms(a + dm @ c[t]) > 1.5 * rms(a)  # the opposite sign doubles it


def test_identify_delay_and_mirror_is_bit_exact():
    plant = tiny("loop.extra_delay_frames=1")
    assert identify_delay(plant) == 2 == plant.total_delay
    pol = PseudoOpenLoop(plant.grid, plant.n_modes, 2, leak=0.97)
    rec = PolRecorder(IntegratorController(0.6), pol, 100)
    loop = ControlLoop(plant, leak=0.97)
    loop.reset(0)
    rec.reset()
    loop.run(rec, 100, metrics=False)
    assert torch.equal(pol.command, loop.command.command)
    assert rec.full and rec.pol_runs().shape == (1, 100, plant.n_modes)


# ---------------------------------------------------------------------------- the fit
def test_fit_recovers_the_optimal_predictor_of_an_ar2_process():
    """AR(2) per mode, 2 frames ahead: the fitted predictor and its error match the theory."""
    g = torch.Generator().manual_seed(0)
    a1, a2, m, frames = 1.6, -0.8, 3, 6000
    runs = []
    for _ in range(3):
        x = torch.zeros(frames, m, dtype=torch.float64)
        e = torch.randn(frames, m, generator=g, dtype=torch.float64)
        for t in range(2, frames):
            x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
        runs.append(x)
    p = fit_predictor(runs, history=2, delay=2)
    # x_{t+2} = (a1^2 + a2) x_t + a1 a2 x_{t-1} + e_{t+2} + a1 e_{t+1}
    w = p.weights_T.double().view(2, m, m)  # (frame, input mode, output mode), oldest first
    f64 = dict(dtype=torch.float64)
    torch.testing.assert_close(torch.diagonal(w[1]), torch.full((m,), a1 * a1 + a2, **f64), atol=0.03, rtol=0)
    torch.testing.assert_close(torch.diagonal(w[0]), torch.full((m,), a1 * a2, **f64), atol=0.03, rtol=0)
    assert float((w - torch.diag_embed(torch.diagonal(w, dim1=1, dim2=2))).abs().max()) < 0.03  # modes decoupled
    optimal = 1 + a1 * a1
    assert p.val_error.tolist() == pytest.approx([optimal] * m, rel=0.06)
    assert bool((p.persistence_error > 1.3 * p.val_error).all())  # better than "hold the last value"
    assert p.fit_s > 0 and p.n_windows == 3 * (frames - 3)


def test_fit_errors_name_the_field():
    runs = torch.randn(2, 100, 4)
    with pytest.raises(ConfigError, match="history") as e:
        fit_predictor(runs, history=0, delay=1)
    assert e.value.key == "history"
    with pytest.raises(ConfigError) as e:
        fit_predictor(runs, history=30, delay=1)  # 30 x 4 features > 71 windows
    assert e.value.key == "train_frames" and "history" in str(e.value)
    with pytest.raises(ConfigError) as e:
        fit_predictor(runs, history=2, delay=0)
    assert e.value.key == "delay"
    with pytest.raises(ConfigError) as e:
        fit_predictor(runs, history=2, delay=1, ridge=(0.0,))
    assert e.value.key == "ridge"
    with pytest.raises(ConfigError) as e:
        LinearSpec(get_scenario("tiny"), train_seeds=(0, 1), eval_seed=0).validate("linear")
    assert e.value.key == "linear.eval_seed"
    with pytest.raises(ConfigError) as e:
        LinearSpec(get_scenario("tiny"), history=0).validate("linear")
    assert e.value.key == "linear.history"


def test_local_predictor_is_one_shared_filter_and_needs_few_frames():
    plant = tiny("loop.delay_frames=2")
    runs = [_pol_run(plant, 0.7, 300, s, 2) for s in (1, 2, 3)]  # 900 frames in all
    p = fit_local_predictor(runs, plant.grid, history=4, delay=2, radius=1)
    kern = p.info["kernel"]
    assert kern.shape == (4, 3, 3) and p.info["variant"] == "local"
    # its MIMO form is the filter applied to the zonal POL, projected back on the modes
    modes, pinv = modal_basis(plant.grid, plant.n_modes)
    c = runs[0][:10].double()
    img = plant.grid.to_image(c @ modes.T)[None]  # (1, T, H, W)
    pred = torch.nn.functional.conv2d(img[:, :4], kern.double()[None], padding=1)[0, 0]
    expect = plant.grid.to_vector(pred) @ pinv.T  # ĉ_{t+2} for t = 3
    torch.testing.assert_close(p.predict(c.float())[0].double(), expect, rtol=1e-4, atol=1e-3)
    # with 900 frames it already predicts frozen flow about as well as the full MIMO fit
    integ, _ = evaluate(plant, IntegratorController(0.7), 1000, 0)
    local, _ = evaluate(plant, LinearPredictiveController(p, PseudoOpenLoop(plant.grid, plant.n_modes, 2)), 1000, 0)
    # measured 2.69-2.75 (eval seeds 0, 10) on extruded screens; 3.28-3.30 on the old periodic FFT
    # screens, which lack ~9 % of the structure function at 1 px (less unpredictable fine structure)
    assert integ["residual"] / local["residual"] > 2.4
    with pytest.raises(ConfigError) as e:
        fit_local_predictor(runs, plant.grid, history=4, delay=2, radius=-1)
    assert e.value.key == "radius"


# ---------------------------------------------------------------------- the control law
def test_persistence_predictor_with_delay_1_is_the_unit_gain_integrator():
    """a_t = M ĉ - l v_{t-1} with ĉ = c_t = B o_t + z_{t-1} and l = 1 is v_t = v_{t-1} + o_t."""
    plant = tiny("wfs.noise=false")
    m = plant.n_modes
    persist = LinearPredictor(
        weights_T=torch.eye(m),
        history=1,
        delay=1,
        n_modes=m,
        ridge=torch.zeros(m),
        val_error=torch.zeros(m),
        val_energy=torch.zeros(m),
        persistence_error=torch.zeros(m),
        fit_s=0.0,
        n_windows=0,
    )
    ctrl = LinearPredictiveController(persist, PseudoOpenLoop(plant.grid, m, 1, leak=1.0))
    runs = []
    for c in (ctrl, IntegratorController(1.0)):
        loop = ControlLoop(plant, leak=1.0)
        loop.reset(2)
        if hasattr(c, "reset"):
            c.reset()
        runs.append(loop.run(c, 80).obs_sq[:, 0])
    torch.testing.assert_close(runs[0], runs[1], rtol=2e-3, atol=1e-9)


def test_controller_reuses_its_buffers_and_rejects_mismatches():
    plant = tiny("loop.delay_frames=2")
    runs = [_pol_run(plant, 0.6, 700, s, 2) for s in (1, 2)]
    p = fit_predictor(runs, 4, 2)
    ctrl = LinearPredictiveController(p, PseudoOpenLoop(plant.grid, plant.n_modes, 2))
    loop = ControlLoop(plant)
    loop.reset(0)
    ctrl.reset()
    ptrs = {ctrl.act(loop.history).data_ptr() for _ in range(3)}
    assert len(ptrs) == 1
    with pytest.raises(ConfigError) as e:
        LinearPredictiveController(p, PseudoOpenLoop(plant.grid, plant.n_modes, 1))
    assert e.value.key == "delay"


def test_refit_from_the_controllers_own_telemetry():
    """Batch EOF: refit on the frames the predictor itself controlled, then keep going in the same loop."""
    plant = tiny("loop.delay_frames=2")
    first = fit_predictor([_pol_run(plant, 0.6, 300, s, 2) for s in (1, 2)], 3, 2)  # a short, weaker first fit
    ctrl = LinearPredictiveController(first, PseudoOpenLoop(plant.grid, plant.n_modes, 2), record=1200)
    loop = ControlLoop(plant)
    loop.reset(7)
    ctrl.reset()
    loop.run(ctrl, 1200)
    new = ctrl.refit(ridge=(1e-4,), history=6)  # one ridge value: one solve, no held-out frames
    assert ctrl.predictor is new and new.history == 6 and new.n_windows == 1200 - 8 + 1
    assert new.info["held_out_windows"] == 0
    after = loop.run(ctrl, 600).obs_sq[:, 0]
    ref = ControlLoop(plant)
    ref.reset(7)
    integ = ref.run(IntegratorController(0.6), 1800).obs_sq[1200:, 0]  # the same frames
    assert float(after.mean()) < 0.5 * float(integ.mean())
    with pytest.raises(ConfigError) as e:
        LinearPredictiveController(first, PseudoOpenLoop(plant.grid, plant.n_modes, 2)).recorded()
    assert e.value.key == "record"


# ---------------------------------------------------------------------- modal integrator
def test_modal_gain_replay_equals_the_closed_loop():
    """Replaying a gain on POL telemetry gives the modal residual the real loop measures (same seed)."""
    plant = tiny("loop.delay_frames=2")
    pol = _pol_run(plant, 0.3, 400, seed=6, delay=2)  # telemetry of another gain
    rep = optimise_modal_gains(pol[None], 2, 0.99, gains=(0.5,), settle=50)
    _, b = modal_basis(plant.grid, plant.n_modes)
    loop = ControlLoop(plant)
    ys = [plant.grid.to_vector(loop.reset(6)[0]).double() @ b.T]  # B o_0
    loop.run(
        IntegratorController(0.5),
        399,
        metrics=False,
        frame_hook=lambda t, o: ys.append(plant.grid.to_vector(o[0]).double() @ b.T),
    )
    y = torch.stack(ys)  # y_t = B o_t, t = 0..399
    torch.testing.assert_close(rep.residual[0], y[50:].pow(2).mean(0), rtol=2e-3, atol=1e-6)
    # uniform modal gains are the single-gain integrator (o lies in the span of the modes)
    runs = []
    for c in (ModalIntegratorController(plant.grid, torch.full((plant.n_modes,), 0.5)), IntegratorController(0.5)):
        loop.reset(1)
        runs.append(loop.run(c, 60).obs_sq[:, 0])
    torch.testing.assert_close(runs[0], runs[1], rtol=1e-3, atol=1e-9)


# --------------------------------------------------------------------- the comparison
@pytest.fixture(scope="module")
def frozen_flow():
    """tiny, 2 frames delay: frozen flow is a linear process the predictor can learn."""
    spec = LinearSpec(
        get_scenario("tiny", ["loop.delay_frames=2"]),
        history=6,
        train_frames=6000,
        train_seeds=(1, 2, 3),
        tune_seed=4,
        eval_seed=0,
        frames=1500,
        scan_frames=300,
    )
    return spec, run_linear(spec)


def test_predictor_beats_the_integrators_on_a_held_out_seed(frozen_flow):
    _, out = frozen_flow
    assert out["delay_frames"] == 2 and out["delay_measured"]
    assert out["ratio"] > 3.0, out  # about 4.9 with 8 000 frames and history 8
    assert out["rms_ratio"] > 1.15, out  # the true residual is dominated by the 8x8 DM's fitting error
    assert out["linear_vs_modal_ratio"] > 3.0, out
    assert out["modal_ratio"] > 1.0, out
    assert out["held_out_prediction_error_nm2"] < 0.5 * out["held_out_persistence_error_nm2"]
    assert out["fit_s"] < 5


def test_comparison_is_deterministic(frozen_flow):
    spec, out = frozen_flow
    again = run_linear(spec)
    for k, v in out.items():
        if not k.endswith("_s") and "frames_per_s" not in k:
            assert again[k] == v, k


def test_cli_linear_json_and_bad_input(capsys):
    from po4ao.cli import main
    from tests.test_cli import last_json, po4ao

    out = last_json(
        po4ao(
            "linear",
            "--scenario",
            "tiny",
            "--extra-delay",
            "1",
            "--history",
            "3",
            "--train-frames",
            "1500",
            "--train-seeds",
            "1",
            "2",
            "--frames",
            "400",
            "--scan-frames",
            "200",
            "--misregistration",
            "0.25",
            "--json",
        )
    )
    assert [r["shift_x_pitch"] for r in out["misregistration"]] == [0.25]
    for key in (
        "scenario",
        "history",
        "train_frames",
        "train_seeds",
        "eval_seed",
        "fit_s",
        "integrator_residual",
        "linear_residual",
        "ratio",
        "rms_ratio",
        "modal_integrator_residual",
        "modal_ratio",
    ):
        assert key in out, key
    assert out["train_seeds"] == [1, 2] and out["history"] == 3 and out["eval_seed"] == 0
    assert math.isclose(out["ratio"], out["integrator_residual"] / out["linear_residual"])
    with pytest.raises(SystemExit) as e:  # refused when parsed, the flag named
        main(["linear", "--scenario", "tiny", "--history", "0"])
    assert e.value.code == 2 and "--history" in capsys.readouterr().err
    assert main(["linear", "--scenario", "tiny", "--train-seeds", "0", "--eval-seed", "0"]) == 2
    assert "eval_seed" in capsys.readouterr().err
    json.dumps(out)


def test_misregistration_rows_reuse_the_centred_fits(frozen_flow):
    """Shift 0 reproduces the centred scores exactly; a DM shifted by 0.4 pitch after the
    calibration and fits raises every fixed controller's true residual."""
    spec, out = frozen_flow
    spec2 = LinearSpec(
        **{**spec.__dict__, "misregistration": (0.0, 0.4), "modal": False, "local_radius": 1, "refit_frames": 900}
    )
    res = run_linear(spec2)
    assert [r["shift_x_pitch"] for r in res["misregistration"]] == [0.0, 0.4]
    centred, shifted = res["misregistration"]
    assert centred["linear_residual"] == res["linear_residual"] == out["linear_residual"]
    assert centred["integrator_residual"] == res["integrator_residual"]
    for name in ("integrator", "linear"):
        assert shifted[f"{name}_rms_nm"] > centred[f"{name}_rms_nm"], (name, shifted, centred)
    assert shifted["ratio"] == pytest.approx(shifted["integrator_residual"] / shifted["linear_residual"])
    # the local predictor re-fitted at the shifted DM on 900 frames of integrator telemetry there
    assert shifted["refit_frames"] == 900 and shifted["local_refit_rms_nm"] is not None
    assert centred["local_refit_residual"] == pytest.approx(centred["local_residual"], rel=0.2)
    with pytest.raises(ConfigError, match="misregistration"):
        LinearSpec(spec.scenario, misregistration=(float("nan"),)).validate("linear")
    with pytest.raises(ConfigError, match="refit_frames"):
        LinearSpec(spec.scenario, refit_frames=100).validate("linear")


def test_local_only_runs_below_the_mimo_fits_minimum(capsys):
    """With too few frames for the MIMO fit, --no-mimo still fits and scores the local predictor."""
    from po4ao.cli import main
    from tests.test_cli import last_json, po4ao

    args = (
        "linear",
        "--scenario",
        "tiny",
        "--extra-delay",
        "1",
        "--history",
        "6",
        "--train-frames",
        "200",
        "--train-seeds",
        "1",
        "2",
        "--frames",
        "400",
        "--scan-frames",
        "200",
        "--no-modal",
    )
    assert main([*args, "--local-radius", "1"]) == 2  # 6 x 20 windows needed from ~90: the MIMO fit refuses
    assert "train_frames" in capsys.readouterr().err
    out = last_json(po4ao(*args, "--local-radius", "1", "--no-mimo", "--json"))
    assert out["linear_residual"] is None and out["ratio"] is None and out["fit_s"] is None
    assert out["local_ratio"] > 1.0, out  # a 6 x 3 x 3 filter from 200 frames beats the integrator
    assert main([*args, "--no-mimo"]) == 2
    assert "mimo" in capsys.readouterr().err
