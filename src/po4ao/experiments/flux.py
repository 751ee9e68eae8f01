"""``po4ao experiment flux``: the paper's low-flux experiment (Figs. 7-8).

The faint source (``ghost-like-faint``, S/N ~ 2), one extra frame, 140 episodes with the
warm-up: the learning curve with the noise floor (the same loop with the turbulence off, open
and closed with the best-gain integrator; Fig. 7), PSFs and contrast (Fig. 8).
"""

from __future__ import annotations

from pathlib import Path

from . import plots
from .delay import contrast_row, reference_curves
from .instruments import read_fits
from .protocol import Experiment, Plan
from .rows import Claims, last_fraction, rms_last, verdict
from .tables import (
    COMPARISON_COLUMNS,
    COMPARISON_KEYS,
    mean,
    pm,
    results_md,
    seeds_label,
)

__all__ = ["Flux"]

PAPER_EPISODES = 140
"""The paper's run, warm-up included."""


class Flux(Experiment):
    name = "flux"
    scenario = "ghost-like-faint"
    takes = ("extra_delay", "late_episodes", "camera_every", "heldout_frames")
    smoke_episodes = 6
    heldout = True
    section = 'Experiments, subsection "Low flux experiment", Figs. 7-8'
    quotes = (
        (
            "snr",
            "we set the light source such that the flux was around 6000 camera counts/frame, while the "
            "detector noise was around 3000 camera counts/frame(S/N ≈ 2)",
            2.0,
        ),
        (
            "episodes",
            "we fixed the additional control delay to 1 frame, resulting in a typical overall delay "
            "of slightly over two frames, and ran the algorithm for 140 episodes, including the "
            "warm-up",
            140,
        ),
        (
            "floor",
            "The cumulative loss here is dominated by photon and sensor noise; hence, we plotted the "
            "cumulative reward when turbulence is not played. It represents the absolute lower limit for "
            "the performance.",
            None,
        ),
        ("dark_hole", "PO4AO considerably reduces the photon flux inside the control radius.", None),
    )

    def episodes(self, pc, warmup: int) -> int:
        return max(1, PAPER_EPISODES - warmup)

    def plan(self, p: Plan) -> None:
        o = p.opts
        extra = 1 if o.extra_delay is None else o.extra_delay
        late = p.late(6)
        p.meta.update(extra_delay=extra, late_episodes=list(late), heldout_frames=p.heldout)
        for s in o.seeds:
            sc = p.scenario(extra)
            p.cell(
                "po4ao",
                f"faint-seed{s}",
                p.run_config(sc, s, p.heldout),
                s,
                {"extra_delay": extra, "total_delay": sc.loop.total_delay},
                camera=p.camera,
                late_episodes=late,
            )
            quiet = p.scenario(extra, ["atmosphere.enabled=false"])
            p.cell(
                "integrator",
                f"floor-open-loop-seed{s}",
                p.run_config(quiet, s, 0),
                s,
                {"turbulence": False, "loop": "open"},
                episodes=p.W + p.E,
                gain=0.0,
                controller="open loop",
            )
            p.cell(
                "integrator",
                f"floor-integrator-seed{s}",
                p.run_config(quiet, s, 0),
                s,
                {"turbulence": False, "loop": "closed"},
                episodes=p.W + p.E,
                scan_scenario=sc,
                controller="integrator",
            )
            p.cell(
                "references",
                f"references-seed{s}",
                p.run_config(sc, s, 0),
                s,
                {},
                camera=p.camera,
                frames=(late[1] - late[0] + 1) * p.T,
            )

    def report(self, meta, cells, results, out: Path) -> dict:
        figs = out / "figures"
        T = meta["episode_length"]
        s0 = meta["training_seeds"][0]
        rows, figures = [], {}
        floors = {}
        for c in cells:
            r = results[c.name]
            if c.kind == "po4ao":
                row = contrast_row(c, r)
                # the controller label sits after the scores (the CSV's column order)
                cg = {k: row.pop(k) for k in ("contrast_gain", "contrast_gain_mean") if k in row}
                row["controller"] = "PO4AO vs integrator (turbulence on)"
                row.update(cg)
                rows.append(row)
            elif c.kind == "integrator":
                ((ctrl, eps),) = r.controllers.items()
                floors[(c.seed, c.params["loop"])] = eps
                rows.append(
                    {
                        "cell": c.name,
                        "seed": c.seed,
                        "controller": f"{ctrl}, turbulence off",
                        "integrator_gain": r.summary.get("integrator_gain"),
                        "integrator_residual": last_fraction([e.mean_obs_sq for e in eps]),
                        "integrator_rms_nm": rms_last([e.residual_rms_nm for e in eps]),
                    }
                )
        po_cell = next(c for c in cells if c.kind == "po4ao" and c.seed == s0)
        r = results[po_cell.name]
        fl = []
        seeds = meta["training_seeds"]
        for loop, label, ls in (
            ("open", "turbulence off, loop open (the paper's floor)", "--"),
            ("closed", "turbulence off, integrator closed", ":"),
        ):
            vals = [[e.cum_obs_sq for e in floors[(s, loop)]] for s in seeds if (s, loop) in floors]
            if vals:
                fl.append({"label": label, "color": "tab:green", "ls": ls, "values": vals})
        po_cells = [results[c.name] for c in cells if c.kind == "po4ao"]
        figures["fig7"] = str(
            plots.learning_curves(
                [
                    {
                        "title": f"{meta['scenario']}, extra delay {meta['extra_delay']}",
                        "warmup": r.warmup_episodes,
                        "po4ao": [[x.cum_obs_sq for x in q.episodes("po4ao")] for q in po_cells],
                        "integrator": [[x.cum_obs_sq for x in q.episodes("integrator")] for q in po_cells],
                    }
                ],
                figs / "fig7_learning_curve.png",
                f"low flux ({seeds_label(seeds)})",
                T,
                floor=fl,
            )
        )
        late = meta["late_episodes"]
        ref = results.get(f"references-seed{s0}")
        fits = r.fits or {}
        if fits.get("po4ao"):
            h = read_fits(fits["po4ao"])["header"]
            figures["fig8"] = str(
                plots.psf_grid(
                    [[read_fits(fits["integrator"])["psf"], read_fits(fits["po4ao"])["psf"]]],
                    [""],
                    ["integrator", "PO4AO"],
                    figs / "fig8_psfs.png",
                    float(h["SAMPLING"]),
                    float(h.get("CTRLRAD", 0)) or None,
                    f"low flux, Lyot coronagraph, episodes {late[0]}-{late[1]}",
                )
            )
            curves = []
            for key, color, label in (
                ("integrator", plots.INTEGRATOR_COLOR, "integrator"),
                ("po4ao", plots.PO4AO_COLOR, "PO4AO"),
            ):
                d = read_fits(fits[key])
                curves.append({"radius": d["radius"], "contrast": d["contrast"][0], "color": color, "label": label})
            curves += reference_curves((ref.fits or {}) if ref is not None else {})
            figures["fig8_contrast"] = str(
                plots.contrast_curves(
                    curves, figs / "fig8_contrast.png", float(h.get("CTRLRAD", 0)) or None, "low flux: contrast"
                )
            )
        system = ref.summary.get("system", {}) if ref is not None else {}
        po_row = next(x for x in rows if x["cell"] == po_cell.name)
        open_floor = last_fraction([e.mean_obs_sq for e in floors.get((s0, "open"), [])])
        ours = {
            "snr": f"{system.get('snr_per_subap', float('nan')):.2g} per subaperture "
            f"({system.get('photons_per_subap', float('nan')):.3g} photons)"
            if system
            else "n/a",
            "episodes": f"{meta['warmup_episodes'] + meta['episodes']} (extra delay {meta['extra_delay']})",
            "floor": (
                f"PO4AO ‖o‖² = {po_row['po4ao_residual'] / open_floor:.2f} x the open-loop noise floor, "
                f"integrator {po_row['integrator_residual'] / open_floor:.2f} x"
            )
            if open_floor
            else "n/a",
            "dark_hole": (
                f"dark-hole intensity integrator ÷ PO4AO {po_row['contrast_gain_mean']:.2f}"
                if po_row.get("contrast_gain_mean")
                else "n/a"
            ),
        }
        cols = [
            ("cell", "cell", "{}"),
            ("seed", "seed", "{}"),
            ("controller", "controller", "{}"),
            *COMPARISON_COLUMNS,
            ("dark-hole gain", "contrast_gain_mean", "{:.2f}"),
        ]
        note = (
            "Floor cells: the same loop with the turbulence off (noise only), for as many episodes; their "
            "‖o‖² is in the integrator column."
        )
        md, over = results_md(self, meta, rows, cols, ["controller"], COMPARISON_KEYS, len(seeds), [note], ours)
        return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "system": system, "over_seeds": over}

    def claims(self, f: dict) -> Claims:
        out = Claims()
        po = [r for r in f["rows"] if r.get("ratio") is not None]
        m = mean([r["ratio"] for r in po])
        out.add(
            "flux",
            "PO4AO ahead at S/N ≈ 2, one extra frame",
            "yes (Fig. 7)",
            pm([r["ratio"] for r in po]),
            verdict(None if m is None else m > 1),
        )
        out.add(
            "flux",
            "the noise floor (turbulence off) as the lower limit",
            "the absolute lower limit",
            f["ours"].get("floor", "n/a"),
            "n/a (compare)",
        )
        g = mean([r.get("contrast_gain_mean") for r in po])
        out.add(
            "flux",
            "PO4AO darkens the control radius",
            "considerably (Fig. 8)",
            pm([r.get("contrast_gain_mean") for r in po]),
            verdict(None if g is None else g > 1),
        )
        if po:
            out.ratio.append((f"flux +{po[0].get('extra_delay')}", [r["ratio"] for r in po]))
            out.contrast.append((f"flux +{po[0].get('extra_delay')}", [r.get("contrast_gain_mean") for r in po]))
        return out
