"""A user's own plant, first class: po4ao.run(plant), --backend module:Factory, the example plant."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import po4ao

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))

from numpy_plant import NumpyPlant  # noqa: E402

SMALL = {
    "rl.episodes": 2,
    "rl.warmup_episodes": 2,
    "replay.warmup_buffer_episodes": 2,
    "rl.episode_length": 60,
    "mdp.n_history": 2,
    "nn.filters": 8,
    "nn.ensemble_size": 2,
    "training.batch_size": 8,
    "training.warmup_dynamics_steps": 10,
    "training.warmup_policy_steps": 5,
    "training.dynamics_steps": 3,
    "training.policy_steps": 2,
    "integrator.scan_frames": 100,
}
JOB_KEYS = {
    "integrator_gain",
    "integrator_residual",
    "po4ao_residual",
    "ratio",
    "frames_to_beat_integrator",
    "frames_to_90pct",
    "scenario",
    "total_delay_frames",
    "run_dir",
    "episodes",
    "seed",
    "wall_s",
}


def test_top_level_exports_are_lazy_and_present():
    code = (
        "import sys, po4ao; assert 'torch' not in sys.modules, 'import po4ao imported torch';"
        "print(po4ao.__version__, po4ao.check_pipeline.__name__, po4ao.ActuatorGrid.__name__, po4ao.run.__name__)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[1:] == ["check_pipeline", "ActuatorGrid", "run"]
    with pytest.raises(AttributeError):
        po4ao.no_such_name  # noqa: B018


def test_po4ao_run_on_a_user_plant(tmp_path):
    plant = NumpyPlant()
    s = po4ao.run(
        plant,
        preset="cpu",
        out=tmp_path / "mine",
        seed=0,
        progress=False,
        log=lambda m: None,
        heldout_frames=120,
        **SMALL,
    )
    assert JOB_KEYS <= set(s), JOB_KEYS - set(s)
    # the held-out evaluation of po4ao run, on the user's (reproducible) plant
    assert s["heldout_seeds"] == [1000, 1001] and s["heldout_frames"] == 120 and s["heldout_ratio"] > 0
    assert s["heldout_rms_ratio"] is not None
    assert s["scenario"] == "NumpyPlant" and s["total_delay_frames"] == 2 and s["backend"] == "python"
    assert s["po4ao_episodes"] == 2 and s["episodes"] == 4
    assert s["integrator_gain"] > 0  # the gain scan ran on the user's plant
    rows = [json.loads(x) for x in (tmp_path / "mine" / "metrics.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in rows] == ["warmup", "warmup", "po4ao", "po4ao"]
    assert all("residual_rms_nm" in r and "strehl" not in r for r in rows)  # only the keys the plant reports
    assert (tmp_path / "mine" / "learning_curve.png").is_file()


def test_po4ao_run_on_a_user_plant_starts_po4ao_from_its_own_reset(tmp_path):
    """One plant object serves the gain scan, the integrator reference and PO4AO: PO4AO's frames must
    follow a reset with the run seed (same turbulence as the reference), not the reference's last frame."""
    log = []

    class Logged(NumpyPlant):
        def reset(self, seed=0):
            log.append(("reset", seed))
            return super().reset(seed)

        def step(self, command):
            log.append(("step", None))
            return super().step(command)

    po4ao.run(
        Logged(),
        preset="cpu",
        out=tmp_path / "mine",
        seed=3,
        progress=False,
        log=lambda m: None,
        heldout_frames=0,
        **{**SMALL, "realtime.guard": False},
    )  # the held-out seeds' resets come after
    po4ao_frames = (SMALL["rl.warmup_episodes"] + SMALL["rl.episodes"]) * SMALL["rl.episode_length"]
    last_reset = max(i for i, (what, _) in enumerate(log) if what == "reset")
    assert log[last_reset] == ("reset", 3)
    assert sum(1 for what, _ in log[last_reset:] if what == "step") == po4ao_frames


def test_a_user_plant_run_has_the_cli_keys_and_is_evaluated_from_python(tmp_path, capsys):
    """``po4ao.run(plant)``'s summary has ``po4ao run --json``'s held-out keys (default 5000 frames per seed);
    ``po4ao evaluate`` cannot rebuild the plant and says how to evaluate from Python, which works."""
    from po4ao.cli import main as cli_main
    from po4ao.config import ConfigError

    plant = NumpyPlant()
    s = po4ao.run(plant, preset="cpu", out=tmp_path / "mine", seed=0, progress=False, log=lambda m: None, **SMALL)
    assert s["heldout_frames"] == 5000 and s["heldout_seeds"] == [1000, 1001]
    assert {"heldout_ratio", "heldout_ratio_std", "heldout_min_block_ratio", "heldout_rms_ratio"} <= set(s)
    hint = r"run\.backend.*po4ao\.run\(plant\).*po4ao\.evaluate\(run_dir, seeds, plant=plant\)"
    with pytest.raises(ConfigError, match=hint):
        po4ao.evaluate(tmp_path / "mine", [7])
    assert cli_main(["evaluate", str(tmp_path / "mine"), "--seeds", "7", "--frames", "120", "--block", "60"]) == 2
    err = capsys.readouterr().err
    assert "po4ao.evaluate(run_dir, seeds, plant=plant)" in err and "unknown backend" not in err
    out = po4ao.evaluate(tmp_path / "mine", [7, 8], frames=120, block=60, plant=NumpyPlant())
    assert out["seeds"] == [7, 8] and out["ratio_mean"] > 0 and len(out["per_seed"]) == 2
    # still learning: the run recorded the modes its policy controls (the plant's, not a scenario's)
    from po4ao.jobs.rundir import open_run

    assert open_run(tmp_path / "mine")[1].run.n_modes == plant.grid.n_modes_available > 0
    t = po4ao.evaluate(tmp_path / "mine", [7], frames=120, block=60, train=True, plant=NumpyPlant())
    assert t["mode"] == "train" and t["ratio_mean"] > 0


