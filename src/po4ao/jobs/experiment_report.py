"""Figures, results table (markdown + JSON) and the paper's statements beside ours, per experiment.

:func:`report` reads the cells' results (:func:`po4ao.jobs.experiment_cells.run_cell`) and their
FITS files, writes ``metrics.jsonl``, ``figures/*.png``, ``results.md`` and returns the summary
that :func:`po4ao.jobs.experiment.run_experiment` writes to ``results.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import experiment_plots as plots
from .experiment_paper import PAPER

__all__ = ["report", "report_all", "cell_entries", "write_csv", "last_fraction", "dark_hole_ratio"]


def last_fraction(values: list[float], frac: float = 0.2) -> float | None:
    """Mean of the last ``frac`` of ``values`` (at least one), as :func:`po4ao.jobs.main.summarise` scores."""
    v = [x for x in values if x is not None]
    if not v:
        return None
    n = max(1, math.ceil(frac * len(v)))
    return sum(v[-n:]) / n


def _rms_last(values: list[float], frac: float = 0.2) -> float | None:
    m = last_fraction([x * x for x in values if x is not None], frac)
    return None if m is None else math.sqrt(m)


def _read(path):
    from ..sim.camera import read_fits

    return read_fits(path)


def dark_hole_ratio(int_fits: str, po_fits: str) -> dict | None:
    """Integrator contrast over PO4AO's in the dark hole (mask edge + 1 λ/D .. control radius).

    ``mean``: ratio of the mean contrasts over the region; ``min``/``max``: over its annuli.
    """
    a, b = _read(int_fits), _read(po_fits)
    h = a["header"]
    r = a["radius"]
    inner = float(h.get("MASKRAD", 0.0)) + 1.0
    outer = float(h.get("CTRLRAD", r.max()))
    sel = (r >= inner) & (r <= outer)
    if not sel.any():
        sel = (r >= float(h.get("MASKRAD", 0.0))) & (r <= outer)
    if not sel.any():
        return None
    ca, cb = a["contrast"][0][sel], b["contrast"][0][sel]
    ratio = ca / np.where(cb > 0, cb, np.nan)
    return {"mean": float(ca.mean() / cb.mean()) if cb.mean() > 0 else None,
            "min": float(np.nanmin(ratio)), "max": float(np.nanmax(ratio)),
            "region_lambda_over_d": [float(r[sel].min()), float(r[sel].max())]}


def _fmt(v, f="{:.3g}"):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f.format(v)
    return str(v)


def _md_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> list[str]:
    lines = ["| " + " | ".join(h for h, _, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k), f) for _, k, f in cols) + " |")
    return lines


def _metrics_lines(name: str, cells: list[dict], results: dict) -> list[str]:
    out = []
    for c in cells:
        r = results[c["name"]]
        for ctrl, rows in (r.get("controllers") or {}).items():
            for row in rows:
                out.append(json.dumps({"experiment": name, "cell": c["name"], **c["params"], "controller": ctrl,
                                       "seed": c["seed"], **row}))
    return out


def _po4ao_row(c: dict, r: dict) -> dict:
    s = r["summary"]
    row = {"cell": c["name"], "seed": c["seed"], **c["params"], "integrator_gain": s.get("integrator_gain"),
           "integrator_residual": s.get("integrator_residual"), "po4ao_residual": s.get("po4ao_residual"),
           "ratio": s.get("ratio"), "integrator_rms_nm": s.get("integrator_residual_rms_nm"),
           "po4ao_rms_nm": s.get("po4ao_residual_rms_nm"), "integrator_strehl": s.get("integrator_strehl"),
           "po4ao_strehl": s.get("po4ao_strehl"), "heldout_ratio": s.get("heldout_ratio"),
           "heldout_seeds": s.get("heldout_seeds"), "frames_to_beat_integrator": s.get("frames_to_beat_integrator"),
           "guard_trips": s.get("guard_trips"), "wall_s": r.get("wall_s")}
    if r.get("fits"):
        row["fits"] = r["fits"]
    return row


def _paper_lines(name: str, ours: dict) -> list[str]:
    p = PAPER[name]
    lines = ["", f"## The paper beside ours ({p['section']})", "",
             "Quoted from `po4ao-ghost-paper.tex` (TeX markup rendered).", "",
             "| paper says | paper value | ours |", "|---|---|---|"]
    for key, quote, value in p["quotes"]:
        shown = "n/a" if value is None else (" - ".join(f"{x:g}" for x in value) if isinstance(value, list)
                                            else f"{value:g}")
        lines.append(f"| \"{quote}\" | {shown} | "
                     f"{ours.get(key, 'n/a')} |")
    return lines


def _seed_statement(meta: dict) -> list[str]:
    held = meta.get("heldout_seeds")
    s = [f"- training seeds (turbulence, noise, networks): {meta['training_seeds']}; learning curves, PSFs, "
         "PSDs and the table's on-line numbers are on these (last 20% of the PO4AO episodes, integrator on the "
         "same frames)"]
    if held:
        s.append(f"- held-out evaluation seeds: {held['seeds']} ({held['frames']} frames each): {held['what']}")
    else:
        s.append("- held-out evaluation: none in this experiment")
    return s


def _header(name: str, meta: dict) -> list[str]:
    return [f"# po4ao experiment {name}", "",
            f"Scenario `{meta['scenario']}`, preset `{meta['preset']}`, {meta['warmup_episodes']} warm-up + "
            f"{meta['episodes']} episodes of {meta['episode_length']} frames"
            + (f" (pre-training {meta['pretrain_episodes']} episodes)" if "pretrain_episodes" in meta else "")
            + ".", "", *_seed_statement(meta),
            *([f"- command: `{meta['command']}`"] if meta.get("command") else []), ""]


# ---------------------------------------------------------------------- seeds
def _seeds_label(seeds) -> str:
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"{len(seeds)} seeds, min-max band"


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _mean(vals) -> float | None:
    v = [x for x in vals if _num(x)]
    return sum(v) / len(v) if v else None


def _std(vals) -> float | None:
    v = [x for x in vals if _num(x)]
    return float(np.std(v, ddof=1)) if len(v) > 1 else None


def _pm(vals, f: str = "{:.2f}") -> str:
    """``mean ± std`` of the numbers in ``vals`` (one value: itself; none: n/a)."""
    m, sd = _mean(vals), _std(vals)
    if m is None:
        return "n/a"
    n = sum(_num(x) for x in vals)
    return f.format(m) + (f" ± {f.format(sd)} (n={n})" if sd is not None else "")


def _by(rows: list[dict], key: str) -> dict:
    out: dict = {}
    for r in rows:
        out.setdefault(r.get(key), []).append(r)
    return out


def _over_seeds(rows: list[dict], group: list[str], keys: list[str]) -> list[dict]:
    """Per configuration (the ``group`` keys): mean, std and count over seeds of every numeric ``keys``."""
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r.get(g) for g in group), []).append(r)
    out = []
    for gk, rs in groups.items():
        d = {g: v for g, v in zip(group, gk)}
        d["n_seeds"] = len({r.get("seed") for r in rs})
        for k in keys:
            vals = [r.get(k) for r in rs]
            if any(_num(v) for v in vals):
                d[f"{k}_mean"], d[f"{k}_std"] = _mean(vals), _std(vals)
        out.append(d)
    return out


def _over_seeds_md(over: list[dict], n_seeds: int, cols=None) -> list[str]:
    """The mean ± spread table (only with several seeds); ``cols``: the results table's columns, for the headers."""
    if n_seeds < 2 or not over:
        return []
    keys = []
    for d in over:
        for k in d:
            if k.endswith("_mean") and k[:-5] not in keys:
                keys.append(k[:-5])
    group = [k for k in over[0] if not k.endswith(("_mean", "_std")) and k != "n_seeds"]
    names = {k: h for h, k, _ in (cols or [])}
    lines = ["", f"## Over seeds (mean ± standard deviation over {n_seeds} training seeds)", "",
             "| " + " | ".join(names.get(k, k) for k in group + ["seeds"] + keys) + " |",
             "|" + "---|" * (len(group) + 1 + len(keys))]
    for d in over:
        cells = [_fmt(d.get(g), "{}") for g in group] + [str(d["n_seeds"])]
        for k in keys:
            m, sd = d.get(f"{k}_mean"), d.get(f"{k}_std")
            cells.append("n/a" if m is None else f"{m:.4g}" + (f" ± {sd:.2g}" if sd is not None else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


# ---------------------------------------------------------------------- cells (--json) and CSV
_ENTRY_KEYS = ("ratio", "rms_ratio", "integrator_residual", "po4ao_residual")


def cell_entries(name: str, meta: dict, cells: list[dict], results: dict) -> list[dict]:
    """One entry per cell: its parameters (``extra_delay``, ``history``, ``shift_um``, ...), ``seed``,
    ``ratio``, ``rms_ratio``, ``integrator_residual``, ``po4ao_residual`` (``--json``'s ``cells``).

    PO4AO cells: the main job's numbers (last 20% of the PO4AO episodes, the integrator on the same
    frames).  An integrator cell: its own ‖o‖² as ``integrator_residual``.  Misregistration: at the
    last DM position (``shift_um``), PO4AO against the integrator calibrated centred (both see
    the DM through the same centred calibration, so ‖o‖² compares); ``segments`` per position.
    """
    out = []
    misreg = {}
    if name == "misregistration":
        pitch = meta["pitch_um"]
        for c in cells:
            if c["params"].get("phase") == "pre-training":
                continue
            r = results[c["name"]]
            eps = r["controllers"]["po4ao"] if c["kind"] == "po4ao" else next(iter(r["controllers"].values()))
            segs = []
            for a, b, shift in _segments(meta, len(eps)):
                part = eps[a - 1:b]
                rms = [e.get("residual_rms_nm") for e in part]
                segs.append({"shift_um": shift * pitch, "mean_obs_sq": _mean([e["mean_obs_sq"] for e in part]),
                             "residual_rms_nm": (math.sqrt(sum(x * x for x in rms) / len(rms))
                                                 if part and None not in rms else None)})
            misreg[c["name"]] = segs
    for c in cells:
        r = results[c["name"]]
        s = r.get("summary") or {}
        e = {"experiment": name, "cell": c["name"], "kind": c["kind"], **c["params"], "seed": c["seed"],
             **{k: s.get(k) for k in _ENTRY_KEYS}, "wall_s": r.get("wall_s")}
        if c["kind"] == "integrator":
            eps = next(iter((r.get("controllers") or {}).values()), [])
            e["integrator_residual"] = last_fraction([x["mean_obs_sq"] for x in eps])
        if c["name"] in misreg:
            segs = misreg[c["name"]]
            e.update(shift_um=segs[-1]["shift_um"], shifts_um=[x["shift_um"] for x in segs], segments=segs,
                     ratio=None, rms_ratio=None, po4ao_residual=None,
                     integrator_residual=segs[-1]["mean_obs_sq"] if c["kind"] == "integrator" else None)
            if c["kind"] == "po4ao":
                e["po4ao_residual"] = segs[-1]["mean_obs_sq"]
                ref = misreg.get(f"integrator-centred-seed{c['seed']}")
                if ref:
                    a, b = ref[-1], segs[-1]
                    e["integrator_residual"] = a["mean_obs_sq"]
                    e["ratio"] = a["mean_obs_sq"] / b["mean_obs_sq"] if b["mean_obs_sq"] else None
                    if a["residual_rms_nm"] and b["residual_rms_nm"]:
                        e["rms_ratio"] = (a["residual_rms_nm"] / b["residual_rms_nm"]) ** 2
        elif name == "misregistration":
            e["shift_um"] = 0.0  # the pre-training: centred
        out.append(e)
    return out


def write_csv(path, rows: list[dict]) -> Path:
    """``rows`` as CSV: one column per key with a scalar value in some row (lists and dicts left out)."""
    import csv
    import io

    cols: list[str] = []
    for r in rows:
        for k, v in r.items():
            if k not in cols and (v is None or isinstance(v, (str, int, float, bool))):
                cols.append(k)
    cols = [k for k in cols if any(r.get(k) is not None for r in rows)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols
                    if r.get(k) is None or isinstance(r.get(k), (str, int, float, bool))})
    from ..runs import atomic_write_text

    atomic_write_text(path, buf.getvalue())
    return Path(path)


# ---------------------------------------------------------------------- delay
def _delay(meta, cells, results, out: Path) -> dict:
    figs = out / "figures"
    T = meta["episode_length"]
    s0 = meta["training_seeds"][0]
    rows, panels = [], {}
    for c in cells:
        if c["kind"] != "po4ao":
            continue
        r = results[c["name"]]
        row = _po4ao_row(c, r)
        if r.get("fits", {}).get("integrator") and r["fits"].get("po4ao"):
            row["contrast_gain"] = dark_hole_ratio(r["fits"]["integrator"], r["fits"]["po4ao"])
            row["contrast_gain_mean"] = (row["contrast_gain"] or {}).get("mean")
        rows.append(row)
        d = c["params"]["extra_delay"]
        if d not in panels:
            panels[d] = {"title": f"extra delay {d} frame(s) (total {c['params']['total_delay']}), integrator gain "
                                  + ("{:.2f}".format(row["integrator_gain"]) if c["seed"] == s0 else "per seed"),
                         "po4ao": [], "integrator": [], "warmup": r["warmup_episodes"]}
        panels[d]["po4ao"].append([x["cum_obs_sq"] for x in r["controllers"]["po4ao"]])
        panels[d]["integrator"].append([x["cum_obs_sq"] for x in r["controllers"]["integrator"]])
    seeds = meta["training_seeds"]
    fig4 = plots.learning_curves(list(panels.values()), figs / "fig4_learning_curves.png",
                                 f"{meta['scenario']}: time delay ({_seeds_label(seeds)})", T)
    mine = [x for x in rows if x["seed"] == s0]
    ref = results.get(f"references-seed{s0}", {}).get("fits", {})
    late = meta["late_episodes"]
    figures = {"fig4": str(fig4)}
    if all(x.get("fits", {}).get("po4ao") for x in mine) and mine:
        imgs = [[_read(x["fits"]["integrator"])["psf"] for x in mine], [_read(x["fits"]["po4ao"])["psf"] for x in mine]]
        h = _read(mine[0]["fits"]["po4ao"])["header"]
        figures["fig5"] = str(plots.psf_grid(
            imgs, ["integrator", "PO4AO"], [f"extra delay {x['extra_delay']}" for x in mine],
            figs / "fig5_psf_grid.png",
            float(h["SAMPLING"]), float(h.get("CTRLRAD", 0)) or None,
            f"Lyot coronagraph, episodes {late[0]}-{late[1]}, {h.get('WAVELEN'):g} nm"))
        curves = []  # one panel per delay (controller = colour), the references in each
        for x in mine:
            same = [y for y in rows if y["extra_delay"] == x["extra_delay"] and y.get("fits", {}).get("po4ao")]
            for key, color, label in (("integrator", plots.INTEGRATOR_COLOR, "integrator (best gain)"),
                                      ("po4ao", plots.PO4AO_COLOR, "PO4AO")):
                ds = [_read(y["fits"][key]) for y in same]
                curves.append({"radius": ds[0]["radius"], "contrast": [d["contrast"][0] for d in ds], "color": color,
                               "label": label, "group": f"extra delay {x['extra_delay']} (total {x['total_delay']})"})
        for key, ls, color, label in (("bench_limit", "-", "0.55", "flat DM, no turbulence"),
                                      ("open_loop", "--", "k", "open loop")):
            if key in ref:
                d = _read(ref[key])
                curves.append({"radius": d["radius"], "contrast": d["contrast"][0], "color": color, "ls": ls,
                               "label": label, "lw": 1.0})
        figures["fig6"] = str(plots.contrast_curves(curves, figs / "fig6_contrast.png",
                                                    float(h.get("CTRLRAD", 0)) or None,
                                                    f"{meta['scenario']}: contrast, episodes {late[0]}-{late[1]}"))
    cols = [("cell", "cell", "{}"), ("extra delay", "extra_delay", "{}"), ("total delay", "total_delay", "{}"),
            ("seed", "seed", "{}"), ("integrator gain", "integrator_gain", "{:.2f}"),
            ("integrator ‖o‖²", "integrator_residual", "{:.4g}"), ("PO4AO ‖o‖²", "po4ao_residual", "{:.4g}"),
            ("ratio", "ratio", "{:.2f}"), ("integrator RMS nm", "integrator_rms_nm", "{:.1f}"),
            ("PO4AO RMS nm", "po4ao_rms_nm", "{:.1f}"), ("held-out ratio", "heldout_ratio", "{:.2f}"),
            ("contrast gain (dark hole)", "contrast_gain_mean", "{:.2f}"),
            ("frames to beat integrator", "frames_to_beat_integrator", "{}")]
    ratios = [x["ratio"] for x in rows if x.get("ratio") is not None]
    cg = [x["contrast_gain"] for x in rows if x.get("contrast_gain")]
    by_delay = _by(rows, "extra_delay")
    ours = {"ratio": ", ".join(f"{_pm([y.get('ratio') for y in g])} (delay +{d})" for d, g in by_delay.items()),
            "frames_to_beat_integrator": ", ".join(f"{_fmt(x['frames_to_beat_integrator'], '{}')} (+{x['extra_delay']})"
                                                   for x in mine),
            "contrast_gain": (f"{min(g['min'] for g in cg):.2f} - {max(g['max'] for g in cg):.2f} over "
                              "annuli, mean " + ", ".join(f"{_pm([y.get('contrast_gain_mean') for y in g])} (+{d})"
                                                          for d, g in by_delay.items())) if cg else "n/a",
            "exposure": f"{(late[1] - late[0] + 1) * T} frames (episodes {late[0]}-{late[1]})"}
    md = _header("delay", meta) + ["## Results (one row per cell)", ""] + _md_table(rows, cols)
    over = _over_seeds(rows, ["extra_delay"], ["integrator_residual", "po4ao_residual", "ratio", "integrator_rms_nm",
                                               "po4ao_rms_nm", "heldout_ratio", "contrast_gain_mean"])
    md += _over_seeds_md(over, len(seeds), cols)
    md += ["", "Ratio: integrator ÷ PO4AO mean ‖o‖² per frame (> 1: PO4AO better). Contrast gain: integrator ÷ "
           "PO4AO azimuthal contrast between the mask edge + 1 λ/D and the DM control radius."]
    md += _paper_lines("delay", ours)
    return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "over_seeds": over,
            "gain_by_delay": {str(x["extra_delay"]): x["integrator_gain"] for x in mine},
            "mean_ratio": sum(ratios) / len(ratios) if ratios else None}


