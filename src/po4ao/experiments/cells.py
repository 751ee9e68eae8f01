"""The cells of the experiments: one controller configuration on one seed, one function.

A :class:`Cell` is a picklable description (its kind, its run configuration, the kind's
settings) with a content key (:func:`content_key`: the same configuration and dependencies,
the same key), so the runner can run cells one after the other, in worker processes or as Ray
tasks, and keep a finished one on ``--resume``.  :func:`run_cell` runs one and writes its
:class:`~po4ao.experiments.rows.CellResult` as ``cell.json``.  Kinds:

``po4ao``
    The main job (:func:`po4ao.jobs.main.run_job`: gain scan, integrator reference on the same
    turbulence, PO4AO, held-out frozen evaluation) in the cell's directory, its plants
    instrumented through ``run_job(plant_wrapper=...)`` (:mod:`po4ao.experiments.instruments`):
    a science camera over a late episode range, the tip-mode coefficients for a temporal PSD, a
    misregistration schedule.
``integrator``
    An integrator alone in the one control loop (:class:`po4ao.loop.ControlLoop`), episode by
    episode: its gain from a gain scan (or given, or 0 for the open loop), optionally under a
    misregistration schedule, optionally re-calibrated (new interaction matrix) and re-tuned at
    every shift.
``references``
    The contrast references of the science camera: the bench limit (flat DM, no turbulence) and
    the open loop (turbulence only).

An interrupted cell restarts from scratch on ``po4ao experiment NAME --resume``: its recorders
(camera exposure, tip series, schedule) count frames from the start of the run, which a
checkpoint does not hold.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .instruments import (
    CameraRecorder,
    InstrumentedPlant,
    ModeRecorder,
    episode_series,
    line_attenuation,
    tip_psd,
    tip_shape,
)
from .rows import CellResult, EpisodeRow

__all__ = ["Cell", "content_key", "run_cell", "load_cell", "KINDS"]


@dataclass
class Cell:
    """One cell of a plan: a controller configuration on one seed (picklable).

    The settings after ``key`` belong to some kinds only (None: not used); only the ones a cell
    sets enter its :func:`content_key`.
    """

    kind: str
    """``po4ao``, ``integrator`` or ``references``."""
    name: str
    dir: str
    """The cell's directory (``<experiment>/cells/<name>``)."""
    psf_dir: str
    """Where its FITS PSFs go (``<experiment>/psf``)."""
    cfg: object
    """The :class:`~po4ao.jobs.rundir.RunConfig` of the cell (scenario, PO4AO budget, seed)."""
    seed: int
    experiment: str
    params: dict
    """What distinguishes the cell in the tables (``extra_delay``, ``history``, ``configuration``, ...)."""
    deps: list[str] = field(default_factory=list)
    """Names of the cells (same experiment) that must finish first."""
    key: str = ""
    pretrained: str | None = None
    """A finished ``po4ao`` cell's directory whose models and buffers start this one (no warm-up)."""
    gain_from: str | None = None
    """A finished cell's directory whose tuned integrator gain this one takes."""
    camera: dict | None = None
    """Science camera: ``{"coronagraph", "every"}``."""
    late_episodes: tuple[int, int] | None = None
    """1-based run episodes (first, last), inclusive, of the camera exposure / the PSD."""
    psd: dict | None = None
    """Tip PSD: ``{"line_hz"}``."""
    misregistration: dict | None = None
    """``{"shifts": [(0-based run episode, fraction of pitch), ...], "roles": [...]}``."""
    frames: int | None = None
    """``references``: frames of the open-loop exposure."""
    episodes: int | None = None
    """``integrator``: episodes to run."""
    gain: float | None = None
    """``integrator``: a fixed gain (0: the open loop) instead of a gain scan."""
    controller: str | None = None
    """``integrator``: the controller's label in the rows."""
    scan_scenario: object | None = None
    """``integrator``: the scenario its gain is scanned on (default its own)."""
    recalibrate: bool | None = None
    """``integrator``: re-calibrate and re-tune at every shift."""

    _UNKEYED = ("dir", "psf_dir", "key", "deps", "pretrained", "gain_from")

    def settings(self) -> dict:
        """The fields that define the cell's work (not where it runs, not its dependencies), unset ones left out."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in self._UNKEYED and getattr(self, f.name) is not None
        }

    def rebased(self, old: str, new: str) -> Cell:
        """A copy with the paths under ``old`` moved under ``new`` (a Ray worker's temporary directory)."""
        kw = {}
        for k in ("dir", "psf_dir", "pretrained", "gain_from"):
            v = getattr(self, k)
            if isinstance(v, str) and v.startswith(old):
                kw[k] = new + v[len(old) :]
        return dataclasses.replace(self, **kw)


def content_key(cell: Cell, dep_keys: list[str]) -> str:
    """16 hex digits of the SHA-256 of the cell's settings and its dependencies' keys (sorted JSON)."""
    from ..config import to_dict

    d = {k: to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in cell.settings().items()}
    d["deps"] = dep_keys
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def load_cell(path: Path, key: str | None = None) -> CellResult | None:
    """A finished cell's ``cell.json`` (with ``key``: only if it is the same cell), its paths re-based to
    where it is now (a moved or gathered directory); None if there is none."""
    try:
        r = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(r, dict) or (key is not None and r.get("key") != key):
        return None
    cell_dir = Path(path).parent
    psf = cell_dir.parent.parent / "psf"
    r["dir"] = str(cell_dir)
    if isinstance(r.get("fits"), dict):
        r["fits"] = {k: str(psf / Path(v).name) for k, v in r["fits"].items()}
    return CellResult.from_json(r)


# ---------------------------------------------------------------------- the kinds' parts
def _log_for(name: str):
    def log(msg):
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)

    return log


