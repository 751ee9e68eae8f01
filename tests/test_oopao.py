"""OOPAO backend: pipeline contract, delay, misregistration, sign convention (needs the oopao extra)."""

import math

import pytest
import torch

pytest.importorskip("OOPAO")

from po4ao.backends import make_plant  # noqa: E402
from po4ao.pipeline_check import check_pipeline  # noqa: E402
from po4ao.sim.scenarios import get_scenario  # noqa: E402

QUIET = ["atmosphere.enabled=false", "wfs.noise=false"]


@pytest.fixture(scope="module")
def tiny_plant():
    return make_plant(get_scenario("tiny"), "oopao")


def test_contract(tiny_plant):
    check_pipeline(tiny_plant)
    assert tiny_plant.batch == 1
    g = tiny_plant.grid
    assert g.modes.shape == (g.n_valid, tiny_plant.kl_variances.shape[0])
    assert tiny_plant.interaction_matrix.shape[1] == g.n_valid
    # the same valid actuators and geometry as the embedded simulator
    emb = make_plant(get_scenario("tiny"), "embedded")
    assert torch.equal(emb.grid.mask, g.mask)
    assert emb.grid.pitch_m == pytest.approx(g.pitch_m)


@pytest.mark.parametrize("extra", [0, 2])
def test_delay_impulse(extra):
    """A DM poke appears in the observation exactly total_delay frames later, not before."""
    p = make_plant(get_scenario("tiny", QUIET + [f"loop.extra_delay_frames={extra}"]), "oopao")
    d = p.total_delay
    assert d == 1 + extra
    o0 = p.reset(0)
    assert float(o0.abs().max()) < 1e-6
    poke = torch.zeros((1,) + p.grid.shape)
    poke.view(-1)[p.grid.index[len(p.grid.index) // 2]] = 0.05
    obs = [p.step(poke)] + [p.step(torch.zeros_like(poke)) for _ in range(d + 1)]
    for k in range(1, d):
        assert float(obs[k - 1].abs().max()) < 1e-6, f"poke seen after {k} < {d} frames"
    seen = obs[d - 1]
    assert float(seen.abs().max()) > 0.01
    # sign convention: the observation asks to remove the poke (v += g o corrects)
    assert float((seen * poke).sum()) < 0
    assert float(obs[d].abs().max()) < 1e-6  # one frame only


def test_misregistration_changes_response(tiny_plant):
    p = make_plant(get_scenario("tiny", QUIET), "oopao")
    poke = torch.zeros((1,) + p.grid.shape)
    poke.view(-1)[p.grid.index[len(p.grid.index) // 2 + 3]] = 0.05
    p.reset(0)
    a = p.step(poke)
    p.set_misregistration(0.2, 0.0, 0.0)
    p.reset(0)
    b = p.step(poke)
    p.set_misregistration(0.0, 0.0, 0.0)
    p.reset(0)
    c = p.step(poke)
    assert torch.allclose(a, c)
    assert float((a - b).norm()) > 0.05 * float(a.norm())
    # scenario field -> OOPAO MisRegistration at construction
    q = make_plant(get_scenario("tiny", QUIET + ["dm.shift_x_pitch=0.2"]), "oopao")
    assert q.misregistration == (0.2, 0.0, 0.0)
    q.reset(0)
    assert torch.allclose(q.step(poke), b, atol=1e-5)


def test_closed_loop_corrects(tiny_plant):
    from po4ao.control.integrator import IntegratorController
    from po4ao.loop import run_loop

    s = run_loop(tiny_plant, IntegratorController(0.4), 400).summary()
    assert s["residual_rms_nm"] < 0.5 * s["open_loop_rms_nm"]
    assert 0 < s["strehl"] <= 1


def test_pyramid_contract():
    p = make_plant(get_scenario("tiny", ["wfs.kind=pyramid"]), "oopao")
    assert p.kind == "pyramid"
    check_pipeline(p, n_steps=3)


def test_kl_modes_are_sensed_with_unit_gain_and_their_rms():
    """OOPAO's diffractive Shack-Hartmann and DM, through the shared calibration: a 20 nm RMS KL mode
    (its phase normalisation comes from the KL sampling grid) is seen by OOPAO's own telescope as 20 nm
    RMS of piston-removed OPD (measured 19.7-20.0 nm), and it comes back as exactly minus itself,
    C_m D P_m = I on the controlled modes with a linear sensor (measured 0.998-1.000)."""
    p = make_plant(get_scenario("tiny", QUIET), "oopao")
    g = p.grid
    assert p.total_delay == 1
    for j in (0, 2, 5, p.n_modes - 1):
        p.reset(0)
        v = g.to_image(g.modes[:, j] * 20.0).unsqueeze(0)
        o = p.step(v)
        assert float(p.metrics()["residual_rms_nm"][0]) == pytest.approx(20.0, rel=0.03), j
        ov, vv = g.to_vector(o[0]).double(), g.to_vector(v[0]).double()
        assert float(-(ov @ vv) / (vv @ vv)) == pytest.approx(1.0, abs=0.01), j
        assert float((ov + vv).norm() / vv.norm()) < 0.02, j


def test_validate_sim_reduced_cases_within_20pct():
    """``validate-sim --reduced`` on two cases (~20 s): OOPAO's best-gain integrator residual within
    ±20 % of the embedded simulator's (measured 0.99-1.14 over seeds 0-2 of the 5 reduced cases), and
    the servo-lag physics on both: 3 frames of delay raise the residual by about the same factor
    (measured 1.31-1.40 embedded, 1.27-1.32 OOPAO) and put the best gain below the integrator's
    stability limit 2 sin(π/10) = 0.618 (roots of z^d - z^(d-1) + g on the unit circle, d = 3;
    measured 0.40-0.50; 1.45-1.8 at d = 1)."""
    from po4ao.cli import build_parser
    from po4ao.jobs.validate import validate_sim

    args = build_parser().parse_args(["validate-sim", "--reduced", "--json", "--wfs", "sh"])
    assert args.reduced and args.func.__name__ == "cmd_validate_sim"
    out = validate_sim("tiny", reduced=True, wfs="sh", cases=["baseline", "delay3"])
    base, slow = out["cases"]
    assert (base["case"], slow["case"]) == ("baseline", "delay3")
    assert (base["total_delay_frames"], slow["total_delay_frames"]) == (1, 3)
    for c in (base, slow):
        assert c["wfs"] == "shack-hartmann"
        assert abs(c["ratio"] - 1) <= 0.2, (c["case"], c["ratio"])
        assert c["within_20pct"]
    assert out["sh_all_within_20pct"]
    limit = 2 * math.sin(math.pi / 10)
    growth = {}
    for backend in ("embedded", "oopao"):
        assert slow[backend]["gain"] < limit < base[backend]["gain"], backend
        growth[backend] = slow[backend]["residual_rms_nm"] / base[backend]["residual_rms_nm"]
        assert growth[backend] > 1.15, growth
    assert growth["oopao"] / growth["embedded"] == pytest.approx(1.0, abs=0.2), growth


@pytest.mark.slow
def test_validate_sim_reduced_within_20pct():
    from po4ao.jobs.validate import validate_sim

    out = validate_sim("tiny", reduced=True, wfs="sh")
    assert out["sh_all_within_20pct"], [(c["case"], c["ratio"]) for c in out["cases"]]