# ---------------------------------------------------------------------- flux
def _flux(meta, cells, results, out: Path) -> dict:
    figs = out / "figures"
    T = meta["episode_length"]
    s0 = meta["training_seeds"][0]
    rows, figures = [], {}
    floors = {}
    for c in cells:
        r = results[c["name"]]
        if c["kind"] == "po4ao":
            row = _po4ao_row(c, r)
            row["controller"] = "PO4AO vs integrator (turbulence on)"
            if r.get("fits", {}).get("integrator") and r["fits"].get("po4ao"):
                row["contrast_gain"] = dark_hole_ratio(r["fits"]["integrator"], r["fits"]["po4ao"])
                row["contrast_gain_mean"] = (row["contrast_gain"] or {}).get("mean")
            rows.append(row)
        elif c["kind"] == "integrator":
            (ctrl, eps), = r["controllers"].items()
            floors[(c["seed"], c["params"]["loop"])] = eps
            rows.append({"cell": c["name"], "seed": c["seed"], "controller": f"{ctrl}, turbulence off",
                         "integrator_gain": r["summary"].get("integrator_gain"),
                         "integrator_residual": last_fraction([e["mean_obs_sq"] for e in eps]),
                         "integrator_rms_nm": _rms_last([e.get("residual_rms_nm") for e in eps])})
    po_cell = next(c for c in cells if c["kind"] == "po4ao" and c["seed"] == s0)
    r = results[po_cell["name"]]
    fl = []
    seeds = meta["training_seeds"]
    for loop, label, ls in (("open", "turbulence off, loop open (the paper's floor)", "--"),
                            ("closed", "turbulence off, integrator closed", ":")):
        vals = [[e["cum_obs_sq"] for e in floors[(s, loop)]] for s in seeds if (s, loop) in floors]
        if vals:
            fl.append({"label": label, "color": "tab:green", "ls": ls, "values": vals})
    po_cells = [results[c["name"]] for c in cells if c["kind"] == "po4ao"]
    figures["fig7"] = str(plots.learning_curves(
        [{"title": f"{meta['scenario']}, extra delay {meta['extra_delay']}", "warmup": r["warmup_episodes"],
          "po4ao": [[x["cum_obs_sq"] for x in q["controllers"]["po4ao"]] for q in po_cells],
          "integrator": [[x["cum_obs_sq"] for x in q["controllers"]["integrator"]] for q in po_cells]}],
        figs / "fig7_learning_curve.png", f"low flux ({_seeds_label(seeds)})", T, floor=fl))
    late = meta["late_episodes"]
    ref = results.get(f"references-seed{s0}", {})
    if r.get("fits", {}).get("po4ao"):
        h = _read(r["fits"]["po4ao"])["header"]
        figures["fig8"] = str(plots.psf_grid(
            [[_read(r["fits"]["integrator"])["psf"], _read(r["fits"]["po4ao"])["psf"]]], [""],
            ["integrator", "PO4AO"], figs / "fig8_psfs.png", float(h["SAMPLING"]), float(h.get("CTRLRAD", 0)) or None,
            f"low flux, Lyot coronagraph, episodes {late[0]}-{late[1]}"))
        curves = []
        for key, color, label in (("integrator", plots.INTEGRATOR_COLOR, "integrator"),
                                  ("po4ao", plots.PO4AO_COLOR, "PO4AO")):
            d = _read(r["fits"][key])
            curves.append({"radius": d["radius"], "contrast": d["contrast"][0], "color": color, "label": label})
        for key, ls, label in (("bench_limit", "-", "flat DM, no turbulence"), ("open_loop", "--", "open loop")):
            if key in ref.get("fits", {}):
                d = _read(ref["fits"][key])
                curves.append({"radius": d["radius"], "contrast": d["contrast"][0], "color": "k", "ls": ls,
                               "label": label, "lw": 1.0})
        figures["fig8_contrast"] = str(plots.contrast_curves(curves, figs / "fig8_contrast.png",
                                                             float(h.get("CTRLRAD", 0)) or None, "low flux: contrast"))
    system = ref.get("summary", {}).get("system", {})
    po_row = next(x for x in rows if x["cell"] == po_cell["name"])
    open_floor = last_fraction([e["mean_obs_sq"] for e in floors.get((s0, "open"), [])])
    ours = {"snr": f"{system.get('snr_per_subap', float('nan')):.2g} per subaperture "
                   f"({system.get('photons_per_subap', float('nan')):.3g} photons)" if system else "n/a",
            "episodes": f"{meta['warmup_episodes'] + meta['episodes']} (extra delay {meta['extra_delay']})",
            "floor": (f"PO4AO ‖o‖² = {po_row['po4ao_residual'] / open_floor:.2f} x the open-loop noise floor, "
                      f"integrator {po_row['integrator_residual'] / open_floor:.2f} x") if open_floor else "n/a",
            "dark_hole": (f"dark-hole intensity integrator ÷ PO4AO {po_row['contrast_gain_mean']:.2f}"
                          if po_row.get("contrast_gain_mean") else "n/a")}
    cols = [("cell", "cell", "{}"), ("seed", "seed", "{}"), ("controller", "controller", "{}"),
            ("integrator gain", "integrator_gain", "{:.2f}"), ("integrator ‖o‖²", "integrator_residual", "{:.4g}"),
            ("PO4AO ‖o‖²", "po4ao_residual", "{:.4g}"), ("ratio", "ratio", "{:.2f}"),
            ("integrator RMS nm", "integrator_rms_nm", "{:.1f}"), ("PO4AO RMS nm", "po4ao_rms_nm", "{:.1f}"),
            ("held-out ratio", "heldout_ratio", "{:.2f}"), ("dark-hole gain", "contrast_gain_mean", "{:.2f}")]
    md = _header("flux", meta) + ["## Results (one row per cell)", ""] + _md_table(rows, cols)
    over = _over_seeds(rows, ["controller"], ["integrator_residual", "po4ao_residual", "ratio", "integrator_rms_nm",
                                              "po4ao_rms_nm", "heldout_ratio", "contrast_gain_mean"])
    md += _over_seeds_md(over, len(seeds), cols)
    md += ["", "Floor cells: the same loop with the turbulence off (noise only), for as many episodes; their "
           "‖o‖² is in the integrator column."]
    md += _paper_lines("flux", ours)
    return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "system": system, "over_seeds": over}


