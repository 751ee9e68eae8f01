"""The pipeline contract: check_pipeline / check_observation accept good plants, reject broken ones."""

from __future__ import annotations

import pytest
import torch

from po4ao.geometry import ActuatorGrid, circular_actuator_mask
from po4ao.pipeline import Pipeline, PipelineError, check_observation, check_pipeline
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
