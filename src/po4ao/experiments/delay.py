"""``po4ao experiment delay``: the paper's time-delay experiment (Figs. 4-6).

Extra delay 0, 1, 2 frames, the same PO4AO hyper-parameters, each against its own best-gain
integrator: learning curves (Fig. 4), science-camera PSFs with a Lyot coronagraph over a late
episode range (Fig. 5), contrast curves with the bench limit and the open loop (Fig. 6).
"""

from __future__ import annotations

from pathlib import Path

from . import plots
from .instruments import dark_hole_ratio, read_fits
from .protocol import Experiment, Plan, check
from .rows import Claims, compare_to_integrator, verdict
from .tables import (
    COMPARISON_COLUMNS,
    COMPARISON_KEYS,
    by,
    fmt,
    mean,
    pm,
    results_md,
    seeds_label,
)

__all__ = ["Delay", "contrast_row"]


def contrast_row(c, r) -> dict:
    """A PO4AO cell's table row (:func:`~po4ao.experiments.rows.compare_to_integrator`) with its dark-hole
    contrast gain (integrator ÷ PO4AO, :func:`~po4ao.experiments.instruments.dark_hole_ratio`) where it imaged."""
    row = compare_to_integrator(c, r).table_row()
    fits = r.fits or {}
    if fits.get("integrator") and fits.get("po4ao"):
        row["contrast_gain"] = dark_hole_ratio(fits["integrator"], fits["po4ao"])
        row["contrast_gain_mean"] = (row["contrast_gain"] or {}).get("mean")
    return row


def reference_curves(ref_fits: dict) -> list[dict]:
    """Fig. 6's black curves: the bench limit (flat DM, no turbulence) and the open loop."""
    curves = []
    for key, ls, color, label in (
        ("bench_limit", "-", "0.55", "flat DM, no turbulence"),
        ("open_loop", "--", "k", "open loop"),
    ):
        if key in ref_fits:
            d = read_fits(ref_fits[key])
            curves.append(
                {
                    "radius": d["radius"],
                    "contrast": d["contrast"][0],
                    "color": color,
                    "ls": ls,
                    "label": label,
                    "lw": 1.0,
                }
            )
    return curves