# ---------------------------------------------------------------------- history
def _spearman(x, y) -> float | None:
    if len(x) < 3:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic)


def _history(meta, cells, results, out: Path) -> dict:
    from ..sim.scenarios import effective_wind_speed

    figs = out / "figures"
    T = meta["episode_length"]
    s0 = meta["training_seeds"][0]
    f0 = meta["vibration_line_hz"]
    rows, figures = [], {}
    mine = []
    for c in cells:
        r = results[c["name"]]
        row = _po4ao_row(c, r)
        psd = r.get("psd", {})
        for role, pre in (("po4ao", "po4ao"), ("integrator", "integrator")):
            line = psd.get(role, {}).get("line") or {}
            row[f"{pre}_line_db"] = line.get("attenuation_db")
            row[f"{pre}_spike_db"] = line.get("spike_db")
            row[f"{pre}_tip_rms_nm"] = psd.get(role, {}).get("rms_residual_nm")
        row.update(controller=f"PO4AO k = {c['params']['history']}", obs=row["po4ao_residual"],
                   rms=row["po4ao_rms_nm"], tip_rms=row["po4ao_tip_rms_nm"], line_db=row["po4ao_line_db"],
                   spike_db=row["po4ao_spike_db"])
        rows.append(row)
        if c["seed"] == s0:
            mine.append((c, r, row))
    # one warm-up for every k: the warm-up episodes are the same frames, the same integrator, the same noise
    warm = {}
    for c in cells:
        eps = [x["cum_obs_sq"] for x in results[c["name"]]["controllers"]["po4ao"] if x["phase"] == "warmup"]
        warm.setdefault(c["seed"], []).append(eps)
    shared = all(all(w == ws[0] for w in ws) for ws in warm.values())
    W = meta["warmup_episodes"]
    cmap = plots._plt().get_cmap("viridis")
    n = len(mine)
    seeds = meta["training_seeds"]
    first_k = {}
    for c in cells:
        first_k.setdefault(c["seed"], c["name"])
    fig_curves = [{"label": "integrator (best gain)", "color": plots.INTEGRATOR_COLOR,
                   "values": [[x["cum_obs_sq"] for x in results[n]["controllers"]["integrator"]][W:]
                              for n in first_k.values()]}] if mine else []
    for i, (c, r, row) in enumerate(mine):
        same = [results[x["name"]] for x in cells if x["params"]["history"] == c["params"]["history"]]
        fig_curves.append({"label": f"PO4AO k = {c['params']['history']}", "color": cmap(i / max(1, n - 1)),
                           "values": [[x["cum_obs_sq"] for x in q["controllers"]["po4ao"]][W:] for q in same]})
    figures["fig9"] = str(_history_curves(fig_curves, figs / "fig9_learning_curves.png",
                                          f"{meta['scenario']}, extra delay {meta['extra_delay']}: history length "
                                          f"({_seeds_label(seeds)}; the shared warm-up not shown)", T, W))
    if mine:
        lo, hi = mine[0], mine[-1]
        ser = []
        ip = lo[1].get("psd", {}).get("integrator")
        if ip:
            ser.append({"f": ip["frequency_hz"], "psd": ip["psd_disturbance"], "label": "open loop (disturbance)",
                        "color": "0.6", "lw": 0.8})
            ser.append({"f": ip["frequency_hz"], "psd": ip["psd_residual"], "label": "integrator",
                        "color": plots.INTEGRATOR_COLOR})
        for (c, r, _), ls, col in ((lo, "--", "tab:orange"), (hi, "-", plots.PO4AO_COLOR)):
            pp = r.get("psd", {}).get("po4ao")
            if pp:
                ser.append({"f": pp["frequency_hz"], "psd": pp["psd_residual"], "ls": ls, "color": col,
                            "label": f"PO4AO k = {c['params']['history']}"})
        late = meta["late_episodes"]
        figures["fig10"] = str(plots.psd_figure(ser, figs / "fig10_psd_tip.png", f0,
                                                f"temporal PSD of mode #1 (tip, +x), episodes {late[0]}-{late[1]}"))
    ks = [row["history"] for _, _, row in mine]
    by_k = _by([x for x in rows if x.get("history") is not None], "history")
    ratios = [_mean([x.get("ratio") for x in by_k[k]]) for k in ks]
    integ = mine[0][2] if mine else {}
    if mine:
        rows.append({"cell": mine[0][0]["name"], "seed": s0, "controller": "integrator (best gain, the reference "
                     "of every cell)", "integrator_gain": integ.get("integrator_gain"),
                     "obs": integ.get("integrator_residual"), "ratio": 1.0, "rms": integ.get("integrator_rms_nm"),
                     "tip_rms": integ.get("integrator_tip_rms_nm"), "line_db": integ.get("integrator_line_db"),
                     "spike_db": integ.get("integrator_spike_db")})
    rho = _spearman(ks, ratios) if None not in ratios else None
    ours = {"wind": f"{effective_wind_speed(cells[0]['cfg'].scenario.atmosphere):.1f} m/s effective wind",
            "trend": ("ratio by k: " + ", ".join(f"k={k}: {_pm([x.get('ratio') for x in by_k[k]])}" for k in ks)
                      + (f"; Spearman rank correlation with k {rho:.2f}" if rho is not None else "")),
            "line": (f"attenuation of the {f0:g} Hz line (residual ÷ open-loop band power): integrator "
                     f"{_fmt(integ.get('integrator_line_db'), '{:.1f}')} dB, "
                     + ", ".join(f"k={row['history']}: {_fmt(row.get('po4ao_line_db'), '{:.1f}')} dB"
                                 for _, _, row in mine)
                     + ("" if meta.get("vibration_in_scenario") else " (this scenario has no vibration line)"))}
    cols = [("cell", "cell", "{}"), ("controller", "controller", "{}"), ("seed", "seed", "{}"),
            ("integrator gain", "integrator_gain", "{:.2f}"), ("‖o‖²", "obs", "{:.4g}"),
            ("ratio integrator ÷ this", "ratio", "{:.2f}"), ("RMS nm", "rms", "{:.1f}"),
            ("held-out ratio", "heldout_ratio", "{:.2f}"), ("tip RMS nm (late)", "tip_rms", "{:.2f}"),
            (f"{f0:g} Hz line dB", "line_db", "{:.1f}"), ("spike over neighbours dB", "spike_db", "{:.1f}")]
    md = _header("history", meta) + [f"- one warm-up for every k (identical warm-up episodes in every cell of a "
                                     f"seed): {'yes' if shared else 'NO'}", "", "## Results (one row per cell)", ""]
    md += _md_table(rows, cols)
    over = _over_seeds(rows, ["controller"], ["obs", "ratio", "rms", "heldout_ratio", "tip_rms", "line_db", "spike_db"])
    md += _over_seeds_md(over, len(seeds), cols)
    md += ["", f"Line dB: band power of the residual tip coefficient over the disturbance's within ±max(1 Hz, 2 bins) "
           f"of {f0:g} Hz (negative: attenuated). Spike dB: that band over the neighbouring bands of the residual "
           "(0 dB: no spike left). The last row is the integrator (the same in every cell: same seed, same gain)."]
    md += _paper_lines("history", ours)
    return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "shared_warmup": shared,
            "over_seeds": over}


