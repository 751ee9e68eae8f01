"""``po4ao experiment misregistration``: the paper's misregistration experiment (Fig. 11).

Calibrate, tune and pre-train centred; then shift the DM by 40, 80, 120 µm (of a 300 µm pitch)
at 1/4, 2/4, 3/4 of 320 episodes with the loop closed: PO4AO (from the pre-trained models, no
warm-up) against the integrator calibrated centred and an integrator re-calibrated and re-tuned
at every shift, all on the same schedule and turbulence.  The measure is the true residual RMS
per DM position (‖o‖² goes through each controller's own reconstructor).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

from . import plots
from .protocol import Experiment, Plan, check
from .rows import Claims, score_segment, verdict
from .tables import by, fmt, mean, pm, results_md, seeds_label

__all__ = ["Misregistration", "segments"]

PAPER_EPISODES = 320
"""The paper's whole schedule."""
SMOKE_PRETRAIN = 3


def segments(meta: dict, n_ep: int) -> list[tuple[int, int, float]]:
    """``(first, last, shift_pitch)`` per DM position: 1-based episodes, inclusive, of ``n_ep`` episodes."""
    sched = meta["schedule"]
    out = []
    for i, s in enumerate(sched):
        a = s["first_episode"]
        b = sched[i + 1]["first_episode"] - 1 if i + 1 < len(sched) else n_ep
        out.append((a, b, s["shift_pitch"]))
    return out


_STYLES = {
    "po4ao": (plots.PO4AO_COLOR, "-", "PO4AO (calibrated, tuned, pre-trained centred)"),
    "integrator-centred": (plots.INTEGRATOR_COLOR, "-", "integrator calibrated centred"),
    "integrator-recalibrated": ("tab:green", "-", "integrator re-calibrated + re-tuned at each shift"),
}