def _camera_for(system, camera: dict):
    from ..sim.camera import ScienceCamera, control_radius

    cr = control_radius(system)
    return ScienceCamera.for_system(
        system,
        coronagraph=camera.get("coronagraph", "lyot"),
        every=camera.get("every", 1),
        field_lambda_over_d=min(system.n_px / 2, 2 * cr + 2),
    )


def _save_psf(camera, path: Path, cell: Cell, controller: str, episodes) -> str:
    extra = {
        "EXPERIM": cell.experiment,
        "CELL": cell.name,
        "SEED": cell.seed,
        "SCENARIO": cell.cfg.scenario.name,
        "DELAY": (cell.cfg.scenario.loop.total_delay, "total loop delay (frames)"),
    }
    camera.save_fits(path, extra, controller=controller, episodes=episodes, overwrite=True)
    return str(path)


def _psd_summary(rec: ModeRecorder, frame_rate: float, f0: float | None) -> dict:
    f, pr = tip_psd(rec.residual, frame_rate)
    _, pd = tip_psd(rec.disturbance, frame_rate)
    out = {
        "frequency_hz": f.tolist(),
        "psd_residual": pr.tolist(),
        "psd_disturbance": pd.tolist(),
        "frames": len(rec.residual),
        "rms_residual_nm": float(np.sqrt(np.mean(np.square(rec.residual)))),
    }
    if f0 is not None and f0 < frame_rate / 2:
        out["line"] = line_attenuation(f, pr, pd, f0)
    return out


def _instrument_factory(cell: Cell, store: dict):
    """``plant_wrapper(plant, role)`` for run_job: the cell's instruments on the roles they name."""
    T = cell.cfg.po4ao.rl.episode_length

    def wrap(plant, role):
        if role not in ("po4ao", "integrator"):
            return plant
        recorders, schedule = [], []
        late = cell.late_episodes  # 1-based run episodes (first, last), inclusive
        if cell.camera and late:
            cam = _camera_for(plant, cell.camera)
            recorders.append(CameraRecorder(cam, (late[0] - 1) * T + 1, late[1] * T))
            store[f"camera:{role}"] = cam
        if cell.psd and late:
            rec = ModeRecorder(plant, tip_shape(plant), (late[0] - 1) * T + 1, late[1] * T)
            recorders.append(rec)
            store[f"modes:{role}"] = rec
        if cell.misregistration and role in cell.misregistration.get("roles", ("po4ao",)):
            for ep, shift in cell.misregistration["shifts"]:  # (0-based run episode, fraction of pitch)
                schedule.append((ep * T + 1 if ep > 0 else 0, lambda p, s=shift: p.set_misregistration(s, 0.0, 0.0)))
        if not recorders and not schedule:
            return plant
        store[f"plant:{role}"] = plant
        return InstrumentedPlant(plant, schedule, recorders)

    return wrap


def _resume_hint(cell: Cell) -> str:
    root = Path(cell.psf_dir).parent
    return (
        f"the cell {cell.name} restarts from scratch when the experiment resumes: po4ao experiment "
        f"{cell.experiment} --resume --out {root} (the same options; `all`: its own --out), finished cells kept"
    )