def test_po4ao_run_rejects_a_broken_plant_before_running(tmp_path):
    class Flipped(NumpyPlant):
        def _measure(self, applied):
            return -super()._measure(applied)

    with pytest.raises(po4ao.PipelineError, match="sign"):
        po4ao.run(Flipped(), out=tmp_path / "x", progress=False, log=lambda m: None, **SMALL)
    assert not (tmp_path / "x").exists()


def test_cli_backend_plugin_runs_the_main_job(tmp_path):
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1"
    )
    args = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--backend",
        "numpy_plant:NumpyPlant",
        "--out",
        str(tmp_path / "r"),
        "--json",
    ] + [a for k, v in SMALL.items() for a in ("--set", f"{k}={v}")]
    p = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["backend"] == "numpy_plant:NumpyPlant" and s["total_delay_frames"] == 2 and s["po4ao_episodes"] == 2
    bad = subprocess.run(
        [sys.executable, "-m", "po4ao.cli", "integrator", "--backend", "no_such_module:Plant", "--frames", "10"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert bad.returncode != 0 and "no_such_module" in bad.stderr and "Traceback" not in bad.stderr


_FACTORY = """
import json
from po4ao.sim import AOSystem


def make(scenario, batch=1, device="cpu", identical_batch=False, record="", n=0, scale=1.0, flag=False, name=""):
    with open(record, "a") as f:
        f.write(json.dumps({"n": n, "scale": scale, "flag": flag, "name": name}) + "\\n")
    return AOSystem(scenario, batch=batch, device=device, identical_batch=identical_batch)
"""


def test_backend_args_reach_the_factory_and_the_run_records_them(tmp_path, monkeypatch, capsys):
    """--backend-arg KEY=VALUE (TOML values) are the factory's keyword arguments, in po4ao integrator and
    po4ao run; the run's config.toml records them, so po4ao evaluate rebuilds the same plant; a key the factory
    does not take, or one po4ao passes itself, is named."""
    import json

    from po4ao.cli import main

    (tmp_path / "argplant.py").write_text(_FACTORY)
    monkeypatch.syspath_prepend(str(tmp_path))
    rec = tmp_path / "calls.jsonl"
    args = [
        "--backend",
        "argplant:make",
        "--backend-arg",
        f"record={json.dumps(str(rec))}",
        "--backend-arg",
        "n=3",
        "--backend-arg",
        "scale=0.5",
        "--backend-arg",
        "flag=true",
        "--backend-arg",
        "name=bench-7",
    ]
    assert main(["integrator", "--scenario", "tiny", "--frames", "20", *args]) == 0
    calls = [json.loads(x) for x in rec.read_text().splitlines()]
    assert calls == [{"n": 3, "scale": 0.5, "flag": True, "name": "bench-7"}]
    out = tmp_path / "r"
    assert (
        main(
            [
                "run",
                "--scenario",
                "tiny",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--heldout-frames",
                "0",
                "--set",
                "integrator.gain=0.4",
                "--out",
                str(out),
                *args,
            ]
        )
        == 0
    )
    assert "n=3" in (out / "config.toml").read_text()
    n_run = len(rec.read_text().splitlines())
    assert n_run > 1
    assert main(["evaluate", str(out), "--seeds", "5", "--frames", "40", "--block", "20"]) == 0
    calls = [json.loads(x) for x in rec.read_text().splitlines()]
    assert len(calls) > n_run and all(c == calls[0] for c in calls)
    capsys.readouterr()
    for bad, needle in (
        ("nosuch=1", "takes no keyword argument 'nosuch'"),
        ("batch=2", "po4ao passes 'batch'"),
        ("n", "KEY=VALUE"),
        ("=1", "is not a keyword argument name"),
    ):
        rc = main(["integrator", "--scenario", "tiny", "--frames", "20", *args, "--backend-arg", bad])
        err = capsys.readouterr().err
        assert rc == 2 and "--backend-arg" in err and needle in err, (bad, err)
    sys.modules.pop("argplant", None)


def test_a_module_backend_is_found_in_the_current_directory(tmp_path, monkeypatch, capsys):
    """``po4ao run --backend myplant:MyPlant`` from the plant's directory finds ./myplant.py (the console script
    does not put the current directory on sys.path, as ``python -m`` does); a module found nowhere says where
    it looked and suggests PYTHONPATH."""
    from po4ao.cli import main

    (tmp_path / "cwdplant.py").write_text(
        "from po4ao.sim import AOSystem\n\ndef make(scenario, batch=1, device='cpu'):\n"
        "    return AOSystem(scenario, batch=batch, device=device)\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [x for x in sys.path if x not in ("", ".", str(tmp_path))])
    assert main(["integrator", "--scenario", "tiny", "--frames", "10", "--backend", "cwdplant:make"]) == 0
    sys.modules.pop("cwdplant", None)
    capsys.readouterr()
    rc = main(["integrator", "--scenario", "tiny", "--frames", "10", "--backend", "nowhere_plant:make"])
    err = capsys.readouterr().err
    assert rc == 2 and "No module named 'nowhere_plant'" in err and "PYTHONPATH" in err and str(tmp_path) in err, err
