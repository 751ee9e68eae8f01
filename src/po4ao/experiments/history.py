"""``po4ao experiment history``: the paper's vibration and MDP-formulation experiment (Figs. 9-10).

History length k = 4 ... 128 on ``ghost-like-vibration`` (+1 frame), one warm-up for all:
learning curves (Fig. 9), the temporal PSD of the tip mode for the integrator, the shortest and
the longest history (Fig. 10), and the vibration line's attenuation (dB).

The warm-up (integrator + seeded modal noise) does not depend on k, so every k cell of a seed
runs the same warm-up episodes, recomputed in each cell to keep the cells independent; the
report says whether they were identical (``shared_warmup``).
"""

from __future__ import annotations

import copy
from pathlib import Path

from . import plots
from .protocol import Experiment, Plan, check
from .rows import Claims, compare_to_integrator, verdict
from .tables import (
    by,
    fmt,
    mean,
    pm,
    results_md,
    seeds_label,
    spearman,
)

__all__ = ["History", "SMALL_HISTORY"]

SMALL_HISTORY = (4, 8, 16)
"""History lengths under ``--quick`` and ``--smoke``."""


class History(Experiment):
    name = "history"
    scenario = "ghost-like-vibration"
    takes = ("history", "extra_delay", "late_episodes", "heldout_frames")
    smoke_episodes = 3
    heldout = True
    section = 'Experiments, subsection "Vibration reduction and effect of MDP formulation" (sec:horizon), Figs. 9-10'
    quotes = (
        ("wind", "this test was run with a slower simulated wind profile (effective wind speed 26 m/s ...)", 26.0),
        (
            "trend",
            "As a general trend, the PO4AO corrections performance improves with the number of history "
            "frames considered.",
            None,
        ),
        (
            "line",
            "The spike is equally strong for the integrator, and PO4AO with four history frames, but the "
            "PO4AO with 128 history frames dampens the spike. Also, PO4AO with 32 and 64 could dampen the "
            "spike to some extent but not all the way as the PO4AO with 128 history frames.",
            None,
        ),
    )

    def plan(self, p: Plan) -> None:
        o = p.opts
        extra = 1 if o.extra_delay is None else o.extra_delay
        ks = (
            o.history
            if o.history is not None
            else (list(SMALL_HISTORY) if o.quick or o.smoke else [4, 8, 16, 32, 64, 128])
        )
        check(bool(ks) and all(k >= 1 for k in ks), "history", f"history lengths >= 1 expected, got {ks}")
        check(len(set(ks)) == len(ks), "history", f"repeats a history length: {ks}")
        check(
            max(ks) < p.T - 1,
            "history",
            f"k = {max(ks)} does not fit in an episode of {p.T} frames (k < episode length - 1; see --episode-length)",
        )
        late = p.late(10)
        sc = p.scenario(extra)
        lines = sc.vibration.lines
        f0 = float(lines[0][0]) if lines else 16.0
        p.meta.update(
            extra_delay=extra,
            history=list(ks),
            late_episodes=list(late),
            heldout_frames=p.heldout,
            vibration_line_hz=f0,
            vibration_in_scenario=bool(lines),
        )
        for s in o.seeds:
            for k in ks:
                pk = copy.deepcopy(p.pc)
                pk.mdp.n_history = k
                p.cell(
                    "po4ao",
                    f"k{k}-seed{s}",
                    p.run_config(sc, s, p.heldout, pc=pk),
                    s,
                    {"history": k, "total_delay": sc.loop.total_delay},
                    psd={"line_hz": f0},
                    late_episodes=late,
                )

    def report(self, meta, cells, results, out: Path) -> dict:
        from ..sim.scenarios import effective_wind_speed

        figs = out / "figures"
        T = meta["episode_length"]
        s0 = meta["training_seeds"][0]
        f0 = meta["vibration_line_hz"]
        rows, figures = [], {}
        mine = []
        for c in cells:
            r = results[c.name]
            row = compare_to_integrator(c, r).table_row()
            psd = r.psd or {}
            for role in ("po4ao", "integrator"):
                line = psd.get(role, {}).get("line") or {}
                row[f"{role}_line_db"] = line.get("attenuation_db")
                row[f"{role}_spike_db"] = line.get("spike_db")
                row[f"{role}_tip_rms_nm"] = psd.get(role, {}).get("rms_residual_nm")
            row.update(
                controller=f"PO4AO k = {c.params['history']}",
                obs=row["po4ao_residual"],
                rms=row["po4ao_rms_nm"],
                tip_rms=row["po4ao_tip_rms_nm"],
                line_db=row["po4ao_line_db"],
                spike_db=row["po4ao_spike_db"],
            )
            rows.append(row)
            if c.seed == s0:
                mine.append((c, r, row))
        # one warm-up for every k: the warm-up episodes are the same frames, the same integrator, the same noise
        warm = {}
        for c in cells:
            eps = [x.cum_obs_sq for x in results[c.name].episodes("po4ao") if x.phase == "warmup"]
            warm.setdefault(c.seed, []).append(eps)
        shared = all(all(w == ws[0] for w in ws) for ws in warm.values())
        W = meta["warmup_episodes"]
        cmap = plots.colormap("viridis")
        n = len(mine)
        seeds = meta["training_seeds"]
        first_k = {}
        for c in cells:
            first_k.setdefault(c.seed, c.name)
        fig_curves = (
            [
                {
                    "label": "integrator (best gain)",
                    "color": plots.INTEGRATOR_COLOR,
                    "values": [
                        [x.cum_obs_sq for x in results[nm].episodes("integrator")][W:] for nm in first_k.values()
                    ],
                }
            ]
            if mine
            else []
        )
        for i, (c, r, row) in enumerate(mine):
            same = [results[x.name] for x in cells if x.params["history"] == c.params["history"]]
            fig_curves.append(
                {
                    "label": f"PO4AO k = {c.params['history']}",
                    "color": cmap(i / max(1, n - 1)),
                    "values": [[x.cum_obs_sq for x in q.episodes("po4ao")][W:] for q in same],
                }
            )
        figures["fig9"] = str(
            plots.history_curves(
                fig_curves,
                figs / "fig9_learning_curves.png",
                f"{meta['scenario']}, extra delay {meta['extra_delay']}: history length "
                f"({seeds_label(seeds)}; the shared warm-up not shown)",
                T,
                W,
            )
        )
        if mine:
            lo, hi = mine[0], mine[-1]
            ser = []
            ip = (lo[1].psd or {}).get("integrator")
            if ip:
                ser.append(
                    {
                        "f": ip["frequency_hz"],
                        "psd": ip["psd_disturbance"],
                        "label": "open loop (disturbance)",
                        "color": "0.6",
                        "lw": 0.8,
                    }
                )
                ser.append(
                    {
                        "f": ip["frequency_hz"],
                        "psd": ip["psd_residual"],
                        "label": "integrator",
                        "color": plots.INTEGRATOR_COLOR,
                    }
                )
            for (c, r, _), ls, col in ((lo, "--", "tab:orange"), (hi, "-", plots.PO4AO_COLOR)):
                pp = (r.psd or {}).get("po4ao")
                if pp:
                    ser.append(
                        {
                            "f": pp["frequency_hz"],
                            "psd": pp["psd_residual"],
                            "ls": ls,
                            "color": col,
                            "label": f"PO4AO k = {c.params['history']}",
                        }
                    )
            late = meta["late_episodes"]
            figures["fig10"] = str(
                plots.psd_figure(
                    ser,
                    figs / "fig10_psd_tip.png",
                    f0,
                    f"temporal PSD of mode #1 (tip, +x), episodes {late[0]}-{late[1]}",
                )
            )
        ks = [row["history"] for _, _, row in mine]
        by_k = by([x for x in rows if x.get("history") is not None], "history")
        ratios = [mean([x.get("ratio") for x in by_k[k]]) for k in ks]
        integ = mine[0][2] if mine else {}
        if mine:
            rows.append(
                {
                    "cell": mine[0][0].name,
                    "seed": s0,
                    "controller": "integrator (best gain, the reference of every cell)",
                    "integrator_gain": integ.get("integrator_gain"),
                    "obs": integ.get("integrator_residual"),
                    "ratio": 1.0,
                    "rms": integ.get("integrator_rms_nm"),
                    "tip_rms": integ.get("integrator_tip_rms_nm"),
                    "line_db": integ.get("integrator_line_db"),
                    "spike_db": integ.get("integrator_spike_db"),
                }
            )
        rho = spearman(ks, ratios) if None not in ratios else None
        ours = {
            "wind": f"{effective_wind_speed(cells[0].cfg.scenario.atmosphere):.1f} m/s effective wind",
            "trend": (
                "ratio by k: "
                + ", ".join(f"k={k}: {pm([x.get('ratio') for x in by_k[k]])}" for k in ks)
                + (f"; Spearman rank correlation with k {rho:.2f}" if rho is not None else "")
            ),
            "line": (
                f"attenuation of the {f0:g} Hz line (residual ÷ open-loop band power): integrator "
                f"{fmt(integ.get('integrator_line_db'), '{:.1f}')} dB, "
                + ", ".join(f"k={row['history']}: {fmt(row.get('po4ao_line_db'), '{:.1f}')} dB" for _, _, row in mine)
                + ("" if meta.get("vibration_in_scenario") else " (this scenario has no vibration line)")
            ),
        }
        cols = [
            ("cell", "cell", "{}"),
            ("controller", "controller", "{}"),
            ("seed", "seed", "{}"),
            ("integrator gain", "integrator_gain", "{:.2f}"),
            ("‖o‖²", "obs", "{:.4g}"),
            ("ratio integrator ÷ this", "ratio", "{:.2f}"),
            ("RMS nm", "rms", "{:.1f}"),
            ("held-out ratio", "heldout_ratio", "{:.2f}"),
            ("tip RMS nm (late)", "tip_rms", "{:.2f}"),
            (f"{f0:g} Hz line dB", "line_db", "{:.1f}"),
            ("spike over neighbours dB", "spike_db", "{:.1f}"),
        ]
        preamble = [
            f"- one warm-up for every k (identical warm-up episodes in every cell of a "
            f"seed): {'yes' if shared else 'NO'}",
            "",
        ]
        note = (
            f"Line dB: band power of the residual tip coefficient over the disturbance's within ±max(1 Hz, 2 "
            f"bins) of {f0:g} Hz (negative: attenuated). Spike dB: that band over the neighbouring bands of the "
            "residual (0 dB: no spike left). The last row is the integrator (the same in every cell: same seed, "
            "same gain)."
        )
        keys = ["obs", "ratio", "rms", "heldout_ratio", "tip_rms", "line_db", "spike_db"]
        md, over = results_md(self, meta, rows, cols, ["controller"], keys, len(seeds), [note], ours, preamble)
        return {
            "rows": rows,
            "figures": figures,
            "ours": ours,
            "markdown": md,
            "shared_warmup": shared,
            "over_seeds": over,
        }

    def claims(self, h: dict) -> Claims:
        out = Claims()
        po = [r for r in h["rows"] if str(r.get("controller", "")).startswith("PO4AO")]
        groups = by(po, "history")
        ks = sorted(groups)
        means = [mean([r.get("ratio") for r in groups[k]]) for k in ks]
        rho = spearman(ks, means) if None not in means else None
        out.add(
            "history",
            "performance improves with the number of history frames",
            "general trend (Fig. 9)",
            ", ".join(f"k={k}: {fmt(m, '{:.2f}')}" for k, m in zip(ks, means))
            + (f"; Spearman {rho:.2f}" if rho is not None else ""),
            verdict(None if rho is None else rho > 0),
        )
        integ = [r for r in h["rows"] if str(r.get("controller", "")).startswith("integrator")]
        lo, hi = (
            (mean([r.get("line_db") for r in groups[ks[0]]]), mean([r.get("line_db") for r in groups[ks[-1]]]))
            if ks
            else (None, None)
        )
        il = mean([r.get("line_db") for r in integ])
        out.add(
            "history",
            "the longest history damps the vibration line, the shortest does not",
            "k = 128 dampens the 16 Hz spike; k = 4 as the integrator (Fig. 10)",
            f"line dB: integrator {fmt(il, '{:.1f}')}, k={ks[0] if ks else '?'} {fmt(lo, '{:.1f}')}, "
            f"k={ks[-1] if ks else '?'} {fmt(hi, '{:.1f}')}",
            verdict(None if lo is None or hi is None else hi < lo),
        )
        if ks:
            out.panels.append(
                {
                    "title": "history length: ratio integrator ÷ PO4AO",
                    "ylabel": "ratio",
                    "labels": [f"k={k}" for k in ks],
                    "paper": None,
                    "one": True,
                    "series": [
                        {
                            "label": "ours",
                            "values": [[r.get("ratio") for r in groups[k]] for k in ks],
                            "color": plots.PO4AO_COLOR,
                        }
                    ],
                }
            )
        return out