# ---------------------------------------------------------------------- the kinds
def _cell_po4ao(cell: Cell, out: Path, log) -> CellResult:
    import copy

    from ..jobs.main import run_job
    from ..runs import RunDir

    cfg = copy.deepcopy(cell.cfg)
    if cell.gain_from:  # the integrator gain tuned by another cell (misregistration: the centred tuning)
        gain = json.loads((Path(cell.gain_from) / "cell.json").read_text())["summary"]["integrator_gain"]
        cfg.po4ao.integrator.gain = float(gain)
    store: dict = {}
    summary = run_job(
        cfg,
        out,
        pretrained=cell.pretrained,
        progress=False,
        log=log,
        overwrite=True,
        plant_wrapper=_instrument_factory(cell, store),
        resume_hint=_resume_hint(cell),
    )
    if summary.get("interrupted"):
        raise KeyboardInterrupt
    rows = RunDir(out, create=False).read_metrics()
    ref = json.loads((out / "integrator.json").read_text())
    T = cfg.po4ao.rl.episode_length
    first = rows[0]["episode"] if rows else 0  # 0 or, from a pre-trained run, its warm-up count
    po = [
        EpisodeRow(
            episode=r["episode"] - first + 1,
            phase=r["phase"],
            mean_obs_sq=r["mean_obs_sq"],
            cum_obs_sq=r["cum_obs_sq"],
            residual_rms_nm=r.get("residual_rms_nm"),
            strehl=r.get("strehl"),
            guard_tripped=True if r.get("guard_trip_frames") else None,
        )
        for r in rows
    ]
    integ = [
        EpisodeRow(episode=j + 1, phase="integrator", mean_obs_sq=m, cum_obs_sq=c)
        for j, (m, c) in enumerate(zip(ref["mean_obs_sq"], ref["cum_obs_sq"]))
    ]
    for j, v in enumerate(ref.get("residual_rms_nm", [])):
        integ[j].residual_rms_nm = v
    for j, v in enumerate(ref.get("strehl", [])):
        integ[j].strehl = v
    result = CellResult(
        name=cell.name,
        kind=cell.kind,
        key=cell.key,
        seed=cell.seed,
        params=cell.params,
        dir=str(out),
        summary=summary,
        controllers={"po4ao": po, "integrator": integ},
        episode_length=T,
        warmup_episodes=0 if cell.pretrained else cfg.po4ao.rl.warmup_episodes,
    )
    scan = out / "gain_scan.json"
    if scan.exists():
        result.gain_scan = json.loads(scan.read_text())
    late = cell.late_episodes
    fits = {}
    for role in ("integrator", "po4ao"):
        cam = store.get(f"camera:{role}")
        if cam is not None and cam.sampled:
            fits[role] = _save_psf(cam, Path(cell.psf_dir) / f"{cell.name}-{role}.fits", cell, role, tuple(late))
    result.fits = fits or None
    if cell.psd:
        psd = {}
        f0 = cell.psd.get("line_hz")
        for role in ("integrator", "po4ao"):
            rec = store.get(f"modes:{role}")
            if rec is not None and len(rec.residual) >= 16:
                psd[role] = _psd_summary(rec, cfg.scenario.loop.frame_rate_hz, f0)
                np.savez(
                    out / f"tip-{role}.npz",
                    residual_nm=np.array(rec.residual),
                    disturbance_nm=np.array(rec.disturbance),
                )
        result.psd = psd
    return result


def _scan_gain(sc, pc, seed: int, out: Path, recalibrated: bool = False) -> float:
    """The best integrator gain on ``sc`` as the main job finds it (batched, identical turbulence, same
    frames: :func:`po4ao.jobs.gain_scan.best_gain_scan`); writes ``out/gain_scan.json``."""
    from ..backends import make_plant
    from ..jobs.gain_scan import best_gain_scan, scan_record

    def make(b):
        p = make_plant(sc, "embedded", batch=b, device=pc.device.inference, identical_batch=True)
        if recalibrated:
            p.recalibrate()
        return p

    scan = best_gain_scan(make, pc.integrator.scan_frames, seed, pc.integrator.leak, sc.name)
    (out / "gain_scan.json").write_text(
        json.dumps(
            scan_record(
                scan,
                seed,
                pc.integrator.scan_frames,
                misregistration_pitch=sc.dm.shift_x_pitch,
                recalibrated=recalibrated,
            )
        )
    )
    return float(scan.best_gain)


