"""The cells of the paper's experiments (:mod:`po4ao.jobs.experiment`), and the instruments they use.

A *cell* is one controller configuration on one seed, run by one function, :func:`run_cell`,
from a picklable spec (a dict): cells are independent units, so the experiment can run them
one after the other or side by side in worker processes.  Kinds:

``po4ao``
    The main job (:func:`po4ao.jobs.main.run_job`: gain scan, integrator reference on the same
    turbulence, PO4AO, held-out frozen evaluation) in the cell's directory, its plants
    instrumented through ``run_job(plant_wrapper=...)``: a science camera over a late episode
    range, the tip-mode coefficients for a temporal PSD, a misregistration schedule.
``integrator``
    An integrator alone in the one control loop (:class:`po4ao.loop.ControlLoop`), episode by
    episode: its gain from a gain scan (or given, or 0 for the open loop), optionally under a
    misregistration schedule, optionally re-calibrated (new interaction matrix) and re-tuned at
    every shift.
``references``
    The contrast references of the science camera: the bench limit (flat DM, no turbulence) and
    the open loop (turbulence only).

Instruments act on the plant, never on the loop: :class:`InstrumentedPlant` counts the frames
since ``reset(seed)`` (frame ``f`` is the measurement after the ``f``-th command, so run episode
``j`` (0-based) holds frames ``j T + 1 .. (j + 1) T``), applies scheduled changes before the
frame they belong to, and shows every measured frame to its recorders.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["InstrumentedPlant", "CameraRecorder", "ModeRecorder", "tip_psd", "line_attenuation",
           "run_cell", "episode_rows"]


# ---------------------------------------------------------------------- instruments
class InstrumentedPlant:
    """A plant with a frame counter, a schedule of changes and recorders (everything else is the plant's).

    Parameters
    ----------
    plant : AOSystem
        The embedded simulator (the recorders read its residual OPD).
    schedule : list of (frame, callable)
        ``callable(plant)`` is applied just before measuring frame ``frame`` (1-based, since the
        last ``reset``); frame 0 applies at ``reset``.
    recorders : list
        Objects with ``on_frame(frame, plant)``, called after every measured frame.
    """

    def __init__(self, plant, schedule=(), recorders=()):
        self.plant = plant
        self.schedule = sorted(schedule, key=lambda e: e[0])
        self.recorders = list(recorders)
        self.frame = 0

    def __getattr__(self, name):  # grid, batch, device, metrics, get_state, total_delay, ...
        if name == "plant":
            raise AttributeError(name)
        return getattr(self.plant, name)

    def _apply(self, frame: int) -> None:
        for f, change in self.schedule:
            if f == frame:
                change(self.plant)

    def reset(self, seed=0):
        self.frame = 0
        self._apply(0)
        o = self.plant.reset(seed)
        for r in self.recorders:
            r.on_frame(0, self.plant)
        return o

    def step(self, command):
        self.frame += 1
        self._apply(self.frame)
        o = self.plant.step(command)
        for r in self.recorders:
            r.on_frame(self.frame, self.plant)
        return o


class CameraRecorder:
    """Adds the residual of frames ``first..last`` (1-based, inclusive) to a science camera."""

    def __init__(self, camera, first: int, last: int):
        self.camera, self.first, self.last = camera, int(first), int(last)

    def on_frame(self, frame, plant):
        if self.first <= frame <= self.last:
            from ..sim.camera import residual_opd

            self.camera.add(residual_opd(plant))


class ModeRecorder:
    """The coefficient (nm RMS on the pupil) of one pupil mode in the residual and in the disturbance.

    ``shape`` is unit RMS over the pupil with zero mean (:func:`po4ao.sim.vibration.mode_shape`),
    so ``c = Σ_P opd · shape / Σ_P 1``.  Frames ``first..last`` (1-based, inclusive).
    """

    def __init__(self, system, shape: np.ndarray, first: int, last: int):
        pupil = np.asarray(system.pupil, dtype=bool)
        w = np.where(pupil, shape, 0.0) / pupil.sum()
        self.w = torch.as_tensor(w, dtype=torch.float64)
        self.first, self.last = int(first), int(last)
        self.residual: list[float] = []
        self.disturbance: list[float] = []

    def on_frame(self, frame, plant):
        if self.first <= frame <= self.last:
            res, dist = plant._last  # the residual and the disturbance OPD (nm) of the frame just measured
            self.residual.append(float((res[0].double().cpu() * self.w).sum()))
            self.disturbance.append(float((dist[0].double().cpu() * self.w).sum()))


# ---------------------------------------------------------------------- analysis
def tip_psd(x, frame_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided temporal PSD (nm²/Hz) of a coefficient series: Welch, Hann window, 50% overlap.

    Segments of up to 1024 frames (the largest power of two <= half the series), so a few
    segments are averaged even for short series.
    """
    from scipy.signal import welch

    x = np.asarray(x, dtype=np.float64)
    if x.size < 16:
        raise ValueError(f"{x.size} frames are too few for a PSD (16 at least)")
    nper = int(min(1024, 2 ** math.floor(math.log2(max(16, x.size // 2)))))
    f, p = welch(x, fs=frame_rate_hz, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant")
    return f, p


def line_attenuation(f, p_res, p_dist, f0: float) -> dict:
    """Attenuation (dB) of a line at ``f0``: band power of the residual over the disturbance's.

    The band is ``f0 ± max(1 Hz, 2 bins)``; ``spike_db`` is the residual's band level over its
    median level in the neighbouring bands (2 to 6 half-widths away): 0 dB means no spike left.
    """
    f = np.asarray(f)
    df = float(f[1] - f[0])
    hw = max(1.0, 2 * df)
    band = np.abs(f - f0) <= hw
    near = (np.abs(f - f0) >= 2 * hw) & (np.abs(f - f0) <= 6 * hw) & (f > 0)
    pr, pd = float(np.sum(p_res[band])), float(np.sum(p_dist[band]))
    out = {"frequency_hz": f0, "band_hz": [f0 - hw, f0 + hw],
           "attenuation_db": 10 * math.log10(pr / pd) if pr > 0 and pd > 0 else None}
    if near.any() and pr > 0:
        floor = float(np.median(p_res[near]))
        out["spike_db"] = 10 * math.log10(float(np.mean(p_res[band])) / floor) if floor > 0 else None
    return out


def episode_rows(obs_sq: torch.Tensor, T: int, rms=None, strehl=None) -> list[dict]:
    """Per-episode rows (mean and cumulative ‖o‖², residual RMS, Strehl) of per-frame series."""
    n = int(obs_sq.shape[0]) // T
    s = obs_sq[: n * T].double().view(n, T)
    rows = [{"mean_obs_sq": float(s[j].mean()), "cum_obs_sq": float(s[j].sum())} for j in range(n)]
    if rms is not None:
        r = rms[: n * T].double().view(n, T)
        for j in range(n):
            rows[j]["residual_rms_nm"] = float(r[j].pow(2).mean().sqrt())
    if strehl is not None:
        st = strehl[: n * T].double().view(n, T)
        for j in range(n):
            rows[j]["strehl"] = float(st[j].mean())
    return rows


# ---------------------------------------------------------------------- cells
def _log_for(name: str):
    def log(msg):
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)

    return log


def _camera_for(system, spec: dict):
    from ..sim.camera import ScienceCamera, control_radius

    cr = control_radius(system)
    return ScienceCamera.for_system(system, coronagraph=spec.get("coronagraph", "lyot"), every=spec.get("every", 1),
                                    field_lambda_over_d=min(system.n_px / 2, 2 * cr + 2))


def _save_psf(camera, path: Path, spec: dict, controller: str, episodes) -> str:
    extra = {"EXPERIM": spec["experiment"], "CELL": spec["name"], "SEED": spec["seed"],
             "SCENARIO": spec["cfg"].scenario.name, "DELAY": (spec["cfg"].scenario.loop.total_delay,
                                                              "total loop delay (frames)")}
    extra.update(spec.get("fits_cards", {}))
    camera.save_fits(path, extra, controller=controller, episodes=episodes, overwrite=True)
    return str(path)


def _tip_shape(system):
    from ..sim.scenarios import VibrationConfig
    from ..sim.vibration import mode_shape

    return mode_shape(system, VibrationConfig(mode="tip"))


def _psd_summary(rec: ModeRecorder, frame_rate: float, f0: float | None) -> dict:
    f, pr = tip_psd(rec.residual, frame_rate)
    _, pd = tip_psd(rec.disturbance, frame_rate)
    out = {"frequency_hz": f.tolist(), "psd_residual": pr.tolist(), "psd_disturbance": pd.tolist(),
           "frames": len(rec.residual), "rms_residual_nm": float(np.sqrt(np.mean(np.square(rec.residual))))}
    if f0 is not None and f0 < frame_rate / 2:
        out["line"] = line_attenuation(f, pr, pd, f0)
    return out


def _instrument_factory(spec: dict, store: dict):
    """``plant_wrapper(plant, role)`` for run_job: the instruments of ``spec`` on the roles they name."""
    T = spec["cfg"].po4ao.rl.episode_length

    def wrap(plant, role):
        if role not in ("po4ao", "integrator"):
            return plant
        recorders, schedule = [], []
        late = spec.get("late_episodes")  # 1-based run episodes (first, last), inclusive
        if spec.get("camera") and late:
            cam = _camera_for(plant, spec["camera"])
            recorders.append(CameraRecorder(cam, (late[0] - 1) * T + 1, late[1] * T))
            store[f"camera:{role}"] = cam
        if spec.get("psd") and late:
            rec = ModeRecorder(plant, _tip_shape(plant), (late[0] - 1) * T + 1, late[1] * T)
            recorders.append(rec)
            store[f"modes:{role}"] = rec
        if spec.get("misregistration") and role in spec["misregistration"].get("roles", ("po4ao",)):
            for ep, shift in spec["misregistration"]["shifts"]:  # (0-based run episode, fraction of pitch)
                schedule.append((ep * T + 1 if ep > 0 else 0,
                                 lambda p, s=shift: p.set_misregistration(s, 0.0, 0.0)))
        if not recorders and not schedule:
            return plant
        store[f"plant:{role}"] = plant
        return InstrumentedPlant(plant, schedule, recorders)

    return wrap


def _cell_po4ao(spec: dict, out: Path, log) -> dict:
    import copy

    from ..runs import RunDir
    from .main import run_job

    cfg = copy.deepcopy(spec["cfg"])
    if spec.get("gain_from"):  # the integrator gain tuned by another cell (misregistration: the centred tuning)
        gain = json.loads((Path(spec["gain_from"]) / "cell.json").read_text())["summary"]["integrator_gain"]
        cfg.po4ao.integrator.gain = float(gain)
    store: dict = {}
    summary = run_job(cfg, out, pretrained=spec.get("pretrained"), progress=False, log=log,
                      overwrite=True, plant_wrapper=_instrument_factory(spec, store))
    if summary.get("interrupted"):
        raise KeyboardInterrupt
    rows = RunDir(out, create=False).read_metrics()
    ref = json.loads((out / "integrator.json").read_text())
    T = cfg.po4ao.rl.episode_length
    first = rows[0]["episode"] if rows else 0  # 0 or, from a pre-trained run, its warm-up count
    po = [{"episode": r["episode"] - first + 1, "phase": r["phase"], "mean_obs_sq": r["mean_obs_sq"],
           "cum_obs_sq": r["cum_obs_sq"], **{k: r[k] for k in ("residual_rms_nm", "strehl") if k in r},
           **({"guard_tripped": True} if r.get("guard_trip_frames") else {})} for r in rows]
    integ = [{"episode": j + 1, "phase": "integrator", "mean_obs_sq": m, "cum_obs_sq": c}
             for j, (m, c) in enumerate(zip(ref["mean_obs_sq"], ref["cum_obs_sq"]))]
    for key in ("residual_rms_nm", "strehl"):
        for j, v in enumerate(ref.get(key, [])):
            integ[j][key] = v
    result = {"summary": summary, "controllers": {"po4ao": po, "integrator": integ}, "episode_length": T,
              "warmup_episodes": 0 if spec.get("pretrained") else cfg.po4ao.rl.warmup_episodes}
    scan = out / "gain_scan.json"
    if scan.exists():
        result["gain_scan"] = json.loads(scan.read_text())
    late = spec.get("late_episodes")
    fits = {}
    for role, label in (("integrator", "integrator"), ("po4ao", "po4ao")):
        cam = store.get(f"camera:{role}")
        if cam is not None and cam.sampled:
            fits[label] = _save_psf(cam, Path(spec["psf_dir"]) / f"{spec['name']}-{label}.fits", spec,
                                    label, tuple(late))
    if fits:
        result["fits"] = fits
    if spec.get("psd"):
        psd = {}
        f0 = spec["psd"].get("line_hz")
        for role in ("integrator", "po4ao"):
            rec = store.get(f"modes:{role}")
            if rec is not None and len(rec.residual) >= 16:
                psd[role] = _psd_summary(rec, cfg.scenario.loop.frame_rate_hz, f0)
                np.savez(out / f"tip-{role}.npz", residual_nm=np.array(rec.residual),
                         disturbance_nm=np.array(rec.disturbance))
        result["psd"] = psd
    return result


def _scan_gain(sc, pc, seed: int, out: Path, recalibrated: bool = False) -> float:
    """The best integrator gain on ``sc`` (as run_job finds it: batched, identical turbulence, same frames)."""
    from ..backends import make_plant
    from .gain_scan import gain_scan

    def make(b):
        p = make_plant(sc, "embedded", batch=b, device=pc.device.inference, identical_batch=True)
        if recalibrated:
            p.recalibrate()
        return p

    scan = gain_scan(make, frames=pc.integrator.scan_frames, seed=seed, leak=pc.integrator.leak)
    if not math.isfinite(min(scan.residual_var)):
        raise RuntimeError(f"gain scan on {sc.name}: no gain closes the loop")
    (out / "gain_scan.json").write_text(json.dumps(
        {"gains": scan.gains, "residual_var": [v if math.isfinite(v) else None for v in scan.residual_var],
         "best_gain": scan.best_gain, "seed": seed, "frames": pc.integrator.scan_frames,
         "misregistration_pitch": sc.dm.shift_x_pitch, "recalibrated": recalibrated}))
    return float(scan.best_gain)


def _cell_integrator(spec: dict, out: Path, log) -> dict:
    """An integrator alone, episode by episode in one continuous loop (see the module docstring)."""
    import copy

    from ..backends import make_plant
    from ..config import to_toml
    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop

    cfg = spec["cfg"]
    sc, pc = cfg.scenario, cfg.po4ao
    T = pc.rl.episode_length
    n_ep = int(spec["episodes"])
    seed = cfg.run.seed
    (out / "config.toml").write_text(to_toml(cfg, header=f"po4ao experiment cell {spec['name']} (integrator)"))
    shifts = dict(spec.get("misregistration", {}).get("shifts", []))  # run episode -> fraction of pitch
    recal = bool(spec.get("recalibrate"))
    gain = spec.get("gain")
    tuned = {}
    if gain is None:
        gain = _scan_gain(spec.get("scan_scenario") or sc, pc, seed, out)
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
            if recal:
                t0 = time.perf_counter()
                plant.recalibrate()
                sc_s = copy.deepcopy(sc)
                sc_s.dm.shift_x_pitch = s
                scan_dir = out / f"scan-shift{s:.4f}"
                scan_dir.mkdir(exist_ok=True)
                gain = _scan_gain(sc_s, pc, seed, scan_dir, recalibrated=True)
                tuned[s] = gain
                ctrl = IntegratorController(float(gain))
                log(f"episode {j + 1}: DM shifted to {s:.3f} pitch, re-calibrated, re-tuned gain {gain:.3g} "
                    f"({time.perf_counter() - t0:.1f} s)")
            else:
                log(f"episode {j + 1}: DM shifted to {s:.3f} pitch (calibration unchanged)")
        res = loop.run(ctrl, T)
        row = episode_rows(res.obs_sq[:, 0], T, None if res.residual_rms_nm is None else res.residual_rms_nm[:, 0],
                           None if res.strehl is None else res.strehl[:, 0])[0]
        if res.open_loop_rms_nm is not None:
            row["open_loop_rms_nm"] = float(res.open_loop_rms_nm[:, 0].double().pow(2).mean().sqrt())
        row.update(episode=j + 1, phase=spec.get("controller", "integrator"), gain=float(gain),
                   misregistration_pitch=plant.misregistration[0])
        rows.append(row)
        with metrics_path.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
    return {"controllers": {spec.get("controller", "integrator"): rows}, "episode_length": T,
            "summary": {"integrator_gain": tuned.get(0.0, float(spec["gain"]) if spec.get("gain") is not None
                                                     else None),
                        "gains_by_shift": {f"{k:g}": v for k, v in tuned.items()}}}


def _cell_references(spec: dict, out: Path, log) -> dict:
    from ..backends import make_plant
    from ..sim.camera import bench_limit, open_loop

    cfg = spec["cfg"]
    plant = make_plant(cfg.scenario, "embedded", batch=1, device=cfg.po4ao.device.inference)
    kw = dict(coronagraph=spec["camera"].get("coronagraph", "lyot"))
    cam = _camera_for(plant, spec["camera"])
    field = cam.field_lambda_over_d
    bench = bench_limit(plant, field_lambda_over_d=field, **kw)
    ol = open_loop(plant, int(spec["frames"]), seed=cfg.run.seed, every=spec["camera"].get("every", 1),
                   field_lambda_over_d=field, **kw)
    psf = Path(spec["psf_dir"])
    return {"fits": {"bench_limit": _save_psf(bench, psf / f"{spec['name']}-bench-limit.fits", spec,
                                              "flat DM, no turbulence", None),
                     "open_loop": _save_psf(ol, psf / f"{spec['name']}-open-loop.fits", spec,
                                            "open loop (flat DM)", None)},
            "summary": {"frames": int(spec["frames"]), "system": plant.describe()}}


_KINDS = {"po4ao": _cell_po4ao, "integrator": _cell_integrator, "references": _cell_references}


def run_cell(spec: dict) -> dict:
    """Run one cell from its spec; writes ``cell.json`` in its directory and returns the result.

    The spec (a picklable dict) names its ``kind`` (``po4ao``, ``integrator``, ``references``),
    ``name``, ``dir``, ``cfg`` (a :class:`~po4ao.jobs.main.RunConfig`) and the kind's settings.
    """
    from ..runs import atomic_write_text, json_safe

    out = Path(spec["dir"])
    out.mkdir(parents=True, exist_ok=True)
    Path(spec["psf_dir"]).mkdir(parents=True, exist_ok=True)
    threads = spec["cfg"].po4ao.device.threads
    if threads:
        torch.set_num_threads(threads)
    log = _log_for(spec["name"])
    t0 = time.perf_counter()
    result = _KINDS[spec["kind"]](spec, out, log)
    result.update(name=spec["name"], kind=spec["kind"], key=spec["key"], seed=spec["seed"],
                  params=spec.get("params", {}), wall_s=time.perf_counter() - t0, dir=str(out))
    atomic_write_text(out / "cell.json", json.dumps(json_safe(result)))
    log(f"done in {result['wall_s']:.1f} s")
    return json_safe(result)