def _history_curves(curves, path, title, T, W):
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for c in curves:
        v = c["values"]
        n = min(len(x) for x in v) if plots._is_multi(v) else len(v)
        plots.band(ax, range(W + 1, W + 1 + n), v, c["label"], log=True, color=c["color"],
                   lw=1.6 if "integrator" in c["label"] else 1.2)
    ax.set_xlabel(f"episode ({T} frames)")
    ax.set_ylabel(r"cumulative $\|o_t\|^2$ per episode")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return plots._save(fig, path)


# ---------------------------------------------------------------------- misregistration
def _segments(meta, n_ep):
    sched = meta["schedule"]
    out = []
    for i, s in enumerate(sched):
        a = s["first_episode"]
        b = sched[i + 1]["first_episode"] - 1 if i + 1 < len(sched) else n_ep
        out.append((a, b, s["shift_pitch"]))
    return out


def _misregistration(meta, cells, results, out: Path) -> dict:
    figs = out / "figures"
    s0 = meta["training_seeds"][0]
    pitch = meta["pitch_um"]
    E = meta["episodes"]
    segs = _segments(meta, E)
    rows, curves = [], {}
    open_loop = {}
    for c in cells:
        if c["kind"] == "integrator":
            eps = next(iter(results[c["name"]]["controllers"].values()))
            open_loop[c["seed"]] = [e.get("open_loop_rms_nm") for e in eps]

    def seg_stats(eps, seed):
        st = []
        ol = open_loop.get(seed, [])
        for a, b, shift in segs:
            part = eps[a - 1:b]
            rms = [e.get("residual_rms_nm") for e in part]
            olp = [x for x in ol[a - 1:b] if x is not None]
            d = {"shift_um": shift * pitch, "shift_pitch": shift, "episodes": [a, b],
                 "mean_obs_sq": sum(e["mean_obs_sq"] for e in part) / len(part) if part else None,
                 "residual_rms_nm": (math.sqrt(sum(x * x for x in rms) / len(rms))
                                     if part and None not in rms else None)}
            if olp and d["residual_rms_nm"] is not None:
                olr = math.sqrt(sum(x * x for x in olp) / len(olp))
                d["diverged"] = any(x is not None and x >= 0.9 * olr for x in rms)
            st.append(d)
        return st

    styles = {"po4ao": (plots.PO4AO_COLOR, "-", "PO4AO (calibrated, tuned, pre-trained centred)"),
              "integrator-centred": (plots.INTEGRATOR_COLOR, "-", "integrator calibrated centred"),
              "integrator-recalibrated": ("tab:green", "-", "integrator re-calibrated + re-tuned at each shift")}
    for c in cells:
        if c["params"].get("phase") == "pre-training":
            continue
        r = results[c["name"]]
        base = c["name"].rsplit("-seed", 1)[0]
        if c["kind"] == "po4ao":
            series = [("po4ao", r["controllers"]["po4ao"], r["summary"].get("integrator_gain")),
                      ("integrator, no misregistration", r["controllers"]["integrator"],
                       r["summary"].get("integrator_gain"))]
        else:
            series = [(base, next(iter(r["controllers"].values())), r["summary"].get("integrator_gain"))]
        for label, eps, gain in series:
            st = seg_stats(eps, c["seed"])
            row = {"cell": c["name"], "seed": c["seed"], "controller": styles.get(label, (0, 0, label))[2],
                   "gain_centred": gain, "segments": st,
                   "gains_by_shift": r["summary"].get("gains_by_shift"),
                   "stable": (not any(s.get("diverged") for s in st)) if any("diverged" in s for s in st) else None}
            for i, s in enumerate(st):
                row[f"rms_{i}"] = s["residual_rms_nm"]
                row[f"obs_{i}"] = s["mean_obs_sq"]
            if label == "po4ao":
                row["guard_trips"] = r["summary"].get("guard_trips")
            rows.append(row)
            color, ls, lab = styles.get(label, ("0.5", ":", "integrator, no misregistration (reference)"))
            if lab not in curves:
                curves[lab] = {"label": lab, "color": color, "ls": ls, "lw": 1.0 if color == "0.5" else 1.4,
                               "cum_obs_sq": [], "residual_rms_nm": []}
            curves[lab]["cum_obs_sq"].append([e["cum_obs_sq"] for e in eps])
            curves[lab]["residual_rms_nm"].append([e.get("residual_rms_nm") for e in eps])
    marks = [(a, f"{shift * pitch:g} µm ({shift:.2f} pitch)") for a, _, shift in segs[1:]]
    for cv in curves.values():
        if any(x is None for v in cv["residual_rms_nm"] for x in v):
            cv["residual_rms_nm"] = None
    seeds = meta["training_seeds"]
    figures = {"fig11": str(plots.misregistration_figure(
        list(curves.values()), marks, figs / "fig11_misregistration.png",
        f"{meta['scenario']}: DM shifted along x while the loop runs ({_seeds_label(seeds)})"))}
    cols = [("cell", "cell", "{}"), ("controller", "controller", "{}"), ("seed", "seed", "{}"),
            ("gain (centred)", "gain_centred", "{:.2f}")]
    for i, (a, b, shift) in enumerate(segs):
        cols.append((f"RMS nm @ {shift * pitch:g} µm (ep. {a}-{b})", f"rms_{i}", "{:.1f}"))
    for i, (a, b, shift) in enumerate(segs):
        cols.append((f"‖o‖² @ {shift * pitch:g} µm", f"obs_{i}", "{:.4g}"))
    cols.append(("stable", "stable", "{}"))
    by = {r["controller"]: r for r in rows if r["seed"] == s0}
    po = by.get(styles["po4ao"][2], {})
    ic = by.get(styles["integrator-centred"][2], {})
    rc = by.get(styles["integrator-recalibrated"][2], {})
    last = len(segs) - 1

    def rms(r, i):
        return _fmt(r.get(f"rms_{i}"), "{:.1f}")

    ours = {"schedule": (f"{E} episodes; shifts {meta['shifts_um']} µm of a {pitch:g} µm pitch = "
                         f"{[round(s, 3) for _, _, s in segs[1:]]} pitch at episodes {[a for a, _, _ in segs[1:]]}"),
            "stability": (f"residual RMS at the last shift: PO4AO {rms(po, last)} nm (stable: "
                          f"{_fmt(po.get('stable'))}), integrator calibrated centred {rms(ic, last)} nm "
                          f"(stable: {_fmt(ic.get('stable'))})"),
            "recalibrated": (f"re-calibrated integrator {rms(rc, last)} nm vs PO4AO {rms(po, last)} nm at the "
                             "last shift"),
            "spike": f"PO4AO guard trips: {_fmt(po.get('guard_trips'))}; episode RMS in fig11"}
    md = _header("misregistration", meta)
    md += ["- the pre-training cell ran the main job centred (gain scan, warm-up, PO4AO); PO4AO then continues "
           "from its models and buffers (no warm-up) while the DM moves; both integrators run the same schedule "
           "on the same turbulence (training seed); the reference row is the centred integrator without "
           "misregistration (the main job's own reference)", "",
           "## Results (one row per controller and seed)", ""]
    md += _md_table(rows, cols)
    over = _over_seeds(rows, ["controller"], [k for _, k, _ in cols[4:]])
    md += _over_seeds_md(over, len(seeds), cols)
    md += ["", "RMS: true residual OPD RMS over the pupil (the only measure comparable across calibrations: ‖o‖² "
           "goes through each controller's own reconstructor). Stable: no episode's residual reached 90% of the "
           "open loop's."]
    md += _paper_lines("misregistration", ours)
    return {"rows": rows, "figures": figures, "ours": ours, "markdown": md, "over_seeds": over}


