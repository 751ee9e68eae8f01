"""scripts/gpu_check.sh, the prepared GPU check, run on the CPU (its quick mode) so that it does not rot
between the sessions that get a GPU."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_gpu_check_script_runs_every_step_on_the_cpu(tmp_path):
    env = dict(os.environ, GPU_CHECK_DEVICE="cpu", GPU_CHECK_QUICK="1", PYTHON=sys.executable)
    p = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    for step in ("env", "tests", "latency", "train", "sim"):
        log = (tmp_path / f"{step}.log").read_text()
        assert log.rstrip().endswith("rc=0"), (step, log[-1500:])
    assert "6 passed" in (tmp_path / "tests.log").read_text()
    sim = (tmp_path / "sim.log").read_text()
    assert sim.count('"total_frames_per_s"') == 2  # extruded and periodic batched totals
