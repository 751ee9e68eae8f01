"""The pipeline contract: check_pipeline / check_observation accept good plants, reject broken ones."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from po4ao.config import ConfigError
from po4ao.geometry import ActuatorGrid, circular_actuator_mask
from po4ao.pipeline import METRIC_KEYS, Pipeline, PipelineError, check_metrics, check_n_modes, check_observation
from po4ao.pipeline_check import PipelineReport, check_pipeline
from po4ao.sim import AOSystem, get_scenario

OUTSIDE = (~torch.from_numpy(circular_actuator_mask(8))).float()
"""1 outside the 8x8 valid-actuator disc, 0 inside."""


@pytest.fixture(scope="module")
def tiny_plant():
    return AOSystem(get_scenario("tiny"), batch=2)


def test_aosystem_satisfies_the_contract(tiny_plant):
    assert isinstance(tiny_plant, Pipeline)
    check_pipeline(tiny_plant)
    check_pipeline(AOSystem(get_scenario("tiny", ["loop.extra_delay_frames=2"])), n_steps=6)


class Wrapped:
    """A pipeline that forwards to an AOSystem and corrupts its observations with ``hook``."""

    def __init__(self, plant, hook=None):
        self._p = plant
        self.grid = plant.grid
        self.batch = plant.batch
        self.hook = hook or (lambda o, t: o)
        self.t = 0

    def reset(self, seed=0):
        self.t = 0
        return self.hook(self._p.reset(seed), self.t)

    def step(self, command):
        self.t += 1
        return self.hook(self._p.step(command), self.t)


def test_wrapper_without_corruption_passes(tiny_plant):
    check_pipeline(Wrapped(tiny_plant))


@pytest.mark.parametrize(
    "hook,message",
    [
        (lambda o, t: o[:, :-1], r"shape \(2, 7, 8\), expected \(2, 8, 8\)"),
        (lambda o, t: o[0], "shape"),
        (lambda o, t: (o * 1000).to(torch.int32), "dtype torch.int32"),
        (lambda o, t: o.numpy(), "must be a torch.Tensor"),
        (lambda o, t: torch.where(torch.arange(64).view(8, 8) == 27, torch.nan, o) if t == 3 else o, "NaN"),
        (lambda o, t: o / 0.0 if t == 2 else o, "NaN/Inf"),
        (lambda o, t: o + 1e-3 * OUTSIDE, "outside the valid actuator mask"),
    ],
    ids=["wrong-shape", "no-batch", "int-dtype", "numpy", "nan-at-step-3", "inf", "outside-mask"],
)
def test_broken_observations_are_rejected(tiny_plant, hook, message):
    with pytest.raises(PipelineError, match=message):
        check_pipeline(Wrapped(tiny_plant, hook))


def test_reset_not_reproducible_is_rejected(tiny_plant):
    class Drifting(Wrapped):
        calls = 0

        def reset(self, seed=0):
            Drifting.calls += 1
            return super().reset(seed + Drifting.calls)  # ignores the seed it was given

    with pytest.raises(PipelineError, match=r"reset\(123\) is not reproducible"):
        check_pipeline(Drifting(tiny_plant))


class Standalone:
    """A minimal plant written from scratch: o_{t+1} = -v_t (no turbulence, delay 1)."""

    def __init__(self, grid, batch=1):
        self.grid = grid
        self.batch = batch

    def reset(self, seed=0):
        return torch.zeros((self.batch,) + self.grid.shape)

    def step(self, command):
        return -command * self.grid.mask


def test_standalone_plant_passes_and_grid_defects_are_caught():
    grid = ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(6)))
    check_pipeline(Standalone(grid, batch=3))

    missing = Standalone(grid)
    del missing.grid
    with pytest.raises(PipelineError, match="grid must be an ActuatorGrid"):
        check_pipeline(missing)

    bad_grid = Standalone(grid)
    bad_grid.grid = circular_actuator_mask(6)  # a mask is not a grid
    with pytest.raises(PipelineError, match="ActuatorGrid, got ndarray"):
        check_pipeline(bad_grid)

    for batch in (0, 1.0, None):
        p = Standalone(grid)
        p.batch = batch
        with pytest.raises(PipelineError, match="batch must be a positive int"):
            check_pipeline(p)

    no_step = Standalone(grid)
    no_step.step = None
    with pytest.raises(PipelineError, match=r"no callable step\(\)"):
        check_pipeline(no_step)

    modes_grid = ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(6)), modes=torch.zeros(5, 3))
    with pytest.raises(PipelineError, match="grid.modes has shape"):
        check_pipeline(Standalone(modes_grid))


def test_check_observation_directly():
    grid = ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(6)))
    ok = grid.to_image(torch.randn(2, grid.n_valid))
    check_observation(ok, grid, 2)
    check_observation(ok.double(), grid, 2)
    with pytest.raises(PipelineError, match="expected \\(3, 6, 6\\)"):
        check_observation(ok, grid, 3)
    bad = ok.clone()
    bad[1, 0, 0] = 0.5  # corner: outside the disc
    with pytest.raises(PipelineError, match="1 non-zero values outside"):
        check_observation(bad, grid, 2, "telemetry frame")
    with pytest.raises(PipelineError, match="^telemetry frame"):
        check_observation(bad, grid, 2, "telemetry frame")


# ------------------------------------------------------------ a user's own plant, first class
def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "numpy_plant.py"
    spec = importlib.util.spec_from_file_location("numpy_plant_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.NumpyPlant


NumpyPlant = _load_example()


def test_running_the_example_prints_the_integrator_and_po4ao(tmp_path):
    """``python examples/numpy_plant.py`` says what it did (it printed nothing): the check, both controllers'
    ||o||^2 and their ratio, the run directory."""
    import os
    import subprocess
    import sys

    path = Path(__file__).resolve().parents[1] / "examples" / "numpy_plant.py"
    p = subprocess.run(
        [sys.executable, str(path), "tiny", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert p.returncode == 0, p.stderr[-2000:]
    out = p.stdout
    assert "pipeline OK" in out and "integrator" in out and "PO4AO" in out and "ratio" in out, out
    assert f"run directory: {tmp_path / 'r'}" in out and (tmp_path / "r" / "summary.json").is_file()


def test_example_numpy_plant_passes_and_reports_delay_2():
    p = NumpyPlant(batch=2)
    assert isinstance(p, Pipeline) and p.grid.shape == (12, 12) and p.grid.modes is None
    r = check_pipeline(p)
    assert isinstance(r, PipelineReport)
    assert r.delay_frames == 2 and r.sign == 1
    assert r.gain == pytest.approx(1.0, abs=1e-5) and r.correlation == pytest.approx(1.0, abs=1e-6)
    assert r.poke.startswith("actuator")  # no KL modes: the central actuator is pushed
    assert r.response[0] == 0.0 and r.response[1] == pytest.approx(1.0, abs=1e-5)
    # only residual_rms_nm: every metric key is optional
    assert r.metric_keys == ("residual_rms_nm",) and set(r.metric_keys) <= set(METRIC_KEYS)
    assert r.reproducible and {"reproducible", "command copy", "push", "metrics", "orientation"} <= set(r.checks)
    assert r.orientation == "ok" and r.orientation_scores["ok"] == pytest.approx(1.0, abs=1e-6)
    assert r.n_modes_available == p.grid.n_valid
    json.dumps(r.to_dict())
    assert "delay 2 frame(s), sign OK" in str(r)
    # an optical gain is measured, not rejected
    assert check_pipeline(NumpyPlant(gain=0.6)).gain == pytest.approx(0.6, abs=1e-5)
    assert check_pipeline(NumpyPlant(delay=4)).delay_frames == 4


def test_embedded_simulator_reports_its_delay_and_sign():
    r = check_pipeline(AOSystem(get_scenario("tiny", ["loop.extra_delay_frames=1"])))
    assert r.delay_frames == 2 and r.sign == 1 and r.poke == "KL mode 0"
    assert r.gain == pytest.approx(1.0, abs=1e-3)
    assert set(r.metric_keys) == set(METRIC_KEYS)


def test_sign_flipped_plant_is_rejected():
    class Flipped(NumpyPlant):
        def step(self, command):
            return -super().step(command)

    with pytest.raises(PipelineError, match="sign is inverted.*o_t is the command change that cancels the residual"):
        check_pipeline(Flipped())


def test_plant_that_does_not_apply_the_command_is_rejected():
    class Deaf(NumpyPlant):
        def step(self, command):
            return super().step(torch.zeros_like(command))

    with pytest.raises(PipelineError, match="no response"):
        check_pipeline(Deaf())
    with pytest.raises(PipelineError, match="max_delay=10"):
        check_pipeline(NumpyPlant(delay=12))
    assert check_pipeline(NumpyPlant(delay=12), max_delay=12).delay_frames == 12


def test_aliasing_plant_is_rejected():
    class Aliasing(NumpyPlant):
        """Keeps the caller's command tensor itself in its delay ring."""

        def reset(self, seed=0):
            self._kept = [torch.zeros((self.batch,) + self.grid.shape)]
            return super().reset(seed)

        def step(self, command):
            self._kept.append(command)  # the bug: a reference, not a copy
            sent = self._kept.pop(0)  # the command of the previous step: delay 2
            self.t += 1
            return self._measure(sent.numpy().reshape(self.batch, -1)[:, self._mask.ravel()])

    with pytest.raises(PipelineError, match="keeps a reference to the command tensor"):
        check_pipeline(Aliasing())