class Delay(Experiment):
    name = "delay"
    scenario = "ghost-like"
    takes = ("delays", "late_episodes", "camera_every", "heldout_frames")
    smoke_episodes = 3
    heldout = True
    section = 'Experiments, subsection "Time delay experiment" (sec:delay), Figs. 4-6'
    quotes = (
        (
            "ratio",
            "Converged PO4AO provides around a factor of 3 improvement in reconstructed wavefront "
            "variance for all delays.",
            3.0,
        ),
        (
            "frames_to_beat_integrator",
            "For time delays, PO4AO outperforms the integrator after the warm-up "
            "of 20 episodes (10k frames), and the performance converges at around 80 "
            "episodes (40k frames).",
            10000,
        ),
        (
            "contrast_gain",
            "We observe a factor of 1.5 - 3 improvement in contrast (depending on angular separation and time delay).",
            [1.5, 3.0],
        ),
        (
            "exposure",
            "the long exposure (~8 sec) science camera images of the integrator and converged PO4AO "
            "after the first 80 episodes",
            8.0,
        ),
    )

    def plan(self, p: Plan) -> None:
        o = p.opts
        delays = o.delays if o.delays is not None else [0, 1, 2]
        check(
            bool(delays) and all(0 <= d <= 100 for d in delays),
            "delays",
            f"extra delays in 0..100 frames expected, got {delays}",
        )
        check(len(set(delays)) == len(delays), "delays", f"repeats a delay: {delays}")
        late = p.late(6)
        p.meta.update(delays=list(delays), late_episodes=list(late), heldout_frames=p.heldout)
        for s in o.seeds:
            for d in delays:
                sc = p.scenario(d)
                p.cell(
                    "po4ao",
                    f"delay{d}-seed{s}",
                    p.run_config(sc, s, p.heldout),
                    s,
                    {"extra_delay": d, "total_delay": sc.loop.total_delay},
                    camera=p.camera,
                    late_episodes=late,
                )
            p.cell(
                "references",
                f"references-seed{s}",
                p.run_config(p.scenario(0), s, 0),
                s,
                {},
                camera=p.camera,
                frames=(late[1] - late[0] + 1) * p.T,
            )

    def report(self, meta, cells, results, out: Path) -> dict:
        figs = out / "figures"
        T = meta["episode_length"]
        s0 = meta["training_seeds"][0]
        rows, panels = [], {}
        for c in cells:
            if c.kind != "po4ao":
                continue
            r = results[c.name]
            row = contrast_row(c, r)
            rows.append(row)
            d = c.params["extra_delay"]
            if d not in panels:
                panels[d] = {
                    "title": f"extra delay {d} frame(s) (total {c.params['total_delay']}), integrator gain "
                    + ("{:.2f}".format(row["integrator_gain"]) if c.seed == s0 else "per seed"),
                    "po4ao": [],
                    "integrator": [],
                    "warmup": r.warmup_episodes,
                }
            panels[d]["po4ao"].append([x.cum_obs_sq for x in r.episodes("po4ao")])
            panels[d]["integrator"].append([x.cum_obs_sq for x in r.episodes("integrator")])
        seeds = meta["training_seeds"]
        fig4 = plots.learning_curves(
            list(panels.values()),
            figs / "fig4_learning_curves.png",
            f"{meta['scenario']}: time delay ({seeds_label(seeds)})",
            T,
        )
        mine = [x for x in rows if x["seed"] == s0]
        ref_cell = results.get(f"references-seed{s0}")
        ref = (ref_cell.fits or {}) if ref_cell is not None else {}
        late = meta["late_episodes"]
        figures = {"fig4": str(fig4)}
        if all(x.get("fits", {}).get("po4ao") for x in mine) and mine:
            imgs = [
                [read_fits(x["fits"]["integrator"])["psf"] for x in mine],
                [read_fits(x["fits"]["po4ao"])["psf"] for x in mine],
            ]
            h = read_fits(mine[0]["fits"]["po4ao"])["header"]
            figures["fig5"] = str(
                plots.psf_grid(
                    imgs,
                    ["integrator", "PO4AO"],
                    [f"extra delay {x['extra_delay']}" for x in mine],
                    figs / "fig5_psf_grid.png",
                    float(h["SAMPLING"]),
                    float(h.get("CTRLRAD", 0)) or None,
                    f"Lyot coronagraph, episodes {late[0]}-{late[1]}, {h.get('WAVELEN'):g} nm",
                )
            )
            curves = []  # one panel per delay (controller = colour), the references in each
            for x in mine:
                same = [y for y in rows if y["extra_delay"] == x["extra_delay"] and y.get("fits", {}).get("po4ao")]
                for key, color, label in (
                    ("integrator", plots.INTEGRATOR_COLOR, "integrator (best gain)"),
                    ("po4ao", plots.PO4AO_COLOR, "PO4AO"),
                ):
                    ds = [read_fits(y["fits"][key]) for y in same]
                    curves.append(
                        {
                            "radius": ds[0]["radius"],
                            "contrast": [d["contrast"][0] for d in ds],
                            "color": color,
                            "label": label,
                            "group": f"extra delay {x['extra_delay']} (total {x['total_delay']})",
                        }
                    )
            curves += reference_curves(ref)
            figures["fig6"] = str(
                plots.contrast_curves(
                    curves,
                    figs / "fig6_contrast.png",
                    float(h.get("CTRLRAD", 0)) or None,
                    f"{meta['scenario']}: contrast, episodes {late[0]}-{late[1]}",
                )
            )
        cols = [
            ("cell", "cell", "{}"),
            ("extra delay", "extra_delay", "{}"),
            ("total delay", "total_delay", "{}"),
            ("seed", "seed", "{}"),
            *COMPARISON_COLUMNS,
            ("contrast gain (dark hole)", "contrast_gain_mean", "{:.2f}"),
            ("frames to beat integrator", "frames_to_beat_integrator", "{}"),
        ]
        ratios = [x["ratio"] for x in rows if x.get("ratio") is not None]
        cg = [x["contrast_gain"] for x in rows if x.get("contrast_gain")]
        by_delay = by(rows, "extra_delay")
        ours = {
            "ratio": ", ".join(f"{pm([y.get('ratio') for y in g])} (delay +{d})" for d, g in by_delay.items()),
            "frames_to_beat_integrator": ", ".join(
                f"{fmt(x['frames_to_beat_integrator'], '{}')} (+{x['extra_delay']})" for x in mine
            ),
            "contrast_gain": (
                f"{min(g['min'] for g in cg):.2f} - {max(g['max'] for g in cg):.2f} over "
                "annuli, mean "
                + ", ".join(f"{pm([y.get('contrast_gain_mean') for y in g])} (+{d})" for d, g in by_delay.items())
            )
            if cg
            else "n/a",
            "exposure": f"{(late[1] - late[0] + 1) * T} frames (episodes {late[0]}-{late[1]})",
        }
        note = (
            "Ratio: integrator ÷ PO4AO mean ‖o‖² per frame (> 1: PO4AO better). Contrast gain: integrator ÷ "
            "PO4AO azimuthal contrast between the mask edge + 1 λ/D and the DM control radius."
        )
        md, over = results_md(self, meta, rows, cols, ["extra_delay"], COMPARISON_KEYS, len(seeds), [note], ours)
        return {
            "rows": rows,
            "figures": figures,
            "ours": ours,
            "markdown": md,
            "over_seeds": over,
            "gain_by_delay": {str(x["extra_delay"]): x["integrator_gain"] for x in mine},
            "mean_ratio": sum(ratios) / len(ratios) if ratios else None,
        }

    def claims(self, d: dict) -> Claims:
        out = Claims()
        rows = [r for r in d["rows"] if r.get("extra_delay") is not None]
        groups = by(rows, "extra_delay")
        means = {k: mean([r.get("ratio") for r in g]) for k, g in groups.items()}
        ahead = all(m is not None and m > 1 for m in means.values()) if means else None
        out.add(
            "delay",
            "PO4AO ahead of its own best-gain integrator at every delay",
            "yes (all three delays)",
            ", ".join(f"+{k}: {pm([r.get('ratio') for r in g])}" for k, g in groups.items()),
            verdict(ahead),
        )
        near = all(m is not None and 2.0 <= m <= 4.0 for m in means.values()) if means else None
        out.add(
            "delay",
            "residual variance ratio integrator ÷ PO4AO, converged",
            "~3 at all delays",
            ", ".join(f"+{k}: {fmt(m, '{:.2f}')}" for k, m in means.items()),
            verdict(near) + " (2-4)",
        )
        cgm = {k: mean([r.get("contrast_gain_mean") for r in g]) for k, g in groups.items()}
        in_band = all(m is not None and 1.5 <= m <= 3.0 for m in cgm.values()) if cgm else None
        out.add(
            "delay",
            "coronagraphic contrast gain in the control radius",
            "1.5-3 (separation and delay)",
            ", ".join(f"+{k}: {pm([r.get('contrast_gain_mean') for r in g])}" for k, g in groups.items()),
            verdict(in_band)
            + "; better at every delay: "
            + verdict(all(m is not None and m > 1 for m in cgm.values()) if cgm else None),
        )
        out.add(
            "delay",
            "frames until PO4AO beats the integrator",
            "~10 000 (after the 20-episode warm-up)",
            ", ".join(
                f"+{k}: {fmt(mean([r.get('frames_to_beat_integrator') for r in g]), '{:.0f}')}"
                for k, g in groups.items()
            ),
            "n/a (compare)",
        )
        for k, g in groups.items():
            out.ratio.append((f"delay +{k}", [r.get("ratio") for r in g]))
            out.contrast.append((f"delay +{k}", [r.get("contrast_gain_mean") for r in g]))
        return out
