"""The main job end to end: learning outcome, determinism, resume, checkpoints, CLI."""

import json
import math
import subprocess
import sys

import pytest

from po4ao.jobs.main import RunConfig, RunSpec, run_job
from po4ao.learning.config import get_preset
from po4ao.runs import CheckpointError
from po4ao.sim import get_scenario

TIMING_KEYS = {"control_s", "control_fps", "train_s", "dynamics_s", "policy_s", "episode_s"}


def _cfg(episodes=2, warmup=2, T=60, extra=None, seed=0, **po):
    over = [
        f"rl.episodes={episodes}",
        f"rl.warmup_episodes={warmup}",
        f"replay.warmup_buffer_episodes={warmup}",
        f"rl.episode_length={T}",
    ]
    over += [f"{k}={v}" for k, v in po.items()]
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"] + (extra or []))
    return RunConfig(
        run=RunSpec(scenario="tiny", seed=seed, checkpoint_every=1), po4ao=get_preset("tiny", over), scenario=sc
    )


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def _rows(d):
    return [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]


def test_po4ao_beats_best_gain_integrator_on_tiny(tmp_path):
    """2 frames total delay: PO4AO's residual is >= 1.5x lower than the best-gain integrator's."""
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=3),
        po4ao=get_preset("quick", ["rl.episodes=10"]),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    assert cfg.scenario.loop.total_delay == 2
    s = run_job(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    # seeds 0-8 of this configuration measured ‖o‖² ratios 1.69-1.96 (seed 3: 1.94; 1.83-2.09 with the
    # periodic screens used before the extruded atmosphere)
    assert s["ratio"] >= 1.5, s
    # not only what the WFS sees: the true residual (piston-removed pupil OPD, the plant's residual_rms_nm)
    # is lower too.  Its variance ratio is capped by the DM fitting error that no controller removes:
    # seeds 0-8 measured 1.20-1.30 (seed 3: 1.30; periodic screens 1.28-1.32); 1.0 is no improvement
    assert (s["integrator_residual_rms_nm"] / s["po4ao_residual_rms_nm"]) ** 2 >= 1.15, s
    # the same from the files, episode by episode: every scored PO4AO episode beats the integrator on the
    # same turbulence (integrator.json holds the integrator's residual of each episode); seeds 0-8: every
    # PO4AO episode 1.17-1.37
    ref = json.loads((tmp_path / "run" / "integrator.json").read_text())
    last = [r for r in _rows(tmp_path / "run") if r["phase"] == "po4ao"][-s["last_episodes_scored"] :]
    per_episode = [(ref["residual_rms_nm"][r["episode"]] / r["residual_rms_nm"]) ** 2 for r in last]
    assert len(per_episode) == 2 and all(x >= 1.1 for x in per_episode), per_episode
    assert s["po4ao_residual_rms_nm"] == pytest.approx(
        math.sqrt(sum(r["residual_rms_nm"] ** 2 for r in last) / len(last)), rel=1e-9
    )
    assert s["frames_to_beat_integrator"] is not None
    for f in (
        "config.toml",
        "metrics.jsonl",
        "checkpoint.pt",
        "learning_curve.png",
        "summary.json",
        "summary.md",
        "integrator.json",
    ):
        assert (tmp_path / "run" / f).is_file(), f
    rows = _rows(tmp_path / "run")
    assert [r["phase"] for r in rows] == ["warmup"] * 4 + ["po4ao"] * 10
    # warm-up noise falls linearly from 2% to 1% of the stroke
    sig = [r["noise_sigma"] for r in rows[:4]]
    assert sig[0] == pytest.approx(0.02) and sig[-1] == pytest.approx(0.01)


def test_same_seed_gives_identical_metrics(tmp_path):
    a = run_job(_cfg(), tmp_path / "a", progress=False, log=lambda m: None)
    b = run_job(_cfg(), tmp_path / "b", progress=False, log=lambda m: None)
    assert _strip(_rows(tmp_path / "a")) == _strip(_rows(tmp_path / "b"))
    assert a["po4ao_residual"] == b["po4ao_residual"]
    c = run_job(_cfg(seed=1), tmp_path / "c", progress=False, log=lambda m: None)
    assert c["po4ao_residual"] != a["po4ao_residual"]


def test_save_load_continue_equals_uninterrupted(tmp_path):
    run_job(_cfg(episodes=3), tmp_path / "full", progress=False, log=lambda m: None)
    run_job(_cfg(episodes=1), tmp_path / "part", progress=False, log=lambda m: None)
    run_job(_cfg(episodes=3), tmp_path / "part", resume=True, progress=False, log=lambda m: None)
    full, part = _strip(_rows(tmp_path / "full")), _strip(_rows(tmp_path / "part"))
    assert len(full) == len(part) == 5
    assert full == part


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", progress=False, log=lambda m: None)
    ck = tmp_path / "r" / "checkpoint.pt"
    good = ck.read_bytes()
    ck.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        run_job(None, tmp_path / "r", resume=True, progress=False, log=lambda m: None)
    ck.write_bytes(good)
    other = _cfg(episodes=1, **{"mdp.n_history": 3})
    with pytest.raises(CheckpointError, match="n_history"):
        run_job(other, tmp_path / "p", pretrained=tmp_path / "r", progress=False, log=lambda m: None)
    with pytest.raises(CheckpointError, match="not a run directory"):
        run_job(None, tmp_path / "nothing", resume=True, progress=False, log=lambda m: None)


def test_pretrained_skips_warmup(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "base", progress=False, log=lambda m: None)
    s = run_job(_cfg(episodes=2), tmp_path / "pre", pretrained=tmp_path / "base", progress=False, log=lambda m: None)
    rows = _rows(tmp_path / "pre")
    assert [r["phase"] for r in rows] == ["po4ao", "po4ao"]
    assert s["warmup_episodes"] == 0


def test_integrator_mode_keeps_integrator_in_control(tmp_path):
    run_job(
        _cfg(episodes=2, **{"integrator.integrator_mode": "true"}), tmp_path / "im", progress=False, log=lambda m: None
    )
    rows = _rows(tmp_path / "im")
    assert [r["phase"] for r in rows] == ["warmup", "warmup", "integrator", "integrator"]
    assert all(r.get("dynamics_steps") == 3 for r in rows[2:])  # training continues


def test_cli_run_smoke(tmp_path):
    out = tmp_path / "cli"
    cmd = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--scenario",
        "tiny",
        "--quick",
        "--episodes",
        "1",
        "--extra-delay",
        "1",
        "--set",
        "rl.warmup_episodes=1",
        "--set",
        "replay.warmup_buffer_episodes=1",
        "--set",
        "rl.episode_length=40",
        "--set",
        "training.warmup_dynamics_steps=5",
        "--set",
        "training.warmup_policy_steps=2",
        "--set",
        "integrator.scan_frames=60",
        "--out",
        str(out),
        "--json",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    for k in (
        "integrator_gain",
        "integrator_residual",
        "po4ao_residual",
        "ratio",
        "frames_to_beat_integrator",
        "frames_to_90pct",
        "wall_s",
    ):
        assert k in s
    text = (out / "config.toml").read_text()
    assert "n_history = 16" in text and "extra_delay_frames = 1" in text
    bad = subprocess.run(
        cmd[:4] + ["--set", "mdp.horizon=0", "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "mdp.horizon" in bad.stderr


def _best_gain(cfg, d):
    """The main job's best-gain step alone (no agent, no reference) in run directory ``d``; returns its log."""
    from po4ao.jobs.main import MainJob
    from po4ao.jobs.plant_factory import PlantFactory
    from po4ao.runs import RunDir

    logs = []
    job = MainJob(RunDir(d), logs.append, progress=False)
    job.cfg, job.plants = cfg, PlantFactory(cfg)
    job.best_gain()
    return logs


def test_a_gain_scanned_for_another_seed_or_physics_is_scanned_again(tmp_path):
    """``po4ao run --config RUN/config.toml`` with a new seed or physics: RUN's scanned gain is found again,
    and the log says why; the same case reuses it; a gain given (not scanned) is kept."""
    from po4ao.config import apply_overrides
    from po4ao.jobs.rundir import read_config

    first = tmp_path / "first"
    _best_gain(_cfg(seed=0), first)
    saved = read_config(first / "config.toml")
    assert saved.run.gain_scan_seed == 0 and saved.run.gain_scan_case and saved.po4ao.integrator.gain > 0
    gain0 = saved.po4ao.integrator.gain

    same = read_config(first / "config.toml")  # same seed, same physics: the scan would find the same gain
    assert not any("gain scan" in m for m in _best_gain(same, tmp_path / "same"))
    assert same.po4ao.integrator.gain == gain0 and not (tmp_path / "same" / "gain_scan.json").exists()

    other_seed = read_config(first / "config.toml")
    other_seed.run.seed = 1
    logs = _best_gain(other_seed, tmp_path / "seed1")
    assert any("scanned for another case (seed 0, not this run's 1)" in m for m in logs), logs
    assert json.loads((tmp_path / "seed1" / "gain_scan.json").read_text())["seed"] == 1
    assert read_config(tmp_path / "seed1" / "config.toml").run.gain_scan_seed == 1

    windy = read_config(first / "config.toml")
    windy.scenario = apply_overrides(windy.scenario, ["atmosphere.wind_scale=2.0"])
    logs = _best_gain(windy, tmp_path / "windy")
    assert any("the same seed, and other physics" in m for m in logs), logs
    assert (tmp_path / "windy" / "gain_scan.json").exists()

    given = read_config(first / "config.toml")
    given.run.seed, given.run.gain_scan_seed, given.run.gain_scan_case = 1, -1, ""
    assert _best_gain(given, tmp_path / "given") == [] and given.po4ao.integrator.gain == gain0


def test_cli_set_integrator_gain_keeps_a_config_files_gain(tmp_path):
    """``--config RUN/config.toml --set integrator.gain=G``: G is given, not a scan's, so it is not rescanned."""
    from po4ao.cli import build_parser
    from po4ao.cli.run import build_run_config
    from po4ao.config import to_toml

    cfg = _cfg(seed=0)
    cfg.po4ao.integrator.gain, cfg.run.gain_scan_seed, cfg.run.gain_scan_case = 0.4, 0, "abc"
    path = tmp_path / "config.toml"
    path.write_text(to_toml(cfg))
    parse = build_parser().parse_args
    kept = build_run_config(parse(["run", "--config", str(path), "--seed", "3"]))
    assert (kept.run.gain_scan_seed, kept.run.seed) == (0, 3)  # the job will rescan: seed 3 is not the scan's 0
    given = build_run_config(parse(["run", "--config", str(path), "--seed", "3", "--set", "integrator.gain=0.4"]))
    assert (given.run.gain_scan_seed, given.run.gain_scan_case, given.po4ao.integrator.gain) == (-1, "", 0.4)


def test_a_simulators_finished_steps_do_not_keep_their_plants(tmp_path):
    """The gain scan's batched simulator and the integrator reference's are collectable once their step is
    done (the scan's 19 systems held ~170 MB to the job's end); PO4AO's plant lives on."""
    import gc
    import weakref

    refs, alive = {}, {}

    def wrap(plant, role):
        if role == "held-out" and not alive:  # after training: which earlier plants still exist?
            gc.collect()
            alive.update({r: ref() is not None for r, ref in refs.items()})
        refs.setdefault(role, weakref.ref(plant))
        return plant

    cfg = _cfg(episodes=1, warmup=1)
    cfg.po4ao.integrator.gain = 0.0  # scan
    cfg.po4ao.integrator.scan_frames = 50
    cfg.run.heldout_frames, cfg.run.heldout_seeds = 50, [7]
    run_job(cfg, tmp_path / "r", progress=False, log=lambda m: None, plant_wrapper=wrap)
    assert refs["gain scan"] and alive == {"gain scan": False, "integrator": False, "po4ao": True}
