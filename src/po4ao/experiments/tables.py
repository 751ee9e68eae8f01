"""Tables of the experiments: mean ± spread over seeds, markdown, CSV, and the parts every results.md shares.

Pure functions of rows (dicts of one table row each: the serialised form of the typed rows of
:mod:`po4ao.experiments.rows`) and of an experiment's metadata; nothing here knows an experiment.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = [
    "fmt",
    "md_table",
    "paper_lines",
    "header",
    "seeds_label",
    "mean",
    "std",
    "pm",
    "by",
    "over_seeds",
    "over_seeds_md",
    "results_md",
    "COMPARISON_COLUMNS",
    "COMPARISON_KEYS",
    "write_csv",
    "spearman",
    "seed_statement",
]


def fmt(v, f="{:.3g}") -> str:
    """A table cell: ``n/a`` for None, ``yes``/``no`` for a boolean, ``f`` for a number, ``str`` otherwise."""
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f.format(v)
    return str(v)


def md_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> list[str]:
    """A markdown table of ``rows``: ``cols`` are ``(header, key, format)``; a missing key is ``n/a``."""
    lines = ["| " + " | ".join(h for h, _, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(k), f) for _, k, f in cols) + " |")
    return lines


def paper_lines(exp, ours: dict) -> list[str]:
    """The section "The paper beside ours": each of ``exp.quotes`` with its value and ours (``ours[key]``)."""
    lines = [
        "",
        f"## The paper beside ours ({exp.section})",
        "",
        "Quoted from `po4ao-ghost-paper.tex` (TeX markup rendered).",
        "",
        "| paper says | paper value | ours |",
        "|---|---|---|",
    ]
    for key, quote, value in exp.quotes:
        shown = (
            "n/a"
            if value is None
            else (" - ".join(f"{x:g}" for x in value) if isinstance(value, list) else f"{value:g}")
        )
        lines.append(f'| "{quote}" | {shown} | {ours.get(key, "n/a")} |')
    return lines


def seed_statement(meta: dict) -> list[str]:
    """The results.md lines that say which seeds trained and which evaluated."""
    held = meta.get("heldout_seeds")
    s = [
        f"- training seeds (turbulence, noise, networks): {meta['training_seeds']}; learning curves, PSFs, "
        "PSDs and the table's on-line numbers are on these (last 20% of the PO4AO episodes, integrator on the "
        "same frames)"
    ]
    if held:
        s.append(f"- held-out evaluation seeds: {held['seeds']} ({held['frames']} frames each): {held['what']}")
    else:
        s.append("- held-out evaluation: none in this experiment")
    return s


def header(name: str, meta: dict) -> list[str]:
    """The top of results.md: title, scenario, preset, budget (episodes x frames), seeds, command."""
    return [
        f"# po4ao experiment {name}",
        "",
        f"Scenario `{meta['scenario']}`, preset `{meta['preset']}`, {meta['warmup_episodes']} warm-up + "
        f"{meta['episodes']} episodes of {meta['episode_length']} frames"
        + (f" (pre-training {meta['pretrain_episodes']} episodes)" if "pretrain_episodes" in meta else "")
        + ".",
        "",
        *seed_statement(meta),
        *([f"- command: `{meta['command']}`"] if meta.get("command") else []),
        "",
    ]


# ---------------------------------------------------------------------- seeds
def seeds_label(seeds) -> str:
    """``seed 0``, or ``3 seeds, min-max band`` (figure titles)."""
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"{len(seeds)} seeds, min-max band"


def num(v) -> bool:
    """A finite int or float (not a boolean)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def mean(vals) -> float | None:
    """Mean of the finite numbers in ``vals`` (None without any)."""
    v = [x for x in vals if num(x)]
    return sum(v) / len(v) if v else None


def std(vals) -> float | None:
    """Sample standard deviation (n - 1) of the finite numbers in ``vals`` (None with fewer than two)."""
    v = [x for x in vals if num(x)]
    return float(np.std(v, ddof=1)) if len(v) > 1 else None


def pm(vals, f: str = "{:.2f}") -> str:
    """``mean ± std`` of the numbers in ``vals`` (one value: itself; none: n/a)."""
    m, sd = mean(vals), std(vals)
    if m is None:
        return "n/a"
    n = sum(num(x) for x in vals)
    return f.format(m) + (f" ± {f.format(sd)} (n={n})" if sd is not None else "")


