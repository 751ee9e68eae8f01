"""The simulator's compiled frame (po4ao.sim.kernels, numba) against its torch/numpy path.

Both draw the same random streams and do the same operations in another summation order,
so they agree to float32 rounding; the physics tests (test_sim.py, test_atmosphere.py)
run with the default kernel, the compiled one where numba is installed.
"""

import math

import numpy as np
import pytest
import torch

from po4ao.sim import AOSystem, get_scenario
from po4ao.sim import kernels as K

pytest.importorskip("numba")


def _pair(name="ghost-like", overrides=(), **kw):
    sc = get_scenario(name, list(overrides))
    return AOSystem(sc, kernel="torch", **kw), AOSystem(sc, kernel="numba", **kw)


def _metrics64(system):
    """Residual and open-loop RMS (nm) of the last frame from its OPD, in float64."""
    res, atm = (x.double().flatten(1) for x in system._last)
    w = torch.from_numpy(system.pupil.ravel() / system.pupil.sum())
    out = []
    for x in (res, atm):
        mean = x @ w
        out.append(((x - mean[:, None]) ** 2 @ w).sqrt())
    return out


def _closed_loop(a, b, frames, seed=3, gain=0.4):
    """Run both systems under one integrator (fed by ``a``'s observations); max relative differences."""
    oa, ob = a.reset(seed), b.reset(seed)
    v = torch.zeros_like(oa)
    d_obs = (oa - ob).abs().max() / oa.abs().max()
    d_met = 0.0
    for _ in range(frames):
        v = (v - gain * oa / a.stroke) * a.command_mask
        oa, ob = a.step(v), b.step(v)
        d_obs = max(d_obs, float((oa - ob).abs().max() / oa.abs().max()))
        ma, mb = a.metrics(), b.metrics()
        d_met = max(d_met, max(float(((ma[k] - mb[k]) / ma[k]).abs().max()) for k in ma))
    return d_obs, d_met


@pytest.mark.parametrize("batch,identical", [(1, False), (3, False), (2, True)])
def test_compiled_frame_matches_the_torch_path_in_closed_loop(batch, identical):
    a, b = _pair(batch=batch, identical_batch=identical)
    assert (a.kernel, b.kernel, b.atmosphere.kernel) == ("torch", "numba", "numba")
    d_obs, d_met = _closed_loop(a, b, 800)
    # float32 rounding that the extrusion carries forward (new lines read earlier ones)
    assert d_obs < 1e-4, d_obs
    assert d_met < 2e-3, d_met
    assert np.array_equal(np.asarray(a.atmosphere._corner), b.atmosphere._corner)


def test_compiled_metrics_are_the_float64_pupil_statistics():
    """The compiled metrics come from float64 moments: within float32 rounding of the exact values."""
    _, b = _pair()
    b.reset(1)
    v = torch.zeros((1, b.n_act, b.n_act))
    for _ in range(50):
        o = b.step(v)
        v = (v - 0.4 * o / b.stroke) * b.command_mask
    m = b.metrics()
    res, atm = _metrics64(b)
    assert torch.allclose(m["residual_rms_nm"].double(), res, rtol=2e-6)
    assert torch.allclose(m["open_loop_rms_nm"].double(), atm, rtol=2e-6)
    lam = b.scenario.science.wavelength_nm
    assert torch.allclose(m["strehl"].double(), torch.exp(-((2 * math.pi * res / lam) ** 2)), rtol=2e-6)


def test_periodic_screens_vibration_and_noise_free_frames_agree():
    for ov in (["atmosphere.screens=periodic"], ["wfs.noise=false"]):
        a, b = _pair(overrides=ov)
        assert b.atmosphere.kernel == ("torch" if "periodic" in ov[0] else "numba")
        d_obs, _ = _closed_loop(a, b, 200)
        assert d_obs < 1e-4, (ov, d_obs)
    a, b = _pair("ghost-like-vibration")
    assert b.vibration is not None
    d_obs, _ = _closed_loop(a, b, 200)
    assert d_obs < 1e-4, d_obs


def test_rotated_dm_falls_back_to_the_dense_influence_functions():
    """A rotated DM (dense influence matrix) is measured by the torch path inside a compiled system."""
    a, b = _pair()
    for s in (a, b):
        s.set_misregistration(0.1, -0.2, 1.5)
    d_obs, _ = _closed_loop(a, b, 100)
    assert d_obs < 1e-4
    for s in (a, b):  # and back to the separable DM: the compiled measurement takes over again
        s.set_misregistration(0.1, 0.0, 0.0)
    d_obs, _ = _closed_loop(a, b, 100)
    assert d_obs < 1e-4
    assert b._metrics is not None


