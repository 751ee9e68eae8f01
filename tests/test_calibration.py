"""po4ao.calibration: KL basis, push-pull interaction matrix, modal reconstructor, delay line."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import po4ao.calibration as cal
from po4ao.calibration import (
    CalibrationError,
    DelayLine,
    kl_modes_von_karman,
    modal_reconstructor,
    piston_removed_covariance,
    push_pull,
)
from po4ao.config import ConfigError
from po4ao.pipeline import PipelineError
from po4ao.sim import AOSystem, get_scenario
from po4ao.turbulence import von_karman_covariance


@pytest.fixture(scope="module")
def tiny():
    return AOSystem(get_scenario("tiny"))


# ---------------------------------------------------------------------------- delay line
@pytest.mark.parametrize("d", [1, 2, 3, 5])
def test_delay_line_impulse_response_is_the_delay(d):
    """A command sent at step t is what the measurement at t + d sees, for exactly one frame."""
    line = DelayLine(d, (2, 3))
    assert torch.equal(line.reset(), torch.zeros(2, 3)) and line.t == 0
    impulse = torch.full((2, 3), 0.5)
    seen = [line.push(impulse if t == 0 else torch.zeros(2, 3)).clone() for t in range(d + 3)]
    # seen[t] is the command applied at time t + 1
    hits = [t + 1 for t, a in enumerate(seen) if bool(a.any())]
    assert hits == [d]
    assert torch.equal(seen[d - 1], impulse)
    assert line.t == d + 3


def test_delay_line_sequence_is_shifted_by_the_delay():
    d = 3
    line = DelayLine(d, (4,), dtype=torch.float64)
    line.reset()
    sent = [torch.full((4,), 0.1 * (t + 1), dtype=torch.float64) for t in range(10)]
    applied = [line.push(v).clone() for v in sent]
    for t, a in enumerate(applied):  # applied at time t + 1 = v_{t + 1 - d}
        k = t + 1 - d
        assert torch.equal(a, sent[k] if k >= 0 else torch.zeros(4, dtype=torch.float64))


def test_delay_line_clips_and_masks():
    line = DelayLine(1, (2, 2))
    line.reset()
    mask = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    out = line.push(torch.tensor([[3.0, 0.4], [-7.0, 0.25]]), clip=1.0, mask=mask)
    assert torch.equal(out, torch.tensor([[1.0, 0.0], [-1.0, 0.25]]))
    out = line.push(torch.tensor([[3.0, 0.4], [-7.0, 0.25]]), clip=None)
    assert torch.equal(out, torch.tensor([[3.0, 0.4], [-7.0, 0.25]]))


def test_delay_line_state_round_trip_continues_identically():
    g = torch.Generator().manual_seed(0)
    a = DelayLine(3, (5,))
    a.reset()
    for _ in range(4):
        a.push(torch.randn(5, generator=g))
    state = a.get_state()
    assert state["t"] == 4 and state["ring"].shape == (3, 5)
    b = DelayLine(3, (5,))
    b.reset()
    b.set_state(state)
    for _ in range(6):
        v = torch.randn(5, generator=g)
        assert torch.equal(a.push(v), b.push(v))
    assert state["ring"].data_ptr() != a.buffer.data_ptr()  # the state is a copy


def test_delay_line_rejects_zero_delay():
    with pytest.raises(ValueError, match="total_delay"):
        DelayLine(0, (3,))


# ------------------------------------------------------------------ interaction matrix
def test_push_pull_recovers_a_linear_operator_and_cancels_even_terms():
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.normal(size=(11, 7)))  # (n_signals, n_valid)
    b = torch.from_numpy(rng.normal(size=(11, 7)))

    def measure(c):  # linear part + a quadratic (even) part that push-pull removes
        return c @ a.T + (c * c) @ b.T

    for chunk in (None, 1, 3, 7, 64):
        d = push_pull(measure, 7, 0.25, chunk=chunk, dtype=torch.float64)
        assert d.shape == (11, 7) and d.dtype == torch.float64 and d.device.type == "cpu"
        torch.testing.assert_close(d, a, rtol=1e-12, atol=1e-12)


def test_push_pull_numpy_measure_and_poke_batches():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 9))
    batches = []

    def measure(c):
        batches.append(c.clone())
        return c.numpy() @ a.T  # NumPy signals (k, n_signals)

    d = push_pull(measure, 9, 0.1, chunk=4, dtype=torch.float64)
    np.testing.assert_allclose(d.numpy(), a, rtol=1e-12, atol=1e-12)
    # pokes: +a then -a on one actuator per row, in chunks of 4, 4, 1
    assert [tuple(c.shape) for c in batches] == [(4, 9), (4, 9), (4, 9), (4, 9), (1, 9), (1, 9)]
    assert torch.equal(batches[0], 0.1 * torch.eye(9, dtype=torch.float64)[:4])
    assert torch.equal(batches[1], -batches[0])


def test_push_pull_of_the_simulator_is_its_interaction_matrix(tiny):
    d = push_pull(tiny._calibration_slopes, tiny.grid.n_valid, tiny.scenario.control.poke_amplitude)
    assert torch.equal(d, tiny.interaction_matrix)
    assert d.shape == (tiny.n_slopes, tiny.grid.n_valid)


# ------------------------------------------------------------------------ reconstructor
@pytest.mark.parametrize("m", [1, 4, 9])
def test_reconstructor_inverts_the_controlled_modes(m):
    rng = np.random.default_rng(2)
    d = torch.from_numpy(rng.normal(size=(30, 12)))
    modes = torch.from_numpy(rng.normal(size=(12, 10)))
    rec = modal_reconstructor(d, modes, m)
    assert rec.shape == (12, 30) and rec.dtype == torch.float64
    q, _ = torch.linalg.qr(modes[:, :m])
    torch.testing.assert_close(rec @ d @ q, q, rtol=0, atol=1e-10)
    torch.testing.assert_close(rec @ d @ modes[:, :m], modes[:, :m], rtol=0, atol=1e-10)
    # the output lies in the span of the controlled modes: P_m C_m = C_m
    torch.testing.assert_close(q @ q.T @ rec, rec, rtol=0, atol=1e-10)


def test_simulator_reconstructor_recovers_its_kl_modes(tiny):
    m = tiny.n_modes
    b = tiny.grid.modes[:, :m].double()
    got = tiny.reconstructor.double() @ tiny.interaction_matrix @ b
    torch.testing.assert_close(got, b, rtol=0, atol=1e-3 * float(b.abs().max()))


@pytest.mark.parametrize("m", [0, -1, 11])
def test_reconstructor_rejects_n_modes_out_of_range(m):
    d = torch.eye(12, dtype=torch.float64)
    modes = torch.eye(12, 10, dtype=torch.float64)
    with pytest.raises(CalibrationError, match="control.n_modes") as e:
        modal_reconstructor(d, modes, m)
    assert e.value.key == "control.n_modes"
    assert isinstance(e.value, ConfigError) and isinstance(e.value, PipelineError)


def test_simulator_rejects_more_modes_than_the_dm_supports(tiny):
    n_avail = tiny.grid.modes.shape[1]
    with pytest.raises(PipelineError, match=f"only {n_avail} KL modes"):
        AOSystem(get_scenario("tiny", [f"control.n_modes={n_avail + 1}"]))


# -------------------------------------------------------------------------- KL basis
def test_piston_removed_covariance_is_q_c_q():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, size=(40, 2))
    c = von_karman_covariance(np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1)), 0.15, 20.0)
    q = np.eye(40) - 1.0 / 40
    got = piston_removed_covariance(pts, 0.15, 20.0)
    np.testing.assert_allclose(got, q @ c @ q, rtol=0, atol=1e-10 * np.abs(c).max())
    np.testing.assert_allclose(got.sum(0), 0, atol=1e-9 * np.abs(c).max())


def test_kl_modes_von_karman_is_the_simulator_basis(tiny):
    f, pts = tiny.kl_sample_points()
    a = tiny.scenario.atmosphere
    modes, var = kl_modes_von_karman(f, pts, a.r0_m, a.L0_m)
    nv = tiny.grid.n_valid
    assert modes.dtype == torch.float64 and modes.shape == (nv, nv - 1)  # piston dropped
    assert torch.equal(modes.float(), tiny.grid.modes)
    assert np.array_equal(var, tiny.kl_variances)
    # fewer valid actuators than modes found: n_valid - 1 kept
    m2, v2 = kl_modes_von_karman(f, pts, a.r0_m, a.L0_m, n_valid=10)
    assert m2.shape == (nv, 9) and v2.shape == (9,)
    assert torch.equal(m2, modes[:, :9])


# ------------------------------------------------------------------------------ layering
def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_calibration_is_shared_ground():
    mods = _imports(Path(cal.__file__))
    local = {m for m in mods if m.startswith(".") or m.startswith("po4ao")}
    assert local <= {".config", ".geometry", ".pipeline", ".turbulence"}, local


def test_cascade_imports_no_backend():
    import po4ao.sim.cascade as cascade

    mods = _imports(Path(cascade.__file__))
    assert not any("backends" in m or "oopao" in m.lower() for m in mods), mods