def test_plant_modifying_the_command_in_place_warns():
    class Clamping(NumpyPlant):
        def step(self, command):
            command.mul_(0.5)
            return super().step(command)

    with pytest.warns(UserWarning, match="in place"):
        r = check_pipeline(Clamping(), poke=None)
    assert any("in place" in w for w in r.warnings) and r.delay_frames is None and "push: poke=None" in r.skipped


@pytest.mark.parametrize(
    "metrics,message",
    [
        (lambda b: {"residual_rms_nm": torch.ones(b, 1)}, r"\['residual_rms_nm'\] has shape \(2, 1\), expected \(2,\)"),
        (lambda b: {"strehl": torch.ones(())}, r"\['strehl'\] has shape \(\), expected \(2,\)"),
        (lambda b: {"residual_rms_nm": np.ones(b)}, r"must be a torch.Tensor of shape \(2,\), got ndarray"),
        (lambda b: {"strehl": 0.5}, "must be a torch.Tensor.*got float"),
        (lambda b: {"residual_rms_nm": torch.ones(b, dtype=torch.int64)}, "dtype torch.int64"),
        (lambda b: {"open_loop_rms_nm": torch.full((b,), float("nan"))}, "NaN"),
        (lambda b: [1.0] * b, "must return a dict"),
    ],
    ids=["extra-dim", "scalar", "numpy", "float", "int", "nan", "list"],
)
def test_bad_metrics_are_rejected(metrics, message):
    class BadMetrics(NumpyPlant):
        def metrics(self):
            return metrics(self.batch)

    with pytest.raises(PipelineError, match=message):
        check_pipeline(BadMetrics(batch=2))