_REPORTS = {"delay": _delay, "flux": _flux, "history": _history, "misregistration": _misregistration}


def report(name: str, meta: dict, cells: list[dict], results: dict, out: Path) -> dict:
    """Write ``metrics.jsonl``, the figures (PNG + PDF), ``results.md`` and ``results.csv``; return the
    summary (``results.json``; ``cells``: :func:`cell_entries`)."""
    from ..runs import atomic_write_text

    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "metrics.jsonl", "\n".join(_metrics_lines(name, cells, results)) + "\n")
    r = _REPORTS[name](meta, cells, results, out)
    md = r.pop("markdown")
    md += ["", "## Figures (PDF beside each PNG)", ""]
    md += [f"![{k}]({Path(v).relative_to(out)})" for k, v in r["figures"].items()]
    md += ["", "## Cells", "", "| cell | kind | seconds | directory |", "|---|---|---|---|"]
    md += [f"| {c['name']} | {c['kind']} | {_fmt(results[c['name']].get('wall_s'), '{:.1f}')} | "
           f"{Path(c['dir']).relative_to(out)} |" for c in cells]
    atomic_write_text(out / "results.md", "\n".join(md) + "\n")
    write_csv(out / "results.csv", r["rows"])

    return {"experiment": name, "scenario": meta["scenario"], "preset": meta["preset"],
            "training_seeds": meta["training_seeds"], "heldout_seeds": meta.get("heldout_seeds"),
            "paper": {"section": PAPER[name]["section"],
                      "quotes": [{"key": k, "quote": q, "value": v} for k, q, v in PAPER[name]["quotes"]]},
            **r, "cells": cell_entries(name, meta, cells, results), "table": str(out / "results.md"),
            "csv": str(out / "results.csv")}


