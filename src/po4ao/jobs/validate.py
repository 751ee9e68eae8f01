"""``po4ao validate-sim``: cross-validation of the embedded simulator against OOPAO.

For matched cases (total delay 1/2/3 frames, bright and faint flux, misregistration
0 and 0.2 pitch, wind x0.5 and x1) both backends run the best-gain leaky integrator
(a gain scan on each backend that minimises the true residual RMS, then a longer
closed loop with the best gain, another seed) and the
residual RMS (nm, piston-removed OPD over the pupil) of each is reported with the
ratio OOPAO / embedded.  The cases vary one parameter at a time around the scenario's
baseline (delay 1, bright, centred DM, wind x1).

Shack-Hartmann cases are expected within ±20 %; pyramid cases (OOPAO only; compared
with the embedded Shack-Hartmann of the same case) should show the same trends, see
docs/validation.md for why they differ (optical gain, aliasing).

``--reduced`` runs a small case set on the ``tiny`` scenario (CI, under a minute; the
pyramid there uses 4 pupil pixels per subaperture).
"""

from __future__ import annotations

import sys
import time

__all__ = ["CASES", "REDUCED_CASES", "VALIDATION_GAINS", "tuned_integrator", "validate_sim"]

CASES = (
    ("baseline", []),
    ("delay2", ["loop.extra_delay_frames=1"]),
    ("delay3", ["loop.extra_delay_frames=2"]),
    ("faint", ["wfs.photons_per_frame=6000.0", "wfs.read_noise_e=1.0"]),
    ("misreg0.2", ["dm.shift_x_pitch=0.2"]),
    ("wind0.5", ["atmosphere.wind_scale=0.5"]),
)
"""(name, scenario overrides): one parameter varied at a time around the baseline."""

REDUCED_CASES = ("baseline", "delay3", "faint", "misreg0.2", "wind0.5")
"""Case names of ``--reduced`` (Shack-Hartmann; the pyramid runs the baseline only)."""

VALIDATION_GAINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2, 1.5, 1.8)
"""Coarse gain grid of the scans (refined by ±0.05 around the best), the same on both backends."""


def tuned_integrator(
    scenario, backend: str, frames: int, scan_frames: int, seed: int = 0, gains=VALIDATION_GAINS, leak: float = 0.99
) -> dict:
    """Gain scan on ``backend`` (grid, then ±0.05 around the best) on the *true* residual RMS,
    and a ``frames``-frame run with the best gain on the next seed.

    The true residual (the plant's ``residual_rms_nm``) is the criterion, not the measured
    ‖o‖²: a diverged loop saturates a diffractive Shack-Hartmann (spots leave the
    subaperture field) and then reports small slopes.  OOPAO plants are built once and
    reused for every gain (each run starts with ``reset``).
    """
    from ..backends import make_plant
    from ..control.integrator import IntegratorController
    from ..loop import run_loop
    from .gain_scan import gain_scan, score_true_residual

    cache = {}
    batched = backend == "embedded"

    def make(b):
        if batched:
            return make_plant(scenario, backend, batch=b, identical_batch=True)
        if "p" not in cache:
            cache["p"] = make_plant(scenario, backend, batch=1)
        return cache["p"]

    t0 = time.perf_counter()
    scan = gain_scan(make, gains, scan_frames, seed=seed, leak=leak, score=score_true_residual)
    best = scan.best_gain
    plant = make(1) if not batched else make_plant(scenario, backend, batch=1)
    res = run_loop(plant, IntegratorController(best), frames, seed=seed + 1, leak=leak)
    s = res.summary()
    return {
        "gain": best,
        "residual_rms_nm": s["residual_rms_nm"],
        "open_loop_rms_nm": s["open_loop_rms_nm"],
        "strehl": s["strehl"],
        "residual_var": s["residual_var"],
        "frames_per_s": frames / res.wall_s,
        "scan": {str(g): v for g, v in zip(scan.gains, scan.residual_var)},
        "wall_s": time.perf_counter() - t0,
    }


def validate_sim(
    scenario_name: str = "ghost-like",
    reduced: bool = False,
    frames: int | None = None,
    scan_frames: int | None = None,
    wfs: str = "both",
    seed: int = 0,
    overrides=None,
    cases: list[str] | None = None,
    log=sys.stderr,
) -> dict:
    """Run the validation cases; returns the JSON summary (see the module docstring)."""
    from ..sim.scenarios import get_scenario
    from .bench_sim import machine_info

    frames = frames or (600 if reduced else 500)
    scan_frames = scan_frames or (200 if reduced else 150)
    names = list(cases) if cases else (list(REDUCED_CASES) if reduced else [n for n, _ in CASES])
    table = dict(CASES)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown validation case(s) {unknown} (known: {', '.join(table)})")
    kinds = {"both": ["shack-hartmann", "pyramid"], "sh": ["shack-hartmann"], "pyramid": ["pyramid"]}[wfs]
    t0 = time.perf_counter()
    out_cases = []
    embedded_cache = {}
    for kind in kinds:
        for name in names:
            if kind == "pyramid" and reduced and name != "baseline":
                continue
            ov = list(overrides or []) + table[name]
            sc = get_scenario(scenario_name, ov)
            if name not in embedded_cache:
                embedded_cache[name] = tuned_integrator(sc, "embedded", frames, scan_frames, seed)
            emb = embedded_cache[name]
            extra = [f"wfs.kind={kind}"]
            if kind == "pyramid" and reduced:
                # 2 px per subaperture on tiny's 7-subaperture pupil (14 px) can lose lock at high gain
                extra.append("wfs.pyramid_px_per_subap=4")
            sc_o = get_scenario(scenario_name, ov + extra)
            oo = tuned_integrator(sc_o, "oopao", frames, scan_frames, seed)
            ratio = oo["residual_rms_nm"] / emb["residual_rms_nm"]
            row = {
                "case": name,
                "wfs": kind,
                "overrides": table[name],
                "total_delay_frames": sc.loop.total_delay,
                "embedded": emb,
                "oopao": oo,
                "ratio": ratio,
                "within_20pct": bool(abs(ratio - 1) <= 0.2) if kind == "shack-hartmann" else None,
            }
            out_cases.append(row)
            print(
                f"{kind:>14} {name:>10}: embedded {emb['residual_rms_nm']:7.1f} nm (g {emb['gain']:.2f}, "
                f"OL {emb['open_loop_rms_nm']:.0f})  oopao {oo['residual_rms_nm']:7.1f} nm (g {oo['gain']:.2f}, "
                f"OL {oo['open_loop_rms_nm']:.0f})  ratio {ratio:.3f}  [{oo['wall_s']:.0f} s]",
                file=log,
                flush=True,
            )
    sh = [c for c in out_cases if c["wfs"] == "shack-hartmann"]
    return {
        "scenario": scenario_name,
        "reduced": reduced,
        "frames": frames,
        "scan_frames": scan_frames,
        "seed": seed,
        "gains": list(VALIDATION_GAINS),
        "cases": out_cases,
        "sh_all_within_20pct": all(c["within_20pct"] for c in sh) if sh else None,
        "wall_s": time.perf_counter() - t0,
        **machine_info(),
    }