def test_check_metrics_accepts_any_subset_and_own_keys():
    assert check_metrics({}, 3) == ()
    assert check_metrics({"strehl": torch.ones(3), "my_flux": torch.zeros(3, dtype=torch.float64)}, 3) == (
        "strehl",
        "my_flux",
    )


def test_non_reproducible_plant_is_measured_on_the_live_disturbance():
    class Live(NumpyPlant):
        reproducible = False
        calls = 0

        def reset(self, seed=0):  # hardware: the turbulence cannot be replayed, whatever the seed
            Live.calls += 1
            return super().reset(1000 + Live.calls)

    with pytest.warns(UserWarning, match="reproducible = False"):
        r = check_pipeline(Live())
    assert not r.reproducible and "reproducible" not in r.checks and "command copy" not in r.checks
    assert any(s.startswith("reproducible") for s in r.skipped)
    assert r.delay_frames == 2 and r.sign == 1 and 0.5 < r.gain < 1.5

    class LiveFlipped(Live):
        def step(self, command):
            return -super().step(command)

    with pytest.warns(UserWarning), pytest.raises(PipelineError, match="sign is inverted"):
        check_pipeline(LiveFlipped())


def test_reset_none_must_work():
    class SeedOnly(NumpyPlant):
        def reset(self, seed=0):
            return super().reset(int(seed))

    with pytest.raises(PipelineError, match=r"reset\(None\) raised TypeError"):
        check_pipeline(SeedOnly())


# ----------------------------------------------------------------- n_modes and the zonal fallback
def test_projector_without_modes_is_the_zonal_identity():
    grid = NumpyPlant().grid
    assert grid.modes is None and grid.n_modes_available == grid.n_valid
    for n in (1, 20, grid.n_valid):
        assert torch.equal(grid.projector(n), torch.eye(grid.n_valid))
    with pytest.raises(ValueError, match="no modal basis"):
        grid.projector()
    with pytest.raises(ValueError, match=rf"between 1 and {grid.n_valid}"):
        grid.projector(grid.n_valid + 1)
    assert check_n_modes(grid, 20) == grid.n_valid  # the zonal projector keeps every actuator


def test_n_modes_is_validated():
    mask = torch.from_numpy(circular_actuator_mask(12))
    grid = ActuatorGrid(mask=mask, modes=torch.linalg.qr(torch.randn(int(mask.sum()), 111))[0])
    assert grid.n_modes_available == 111
    assert check_n_modes(grid, 111) == 111 and check_n_modes(grid, np.int64(5)) == 5
    for bad in (0, -1, 500):
        with pytest.raises(ConfigError, match=r"control.n_modes: must be between 1 and 111") as e:
            check_n_modes(grid, bad)
        assert e.value.key == "control.n_modes" and isinstance(e.value, ValueError)
        with pytest.raises(ValueError, match="between 1 and 111"):
            grid.projector(bad)
    for bad in (2.5, True, "10"):
        with pytest.raises(ConfigError, match="control.n_modes: must be an int"):
            check_n_modes(grid, bad)
        with pytest.raises(ValueError, match="must be an int"):
            grid.projector(bad)
    assert int(torch.linalg.matrix_rank(grid.projector(7).double(), atol=1e-6)) == 7
