"""Vibration lines (po4ao.sim.vibration): spectrum, amplitude, seeding, config errors, the simulator hook."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from po4ao.config import ConfigError, load_toml, to_toml
from po4ao.sim import AOSystem, get_scenario
from po4ao.sim.scenarios import Scenario, VibrationConfig, effective_wind_speed
from po4ao.sim.vibration import Vibration, mode_shape

FS = 350.0


def vib(lines, batch=1, **kw) -> Vibration:
    return Vibration(VibrationConfig(lines=tuple(lines), **kw), np.ones((4, 4)), FS, batch=batch)


def periodogram(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    x = x - x.mean()
    p = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    return np.fft.rfftfreq(len(x), 1 / fs), p


@pytest.mark.parametrize("f0,jitter", [(16.0, 0.0), (16.0, 0.3), (47.3, 0.0), (120.0, 1.0)])
def test_psd_peaks_at_the_line_frequency_and_rms_is_the_amplitude(f0, jitter):
    n = 2**15  # 94 s at 350 Hz: bins of 0.011 Hz
    c = vib([(f0, 20.0, jitter)], batch=2).coefficients(seed=3, t0=0, n=n)
    assert c.shape == (n, 2)
    for b in range(2):
        f, p = periodogram(c[:, b], FS)
        df = f[1]
        tol = df if jitter == 0 else df + 3 * jitter  # the jittered line wanders by ~jitter_hz
        assert abs(f[p.argmax()] - f0) <= tol
        assert np.sqrt(np.mean(c[:, b] ** 2)) == pytest.approx(20.0, rel=0.02)


def test_several_lines_add_in_quadrature_and_each_shows_in_the_psd():
    v = vib([(16.0, 20.0), (55.0, 10.0, 0.0, 90.0)])
    assert v.rms_nm == pytest.approx(math.sqrt(500))
    c = v.coefficients(seed=0, t0=0, n=35000)[:, 0]
    assert np.sqrt(np.mean(c**2)) == pytest.approx(math.sqrt(500), rel=0.01)
    f, p = periodogram(c, FS)
    for f0 in (16.0, 55.0):
        near = np.abs(f - f0) < 10  # the strongest bin within ±10 Hz is the line's
        assert abs(f[near][p[near].argmax()] - f0) <= f[1]
        assert p[near].max() > 1e6 * np.median(p)  # a line far above the leakage floor


def test_fixed_phase_is_honoured():
    c = vib([(10.0, 1.0, 0.0, 90.0)]).coefficients(seed=123, t0=0, n=1)
    assert c[0, 0] == pytest.approx(math.sqrt(2))  # √2 a sin(90°)


def test_reproducible_from_the_seed_and_random_access():
    lines = [(16.0, 20.0, 0.5)]
    a = vib(lines, batch=3).coefficients(seed=7, t0=0, n=9000)
    b = vib(lines, batch=3).coefficients(seed=7, t0=0, n=9000)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, vib(lines, batch=3).coefficients(seed=8, t0=0, n=9000))
    assert not np.allclose(a[:, 0], a[:, 1])  # independent systems of a batch
    # any frame range equals the same frames of one long call (a resumed run sees the same vibration),
    # across the chunk boundaries of the jitter generator
    v = vib(lines, batch=3)
    np.testing.assert_allclose(v.coefficients(7, 5000, 10), a[5000:5010], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v.coefficients(7, 4090, 12), a[4090:4102], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v.coefficients(7, 3, 2), a[3:5], rtol=0, atol=1e-9)  # backwards
    # without jitter, the closed form
    v0 = vib([(16.0, 20.0)])
    np.testing.assert_allclose(v0.coefficients(1, 12345, 3), v0.coefficients(1, 0, 12348)[12345:], atol=1e-9)
    # identical batch
    same = Vibration(VibrationConfig(lines=tuple(lines)), np.ones((4, 4)), FS, batch=3, identical_batch=True)
    c = same.coefficients(7, 0, 100)
    assert np.array_equal(c[:, 0], c[:, 2])


def test_mode_shapes_are_unit_rms_over_the_pupil():
    s = AOSystem(get_scenario("tiny", ["vibration.lines=[[16.0, 30.0]]"]))
    c = torch.as_tensor(s._px_coord)
    for mode, kw in (("tip", {}), ("tilt", {}), ("kl", {"kl_index": 4})):
        m = mode_shape(s, VibrationConfig(lines=((16.0, 1.0),), mode=mode, **kw))
        v = m[s.pupil]
        assert abs(v.mean()) < 1e-12 and np.sqrt(np.mean(v**2)) == pytest.approx(1.0)
        assert np.all(m[~s.pupil] == 0)
    tip = mode_shape(s, VibrationConfig(mode="tip"))
    yy, xx = np.meshgrid(c.numpy(), c.numpy(), indexing="ij")
    assert np.corrcoef(tip[s.pupil], xx[s.pupil])[0, 1] == pytest.approx(1.0)  # tip: along x (wind 0°)
    assert s.vibration is not None and s.vibration.rms_nm == 30.0
    assert AOSystem(get_scenario("tiny")).vibration is None  # default: no vibration


# ------------------------------------------------------------------------ the config section
@pytest.mark.parametrize(
    "override,key,msg",
    [
        ("vibration.lines=[[16.0]]", "vibration.lines[0]", "(frequency_hz, amplitude_nm"),
        ("vibration.lines=[[16.0, 1.0], [0.0, 1.0]]", "vibration.lines[1]", "frequency_hz must be > 0"),
        ("vibration.lines=[[16.0, -1.0]]", "vibration.lines[0]", "amplitude_nm must be >= 0"),
        ("vibration.lines=[[16.0, 1.0, -0.1]]", "vibration.lines[0]", "jitter_hz must be >= 0"),
        ("vibration.lines=[[16.0, 1.0, 0.0, 0.0, 1.0]]", "vibration.lines[0]", "got 5 values"),
        ("vibration.lines=[[300.0, 1.0]]", "vibration.lines[0]", "Nyquist"),
        ('vibration.lines=[[16.0, "big"]]', "vibration.lines[0][1]", "expected a number"),
        ("vibration.lines=[16.0, 1.0]", "vibration.lines[0]", "expected a list"),
        ('vibration.mode="piston"', "vibration.mode", "must be one of"),
        ("vibration.jitter_time_s=0", "vibration.jitter_time_s", "must be > 0"),
        ("vibration.kl_index=-1", "vibration.kl_index", "must be >= 0"),
        ("vibration.amplitude=3", "vibration.amplitude", "unknown key"),
    ],
)
def test_config_errors_name_the_field(override, key, msg):
    with pytest.raises(ConfigError, match=re.escape(msg)) as e:
        get_scenario("ghost-like", [override])
    assert e.value.key == key and str(e.value).startswith(key)


def test_kl_index_must_be_a_controlled_mode():
    with pytest.raises(ConfigError, match="control.n_modes") as e:
        get_scenario("tiny", ["vibration.lines=[[16.0, 1.0]]", 'vibration.mode="kl"', "vibration.kl_index=20"])
    assert e.value.key == "vibration.kl_index"


def test_ghost_like_vibration_variant(tmp_path):
    s = get_scenario("ghost-like-vibration")
    base = get_scenario("ghost-like")
    assert effective_wind_speed(s.atmosphere) == pytest.approx(26.0)  # the paper's history experiment
    assert s.vibration.lines == ((16.0, 20.0),) and s.vibration.mode == "tip"
    assert (s.dm, s.wfs, s.loop, s.control) == (base.dm, base.wfs, base.loop, base.control)
    assert base.vibration.lines == ()  # the other presets: no vibration
    path = tmp_path / "s.toml"
    path.write_text(to_toml(s))
    assert load_toml(Scenario, path) == s


# ------------------------------------------------------------------------ the simulator hook
def test_vibration_is_in_the_open_loop_residual_and_metrics():
    line = "vibration.lines=[[16.0, 30.0]]"
    s = AOSystem(get_scenario("tiny", ["atmosphere.enabled=false", "wfs.noise=false", line]), batch=2)
    o = s.reset(5)
    zero = torch.zeros_like(o)
    rms, coef = [], []
    shape = torch.as_tensor(mode_shape(s, s.scenario.vibration), dtype=torch.float32)
    w = torch.as_tensor(s.pupil, dtype=torch.float32) / s.pupil.sum()
    for _ in range(1000):  # 2 s at 500 Hz: 32 periods
        s.step(zero)
        res, atm = s._last
        assert torch.equal(res, atm)  # flat DM: the residual is the disturbance
        rms.append(s.metrics()["open_loop_rms_nm"])
        coef.append((res * shape * w).sum((-2, -1)))
    rms = torch.stack(rms).double()
    assert torch.allclose(rms.square().mean(0).sqrt(), torch.full((2,), 30.0, dtype=torch.float64), rtol=0.01)
    coef = torch.stack(coef).double().numpy()
    expected = s.vibration.coefficients(5, 1, 1000)
    np.testing.assert_allclose(coef, expected, atol=1e-3 * 30)
    f, p = periodogram(coef[:, 0], s.frame_rate)
    assert abs(f[p.argmax()] - 16.0) <= f[1]
    # the WFS sees it: the observation is not zero
    assert float(s.step(zero).abs().max()) > 0


def test_vibration_adds_to_the_turbulence_and_is_independent_of_the_noise():
    line = "vibration.lines=[[16.0, 30.0, 0.2]]"
    with_v = AOSystem(get_scenario("tiny", [line]))
    without = AOSystem(get_scenario("tiny"))
    quiet = AOSystem(get_scenario("tiny", [line, "wfs.noise=false"]))
    diffs = []
    for s in (with_v, without, quiet):
        s.reset(11)
    for _ in range(50):
        atm = []
        for s in (with_v, without, quiet):
            s.step(torch.zeros((1, s.n_act, s.n_act)))
            atm.append(s._last[1])
        diffs.append(atm[0] - atm[1])
        assert torch.equal(atm[0], atm[2])  # the noise settings do not change the vibration
    t = with_v.t
    expected = with_v.vibration.opd(t, 11)
    assert torch.allclose(diffs[-1], expected, atol=1e-3)


def test_resume_sees_the_same_vibration():
    sc = get_scenario("tiny", ["vibration.lines=[[16.0, 30.0, 0.5]]", "atmosphere.enabled=false"])
    a = AOSystem(sc)
    a.reset(2)
    zero = torch.zeros((1, a.n_act, a.n_act))
    for _ in range(30):
        a.step(zero)
    state = a.get_state()
    nxt = [a.step(zero) for _ in range(5)]
    b = AOSystem(sc)
    b.set_state(state)
    for o in nxt:
        assert torch.allclose(b.step(zero), o, atol=1e-5)