# ---------------------------------------------------------------------- all: one report
def _verdict(ok) -> str:
    return "n/a" if ok is None else ("yes" if ok else "no")


def _comparisons(subs: dict) -> tuple[list[dict], list[dict]]:
    """(rows of the report's table: claim, paper, ours, agrees), (panels of the summary figure)."""
    comp, panels = [], []

    def add(exp, claim, paper, ours, agrees):
        comp.append({"experiment": exp, "claim": claim, "paper": paper, "ours": ours, "agrees": agrees})

    ratio_lab, ratio_vals, cg_lab, cg_vals = [], [], [], []
    d = subs.get("delay")
    if d:
        rows = [r for r in d["rows"] if r.get("extra_delay") is not None]
        by = _by(rows, "extra_delay")
        means = {k: _mean([r.get("ratio") for r in g]) for k, g in by.items()}
        ahead = all(m is not None and m > 1 for m in means.values()) if means else None
        add("delay", "PO4AO ahead of its own best-gain integrator at every delay", "yes (all three delays)",
            ", ".join(f"+{k}: {_pm([r.get('ratio') for r in g])}" for k, g in by.items()), _verdict(ahead))
        near = all(m is not None and 2.0 <= m <= 4.0 for m in means.values()) if means else None
        add("delay", "residual variance ratio integrator ÷ PO4AO, converged", "~3 at all delays",
            ", ".join(f"+{k}: {_fmt(m, '{:.2f}')}" for k, m in means.items()), _verdict(near) + " (2-4)")
        cgm = {k: _mean([r.get("contrast_gain_mean") for r in g]) for k, g in by.items()}
        in_band = all(m is not None and 1.5 <= m <= 3.0 for m in cgm.values()) if cgm else None
        add("delay", "coronagraphic contrast gain in the control radius", "1.5-3 (separation and delay)",
            ", ".join(f"+{k}: {_pm([r.get('contrast_gain_mean') for r in g])}" for k, g in by.items()),
            _verdict(in_band) + "; better at every delay: "
            + _verdict(all(m is not None and m > 1 for m in cgm.values()) if cgm else None))
        add("delay", "frames until PO4AO beats the integrator", "~10 000 (after the 20-episode warm-up)",
            ", ".join(f"+{k}: {_fmt(_mean([r.get('frames_to_beat_integrator') for r in g]), '{:.0f}')}"
                      for k, g in by.items()), "n/a (compare)")
        for k, g in by.items():
            ratio_lab.append(f"delay +{k}")
            ratio_vals.append([r.get("ratio") for r in g])
            cg_lab.append(f"delay +{k}")
            cg_vals.append([r.get("contrast_gain_mean") for r in g])
    f = subs.get("flux")
    if f:
        po = [r for r in f["rows"] if r.get("ratio") is not None]
        m = _mean([r["ratio"] for r in po])
        add("flux", "PO4AO ahead at S/N ≈ 2, one extra frame", "yes (Fig. 7)", _pm([r["ratio"] for r in po]),
            _verdict(None if m is None else m > 1))
        add("flux", "the noise floor (turbulence off) as the lower limit", "the absolute lower limit",
            f["ours"].get("floor", "n/a"), "n/a (compare)")
        g = _mean([r.get("contrast_gain_mean") for r in po])
        add("flux", "PO4AO darkens the control radius", "considerably (Fig. 8)",
            _pm([r.get("contrast_gain_mean") for r in po]), _verdict(None if g is None else g > 1))
        if po:
            ratio_lab.append(f"flux +{po[0].get('extra_delay')}")
            ratio_vals.append([r["ratio"] for r in po])
            cg_lab.append(f"flux +{po[0].get('extra_delay')}")
            cg_vals.append([r.get("contrast_gain_mean") for r in po])
    if ratio_lab:
        panels.append({"title": "residual variance ratio integrator ÷ PO4AO", "ylabel": "ratio (> 1: PO4AO better)",
                       "labels": ratio_lab, "paper": 3.0, "one": True,
                       "series": [{"label": "ours", "values": ratio_vals, "color": plots.PO4AO_COLOR}]})
        panels.append({"title": "contrast gain in the dark hole (integrator ÷ PO4AO)", "ylabel": "contrast gain",
                       "labels": cg_lab, "paper": (1.5, 3.0), "one": True,
                       "series": [{"label": "ours", "values": cg_vals, "color": plots.PO4AO_COLOR}]})
    h = subs.get("history")
    if h:
        po = [r for r in h["rows"] if str(r.get("controller", "")).startswith("PO4AO")]
        by = _by(po, "history")
        ks = sorted(by)
        means = [_mean([r.get("ratio") for r in by[k]]) for k in ks]
        rho = _spearman(ks, means) if None not in means else None
        add("history", "performance improves with the number of history frames", "general trend (Fig. 9)",
            ", ".join(f"k={k}: {_fmt(m, '{:.2f}')}" for k, m in zip(ks, means))
            + (f"; Spearman {rho:.2f}" if rho is not None else ""), _verdict(None if rho is None else rho > 0))
        integ = [r for r in h["rows"] if str(r.get("controller", "")).startswith("integrator")]
        lo, hi = (_mean([r.get("line_db") for r in by[ks[0]]]), _mean([r.get("line_db") for r in by[ks[-1]]])) \
            if ks else (None, None)
        il = _mean([r.get("line_db") for r in integ])
        add("history", "the longest history damps the vibration line, the shortest does not",
            "k = 128 dampens the 16 Hz spike; k = 4 as the integrator (Fig. 10)",
            f"line dB: integrator {_fmt(il, '{:.1f}')}, k={ks[0] if ks else '?'} {_fmt(lo, '{:.1f}')}, "
            f"k={ks[-1] if ks else '?'} {_fmt(hi, '{:.1f}')}",
            _verdict(None if lo is None or hi is None else hi < lo))
        if ks:
            panels.append({"title": "history length: ratio integrator ÷ PO4AO", "ylabel": "ratio",
                           "labels": [f"k={k}" for k in ks], "paper": None, "one": True,
                           "series": [{"label": "ours", "values": [[r.get("ratio") for r in by[k]] for k in ks],
                                       "color": plots.PO4AO_COLOR}]})
    mr = subs.get("misregistration")
    if mr:
        rows = [r for r in mr["rows"] if r.get("segments")]
        by = _by(rows, "controller")
        po = next((g for c, g in by.items() if c.startswith("PO4AO")), [])
        ic = next((g for c, g in by.items() if c.startswith("integrator calibrated")), [])
        rc = next((g for c, g in by.items() if c.startswith("integrator re-calibrated")), [])
        n = len(po[0]["segments"]) if po else 0
        last = n - 1

        def at(g, i):
            return [r["segments"][i]["residual_rms_nm"] for r in g if len(r["segments"]) > i]

        stable = all(r.get("stable") for r in po) if po and all(r.get("stable") is not None for r in po) else None
        add("misregistration", "PO4AO stable through the last shift", "yes (Fig. 11)",
            f"RMS {_pm(at(po, last), '{:.1f}')} nm at the last position; stable: {_verdict(stable)}",
            _verdict(stable))
        worse = (_mean(at(ic, last)) > _mean(at(ic, 0))) if ic and n > 1 else None
        add("misregistration", "the integrator calibrated centred degrades as the DM moves", "gets unstable",
            f"RMS {_pm(at(ic, 0), '{:.1f}')} nm centred -> {_pm(at(ic, last), '{:.1f}')} nm at the last position; "
            f"stable: {_verdict(all(r.get('stable') for r in ic) if ic else None)}",
            _verdict(worse) + " (degrades; unstable: " +
            _verdict(not all(r.get("stable") for r in ic) if ic else None) + ")")
        if po and rc:
            pairs = [(a, b) for a, b in zip(at(po, last), at(rc, last)) if a is not None and b is not None]
            loses = all(b > a for a, b in pairs) if pairs else None
        else:
            loses = None
        add("misregistration", "the re-calibrated integrator still loses to PO4AO", "by a large margin",
            f"last position: re-calibrated {_pm(at(rc, last), '{:.1f}')} nm vs PO4AO {_pm(at(po, last), '{:.1f}')} nm",
            _verdict(loses))
        if n:
            labels = [f"{s['shift_um']:g} µm" for s in po[0]["segments"]]
            series = [{"label": lab, "values": [at(g, i) for i in range(n)], "color": col, "marker": mk}
                      for lab, g, col, mk in (("PO4AO", po, plots.PO4AO_COLOR, "o"),
                                              ("integrator centred", ic, plots.INTEGRATOR_COLOR, "s"),
                                              ("integrator re-calibrated", rc, "tab:green", "^")) if g]
            panels.append({"title": "misregistration: true residual RMS per DM position", "ylabel": "RMS (nm)",
                           "labels": labels, "paper": None, "series": series})
    return comp, panels