def _cell_integrator(cell: Cell, out: Path, log) -> CellResult:
    """An integrator alone, episode by episode in one continuous loop (see the module docstring)."""
    import copy

    from ..backends import make_plant
    from ..config import to_toml
    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop

    cfg = cell.cfg
    sc, pc = cfg.scenario, cfg.po4ao
    T = pc.rl.episode_length
    n_ep = int(cell.episodes)
    seed = cfg.run.seed
    label = cell.controller or "integrator"
    (out / "config.toml").write_text(to_toml(cfg, header=f"po4ao experiment cell {cell.name} (integrator)"))
    shifts = dict((cell.misregistration or {}).get("shifts", []))  # run episode -> fraction of pitch
    gain = cell.gain
    tuned = {}
    if gain is None:
        gain = _scan_gain(cell.scan_scenario or sc, pc, seed, out)
        tuned[0.0] = gain
    log(f"integrator gain {gain:.3g}")
    plant = make_plant(sc, "embedded", batch=1, device=pc.device.inference)
    loop = ControlLoop(plant, leak=pc.integrator.leak, device=pc.device.inference)
    loop.reset(seed)
    rows = []
    ctrl = IntegratorController(float(gain))
    metrics_path = out / "metrics.jsonl"
    metrics_path.write_text("")
    for j in range(n_ep):
        if j in shifts and j > 0:
            s = float(shifts[j])
            plant.set_misregistration(s, 0.0, 0.0)
            if cell.recalibrate:
                t0 = time.perf_counter()
                plant.recalibrate()
                sc_s = copy.deepcopy(sc)
                sc_s.dm.shift_x_pitch = s
                scan_dir = out / f"scan-shift{s:.4f}"
                scan_dir.mkdir(exist_ok=True)
                gain = _scan_gain(sc_s, pc, seed, scan_dir, recalibrated=True)
                tuned[s] = gain
                ctrl = IntegratorController(float(gain))
                log(
                    f"episode {j + 1}: DM shifted to {s:.3f} pitch, re-calibrated, re-tuned gain {gain:.3g} "
                    f"({time.perf_counter() - t0:.1f} s)"
                )
            else:
                log(f"episode {j + 1}: DM shifted to {s:.3f} pitch (calibration unchanged)")
        res = loop.run(ctrl, T)
        row = episode_series(
            res.obs_sq[:, 0],
            T,
            None if res.residual_rms_nm is None else res.residual_rms_nm[:, 0],
            None if res.strehl is None else res.strehl[:, 0],
        )[0]
        if res.open_loop_rms_nm is not None:
            row.open_loop_rms_nm = float(res.open_loop_rms_nm[:, 0].double().pow(2).mean().sqrt())
        row.episode, row.phase, row.gain = j + 1, label, float(gain)
        row.misregistration_pitch = plant.misregistration[0]
        rows.append(row)
        with metrics_path.open("a") as fh:
            fh.write(json.dumps(row.to_json()) + "\n")
    return CellResult(
        name=cell.name,
        kind=cell.kind,
        key=cell.key,
        seed=cell.seed,
        params=cell.params,
        dir=str(out),
        controllers={label: rows},
        episode_length=T,
        summary={
            "integrator_gain": tuned.get(0.0, float(cell.gain) if cell.gain is not None else None),
            "gains_by_shift": {f"{k:g}": v for k, v in tuned.items()},
        },
    )


def _cell_references(cell: Cell, out: Path, log) -> CellResult:
    from ..backends import make_plant
    from ..sim.camera import bench_limit, open_loop

    cfg = cell.cfg
    plant = make_plant(cfg.scenario, "embedded", batch=1, device=cfg.po4ao.device.inference)
    kw = dict(coronagraph=cell.camera.get("coronagraph", "lyot"))
    cam = _camera_for(plant, cell.camera)
    field_ = cam.field_lambda_over_d
    bench = bench_limit(plant, field_lambda_over_d=field_, **kw)
    ol = open_loop(
        plant, int(cell.frames), seed=cfg.run.seed, every=cell.camera.get("every", 1), field_lambda_over_d=field_, **kw
    )
    psf = Path(cell.psf_dir)
    fits = {
        "bench_limit": _save_psf(bench, psf / f"{cell.name}-bench-limit.fits", cell, "flat DM, no turbulence", None),
        "open_loop": _save_psf(ol, psf / f"{cell.name}-open-loop.fits", cell, "open loop (flat DM)", None),
    }
    return CellResult(
        name=cell.name,
        kind=cell.kind,
        key=cell.key,
        seed=cell.seed,
        params=cell.params,
        dir=str(out),
        fits=fits,
        summary={"frames": int(cell.frames), "system": plant.describe()},
    )


KINDS = {"po4ao": _cell_po4ao, "integrator": _cell_integrator, "references": _cell_references}
"""Cell kind -> ``run(cell, out_dir, log) -> CellResult``."""


def run_cell(cell: Cell) -> CellResult:
    """Run one cell; writes ``cell.json`` in its directory and returns its result (as read back from it)."""
    from ..runs import atomic_write_text, json_safe

    out = Path(cell.dir)
    out.mkdir(parents=True, exist_ok=True)
    Path(cell.psf_dir).mkdir(parents=True, exist_ok=True)
    threads = cell.cfg.po4ao.device.threads
    if threads:
        torch.set_num_threads(threads)
    log = _log_for(cell.name)
    t0 = time.perf_counter()
    result = KINDS[cell.kind](cell, out, log)
    result.wall_s = time.perf_counter() - t0
    data = json_safe(result.to_json())
    atomic_write_text(out / "cell.json", json.dumps(data))
    log(f"done in {result.wall_s:.1f} s")
    return CellResult.from_json(data)
