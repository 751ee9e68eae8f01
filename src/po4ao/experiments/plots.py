"""Figures of the paper's experiments (Figs. 4-11), matplotlib, headless, one PNG each and a PDF beside it.

Every function takes plain lists and arrays (what the cells wrote) and a path, and returns the
path of the PNG.  A curve given as a list of series (one per seed) is drawn as their mean with a
shaded band from their minimum to their maximum.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import plain_log_axis

__all__ = [
    "learning_curves",
    "history_curves",
    "psf_grid",
    "contrast_curves",
    "psd_figure",
    "misregistration_figure",
    "band",
    "summary_figure",
    "PO4AO_COLOR",
    "INTEGRATOR_COLOR",
    "STYLES",
    "colormap",
]

PO4AO_COLOR, INTEGRATOR_COLOR = "tab:red", "tab:blue"
STYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1)))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    """Save ``fig`` as ``path`` (PNG) and the same name with ``.pdf``; returns the PNG's path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    fig.savefig(path.with_suffix(".pdf"))
    _plt().close(fig)
    return path


def _is_multi(values) -> bool:
    return len(values) > 0 and isinstance(values[0], (list, tuple, np.ndarray))


def band(ax, x, values, label: str = "", log: bool = False, **kw):
    """Draw one curve (a list of values) or, for a list of series (one per seed), their mean and a
    shaded min-max band; ``x`` is the abscissa (or None: 1, 2, ...)."""
    if _is_multi(values):
        n = min(len(v) for v in values)
        arr = np.array([[np.nan if y is None else y for y in v[:n]] for v in values], dtype=float)
        mean = np.nanmean(arr, axis=0)
        xs = np.arange(1, n + 1) if x is None else np.asarray(x)[:n]
        if len(values) > 1:
            label = f"{label} (mean, min-max of {len(values)} seeds)" if label else label
            ax.fill_between(xs, np.nanmin(arr, axis=0), np.nanmax(arr, axis=0), color=kw.get("color"), alpha=0.2, lw=0)
        values = mean
    else:
        values = np.array([np.nan if y is None else y for y in values], dtype=float)
        xs = np.arange(1, len(values) + 1) if x is None else np.asarray(x)[: len(values)]
    line = ax.plot(xs, values, label=label, **kw)
    if log:
        ax.set_yscale("log")
    return line