class Misregistration(Experiment):
    name = "misregistration"
    scenario = "ghost-like"
    takes = ("shifts_um", "pitch_um", "pretrain_episodes", "extra_delay")
    quick_episodes = 12  # 3 episodes per DM position
    smoke_episodes = 8
    section = 'Experiments, subsection "Misregistration experiment", Fig. 11'
    quotes = (
        (
            "schedule",
            "The whole experiment lasts 320 episodes. The first 80 episodes are run with no "
            "misregistration. [...] The DM actuator spacing is 300 µm, meaning that 120 µm corresponds "
            "to a 40% shift.",
            [40, 80, 120],
        ),
        (
            "stability",
            "PO4AO is able to obtain stability and performance with dynamic misregistration while "
            "the integrator gets unstable.",
            None,
        ),
        ("recalibrated", "PO4AO Also outperforms the re-calibrated integrator by a large margin.", None),
        (
            "spike",
            "we observed PO4AO some instability when we first moved the mirror (see the spike around "
            "episode (76)), but PO4AO automatically recovered from this.",
            None,
        ),
    )

    def episodes(self, pc, warmup: int) -> int:
        return PAPER_EPISODES

    def plan(self, p: Plan) -> None:
        from ..learning.config import get_preset

        o, E = p.opts, p.E
        extra = 0 if o.extra_delay is None else o.extra_delay
        shifts_um = o.shifts_um if o.shifts_um is not None else [40.0, 80.0, 120.0]
        pitch = o.pitch_um if o.pitch_um is not None else 300.0
        check(pitch > 0 and math.isfinite(pitch), "pitch_um", f"must be > 0, got {pitch}")
        check(bool(shifts_um), "shifts_um", "needs at least one shift")
        check(
            all(abs(u / pitch) <= 2 for u in shifts_um),
            "shifts_um",
            f"shifts must be within ±2 pitches ({2 * pitch:g} µm), got {shifts_um}",
        )
        n_seg = len(shifts_um) + 1
        check(E >= n_seg, "episodes", f"{E} episodes cannot hold {n_seg} segments (one per DM position)")
        # pre-training: the preset's own main-job budget (--quick: the quick preset's)
        pre = (
            o.pretrain_episodes
            if o.pretrain_episodes is not None
            else (SMOKE_PRETRAIN if o.smoke else get_preset("quick" if o.quick else o.preset).rl.episodes)
        )
        check(pre >= 1, "pretrain_episodes", f"must be >= 1, got {pre}")
        starts = [round(E * i / n_seg) for i in range(n_seg)]
        sched = [(0, 0.0)] + [(starts[i + 1], u / pitch) for i, u in enumerate(shifts_um)]
        p.meta.update(
            extra_delay=extra,
            shifts_um=list(shifts_um),
            pitch_um=pitch,
            schedule=[{"first_episode": ep + 1, "shift_pitch": s} for ep, s in sched],
            pretrain_episodes=pre,
        )
        misreg = {"shifts": sched, "roles": ["po4ao"]}
        sc = p.scenario(extra)
        for s in o.seeds:
            pp = copy.deepcopy(p.pc)
            pp.rl.episodes = pre
            pretrain = p.cell("po4ao", f"pretrain-seed{s}", p.run_config(sc, s, 0, pc=pp), s, {"phase": "pre-training"})
            p.cell(
                "po4ao",
                f"po4ao-seed{s}",
                p.run_config(sc, s, 0),
                s,
                {"configuration": "PO4AO, pre-trained centred"},
                misregistration=misreg,
                pretrained=pretrain.dir,
                gain_from=pretrain.dir,
                deps=[pretrain.name],
            )
            p.cell(
                "integrator",
                f"integrator-centred-seed{s}",
                p.run_config(sc, s, 0),
                s,
                {"configuration": "integrator, calibrated centred"},
                episodes=E,
                misregistration=misreg,
                controller="integrator (centred calibration)",
            )
            p.cell(
                "integrator",
                f"integrator-recalibrated-seed{s}",
                p.run_config(sc, s, 0),
                s,
                {"configuration": "integrator, re-calibrated at each shift"},
                episodes=E,
                misregistration=misreg,
                recalibrate=True,
                controller="integrator (re-calibrated)",
            )

    def entries(self, meta, cells, results, entries):
        """At the last DM position (``shift_um``): PO4AO against the integrator calibrated centred (both see
        the DM through the same centred calibration, so ‖o‖² compares); ``segments`` per position."""
        pitch = meta["pitch_um"]
        segs = {}
        for c in cells:
            if c.params.get("phase") == "pre-training":
                continue
            r = results[c.name]
            eps = r.episodes("po4ao") if c.kind == "po4ao" else r.episodes()
            segs[c.name] = [score_segment(eps, a, b, shift, pitch) for a, b, shift in segments(meta, len(eps))]
        for c, e in zip(cells, entries):
            if c.name not in segs:
                e["shift_um"] = 0.0  # the pre-training: centred
                continue
            mine = segs[c.name]
            e.update(
                shift_um=mine[-1].shift_um,
                shifts_um=[x.shift_um for x in mine],
                segments=[x.entry() for x in mine],
                ratio=None,
                rms_ratio=None,
                po4ao_residual=None,
                integrator_residual=mine[-1].mean_obs_sq if c.kind == "integrator" else None,
            )
            if c.kind == "po4ao":
                e["po4ao_residual"] = mine[-1].mean_obs_sq
                ref = segs.get(f"integrator-centred-seed{c.seed}")
                if ref:
                    a, b = ref[-1], mine[-1]
                    e["integrator_residual"] = a.mean_obs_sq
                    e["ratio"] = a.mean_obs_sq / b.mean_obs_sq if b.mean_obs_sq else None
                    if a.residual_rms_nm and b.residual_rms_nm:
                        e["rms_ratio"] = (a.residual_rms_nm / b.residual_rms_nm) ** 2
        return entries

    def report(self, meta, cells, results, out: Path) -> dict:
        figs = out / "figures"
        s0 = meta["training_seeds"][0]
        pitch = meta["pitch_um"]
        E = meta["episodes"]
        segs = segments(meta, E)
        rows, curves = [], {}
        open_loop = {}
        for c in cells:
            if c.kind == "integrator":
                open_loop[c.seed] = [e.open_loop_rms_nm for e in results[c.name].episodes()]
        for c in cells:
            if c.params.get("phase") == "pre-training":
                continue
            r = results[c.name]
            base = c.name.rsplit("-seed", 1)[0]
            gain = r.summary.get("integrator_gain")
            if c.kind == "po4ao":
                series = [("po4ao", r.episodes("po4ao")), ("integrator, no misregistration", r.episodes("integrator"))]
            else:
                series = [(base, r.episodes())]
            for label, eps in series:
                st = [score_segment(eps, a, b, shift, pitch, open_loop.get(c.seed, [])) for a, b, shift in segs]
                known = [x.diverged for x in st if x.diverged is not None]
                row = {
                    "cell": c.name,
                    "seed": c.seed,
                    "controller": _STYLES.get(label, (0, 0, label))[2],
                    "gain_centred": gain,
                    "segments": [x.row() for x in st],
                    "gains_by_shift": r.summary.get("gains_by_shift"),
                    "stable": (not any(known)) if known else None,
                }
                for i, x in enumerate(st):
                    row[f"rms_{i}"] = x.residual_rms_nm
                    row[f"obs_{i}"] = x.mean_obs_sq
                if label == "po4ao":
                    row["guard_trips"] = r.summary.get("guard_trips")
                rows.append(row)
                color, ls, lab = _STYLES.get(label, ("0.5", ":", "integrator, no misregistration (reference)"))
                if lab not in curves:
                    curves[lab] = {
                        "label": lab,
                        "color": color,
                        "ls": ls,
                        "lw": 1.0 if color == "0.5" else 1.4,
                        "cum_obs_sq": [],
                        "residual_rms_nm": [],
                    }
                curves[lab]["cum_obs_sq"].append([e.cum_obs_sq for e in eps])
                curves[lab]["residual_rms_nm"].append([e.residual_rms_nm for e in eps])
        marks = [(a, f"{shift * pitch:g} µm ({shift:.2f} pitch)") for a, _, shift in segs[1:]]
        for cv in curves.values():
            if any(x is None for v in cv["residual_rms_nm"] for x in v):
                cv["residual_rms_nm"] = None
        seeds = meta["training_seeds"]
        figures = {
            "fig11": str(
                plots.misregistration_figure(
                    list(curves.values()),
                    marks,
                    figs / "fig11_misregistration.png",
                    f"{meta['scenario']}: DM shifted along x while the loop runs ({seeds_label(seeds)})",
                )
            )
        }
        cols = [
            ("cell", "cell", "{}"),
            ("controller", "controller", "{}"),
            ("seed", "seed", "{}"),
            ("gain (centred)", "gain_centred", "{:.2f}"),
        ]
        for i, (a, b, shift) in enumerate(segs):
            cols.append((f"RMS nm @ {shift * pitch:g} µm (ep. {a}-{b})", f"rms_{i}", "{:.1f}"))
        for i, (a, b, shift) in enumerate(segs):
            cols.append((f"‖o‖² @ {shift * pitch:g} µm", f"obs_{i}", "{:.4g}"))
        cols.append(("stable", "stable", "{}"))
        mine = {r["controller"]: r for r in rows if r["seed"] == s0}
        po = mine.get(_STYLES["po4ao"][2], {})
        ic = mine.get(_STYLES["integrator-centred"][2], {})
        rc = mine.get(_STYLES["integrator-recalibrated"][2], {})
        last = len(segs) - 1

        def rms(r, i):
            return fmt(r.get(f"rms_{i}"), "{:.1f}")

        ours = {
            "schedule": (
                f"{E} episodes; shifts {meta['shifts_um']} µm of a {pitch:g} µm pitch = "
                f"{[round(s, 3) for _, _, s in segs[1:]]} pitch at episodes {[a for a, _, _ in segs[1:]]}"
            ),
            "stability": (
                f"residual RMS at the last shift: PO4AO {rms(po, last)} nm (stable: "
                f"{fmt(po.get('stable'))}), integrator calibrated centred {rms(ic, last)} nm "
                f"(stable: {fmt(ic.get('stable'))})"
            ),
            "recalibrated": (
                f"re-calibrated integrator {rms(rc, last)} nm vs PO4AO {rms(po, last)} nm at the last shift"
            ),
            "spike": f"PO4AO guard trips: {fmt(po.get('guard_trips'))}; episode RMS in fig11",
        }
        preamble = [
            "- the pre-training cell ran the main job centred (gain scan, warm-up, PO4AO); PO4AO then continues "
            "from its models and buffers (no warm-up) while the DM moves; both integrators run the same schedule "
            "on the same turbulence (training seed); the reference row is the centred integrator without "
            "misregistration (the main job's own reference)",
            "",
        ]
        note = (
            "RMS: true residual OPD RMS over the pupil (the only measure comparable across calibrations: ‖o‖² "
            "goes through each controller's own reconstructor). Stable: no episode's residual reached 90% of the "
            "open loop's."
        )
        md, over = results_md(
            self,
            meta,
            rows,
            cols,
            ["controller"],
            [k for _, k, _ in cols[4:]],
            len(seeds),
            [note],
            ours,
            preamble,
            heading="## Results (one row per controller and seed)",
        )
        return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "over_seeds": over}

    def claims(self, mr: dict) -> Claims:
        out = Claims()
        rows = [r for r in mr["rows"] if r.get("segments")]
        groups = by(rows, "controller")
        po = next((g for c, g in groups.items() if c.startswith("PO4AO")), [])
        ic = next((g for c, g in groups.items() if c.startswith("integrator calibrated")), [])
        rc = next((g for c, g in groups.items() if c.startswith("integrator re-calibrated")), [])
        n = len(po[0]["segments"]) if po else 0
        last = n - 1

        def at(g, i):
            return [r["segments"][i]["residual_rms_nm"] for r in g if len(r["segments"]) > i]

        stable = all(r.get("stable") for r in po) if po and all(r.get("stable") is not None for r in po) else None
        out.add(
            "misregistration",
            "PO4AO stable through the last shift",
            "yes (Fig. 11)",
            f"RMS {pm(at(po, last), '{:.1f}')} nm at the last position; stable: {verdict(stable)}",
            verdict(stable),
        )
        worse = (mean(at(ic, last)) > mean(at(ic, 0))) if ic and n > 1 else None
        out.add(
            "misregistration",
            "the integrator calibrated centred degrades as the DM moves",
            "gets unstable",
            f"RMS {pm(at(ic, 0), '{:.1f}')} nm centred -> {pm(at(ic, last), '{:.1f}')} nm at the last position; "
            f"stable: {verdict(all(r.get('stable') for r in ic) if ic else None)}",
            verdict(worse)
            + " (degrades; unstable: "
            + verdict(not all(r.get("stable") for r in ic) if ic else None)
            + ")",
        )
        if po and rc:
            pairs = [(a, b) for a, b in zip(at(po, last), at(rc, last)) if a is not None and b is not None]
            loses = all(b > a for a, b in pairs) if pairs else None
        else:
            loses = None
        out.add(
            "misregistration",
            "the re-calibrated integrator still loses to PO4AO",
            "by a large margin",
            f"last position: re-calibrated {pm(at(rc, last), '{:.1f}')} nm vs PO4AO {pm(at(po, last), '{:.1f}')} nm",
            verdict(loses),
        )
        if n:
            labels = [f"{s['shift_um']:g} µm" for s in po[0]["segments"]]
            series = [
                {"label": lab, "values": [at(g, i) for i in range(n)], "color": col, "marker": mk}
                for lab, g, col, mk in (
                    ("PO4AO", po, plots.PO4AO_COLOR, "o"),
                    ("integrator centred", ic, plots.INTEGRATOR_COLOR, "s"),
                    ("integrator re-calibrated", rc, "tab:green", "^"),
                )
                if g
            ]
            out.panels.append(
                {
                    "title": "misregistration: true residual RMS per DM position",
                    "ylabel": "RMS (nm)",
                    "labels": labels,
                    "paper": None,
                    "series": series,
                }
            )
        return out