def report_all(subs: dict, out: Path) -> dict:
    """``po4ao experiment all``: ``report.md``, ``results.csv`` (every cell of every experiment) and
    ``figures/summary.png`` (+ PDF): each of our results beside the paper's numbers."""
    from ..runs import atomic_write_text

    out = Path(out)
    comp, panels = _comparisons(subs)
    figures = {}
    if panels:
        figures["summary"] = str(plots.summary_figure(panels, out / "figures" / "summary.png",
                                                      "po4ao experiment all: ours (points, min-max over seeds) "
                                                      "beside the paper (dashed line / band)"))
    cells = [e for s in subs.values() for e in s["cells"]]
    write_csv(out / "results.csv", cells)
    md = ["# po4ao experiment all: the paper's experiments, ours beside the paper's", ""]
    for n, s in subs.items():
        md.append(f"- `{n}`: scenario `{s['scenario']}`, preset `{s['preset']}`, seeds {s['training_seeds']}, "
                  f"{len(s['cells'])} cells, {_fmt(s.get('wall_s'), '{:.0f}')} s of cells; "
                  f"[{n}/results.md]({n}/results.md)")
    quick = [n for n, s in subs.items() if s.get("preset") == "quick"]
    if quick:
        md += ["", f"**Smoke budget** (`--quick`: {', '.join(quick)}): a few 100-frame episodes check that every "
               "piece runs; these numbers say nothing about the method, and the paper's are not expected."]
    md += ["", "## The paper beside ours", "",
           "Agrees: whether our number says what the paper says (the paper's GHOST bench vs our simulator; "
           "see docs/experiments.md, \"Where we differ from the paper\"). Several seeds: mean ± standard "
           "deviation.", "", "| experiment | the paper says | paper | ours | agrees |", "|---|---|---|---|---|"]
    md += [f"| {c['experiment']} | {c['claim']} | {c['paper']} | {c['ours']} | {c['agrees']} |" for c in comp]
    md += ["", "## Figures (PDF beside each PNG)", ""]
    if figures:
        md.append(f"![summary]({Path(figures['summary']).relative_to(out)})")
    for n, s in subs.items():
        for k, v in s["figures"].items():
            try:
                rel = Path(v).relative_to(out)
            except ValueError:
                rel = Path(v)
            md.append(f"- {n} {k}: [{rel}]({rel})")
    for n, s in subs.items():
        md += ["", f"## {n}: the paper's quotes beside ours", "", "| paper says | ours |", "|---|---|"]
        md += [f"| \"{q['quote']}\" | {s['ours'].get(q['key'], 'n/a')} |" for q in s["paper"]["quotes"]]
    atomic_write_text(out / "report.md", "\n".join(md) + "\n")
    return {"experiment": "all", "cells": cells, "comparisons": comp, "figures": figures,
            "experiments": {n: {"dir": s["dir"], "table": s["table"], "csv": s["csv"], "figures": s["figures"],
                                "wall_s": s.get("wall_s"), "n_cells": len(s["cells"])} for n, s in subs.items()},
            "table": str(out / "report.md"), "csv": str(out / "results.csv")}
