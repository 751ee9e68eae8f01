"""Orientation and registration checks: check_pipeline and ``po4ao rtc check`` name a transposed, flipped,
rotated or one-actuator-shifted DM, and tell it from one that does not respond (issue 26, item 7)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from po4ao.cli import main
from po4ao.geometry import circular_actuator_mask
from po4ao.pipeline import ORIENTATIONS, PipelineError, RegistrationError, apply_orientation
from po4ao.pipeline_check import check_pipeline
from po4ao.sim import AOSystem, get_scenario


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "numpy_plant.py"
    spec = importlib.util.spec_from_file_location("numpy_plant_example_orientation", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.NumpyPlant


NumpyPlant = _load_example()


class Oriented:
    """A plant whose DM applies the command with an orientation error (``po4ao.pipeline.ORIENTATIONS``)."""

    def __init__(self, plant, orientation):
        self._p, self.orientation = plant, orientation
        self.grid, self.batch = plant.grid, plant.batch
        self.reproducible = getattr(plant, "reproducible", True)

    def reset(self, seed=0):
        return self._p.reset(seed)

    def step(self, command):
        return self._p.step(apply_orientation(command, self.orientation) * self.grid.mask)


class LiveNumpy(NumpyPlant):
    """A bench-like plant: cannot replay its disturbance (``reproducible = False``)."""

    reproducible = False

    def reset(self, seed=0):
        self._n = getattr(self, "_n", 0) + 1
        return super().reset(1000 + self._n)


def _orientation(plant, **kw) -> str:
    try:
        r = check_pipeline(plant, **kw)
    except RegistrationError as e:
        assert e.report.orientation == e.orientation
        return e.orientation
    assert "orientation" in r.checks
    return r.orientation


@pytest.fixture(scope="module")
def tiny():
    return AOSystem(get_scenario("tiny"))


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_every_orientation_is_named_on_the_embedded_simulator(tiny, orientation):
    """8x8 DM with KL modes, SH sensor: a single central actuator or KL mode 0 cannot tell these apart."""
    assert _orientation(Oriented(tiny, orientation)) == orientation


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_every_orientation_is_named_on_a_zonal_numpy_plant(orientation):
    """12x12 DM without modes (the central actuator is the push), delay 2."""
    assert _orientation(Oriented(NumpyPlant(batch=2), orientation)) == orientation


@pytest.mark.parametrize("orientation", ["ok", "transposed", "flip_y", "rot270", "shift -1 x", "shift +1 y"])
def test_orientation_on_the_live_disturbance(orientation):
    """A non-reproducible plant: push-pull cycles on the live disturbance, as ``po4ao rtc check`` does."""
    with pytest.warns(UserWarning, match="reproducible = False"):
        assert _orientation(Oriented(LiveNumpy(), orientation), cycles=6) == orientation


def test_a_correct_plant_reports_ok_and_a_transposed_one_is_an_error_not_correlation_1(tiny):
    r = check_pipeline(tiny)
    assert r.orientation == "ok" and {"push", "orientation"} <= set(r.checks)
    assert max(r.orientation_scores, key=lambda k: abs(r.orientation_scores[k])) == "ok"
    assert set(r.orientation_scores) == set(ORIENTATIONS)
    assert "orientation ok" in str(r) and r.probe and json.dumps(r.to_dict())
    # the old single push passes a transposed DM; the probe does not
    with pytest.raises(RegistrationError, match=r"DM orientation: the DM applies the command transposed") as e:
        check_pipeline(Oriented(tiny, "transposed"))
    assert e.value.orientation == "transposed" and isinstance(e.value, PipelineError)
    assert e.value.report.orientation_scores["transposed"] > e.value.report.orientation_scores["ok"]
    assert "push" not in e.value.report.checks


def test_flipped_and_shifted_dm_are_named_not_no_response():
    """The zonal push of the central actuator misses a flipped or shifted DM: the message says what it is."""
    with pytest.raises(RegistrationError, match=r"flipped along x.*push of actuator \(5, 5\) was not seen") as e:
        check_pipeline(Oriented(NumpyPlant(), "flip_x"))
    assert "no response" not in str(e.value) and "apply_orientation(command, 'flip_x')" in str(e.value)
    with pytest.raises(RegistrationError, match=r"shifted by \+1 actuator along y.*'shift -1 y'\) undoes it"):
        check_pipeline(Oriented(NumpyPlant(), "shift +1 y"))
    with pytest.raises(RegistrationError, match=r"rotated by 90°.*'rot270'\) undoes it"):
        check_pipeline(Oriented(NumpyPlant(), "rot90"))


def test_a_dm_that_does_not_respond_is_no_response():
    class Deaf(NumpyPlant):
        def step(self, command):
            return super().step(torch.zeros_like(command))

    with pytest.raises(RegistrationError, match="no response.*the orientation probe saw no response either") as e:
        check_pipeline(Deaf())
    assert e.value.orientation == "no response" == e.value.report.orientation

    class LiveDeaf(LiveNumpy):
        def step(self, command):
            return super().step(torch.zeros_like(command))

    with pytest.warns(UserWarning), pytest.raises(RegistrationError, match="no response") as e:
        check_pipeline(LiveDeaf(), cycles=4)
    assert e.value.orientation == "no response"


def test_orientation_probe_can_be_skipped():
    r = check_pipeline(Oriented(NumpyPlant(), "transposed"), orientation=False)  # the central push passes it
    assert r.orientation is None and "orientation: orientation=False" in r.skipped and r.correlation > 0.99
    r = check_pipeline(NumpyPlant(), poke=None)
    assert r.orientation is None and "orientation: poke=None" in r.skipped


def test_apply_orientation_and_its_inverse():
    x = torch.arange(2 * 25, dtype=torch.float64).view(2, 5, 5)
    inverse = {"rot90": "rot270", "rot270": "rot90"}
    for o in ORIENTATIONS[:8]:  # the rigid ones: invertible
        y = apply_orientation(x, o)
        assert y.shape == x.shape and y.data_ptr() != x.data_ptr()
        assert torch.equal(apply_orientation(y, inverse.get(o, o)), x)
    assert torch.equal(apply_orientation(x, "transposed")[0], x[0].T)
    assert torch.equal(apply_orientation(x, "flip_x")[0, :, 0], x[0, :, -1])
    assert torch.equal(apply_orientation(x, "rot90")[0], torch.from_numpy(np.rot90(x[0].numpy()).copy()))
    s = apply_orientation(x, "shift +1 x")[0]
    assert torch.equal(s[:, 1:], x[0, :, :-1]) and not s[:, 0].any()
    s = apply_orientation(x, "shift -1 y")[0]
    assert torch.equal(s[:-1], x[0, 1:]) and not s[-1].any()
    with pytest.raises(ValueError, match="orientation 'mirror'.*transposed"):
        apply_orientation(x, "mirror")


# ------------------------------------------------------------------------- po4ao rtc check on a bench
def _fake_bench(tmp_path, orientation, frames):
    """A lockstep RTC in a thread: residual = -(the DM command as the DM applies it), over ISIO streams."""
    from po4ao.rtc.bench import write_bench
    from po4ao.rtc.stream import FrameReader, create_stream

    shm = Path(tempfile.mkdtemp(prefix="po4ao-or-", dir="/tmp"))
    mask = circular_actuator_mask(8)
    nv, idx = int(mask.sum()), np.flatnonzero(mask.ravel())
    res = create_stream("isio", "or_res", (nv,), np.float32, shm)
    dm = create_stream("isio", "or_dm", (nv,), np.float32, shm)
    bench = write_bench(
        tmp_path / "bench.toml", residual="or_res", dm="or_dm", mask=mask, directory=str(shm), timeout_s=5.0
    )
    rng = np.random.default_rng(0)
    res.write(np.zeros(nv, np.float32))
    reader = FrameReader(dm)
    stop = threading.Event()

    def rtc():
        img = np.zeros(mask.size)
        for _ in range(frames):
            try:
                f = reader.next(0.2)
            except Exception:  # noqa: BLE001 - a timeout: the check is over, or it stopped
                if stop.is_set():
                    return
                continue
            img[idx] = f.data
            applied = apply_orientation(torch.from_numpy(img.reshape(mask.shape)), orientation).numpy().ravel()
            res.write((-applied[idx] + 0.002 * rng.standard_normal(nv)).astype(np.float32))

    th = threading.Thread(target=rtc, daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(5)
        for s in (res, dm):
            s.destroy()
        shutil.rmtree(shm, ignore_errors=True)

    return bench, close


@pytest.mark.parametrize("orientation", ["ok", "transposed", "flip_x", "shift -1 x"])
def test_rtc_check_names_the_orientation(tmp_path, capsys, orientation):
    bench, close = _fake_bench(tmp_path, orientation, frames=100_000)
    try:
        rc = main(["rtc", "check", "--bench", str(bench), "--cycles", "4", "--json"])
    finally:
        close()
    cap = capsys.readouterr()
    out = json.loads(cap.out.strip().splitlines()[-1])
    assert out["report"]["orientation"] == orientation
    if orientation == "ok":
        assert rc == 0 and out["report"]["delay_frames"] == 1 and "error" not in out
        assert "orientation ok" in cap.err
    else:
        assert rc == 1 and "DM orientation" in out["error"]
        assert f"orientation: {orientation}" in cap.err and "po4ao: plant error: DM orientation" in cap.err