def by(rows: list[dict], key: str) -> dict:
    """``rows`` grouped by ``row[key]``, in first-seen order."""
    out: dict = {}
    for r in rows:
        out.setdefault(r.get(key), []).append(r)
    return out


def over_seeds(rows: list[dict], group: list[str], keys: list[str]) -> list[dict]:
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
            if any(num(v) for v in vals):
                d[f"{k}_mean"], d[f"{k}_std"] = mean(vals), std(vals)
        out.append(d)
    return out


def over_seeds_md(over: list[dict], n_seeds: int, cols=None) -> list[str]:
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
    lines = [
        "",
        f"## Over seeds (mean ± standard deviation over {n_seeds} training seeds)",
        "",
        "| " + " | ".join(names.get(k, k) for k in group + ["seeds"] + keys) + " |",
        "|" + "---|" * (len(group) + 1 + len(keys)),
    ]
    for d in over:
        cells = [fmt(d.get(g), "{}") for g in group] + [str(d["n_seeds"])]
        for k in keys:
            m, sd = d.get(f"{k}_mean"), d.get(f"{k}_std")
            cells.append("n/a" if m is None else f"{m:.4g}" + (f" ± {sd:.2g}" if sd is not None else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


COMPARISON_COLUMNS: list[tuple[str, str, str]] = [
    ("integrator gain", "integrator_gain", "{:.2f}"),
    ("integrator ‖o‖²", "integrator_residual", "{:.4g}"),
    ("PO4AO ‖o‖²", "po4ao_residual", "{:.4g}"),
    ("ratio", "ratio", "{:.2f}"),
    ("integrator RMS nm", "integrator_rms_nm", "{:.1f}"),
    ("PO4AO RMS nm", "po4ao_rms_nm", "{:.1f}"),
    ("held-out ratio", "heldout_ratio", "{:.2f}"),
]
"""The results-table columns of a PO4AO-vs-integrator comparison (:class:`~po4ao.experiments.rows.ComparisonRow`)."""

COMPARISON_KEYS: list[str] = [k for _, k, _ in COMPARISON_COLUMNS[1:]] + ["contrast_gain_mean"]
"""The comparison's values averaged over seeds: its columns but the gain, and the dark-hole gain."""


def results_md(
    exp,
    meta: dict,
    rows: list[dict],
    cols: list[tuple[str, str, str]],
    group: list[str],
    keys: list[str],
    n_seeds: int,
    notes: list[str],
    ours: dict,
    preamble: list[str] = (),
    heading: str = "## Results (one row per cell)",
) -> tuple[list[str], list[dict]]:
    """The body of an experiment's results.md, in the order every experiment writes it.

    :func:`header`, ``preamble``, the results table, the mean ± spread table over seeds (with
    several seeds), ``notes`` after an empty line, then :func:`paper_lines`.

    Parameters
    ----------
    exp : Experiment
        The experiment (its ``name``, ``section`` and ``quotes``).
    meta : dict
        Its metadata (:func:`header`).
    rows : list of dict
        One row per cell (or per controller and seed).
    cols : list of (header, key, format)
        The results table's columns (:func:`md_table`).
    group, keys : list of str
        The configuration keys and the values of :func:`over_seeds`.
    n_seeds : int
        Training seeds (the table over seeds needs 2 or more).
    notes : list of str
        Lines under the tables (what the columns mean).
    ours : dict
        Our values beside the paper's (:func:`paper_lines`).
    preamble : list of str
        Lines between the header and the results heading.
    heading : str
        The results table's heading.

    Returns
    -------
    markdown : list of str
        The lines.
    over : list of dict
        :func:`over_seeds` of ``rows``.
    """
    md = header(exp.name, meta) + list(preamble) + [heading, ""] + md_table(rows, cols)
    over = over_seeds(rows, group, keys)
    md += over_seeds_md(over, n_seeds, cols)
    md += ["", *notes]
    md += paper_lines(exp, ours)
    return md, over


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
        w.writerow(
            {
                k: ("" if r.get(k) is None else r.get(k))
                for k in cols
                if r.get(k) is None or isinstance(r.get(k), (str, int, float, bool))
            }
        )
    from ..runs import atomic_write_text

    atomic_write_text(path, buf.getvalue())
    return Path(path)


def spearman(x, y) -> float | None:
    """Spearman's rank correlation of ``x`` and ``y`` (None with fewer than 3 points)."""
    if len(x) < 3:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic)
