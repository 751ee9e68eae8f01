"""``po4ao experiment all``'s report: every experiment's claims beside the paper's, one table and one figure.

Each experiment contributes its lines (:meth:`po4ao.experiments.protocol.Experiment.claims`
returns :class:`~po4ao.experiments.rows.Claims`): rows of the table (:class:`~po4ao.experiments.rows.Claim`: the paper says, paper, ours,
agrees), points for the two shared panels (the residual ratio and the contrast gain, where the
paper gives numbers) and panels of its own; :func:`report_all` writes ``report.md``,
``results.csv`` (every cell of every experiment) and ``figures/summary.png``.
"""

from __future__ import annotations

from pathlib import Path

from . import plots
from .registry import get_experiment
from .tables import fmt, write_csv

__all__ = ["report_all"]


def _comparisons(subs: dict) -> tuple[list[dict], list[dict]]:
    """(rows of the report's table), (panels of the summary figure): the shared panels first."""
    comp, ratio, contrast, own = [], [], [], []
    for name, sub in subs.items():
        c = get_experiment(name).claims(sub)
        comp += [x.to_json() for x in c.rows]
        ratio += c.ratio
        contrast += c.contrast
        own += c.panels
    panels = []
    if ratio:
        panels.append(
            {
                "title": "residual variance ratio integrator ÷ PO4AO",
                "ylabel": "ratio (> 1: PO4AO better)",
                "labels": [lab for lab, _ in ratio],
                "paper": 3.0,
                "one": True,
                "series": [{"label": "ours", "values": [v for _, v in ratio], "color": plots.PO4AO_COLOR}],
            }
        )
        panels.append(
            {
                "title": "contrast gain in the dark hole (integrator ÷ PO4AO)",
                "ylabel": "contrast gain",
                "labels": [lab for lab, _ in contrast],
                "paper": (1.5, 3.0),
                "one": True,
                "series": [{"label": "ours", "values": [v for _, v in contrast], "color": plots.PO4AO_COLOR}],
            }
        )
    return comp, panels + own


def report_all(subs: dict, out: Path) -> dict:
    """``po4ao experiment all``: ``report.md``, ``results.csv`` (every cell of every experiment) and
    ``figures/summary.png`` (+ PDF): each of our results beside the paper's numbers."""
    from ..runs import atomic_write_text

    out = Path(out)
    comp, panels = _comparisons(subs)
    figures = {}
    if panels:
        figures["summary"] = str(
            plots.summary_figure(
                panels,
                out / "figures" / "summary.png",
                "po4ao experiment all: ours (points, min-max over seeds) beside the paper (dashed line / band)",
            )
        )
    cells = [e for s in subs.values() for e in s["cells"]]
    write_csv(out / "results.csv", cells)
    md = ["# po4ao experiment all: the paper's experiments, ours beside the paper's", ""]
    for n, s in subs.items():
        md.append(
            f"- `{n}`: scenario `{s['scenario']}`, preset `{s['preset']}`, seeds {s['training_seeds']}, "
            f"{len(s['cells'])} cells, {fmt(s.get('wall_s'), '{:.0f}')} s of cells; "
            f"[{n}/results.md]({n}/results.md)"
        )
    quick = [n for n, s in subs.items() if s.get("budget") == "quick"]
    if quick:
        md += [
            "",
            f"**Quick budget** (`--quick`: {', '.join(quick)}): the `quick` preset, 4 warm-up + 12 episodes "
            "of 300 frames (the paper trains 80+ episodes of 500 frames): PO4AO's lead over its integrator, not "
            "its size; claims that need a converged policy (the vibration line, the history trend) may not show.",
        ]
    smoke = [n for n, s in subs.items() if s.get("budget") == "smoke"]
    if smoke:
        md += [
            "",
            f"**Smoke budget** (`--smoke`: {', '.join(smoke)}): a few 100-frame episodes check that every "
            "piece runs; these numbers say nothing about the method, and the paper's are not expected.",
        ]
    md += [
        "",
        "## The paper beside ours",
        "",
        "Agrees: whether our number says what the paper says (the paper's GHOST bench vs our simulator; "
        'see docs/experiments.md, "Where we differ from the paper"). Several seeds: mean ± standard '
        "deviation.",
        "",
        "| experiment | the paper says | paper | ours | agrees |",
        "|---|---|---|---|---|",
    ]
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
        md += [f'| "{q["quote"]}" | {s["ours"].get(q["key"], "n/a")} |' for q in s["paper"]["quotes"]]
    atomic_write_text(out / "report.md", "\n".join(md) + "\n")
    return {
        "experiment": "all",
        "cells": cells,
        "comparisons": comp,
        "figures": figures,
        "experiments": {
            n: {
                "dir": s["dir"],
                "table": s["table"],
                "csv": s["csv"],
                "figures": s["figures"],
                "wall_s": s.get("wall_s"),
                "n_cells": len(s["cells"]),
            }
            for n, s in subs.items()
        },
        "table": str(out / "report.md"),
        "csv": str(out / "results.csv"),
    }