def learning_curves(
    panels: list[dict], path, title: str = "", episode_length: int | None = None, floor: list[dict] | None = None
) -> Path:
    """Cumulative ‖o‖² per episode, one panel per entry (Figs. 4 and 7).

    ``panels``: ``{"title", "po4ao": [...], "integrator": [...], "warmup": W}`` (one value per
    episode, episode 1 first; or one such list per seed: mean and band); ``floor``: extra dashed
    curves ``{"label", "values", "color"}`` drawn on every panel (the low-flux noise floor).  The
    legend sits under the panels, outside the data (the warm-up's curves start high, where a
    legend inside a panel would cover them).
    """
    plt = _plt()
    n = len(panels)
    fig, axes = plt.subplots(
        n, 1, figsize=(7, 2.6 * n + 0.9), dpi=110, sharex=True, squeeze=False, layout="constrained"
    )
    for ax, p in zip(axes[:, 0], panels):
        band(ax, None, p["integrator"], "integrator (best gain)", log=True, color=INTEGRATOR_COLOR)
        band(ax, None, p["po4ao"], "PO4AO", log=True, color=PO4AO_COLOR)
        for fl in floor or []:
            band(
                ax, None, fl["values"], fl["label"], log=True, color=fl.get("color", "tab:green"), ls=fl.get("ls", "--")
            )
        if p.get("warmup"):
            ax.axvline(p["warmup"] + 0.5, color="gray", ls="--", lw=1, label="end of warm-up")
        ax.set_ylabel(r"cumulative $\|o_t\|^2$")
        ax.set_title(p.get("title", ""), fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        plain_log_axis(ax)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    from matplotlib.ticker import MaxNLocator

    axes[-1, 0].xaxis.set_major_locator(MaxNLocator(integer=True))  # whole episodes
    axes[-1, 0].set_xlabel("episode" + (f" ({episode_length} frames)" if episode_length else ""))
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def history_curves(curves: list[dict], path, title: str, T: int, W: int) -> Path:
    """Cumulative ‖o‖² per episode after the shared warm-up, one curve per history length (Fig. 9).

    ``curves``: ``{"label", "color", "values"}`` (values from episode ``W + 1``; one list per seed: mean and band).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for c in curves:
        v = c["values"]
        n = min(len(x) for x in v) if _is_multi(v) else len(v)
        band(
            ax,
            range(W + 1, W + 1 + n),
            v,
            c["label"],
            log=True,
            color=c["color"],
            lw=1.6 if "integrator" in c["label"] else 1.2,
        )
    ax.set_xlabel(f"episode ({T} frames)")
    ax.set_ylabel(r"cumulative $\|o_t\|^2$ per episode")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    plain_log_axis(ax)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def colormap(name: str = "viridis"):
    """A matplotlib colormap (headless backend)."""
    return _plt().get_cmap(name)


def psf_grid(
    images: list[list[np.ndarray]],
    row_labels: list[str],
    col_labels: list[str],
    path,
    sampling: float,
    control_radius: float | None = None,
    title: str = "",
    crop: float | None = None,
) -> Path:
    """Long-exposure PSFs (units of the diffraction-limited peak), log scale, one colour scale (Figs. 5, 8).

    ``crop``: half-width of the field shown (λ/D); default 1.25 × the control radius (the dark
    hole and its edge), or the whole image without one.  Panels sit edge to edge with the
    colour bar beside them (constrained layout: no empty margins).
    """
    plt = _plt()
    from matplotlib.colors import LogNorm

    nr, nc = len(images), len(images[0])
    half = max(im.shape[0] for row in images for im in row) / 2 / sampling
    c = min(half, crop if crop else (1.25 * control_radius if control_radius else half))
    vals = []
    for row in images:
        for im in row:
            h = im.shape[0] / 2 / sampling
            k = int(round((h - c) * sampling)) if c < h else 0
            sub = im[k : im.shape[0] - k, k : im.shape[1] - k] if k else im
            vals.append(sub[sub > 0].ravel())
    vals = np.concatenate(vals) if vals else np.zeros(0)
    vmax = float(vals.max()) if vals.size else 1.0
    vmin = max(vmax * 1e-6, float(np.percentile(vals, 1)) if vals.size else 1e-8)
    fig, axes = plt.subplots(
        nr,
        nc,
        figsize=(2.3 * nc + 1.1, 2.3 * nr + (0.45 if title else 0.15)),
        dpi=130,
        squeeze=False,
        sharex=True,
        sharey=True,
        layout="constrained",
    )
    fig.get_layout_engine().set(w_pad=0.02, h_pad=0.02, wspace=0.02, hspace=0.02)
    im_h = None
    for i, row in enumerate(images):
        for j, im in enumerate(row):
            ax = axes[i, j]
            h = im.shape[0] / 2 / sampling
            im_h = ax.imshow(
                np.clip(im, vmin, None),
                origin="lower",
                norm=LogNorm(vmin=vmin, vmax=vmax),
                extent=(-h, h, -h, h),
                cmap="inferno",
                interpolation="nearest",
            )
            ax.set_xlim(-c, c)
            ax.set_ylim(-c, c)
            if control_radius:
                t = np.linspace(0, 2 * np.pi, 200)
                ax.plot(control_radius * np.cos(t), control_radius * np.sin(t), color="w", lw=0.6, ls="--")
            if i == 0:
                ax.set_title(col_labels[j], fontsize=9)
            if j == 0:
                ax.set_ylabel(f"{row_labels[i]}\nλ/D" if row_labels[i] else "λ/D", fontsize=9)
            if i == nr - 1:
                ax.set_xlabel("λ/D", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.colorbar(im_h, ax=axes, shrink=0.9, pad=0.01, aspect=25 * nr, label="intensity / diffraction-limited peak")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def contrast_curves(curves: list[dict], path, control_radius: float | None = None, title: str = "") -> Path:
    """Azimuthal average contrast (Fig. 6): ``{"radius", "contrast", "label", "color", "ls", "group"}`` each
    (``contrast``: one curve, or a list of curves, one per seed: mean and band).

    Curves with a ``group`` (e.g. "extra delay 1") are drawn in one panel per group, side by side
    on one y scale; curves without one (the references: flat DM, open loop) in every panel.  The
    legend sits under the panels, outside the data.
    """
    plt = _plt()
    groups = list(dict.fromkeys(c["group"] for c in curves if c.get("group") is not None))
    common = [c for c in curves if c.get("group") is None]
    n = max(1, len(groups))
    fig, axes = plt.subplots(
        1, n, figsize=(3.6 * n + 0.8 if n > 1 else 7.0, 4.2), dpi=120, sharey=True, squeeze=False, layout="constrained"
    )
    handles = {}
    for k, ax in enumerate(axes[0]):
        mine = [c for c in curves if c.get("group") == groups[k]] if groups else curves
        for c in (mine + common) if groups else mine:
            ref = c.get("group") is None and groups
            line = band(
                ax,
                c["radius"],
                c["contrast"],
                c["label"],
                log=True,
                color=c.get("color"),
                ls=c.get("ls", "-"),
                lw=c.get("lw", 1.0 if ref else 1.5),
                alpha=0.8 if ref else 1.0,
            )
            handles.setdefault(line[0].get_label(), line[0])
        if control_radius:
            v = ax.axvline(
                control_radius, color="gray", ls=":", lw=1, label=f"DM control radius {control_radius:.1f} λ/D"
            )
            handles.setdefault(v.get_label(), v)
        if groups:
            ax.set_title(str(groups[k]), fontsize=10)
        ax.set_xlabel("separation (λ/D)")
        ax.grid(True, which="both", alpha=0.3)
        plain_log_axis(ax)
    axes[0, 0].set_ylabel("contrast (azimuthal mean / unmasked peak)")
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="outside lower center",
        ncol=min(len(handles), 5),
        fontsize=8,
        frameon=False,
    )
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def psd_figure(series: list[dict], path, line_hz: float | None = None, title: str = "") -> Path:
    """Temporal PSDs of mode #1 (tip), log-log (Fig. 10): ``{"f", "psd", "label", "color", "ls"}`` each."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for s in series:
        f, p = np.asarray(s["f"]), np.asarray(s["psd"])
        keep = f > 0
        ax.loglog(f[keep], p[keep], color=s.get("color"), ls=s.get("ls", "-"), lw=s.get("lw", 1.2), label=s["label"])
    if line_hz:
        ax.axvline(line_hz, color="gray", ls=":", lw=1, label=f"vibration line {line_hz:g} Hz")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("PSD of the tip coefficient (nm²/Hz)")
    ax.grid(True, which="both", alpha=0.3)
    plain_log_axis(ax, "x")
    plain_log_axis(ax, "y")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def misregistration_figure(curves: list[dict], shifts: list[tuple[int, float]], path, title: str = "") -> Path:
    """Cumulative ‖o‖² and residual RMS per episode under a misregistration schedule (Fig. 11).

    ``curves``: ``{"label", "color", "cum_obs_sq": [...], "residual_rms_nm": [...], "ls"}``;
    ``shifts``: ``(first episode of the new position, 1-based; label)``, drawn as dashed lines.
    """
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6.4), dpi=110, sharex=True)
    for c in curves:
        kw = dict(color=c.get("color"), ls=c.get("ls", "-"), lw=c.get("lw", 1.3), label=c["label"])
        band(a1, None, c["cum_obs_sq"], log=True, **kw)
        if c.get("residual_rms_nm"):
            band(a2, None, c["residual_rms_nm"], **kw)
    for ep, label in shifts:
        for ax in (a1, a2):
            ax.axvline(ep - 0.5, color="k", ls="--", lw=0.8)
        a1.text(ep - 0.5, 1.0, f" {label}", transform=a1.get_xaxis_transform(), fontsize=7, va="bottom")
    a1.set_ylabel(r"cumulative $\|o_t\|^2$ per episode")
    a2.set_ylabel("true residual RMS (nm)")
    a2.set_xlabel("episode")
    for ax in (a1, a2):
        ax.grid(True, which="both", alpha=0.3)
    plain_log_axis(a1)
    a1.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def summary_figure(panels: list[dict], path, title: str = "") -> Path:
    """``po4ao experiment all``: one panel per comparison with the paper, side by side.

    ``panels``: ``{"title", "ylabel", "labels": [...], "series": [{"label", "values": [[per seed] per
    label], "color"}], "paper": value, (lo, hi) band or None, "log": bool}``: points with min-max
    error bars over seeds, the paper's value as a dashed line (a band: shaded).
    """
    plt = _plt()
    n = len(panels)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 3.6 * rows), dpi=110, squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, p in zip(axes.ravel(), panels):
        labels = p["labels"]
        x = np.arange(len(labels))
        k = len(p["series"])
        for i, s in enumerate(p["series"]):
            off = (i - (k - 1) / 2) * 0.12
            mean, lo, hi = [], [], []
            for v in s["values"]:
                v = [y for y in (v or []) if y is not None and np.isfinite(y)]
                mean.append(np.mean(v) if v else np.nan)
                lo.append(min(v) if v else np.nan)
                hi.append(max(v) if v else np.nan)
            mean, lo, hi = (np.array(a, dtype=float) for a in (mean, lo, hi))
            ax.errorbar(
                x + off,
                mean,
                yerr=[mean - lo, hi - mean],
                fmt=s.get("marker", "o"),
                color=s.get("color"),
                capsize=3,
                label=s["label"],
            )
        paper = p.get("paper")
        if isinstance(paper, (list, tuple)):
            ax.axhspan(paper[0], paper[1], color="0.5", alpha=0.2, label=f"paper {paper[0]:g}-{paper[1]:g}")
        elif paper is not None:
            ax.axhline(paper, color="0.3", ls="--", lw=1, label=f"paper ~{paper:g}")
        if p.get("one", False):
            ax.axhline(1.0, color="0.6", ls=":", lw=1)
        if p.get("log"):
            ax.set_yscale("log")
            plain_log_axis(ax)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=8)
        ax.set_ylabel(p.get("ylabel", ""), fontsize=9)
        ax.set_title(p.get("title", ""), fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)
