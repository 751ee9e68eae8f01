"""``po4ao experiment NAME``: smoke runs of the paper's four experiments on ``tiny``, outputs, errors."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

PNG = b"\x89PNG\r\n\x1a\n"


def po4ao(*args, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "po4ao.cli", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def run_ok(*args, stderr=False, timeout=120):
    p = po4ao(*args, "--json", timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    s = json.loads([ln for ln in p.stdout.splitlines() if ln.strip()][-1])
    return (s, p.stderr) if stderr else s


ENTRY_KEYS = {"experiment", "cell", "kind", "seed", "ratio", "rms_ratio", "integrator_residual", "po4ao_residual"}


def numbers(summary):
    """What a run computed (its cells' entries and table rows), without wall times and paths."""

    def strip(d):
        return {k: v for k, v in d.items() if k not in ("wall_s", "fits")}

    return [strip(e) for e in summary["cells"]], [strip(r) for r in summary["rows"]]


def read_jsonl(path):
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def check_common(out, summary, n_cells):
    """config, metrics per cell, cell.json, results table (markdown + JSON), figures."""
    cfg = json.loads((out / "config.json").read_text())
    assert len(cfg["cells"]) == n_cells == summary["n_cells"] == len(summary["cells"])
    assert summary["experiment"] == cfg["experiment"] and summary["dir"] == str(out)
    assert [e["cell"] for e in summary["cells"]] == [c["name"] for c in cfg["cells"]]
    for e in summary["cells"]:  # --json: one entry per cell with its parameters and numbers
        assert ENTRY_KEYS <= set(e) and e["experiment"] == cfg["experiment"]
    assert cfg["training_seeds"] == [0]
    for c in cfg["cells"]:
        cell = json.loads((out / "cells" / c["name"] / "cell.json").read_text())
        assert cell["key"] == c["key"] and cell["name"] == c["name"]
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == summary["experiment"]
    assert results["paper"]["quotes"] and results["paper"]["section"]
    md = (out / "results.md").read_text()
    assert "## The paper beside ours" in md and "training seeds" in md
    for name, path in summary["figures"].items():
        with open(path, "rb") as f:
            assert f.read(8) == PNG, name
        with open(os.path.splitext(path)[0] + ".pdf", "rb") as f:  # a PDF beside every PNG
            assert f.read(5) == b"%PDF-", name
    import csv

    with open(out / "results.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert [r["cell"] for r in csv_rows] == [r["cell"] for r in results["rows"]]
    lines = read_jsonl(out / "metrics.jsonl")
    assert {ln["cell"] for ln in lines} <= {c["name"] for c in cfg["cells"]}
    return cfg, md, lines


def table_rows(md: str, cell: str) -> list[str]:
    """Rows of the results table (not of the list of cells at the end) that belong to ``cell``."""
    results = md.split("## Results", 1)[1].split("\n## ", 1)[0]
    return [ln for ln in results.splitlines() if ln.startswith(f"| {cell} |")]


# ---------------------------------------------------------------------- the four experiments
def test_delay_smoke(tmp_path):
    from po4ao.sim.camera import read_fits

    out = tmp_path / "delay"
    s, err = run_ok(
        "experiment", "delay", "--scenario", "tiny", "--smoke", "--episodes", "2", "--out", str(out), stderr=True
    )
    cfg, md, lines = check_common(out, s, 4)  # 3 delays + the references
    # one progress line per cell: done/total and the ratio so far
    progress = [ln for ln in err.splitlines() if ln.startswith("[") and "/4] " in ln]
    assert [ln.split("]")[0] for ln in progress] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    assert "ratio" in progress[0] and "so far: mean ratio" in progress[-1]
    entries = {e["cell"]: e for e in s["cells"]}
    for d in (0, 1, 2):
        e = entries[f"delay{d}-seed0"]
        assert e["extra_delay"] == d and e["seed"] == 0 and e["kind"] == "po4ao"
        assert e["ratio"] == pytest.approx(e["integrator_residual"] / e["po4ao_residual"])
        assert e["rms_ratio"] > 0
    assert set(s["figures"]) == {"fig4", "fig5", "fig6"}
    T, W, E = cfg["episode_length"], cfg["warmup_episodes"], cfg["episodes"]
    assert cfg["late_episodes"] == [W + 1, W + E]  # the last PO4AO episodes, never the warm-up
    for d in (0, 1, 2):
        name = f"delay{d}-seed0"
        assert len(table_rows(md, name)) == 1
        mine = [ln for ln in lines if ln["cell"] == name]
        assert sum(ln["controller"] == "po4ao" for ln in mine) == W + E
        assert sum(ln["controller"] == "integrator" for ln in mine) == W + E
        for ctrl in ("integrator", "po4ao"):
            f = read_fits(out / "psf" / f"{name}-{ctrl}.fits")
            h = f["header"]
            assert h["CORONAG"] == "lyot" and h["CELL"] == name and h["CONTROLR"] == ctrl
            assert (h["EPIFIRST"], h["EPILAST"]) == tuple(cfg["late_episodes"])
            assert h["NFRAMES"] == E * T and h["DELAY"] == d + 1
            assert f["psf"].ndim == 2 and np.isfinite(f["psf"]).all() and f["unmasked"] is not None
            assert 0 < h["STREHL"] <= 1
    for ref in ("bench-limit", "open-loop"):
        assert (out / "psf" / f"references-seed0-{ref}.fits").exists()
    rows = {r["cell"]: r for r in s["rows"]}
    assert all(r["heldout_seeds"] == [1000, 1001] for r in rows.values())
    # servo lag: the best integrator gain falls with the delay (each delay scanned on its own)
    gains = {
        d: json.loads((out / "cells" / f"delay{d}-seed0" / "gain_scan.json").read_text())["best_gain"]
        for d in (0, 1, 2)
    }
    assert gains[2] < gains[0], gains
    assert gains == {int(k): v for k, v in s["gain_by_delay"].items()}
    assert s["rows"][0]["contrast_gain"]["mean"] > 0
    # --plot-only: the figures and tables come back from the saved results alone, the same numbers
    for f in (out / "figures").iterdir():
        f.unlink()
    (out / "results.csv").unlink()
    again = run_ok("experiment", "delay", "--plot-only", str(out))
    assert again["plot_only"] is True and set(again["figures"]) == set(s["figures"])
    assert numbers(again) == numbers(s)
    check_common(out, again, 4)


def test_flux_smoke(tmp_path):
    out = tmp_path / "flux"
    s = run_ok("experiment", "flux", "--scenario", "tiny", "--smoke", "--out", str(out))
    cfg, md, lines = check_common(out, s, 4)
    assert cfg["extra_delay"] == 1
    assert {"fig7", "fig8"} <= set(s["figures"])
    rows = {r["cell"]: r for r in s["rows"]}
    po = rows["faint-seed0"]
    floor_open, floor_closed = rows["floor-open-loop-seed0"], rows["floor-integrator-seed0"]
    # the noise floor (turbulence off) is far below anything with turbulence
    assert 0 < floor_open["integrator_residual"] < 0.1 * po["integrator_residual"]
    assert 0 < floor_closed["integrator_residual"] < 0.1 * po["integrator_residual"]
    assert floor_open["integrator_gain"] == 0.0 and floor_closed["integrator_gain"] == po["integrator_gain"]
    total = cfg["warmup_episodes"] + cfg["episodes"]
    for name in ("floor-open-loop-seed0", "floor-integrator-seed0"):
        assert len(read_jsonl(out / "cells" / name / "metrics.jsonl")) == total
        assert len(table_rows(md, name)) == 1


def test_history_smoke(tmp_path):
    out = tmp_path / "history"
    s = run_ok(
        "experiment",
        "history",
        "--scenario",
        "tiny",
        "--smoke",
        "--history",
        "2,6",
        "--set",
        "vibration.lines=[[16.0, 20.0]]",
        "--out",
        str(out),
    )
    cfg, md, lines = check_common(out, s, 2)
    assert cfg["history"] == [2, 6] and cfg["extra_delay"] == 1 and cfg["vibration_line_hz"] == 16.0
    assert {"fig9", "fig10"} <= set(s["figures"])
    assert s["shared_warmup"] is True  # one warm-up for every k: identical warm-up episodes
    po_rows = [r for r in s["rows"] if r["controller"].startswith("PO4AO")]
    assert [r["history"] for r in po_rows] == [2, 6]
    for r in po_rows + [s["rows"][-1]]:
        assert r["line_db"] is not None and math.isfinite(r["line_db"])
        assert r["tip_rms"] > 0
    for k in (2, 6):
        tip = np.load(out / "cells" / f"k{k}-seed0" / "tip-po4ao.npz")
        assert tip["residual_nm"].shape == tip["disturbance_nm"].shape == (cfg["episodes"] * cfg["episode_length"],)
        assert len(table_rows(md, f"k{k}-seed0")) == 2 - (k == 6)  # k2's cell also carries the integrator row


def test_misregistration_smoke_and_resume(tmp_path):
    out = tmp_path / "misreg"
    s = run_ok("experiment", "misregistration", "--scenario", "tiny", "--smoke", "--out", str(out))
    cfg, md, lines = check_common(out, s, 4)
    E = cfg["episodes"]
    assert [x["first_episode"] for x in cfg["schedule"]] == [1, 1 + E // 4, 1 + E // 2, 1 + 3 * E // 4]
    assert [round(x["shift_pitch"], 4) for x in cfg["schedule"]] == [0.0, 0.1333, 0.2667, 0.4]
    assert set(s["figures"]) == {"fig11"}
    controllers = {r["controller"] for r in s["rows"]}
    assert {
        "PO4AO (calibrated, tuned, pre-trained centred)",
        "integrator calibrated centred",
        "integrator re-calibrated + re-tuned at each shift",
    } <= controllers
    for r in s["rows"]:
        assert len(r["segments"]) == 4 and all(x["residual_rms_nm"] > 0 for x in r["segments"])
    entries = {e["cell"]: e for e in s["cells"]}
    po = entries["po4ao-seed0"]  # at the last DM position, against the integrator calibrated centred
    assert po["shift_um"] == 120.0 and po["shifts_um"] == [0.0, 40.0, 80.0, 120.0]
    assert po["integrator_residual"] == entries["integrator-centred-seed0"]["integrator_residual"]
    assert po["ratio"] == pytest.approx(po["integrator_residual"] / po["po4ao_residual"])
    po = [ln for ln in lines if ln["cell"] == "po4ao-seed0" and ln["controller"] == "po4ao"]
    assert [ln["episode"] for ln in po] == list(range(1, E + 1))
    assert all(ln["phase"] == "po4ao" for ln in po)  # pre-trained: no warm-up
    rec = read_jsonl(out / "cells" / "integrator-recalibrated-seed0" / "metrics.jsonl")
    assert [round(r["misregistration_pitch"], 4) for r in rec[E // 4 - 1 : E // 4 + 1]] == [0.0, 0.1333]
    # a finished experiment: refused without a flag, every cell kept with --resume
    p = po4ao("experiment", "misregistration", "--scenario", "tiny", "--smoke", "--out", str(out))
    assert p.returncode == 2 and "--resume" in p.stderr and "Traceback" not in p.stderr
    p = po4ao("experiment", "misregistration", "--scenario", "tiny", "--smoke", "--out", str(out), "--resume")
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stderr.count("(--resume): kept") == 4


MISREG_SMALL = (
    "experiment",
    "misregistration",
    "--scenario",
    "tiny",
    "--smoke",
    "--episodes",
    "4",
    "--pretrain-episodes",
    "2",
)


@pytest.fixture(scope="module")
def one_by_one(tmp_path_factory):
    """The small misregistration experiment (a dependency: pre-training -> PO4AO), cells one by one."""
    return run_ok(*MISREG_SMALL, "--out", str(tmp_path_factory.mktemp("one") / "x"))


@pytest.mark.parametrize(
    "how",
    [
        pytest.param(["--jobs", "2"], id="pool"),
        pytest.param(
            ["--ray"],
            id="ray",
            marks=pytest.mark.skipif(
                __import__("importlib.util").util.find_spec("ray") is None, reason="ray is not installed (po4ao[ray])"
            ),
        ),
    ],
)
def test_pool_and_ray_give_the_numbers_of_cells_one_by_one(how, one_by_one, tmp_path):
    # ~15-25 s each on 2 loaded cores (a local Ray instance starts in ~5 s)
    out = tmp_path / "x"
    # Ray: its local instance and a worker process per cell (each importing torch) take minutes on loaded cores
    s = run_ok(*MISREG_SMALL, *how, "--out", str(out), timeout=600 if "--ray" in how else 120)
    assert s["n_cells"] == 4 and (s["ray"] == "local") == ("--ray" in how)
    # cells are independent units: in workers or Ray tasks they give the same numbers (sync training)
    assert numbers(s) == numbers(one_by_one)
    # results gathered back into the experiment directory, paths rewritten to it
    for c in ("pretrain-seed0", "po4ao-seed0", "integrator-centred-seed0", "integrator-recalibrated-seed0"):
        cell = json.loads((out / "cells" / c / "cell.json").read_text())
        assert cell["dir"] == str(out / "cells" / c)
        assert (out / "cells" / c / "metrics.jsonl").exists()
    assert (out / "cells" / "po4ao-seed0" / "checkpoint.pt").exists()
    assert (out / "figures" / "fig11_misregistration.png").exists()
    assert "/tmp/po4ao-cell-" not in (out / "results.json").read_text()


@pytest.mark.slow  # the four experiments on a small budget: ~35 s on 2 loaded cores
def test_all_one_report_beside_the_paper(tmp_path):
    out = tmp_path / "all"
    s = run_ok(
        "experiment",
        "all",
        "--scenario",
        "tiny",
        "--smoke",
        "--episodes",
        "4",
        "--delays",
        "0",
        "--history",
        "2",
        "--heldout-frames",
        "0",
        "--set",
        "vibration.lines=[[16.0, 20.0]]",
        "--out",
        str(out),
    )
    assert s["experiment"] == "all" and s["dir"] == str(out)
    assert {e["experiment"] for e in s["cells"]} == {"delay", "flux", "history", "misregistration"}
    assert all(ENTRY_KEYS <= set(e) for e in s["cells"])
    assert {e["history"] for e in s["cells"] if e["experiment"] == "history"} == {2}
    for name in ("delay", "flux", "history", "misregistration"):
        sub = json.loads((out / name / "results.json").read_text())
        assert sub["experiment"] == name and (out / name / "results.csv").exists()
    md = (out / "report.md").read_text()
    assert "## The paper beside ours" in md and "Smoke budget" in md
    claims = {(c["experiment"], c["claim"]) for c in s["comparisons"]}
    assert ("delay", "residual variance ratio integrator ÷ PO4AO, converged") in claims
    assert ("misregistration", "the re-calibrated integrator still loses to PO4AO") in claims
    assert "~3 at all delays" in md and "1.5-3" in md
    with open(s["figures"]["summary"], "rb") as f:
        assert f.read(8) == PNG
    assert (out / "figures" / "summary.pdf").exists()
    assert len((out / "results.csv").read_text().splitlines()) == 1 + len(s["cells"])
    again = run_ok("experiment", "all", "--plot-only", str(out))
    assert numbers({"cells": again["cells"], "rows": []}) == numbers({"cells": s["cells"], "rows": []})
    assert again["comparisons"] == s["comparisons"]


def test_several_seeds_mean_and_spread(tmp_path):
    out = tmp_path / "seeds"
    s = run_ok(
        "experiment",
        "delay",
        "--scenario",
        "tiny",
        "--smoke",
        "--episodes",
        "1",
        "--delays",
        "0",
        "--heldout-frames",
        "0",
        "--seeds",
        "0",
        "1",
        "--out",
        str(out),
    )
    md = (out / "results.md").read_text()
    assert "## Over seeds (mean ± standard deviation over 2 training seeds)" in md
    (over,) = s["over_seeds"]
    ratios = [e["ratio"] for e in s["cells"] if e["kind"] == "po4ao"]
    assert over["n_seeds"] == 2 and over["ratio_mean"] == pytest.approx(sum(ratios) / 2)
    assert over["ratio_std"] == pytest.approx(float(np.std(ratios, ddof=1)))
    assert "± " in s["ours"]["ratio"]  # the paper comparison quotes mean ± spread


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "args, needle",
    [
        (["nope"], "NAME"),
        (["flux", "--delays", "0,1"], "--delays"),
        (["delay", "--history", "4"], "--history"),
        (["history", "--history", "2,x"], "--history"),
        (["history", "--smoke", "--scenario", "tiny", "--history", "4,200"], "--history"),
        (["delay", "--smoke", "--scenario", "tiny", "--late-episodes", "1:99"], "--late-episodes"),
        (["delay", "--late-episodes", "5:3"], "--late-episodes"),
        (["misregistration", "--smoke", "--scenario", "tiny", "--shifts-um", "900"], "--shifts-um"),
        (["misregistration", "--late-episodes", "1:2"], "--late-episodes"),
        (["delay", "--extra-delay", "1"], "--extra-delay"),
        (["delay", "--seeds", "1", "1"], "--seeds"),
        (["delay", "--scenario", "no-such"], "no-such"),
        (["delay", "--set", "rl.no_such_key=1"], "rl.no_such_key"),
        (["delay", "--jobs", "0"], "--jobs"),
        (["delay", "--quick", "--smoke"], "--smoke"),
        (["delay", "--cpus-per-cell", "2"], "--cpus-per-cell"),
        (["all", "--delays", "0,0"], "--delays"),
        (["all", "--history", "4,x"], "--history"),
    ],
)
def test_bad_name_and_options_name_the_option(args, needle, tmp_path, capsys):
    from po4ao.cli import main

    try:
        rc = main(["experiment", *args, "--out", str(tmp_path / "x")])
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "x").exists()  # refused before any work


def test_ray_missing_is_bad_input_naming_the_extra(tmp_path, capsys, monkeypatch):
    import po4ao.experiments.runner as er
    from po4ao.cli import main

    monkeypatch.setattr(er, "ray_available", lambda: False)
    assert main(["experiment", "delay", "--ray", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--ray" in err and "po4ao[ray]" in err and not (tmp_path / "x").exists()


def test_plot_only_needs_a_finished_experiment(tmp_path, capsys):
    from po4ao.cli import main

    assert main(["experiment", "delay", "--plot-only", str(tmp_path)]) == 2
    assert "no config.json" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"experiment": "flux"}))
    assert main(["experiment", "delay", "--plot-only", str(tmp_path)]) == 2
    assert "'flux'" in capsys.readouterr().err


# ---------------------------------------------------------------------- the instruments
def test_instrumented_plant_schedule_and_recorders():
    from po4ao.backends import make_plant
    from po4ao.control.integrator import IntegratorController
    from po4ao.experiments.instruments import InstrumentedPlant, ModeRecorder, tip_shape
    from po4ao.loop import ControlLoop
    from po4ao.sim.scenarios import get_scenario

    plant = make_plant(get_scenario("tiny"), "embedded", batch=1)
    seen = []

    class Probe:
        def on_frame(self, frame, p):
            seen.append((frame, p.misregistration[0]))

    rec = ModeRecorder(plant, tip_shape(plant), 11, 20)
    schedule = [(0, lambda p: p.set_misregistration(0.0)), (11, lambda p: p.set_misregistration(0.25))]
    ip = InstrumentedPlant(plant, schedule, [Probe(), rec])
    loop = ControlLoop(ip, leak=0.99)
    loop.reset(0)
    loop.run(IntegratorController(0.5), 30)
    assert seen[0] == (0, 0.0) and [f for f, _ in seen] == list(range(31))
    assert all(s == 0.0 for f, s in seen if f <= 10) and all(s == 0.25 for f, s in seen if f >= 11)
    assert len(rec.residual) == len(rec.disturbance) == 10
    loop.reset(0)  # a reset applies frame 0's entries: centred again
    assert plant.misregistration[0] == 0.0 and ip.frame == 0


def test_recalibrate_centred_is_the_original_calibration():
    from po4ao.backends import make_plant
    from po4ao.sim.scenarios import get_scenario

    plant = make_plant(get_scenario("tiny"), "embedded", batch=1)
    rec0, d0, grid0 = plant.reconstructor.clone(), plant.interaction_matrix.clone(), plant.grid
    plant.recalibrate()
    assert torch.allclose(plant.reconstructor, rec0, atol=1e-5 * float(rec0.abs().max()))
    plant.set_misregistration(0.4)
    assert torch.equal(plant.interaction_matrix, d0)  # a drifting DM keeps the old calibration
    plant.recalibrate()
    assert not torch.allclose(plant.interaction_matrix, d0, atol=1e-3 * float(d0.abs().max()))
    assert not torch.allclose(plant.reconstructor, rec0, atol=1e-3 * float(rec0.abs().max()))
    assert plant.grid is grid0 and torch.equal(plant.grid.modes, grid0.modes)  # the modes stay the centred ones


def test_line_attenuation_of_a_known_sinusoid():
    from po4ao.experiments.instruments import line_attenuation, tip_psd

    fs, n = 350.0, 8192
    t = np.arange(n) / fs
    rng = np.random.default_rng(0)
    dist = 20 * math.sqrt(2) * np.sin(2 * np.pi * 16 * t) + rng.normal(0, 1, n)
    res = 2 * math.sqrt(2) * np.sin(2 * np.pi * 16 * t) + rng.normal(0, 1, n)  # the line cut 10x in amplitude
    f, pd = tip_psd(dist, fs)
    _, pr = tip_psd(res, fs)
    out = line_attenuation(f, pr, pd, 16.0)
    assert out["attenuation_db"] == pytest.approx(-20.0, abs=0.5)
    assert out["spike_db"] > 10  # the residual line still stands out of its noise


# ---------------------------------------------------------------------- the protocol: plan, registry, runner
def test_plan_cells_and_content_keys(tmp_path):
    from po4ao.experiments.planning import plan_experiment
    from po4ao.experiments.protocol import ExperimentOptions

    o = ExperimentOptions(scenario="tiny", smoke=True, delays=[0, 2], seeds=[0, 1])
    meta, cells = plan_experiment("delay", o, tmp_path)
    assert [c.name for c in cells] == [
        "delay0-seed0",
        "delay2-seed0",
        "references-seed0",
        "delay0-seed1",
        "delay2-seed1",
        "references-seed1",
    ]
    assert [c.kind for c in cells[:3]] == ["po4ao", "po4ao", "references"]
    assert cells[1].params == {"extra_delay": 2, "total_delay": cells[1].cfg.scenario.loop.total_delay}
    assert cells[0].dir == str(tmp_path / "cells" / "delay0-seed0") and cells[0].psf_dir == str(tmp_path / "psf")
    assert meta["late_episodes"] == [meta["warmup_episodes"] + 1, meta["warmup_episodes"] + meta["episodes"]]
    # the key is the content: the same plan elsewhere has the same keys, another budget other keys
    _, again = plan_experiment("delay", o, tmp_path / "elsewhere")
    assert [c.key for c in again] == [c.key for c in cells] and len({c.key for c in cells}) == len(cells)
    _, longer = plan_experiment(
        "delay", ExperimentOptions(scenario="tiny", smoke=True, delays=[0, 2], seeds=[0, 1], episodes=5), tmp_path
    )
    assert longer[0].key != cells[0].key
    # a dependency's key enters its dependant's
    meta, cells = plan_experiment("misregistration", ExperimentOptions(scenario="tiny", smoke=True), tmp_path)
    po = next(c for c in cells if c.name == "po4ao-seed0")
    assert po.deps == ["pretrain-seed0"] and po.pretrained == str(tmp_path / "cells" / "pretrain-seed0")


def test_an_interrupted_cell_names_the_experiment_command(tmp_path):
    from po4ao.experiments.cells import _resume_hint
    from po4ao.experiments.planning import plan_experiment
    from po4ao.experiments.protocol import ExperimentOptions

    _, cells = plan_experiment("delay", ExperimentOptions(scenario="tiny", smoke=True), tmp_path)
    hint = _resume_hint(cells[0])
    assert f"po4ao experiment delay --resume --out {tmp_path}" in hint and "restarts from scratch" in hint
    assert "po4ao run" not in hint


def test_a_new_experiment_is_one_module_and_one_registry_line(tmp_path):
    """A tiny fake experiment: registered, planned, run through the runner, reported, resumed, redrawn."""
    from po4ao.experiments import driver, registry
    from po4ao.experiments.protocol import Experiment
    from po4ao.experiments.rows import last_fraction
    from po4ao.experiments.tables import header, md_table, paper_lines

    class Fake(Experiment):
        name = "fake"
        scenario = "tiny"
        takes = ("extra_delay",)
        smoke_episodes = 2
        section = "nowhere"
        quotes = (("gain", "the integrator closes the loop", None),)

        def plan(self, p):
            for s in p.opts.seeds:
                for g in (0.3, 0.6):
                    p.cell(
                        "integrator",
                        f"g{g}-seed{s}",
                        p.run_config(p.scenario(p.opts.extra_delay), s),
                        s,
                        {"gain": g},
                        episodes=p.W + p.E,
                        gain=g,
                    )

        def report(self, meta, cells, results, out):
            rows = [
                {
                    "cell": c.name,
                    "seed": c.seed,
                    "gain": c.params["gain"],
                    "residual": last_fraction([e.mean_obs_sq for e in results[c.name].episodes()]),
                }
                for c in cells
            ]
            ours = {"gain": f"{len(rows)} integrators"}
            md = header(self.name, meta) + ["## Results", ""]
            md += md_table(rows, [("cell", "cell", "{}"), ("residual", "residual", "{:.3g}")]) + paper_lines(self, ours)
            return {"rows": rows, "figures": {}, "ours": ours, "markdown": md, "over_seeds": []}

    registry.register(Fake())
    try:
        out = tmp_path / "fake"
        opts = driver.ExperimentOptions(smoke=True, extra_delay=1)
        s = driver.run_experiment("fake", opts, out, log=lambda m: None)
        assert [e["cell"] for e in s["cells"]] == ["g0.3-seed0", "g0.6-seed0"]
        assert all(e["integrator_residual"] > 0 and e["kind"] == "integrator" for e in s["cells"])
        assert [r["gain"] for r in s["rows"]] == [0.3, 0.6] and s["ours"]["gain"] == "2 integrators"
        assert "| g0.3-seed0 |" in (out / "results.md").read_text()
        assert (out / "results.csv").read_text().splitlines()[0] == "cell,seed,gain,residual"
        # only this experiment takes --extra-delay now, and the error says so
        from po4ao.config import ConfigError

        with pytest.raises(ConfigError, match="fake"):
            driver.run_experiment("delay", driver.ExperimentOptions(extra_delay=1), tmp_path / "d", log=lambda m: None)
        said = []
        again = driver.run_experiment("fake", opts, out, resume=True, log=said.append)
        assert sum("(--resume): kept" in m for m in said) == 2 and numbers(again) == numbers(s)
        assert numbers(driver.plot_only("fake", out)) == numbers(s)
    finally:
        registry.REGISTRY.pop("fake", None)


def test_quick_is_the_quick_preset_and_smoke_the_smoke_budget(tmp_path):
    from po4ao.config import ConfigError
    from po4ao.experiments.planning import plan_experiment
    from po4ao.experiments.protocol import ExperimentOptions
    from po4ao.learning.config import get_preset

    q = get_preset("quick")
    meta, cells = plan_experiment("delay", ExperimentOptions(quick=True), tmp_path)
    assert (meta["budget"], meta["preset"], meta["scenario"]) == ("quick", "quick", "ghost-like")
    assert (meta["episode_length"], meta["warmup_episodes"], meta["episodes"]) == (
        q.rl.episode_length,
        q.rl.warmup_episodes,
        q.rl.episodes,
    )
    assert cells[0].cfg.po4ao.training.dynamics_steps == q.training.dynamics_steps  # not cut
    assert meta["heldout_frames"] == 1000 and cells[0].camera["every"] == 2
    meta, _ = plan_experiment("misregistration", ExperimentOptions(quick=True), tmp_path)
    assert meta["episodes"] == 12 and meta["pretrain_episodes"] == q.rl.episodes
    meta, _ = plan_experiment("history", ExperimentOptions(quick=True), tmp_path)
    assert meta["history"] == [4, 8, 16]
    meta, cells = plan_experiment("delay", ExperimentOptions(smoke=True), tmp_path)
    assert (meta["budget"], meta["episode_length"], meta["warmup_episodes"], meta["episodes"]) == ("smoke", 100, 2, 3)
    assert meta["heldout_frames"] == 100
    with pytest.raises(ConfigError, match="exclude"):
        plan_experiment("delay", ExperimentOptions(quick=True, smoke=True), tmp_path)
