"""The integrator gain scan: the best-gain baseline for one exact case, and that baseline's reference run."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..control.integrator import IntegratorController
from ..loop import ControlLoop, LoopResult, plant_clock, run_loop, settle_frames

__all__ = [
    "DEFAULT_GAINS",
    "GainScanResult",
    "NoSignalError",
    "check_signal",
    "gain_scan",
    "best_gain_scan",
    "scan_record",
    "loop_closed",
    "score_obs_sq",
    "score_true_residual",
    "integrator_reference",
]

DEFAULT_GAINS = tuple(round(g, 2) for g in np.arange(0.1, 1.91, 0.1))
"""Coarse grid of the gain scan; refined by ±0.05 around the best value."""


@dataclass
class GainScanResult:
    """Outcome of :func:`gain_scan`."""

    best_gain: float
    gains: list[float]
    residual_var: list[float]
    """The score of each gain (by default mean ‖o‖² per frame after settling)."""


def loop_closed(res: LoopResult) -> list[bool]:
    """Per system: did the loop close?

    With the plant's true metrics: the residual RMS after settling is below 90% of the
    open-loop RMS.  Without them: ‖o‖² after settling is finite and below the first
    frame's (the loop starts open, from a flat DM).
    """
    s0 = settle_frames(res.frames)
    if res.residual_rms_nm is not None and res.open_loop_rms_nm is not None:
        rms = res.residual_rms_nm[s0:].double().pow(2).mean(0).sqrt()
        ol = res.open_loop_rms_nm[s0:].double().pow(2).mean(0).sqrt()
        return (torch.isfinite(rms) & (rms < 0.9 * ol)).tolist()
    v = res.residual_var_per_system(s0)
    first = res.obs_sq[0].double()
    return (torch.isfinite(v) & (v < first)).tolist()


def score_obs_sq(res: LoopResult) -> list[float]:
    """Mean ‖o‖² per system after settling; a gain whose loop does not close scores ``inf``.

    When the plant reports the true residual and open-loop RMS, a gain whose residual is
    not below 90% of the open loop is scored ``inf``: a diverged loop saturates the DM,
    and a diffractive sensor (OOPAO's Shack-Hartmann at long delays) then *under*-reports
    the residual, so ‖o‖² alone can pick a diverging gain.
    """
    v = res.residual_var_per_system()
    if res.residual_rms_nm is not None and res.open_loop_rms_nm is not None:
        s0 = settle_frames(res.frames)
        rms = res.residual_rms_nm[s0:].double().pow(2).mean(0).sqrt()
        ol = res.open_loop_rms_nm[s0:].double().pow(2).mean(0).sqrt()
        v = torch.where(rms < 0.9 * ol, v, torch.full_like(v, float("inf")))
    return v.tolist()


def score_true_residual(res: LoopResult) -> list[float]:
    """Residual RMS (nm) per system after settling (the plant's ``residual_rms_nm``)."""
    if res.residual_rms_nm is None:
        raise ValueError("score_true_residual needs a plant that reports metrics()['residual_rms_nm']")
    s = settle_frames(res.frames)
    v = res.residual_rms_nm[s:].double().pow(2).mean(0).sqrt()
    return torch.where(torch.isfinite(v), v, torch.full_like(v, float("inf"))).tolist()


class NoSignalError(RuntimeError):
    """The plant's observations were all zero: there is nothing for a controller to correct or a gain to tune."""


def check_signal(res: LoopResult, plant, what: str) -> None:
    """Raise :class:`NoSignalError` when every observation of ``res`` was zero (‖o‖² = 0 on every frame)."""
    if res.frames and bool((res.obs_sq == 0).all()):
        name = getattr(plant, "name", None) or type(plant).__name__
        raise NoSignalError(
            f"the plant {name} gives no signal: its observation was zero on all {res.frames} frames "
            f"of the {what} (||o||^2 = 0), so no gain or controller can be compared; check the "
            "plant (a disturbance of amplitude 0, no flux, a sensor that is not read, or "
            "observations that are not the command change that cancels the residual)"
        )


def gain_scan(
    make_plant,
    gains=DEFAULT_GAINS,
    frames: int = 1000,
    seed: int = 0,
    leak: float = 0.99,
    refine: bool = True,
    progress=None,
    score=score_obs_sq,
    telemetry=None,
) -> GainScanResult:
    """Find the integrator gain with the lowest score for a fixed frame budget and seed.

    Parameters
    ----------
    make_plant : callable
        ``make_plant(batch) -> pipeline``; when the pipeline supports ``batch > 1`` all
        gains of one pass run side by side (same turbulence when the plant shares it
        across the batch, see :class:`po4ao.sim.AOSystem`).  A plant whose ``batch``
        differs from the request is run one gain at a time.  A free-running plant
        (``clock = "free"``, a bench) is built once and serves the refinement too.
    gains : sequence of float
        Coarse grid.
    frames : int
        Frames per gain (the first 20%, at most 200, are discarded as settling).
    leak : float
        Integrator leak (the run's ``integrator.leak``).
    refine : bool
        Also try ±0.05 around the best coarse gain.
    score : callable
        ``score(LoopResult) -> list`` of one value per system, lower is better:
        :func:`score_obs_sq` (default) or :func:`score_true_residual`.
    telemetry : Telemetry or None, or callable
        Records a scan that runs one gain at a time on a plant of the telemetry's batch (a
        bench): each gain's frames as one episode of the ``"gain_scan"`` stream (phase
        ``"gain scan"``, numbered 0, 1, ... in the order the gains ran, its index entry holding
        the ``gain``).  A callable ``telemetry(plant) -> Telemetry or None`` is called with the
        first plant built (the job starts its telemetry from it).  Gains run side by side on a
        batched plant are not recorded (the telemetry holds one system per frame).
    """

    built = []  # a free-running plant (a bench), built once: re-attaching it leaves the DM waiting

    tel = [None if callable(telemetry) else telemetry, callable(telemetry)]  # [Telemetry, not asked yet]
    n_run = [0]  # gains run one at a time so far: their episode numbers

    def evaluate(gs):
        gs = [float(g) for g in gs]
        plant = built[0] if built else make_plant(len(gs))
        if not built and plant.batch == 1 and plant_clock(plant) == "free":
            built.append(plant)
        if tel[1]:
            tel[:] = [telemetry(plant), False]

        def run(ctrl, gain=None):
            t = tel[0] if gain is not None and tel[0] is not None and tel[0].tap.batch == plant.batch else None
            if t is None:
                res = run_loop(plant, ctrl, frames, seed=seed, leak=leak, progress=progress)
            else:
                t.begin_episode(n_run[0], "gain scan", frames, 0, stream="gain_scan")  # a fresh loop: frame 0
                n_run[0] += 1
                ok = False
                try:
                    res = run_loop(plant, ctrl, frames, seed=seed, leak=leak, progress=progress, tap=t.tap)
                    ok = True
                finally:
                    t.end_episode(complete=ok, gain=gain, seed=seed)
            check_signal(res, plant, "gain scan")
            return score(res)

        if plant.batch == len(gs):
            return run(IntegratorController(torch.tensor(gs)), gs[0] if len(gs) == 1 else None)
        return [run(IntegratorController(g), g)[0] for g in gs]

    tried = dict(zip([float(g) for g in gains], evaluate(gains)))
    if refine:
        best = min(tried, key=tried.get)
        extra = [g for g in (round(best - 0.05, 3), round(best + 0.05, 3)) if g > 0 and g not in tried]
        if extra:
            tried.update(zip(extra, evaluate(extra)))
    gs = sorted(tried)
    best = min(tried, key=tried.get)
    return GainScanResult(best_gain=best, gains=gs, residual_var=[tried[g] for g in gs])


def _concat(parts: list[LoopResult]) -> LoopResult:
    """One :class:`LoopResult` of consecutive runs."""
    out = LoopResult(obs_sq=torch.cat([p.obs_sq for p in parts]), wall_s=sum(p.wall_s for p in parts))
    for k in ("residual_rms_nm", "open_loop_rms_nm", "strehl"):
        if all(getattr(p, k) is not None for p in parts):
            setattr(out, k, torch.cat([getattr(p, k) for p in parts]))
    return out


def best_gain_scan(make_plant, frames: int, seed: int, leak: float, label: str, telemetry=None) -> GainScanResult:
    """The best-gain integrator of one exact case (:func:`gain_scan`), refusing a case no gain closes.

    What the main job and the experiments' integrator cells both score against: ``make_plant(batch)``
    builds the case's plant (identical turbulence across the batch), ``label`` names it in the error;
    ``telemetry`` as :func:`gain_scan`'s.

    Raises
    ------
    RuntimeError
        Every gain diverged or left the residual >= 90% of the open loop's.
    """
    scan = gain_scan(make_plant, frames=frames, seed=seed, leak=leak, telemetry=telemetry)
    if not math.isfinite(min(scan.residual_var)):
        raise RuntimeError(
            f"gain scan on {label}: no gain of {scan.gains[0]:g}..{scan.gains[-1]:g} "
            "closes the loop (every one diverged or left the residual >= 90% of open loop); "
            "there is no integrator baseline for this case"
        )
    return scan


def scan_record(scan: GainScanResult, seed: int, frames: int, **extra) -> dict:
    """``gain_scan.json``: the gains, their scores (None for a gain that did not close), the best, and ``extra``."""
    return {
        "gains": scan.gains,
        "residual_var": [v if math.isfinite(v) else None for v in scan.residual_var],
        "best_gain": scan.best_gain,
        "seed": seed,
        "frames": frames,
        **extra,
    }


def integrator_reference(
    plant,
    gain: float,
    leak: float,
    seed: int,
    episodes: int,
    T: int,
    progress=None,
    telemetry=None,
    first_episode: int = 0,
):
    """The main job's reference: the integrator of ``gain`` on ``plant`` (reset with ``seed``), ``episodes`` x ``T``.

    Returns the per-episode cumulative and mean ‖o‖² (and the plant's residual RMS and
    Strehl where it reports them) as integrator.json holds them, and whether the loop closed.
    With ``telemetry`` (:class:`po4ao.telemetry.Telemetry`) every frame is recorded, one
    episode per ``T`` frames (stream ``"reference"``, phase ``"integrator"``, numbered from
    ``first_episode`` like PO4AO's); the loop runs episode by episode then, with the same
    frames and results (its state carries over between runs).
    """
    loop = ControlLoop(plant, leak=leak)
    loop.reset(seed)
    ctl = IntegratorController(gain)
    if telemetry is None:
        res = loop.run(ctl, episodes * T, progress=progress)
    else:
        parts = []
        for e in range(episodes):
            telemetry.begin_episode(first_episode + e, "integrator", T, loop.t, stream="reference")
            parts.append(loop.run(ctl, T, progress=progress, tap=telemetry.tap))
            telemetry.end_episode()
        res = _concat(parts)
    check_signal(res, plant, "integrator reference")
    closed = bool(loop_closed(res)[0])
    s = res.obs_sq[:, 0].double().view(episodes, T)
    out = {
        "gain": gain,
        "episodes": episodes,
        "episode_length": T,
        "cum_obs_sq": s.sum(1).tolist(),
        "mean_obs_sq": s.mean(1).tolist(),
        "fps": res.frames / res.wall_s,
    }
    if res.residual_rms_nm is not None:
        r = res.residual_rms_nm[:, 0].double().view(episodes, T)
        out["residual_rms_nm"] = r.pow(2).mean(1).sqrt().tolist()
    if res.strehl is not None:
        out["strehl"] = res.strehl[:, 0].double().view(episodes, T).mean(1).tolist()
    return out, closed