def test_jumps_in_time_extrude_in_parts_like_the_numpy_path():
    a, b = _pair()
    pa, pb = a.atmosphere, b.atmosphere
    g = torch.Generator()
    pa.reset(g.manual_seed(4))
    pb.reset(g.manual_seed(4))
    for t in [0.0, 0.01, 0.02, 5.0, 4.99, 30.0, 0.0]:  # far beyond the buffer, and backwards
        x, y = pa.phase(t), pb.phase(t)
        assert float((x - y).abs().max() / x.abs().max()) < 1e-4, t
        assert np.array_equal(np.asarray(pa._corner), pb._corner)
        assert np.array_equal(np.asarray(pa._origin), pb._origin)


def test_compiled_state_round_trip_continues_bit_identically():
    _, b = _pair()
    _, c = _pair()
    b.reset(2)
    v = 0.01 * torch.ones((1, b.n_act, b.n_act)) * b.command_mask
    for _ in range(30):
        b.step(v)
    state = b.get_state()
    ref = [b.step(v).clone() for _ in range(40)]
    c.set_state(state)
    got = [c.step(v).clone() for _ in range(40)]
    assert all(torch.equal(x, y) for x, y in zip(ref, got))


def test_a_nan_command_gives_non_finite_observations_on_both_paths():
    a, b = _pair()
    for s in (a, b):
        s.reset(0)
        v = torch.zeros((1, s.n_act, s.n_act))
        v[0, 12, 12] = float("nan")
        assert not torch.isfinite(s.step(v)).all()


def test_kernel_choice_and_errors(monkeypatch):
    assert K.resolve("torch") == "torch"
    assert K.resolve("auto") == "numba"
    with pytest.raises(ValueError, match="kernel="):
        K.resolve("fortran")
    with pytest.raises(ValueError, match="kernel="):
        AOSystem(get_scenario("tiny"), kernel="fast")
    assert AOSystem(get_scenario("tiny")).describe()["kernel"] == "numba"
    assert AOSystem(get_scenario("tiny"), dtype=torch.float64).kernel == "torch"  # float32 only
    monkeypatch.setenv("PO4AO_NO_NUMBA", "1")
    K.load.cache_clear()
    try:
        assert K.resolve("auto") == "torch"
        with pytest.raises(ValueError, match="numba is not importable"):
            K.resolve("numba")
        assert AOSystem(get_scenario("tiny")).kernel == "torch"
    finally:
        monkeypatch.delenv("PO4AO_NO_NUMBA")
        K.load.cache_clear()
    assert K.resolve("auto") == "numba"


def test_a_numba_that_cannot_compile_falls_back_to_the_torch_path_with_a_warning(monkeypatch):
    def broken():
        raise RuntimeError("LLVM says no")

    monkeypatch.setattr(K, "_build", broken)
    K.load.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="could not compile"):
            assert K.resolve("auto") == "torch"
        assert AOSystem(get_scenario("tiny")).kernel == "torch"
    finally:
        monkeypatch.undo()
        K.load.cache_clear()
    assert K.resolve("auto") == "numba"


def test_the_kernels_are_compiled_when_loaded_for_the_simulators_argument_types():
    """No frame waits for the compiler: loading compiles each kernel once, for the types the
    simulator passes, and running systems (one, a batch) adds no signature."""
    ns = K.load()
    before = {f: len(getattr(ns, f).signatures) for f in ("atmosphere_plan", "atmosphere_frame", "measure_frame")}
    assert all(n >= 1 for n in before.values())
    for b in (1, 2):
        p = AOSystem(get_scenario("tiny"), batch=b)
        p.reset(0)
        p.step(torch.zeros((b, p.n_act, p.n_act)))
        p.metrics()
    assert {f: len(getattr(ns, f).signatures) for f in before} == before


def test_a_recalibration_reaches_the_compiled_frame():
    """recalibrate() rewrites the reconstructor in place: the compiled frame must not keep its old copy
    (it did: the misregistration experiment's re-calibrated integrator was the centred one)."""
    a, b = _pair("tiny")
    for s in (a, b):
        s.reset(3)
        s.step(torch.zeros(1, s.n_act, s.n_act))  # the compiled frame caches the reconstructor here
        s.set_misregistration(0.4)
        s.recalibrate()
    v = 0.02 * torch.randn(1, a.n_act, a.n_act, generator=torch.Generator().manual_seed(0))
    oa, ob = a.step(v.clone()), b.step(v.clone())
    assert float((oa - ob).abs().max()) <= 1e-4 * float(oa.abs().max())
