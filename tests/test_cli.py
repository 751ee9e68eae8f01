"""Subprocess smoke tests of the ``po4ao`` command line (tiny budgets)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest


def po4ao(*args, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "po4ao.cli", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def last_json(proc):
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert lines, f"no stdout; stderr: {proc.stderr[-2000:]}"
    return json.loads(lines[-1])


def test_integrator_json():
    out = last_json(po4ao("integrator", "--scenario", "tiny", "--frames", "300", "--json"))
    for key in ("scenario", "frames", "gain", "residual_var", "residual_rms_nm", "open_loop_rms_nm", "strehl"):
        assert key in out, key
    assert out["scenario"] == "tiny" and out["frames"] == 300
    assert out["gain"] == pytest.approx(0.4)  # the scenario default
    assert 0 < out["residual_rms_nm"] < 0.5 * out["open_loop_rms_nm"]
    assert 0 < out["strehl"] <= 1
    assert out["residual_var"] > 0


def test_integrator_tune_gain_and_overrides():
    out = last_json(
        po4ao(
            "integrator",
            "--scenario",
            "tiny",
            "--frames",
            "200",
            "--tune-gain",
            "--scan-frames",
            "200",
            "--extra-delay",
            "1",
            "--set",
            "wfs.noise=false",
            "--json",
        )
    )
    assert out["total_delay_frames"] == 2
    scan = out["gain_scan"]
    assert len(scan["gains"]) == len(scan["residual_var"]) >= 15
    var = [float("inf") if v is None else v for v in scan["residual_var"]]  # null: the loop did not close
    best = scan["gains"][var.index(min(var))]
    assert out["gain"] == pytest.approx(best)
    assert 0.1 < out["gain"] < 1.0  # delay 2: the integrator is unstable above g = 1


def test_bench_sim_json():
    """Every rate is the frames it timed over the seconds it reports, and those seconds were spent
    inside the process (a rate in the wrong unit, or of the wrong frame count, breaks it)."""
    t0 = time.perf_counter()
    out = last_json(po4ao("bench", "sim", "--scenario", "tiny", "--frames", "200", "--batch", "2", "--json"))
    process_s = time.perf_counter() - t0
    assert out["scenario"] == "tiny" and out["frames"] == 200 and out["batch"] == 2
    assert out["batch_frames"] == 100  # max(frames // batch, 100) loop frames of 2 systems each
    timed = [
        (out["frames"], out["wall_s"], out["frames_per_s"]),
        (out["batch"] * out["batch_frames"], out["batch_wall_s"], out["total_frames_per_s"]),
    ]
    if out.get("oopao_frames_per_s") is not None:
        assert out["oopao_frames"] == 100
        timed.append((out["oopao_frames"], out["oopao_wall_s"], out["oopao_frames_per_s"]))
        assert out["speedup"] == pytest.approx(out["frames_per_s"] / out["oopao_frames_per_s"])
    for frames, wall, fps in timed:
        assert 0 < wall < process_s
        assert fps == pytest.approx(frames / wall, rel=1e-9)
        assert 5 < fps < 1e6  # tiny runs ~800 frames/s on one loaded core
    assert sum(w for _, w, _ in timed) < process_s
    assert out["batch_gain"] == pytest.approx(out["total_frames_per_s"] / out["frames_per_s"])


def test_bad_override_exits_nonzero_naming_the_key():
    p = po4ao("integrator", "--scenario", "tiny", "--frames", "10", "--set", "loop.delay_frames=0", "--json")
    assert p.returncode != 0
    assert "loop.delay_frames" in p.stderr
    assert "Traceback" not in p.stderr
    p = po4ao("integrator", "--scenario", "no-such-scenario", "--frames", "10")
    assert p.returncode != 0 and "no-such-scenario" in p.stderr and "Traceback" not in p.stderr


def test_installed_script_runs_if_present():
    script = os.path.join(os.path.dirname(sys.executable), "po4ao")
    if not os.path.exists(script):
        pytest.skip("po4ao console script not installed next to the interpreter")
    p = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "integrator" in p.stdout


# ------------------------------------------------------------------------------ a plant's own errors
_PLUGIN = '''
import torch
from po4ao.geometry import ActuatorGrid, circular_actuator_mask


class Plant:
    """o_{t+1} = -v_t; ``step`` raises ``FAIL`` at the third call (None: never)."""

    FAIL = None

    def __init__(self, scenario=None):
        self.grid = ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(6)))
        self.batch, self.t = 1, 0

    def reset(self, seed=0):
        self.t = 0
        return torch.zeros((1,) + self.grid.shape)

    def step(self, command):
        self.t += 1
        if self.t == 3 and self.FAIL is not None:
            raise self.FAIL
        return -command * self.grid.mask


class Disconnects(Plant):
    FAIL = ConnectionResetError(104, "the bench closed the link")


class EIO(Plant):
    FAIL = OSError(5, "Input/output error")


class Buggy(Plant):
    FAIL = KeyError("slopes")


class BadFrame(Plant):
    FAIL = ValueError("frame 3 has 31 values, expected 32")


def broken(scenario, **kw):
    raise RuntimeError("no licence server")


class Unreachable:
    def __init__(self, scenario):
        raise ConnectionRefusedError(111, "Connection refused")


def missing_file(scenario, **kw):
    open("/nonexistent/po4ao/calibration.fits")
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    (tmp_path / "po4ao_test_plugin.py").write_text(_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "po4ao_test_plugin"
    sys.modules.pop("po4ao_test_plugin", None)


@pytest.mark.parametrize(
    "factory,code,line",
    [
        (
            "Disconnects",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:Disconnects': Disconnects.step() raised "
            "ConnectionResetError: [Errno 104] the bench closed the link",
        ),
        (
            "EIO",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:EIO': EIO.step() raised OSError: [Errno 5] "
            "Input/output error",
        ),
        (
            "Buggy",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:Buggy': Buggy.step() raised KeyError: 'slopes' (at ",
        ),
        (
            "BadFrame",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:BadFrame': BadFrame.step() raised ValueError: "
            "frame 3 has 31 values, expected 32",
        ),
        (
            "broken",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:broken': its factory broken raised RuntimeError: "
            "no licence server",
        ),
        (
            "Unreachable",
            1,
            "po4ao: plant error: backend 'po4ao_test_plugin:Unreachable': its factory Unreachable raised "
            "ConnectionRefusedError: [Errno 111] Connection refused",
        ),
        (
            "missing_file",
            2,
            "po4ao: error: backend 'po4ao_test_plugin:missing_file': its factory missing_file "
            "raised FileNotFoundError: [Errno 2] No such file or directory: '/nonexistent/po4ao/calibration.fits'",
        ),
    ],
    ids=[
        "connection-error-in-step",
        "eio-in-step",
        "bug-in-step",
        "value-error-in-step",
        "factory-raises",
        "factory-cannot-connect",
        "factory-missing-file",
    ],
)
def test_a_plant_or_factory_that_raises_is_named_with_the_exception_type(plugin, capsys, factory, code, line):
    """A plant's ConnectionError/OSError while running is a failure (1), not bad input (2), and the line names
    the backend and the exception type; so does a raising factory (a missing file there stays bad input)."""
    from po4ao.cli import main

    rc = main(["integrator", "--backend", f"{plugin}:{factory}", "--frames", "10"])
    err = capsys.readouterr().err
    assert rc == code, err
    assert any(x.startswith(line) for x in err.splitlines()), err


def test_the_same_plant_without_a_fault_runs(plugin, capsys):
    from po4ao.cli import main

    assert main(["integrator", "--backend", f"{plugin}:Plant", "--frames", "10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 10
