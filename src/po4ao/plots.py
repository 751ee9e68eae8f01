"""Figures like the paper's (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["learning_curve", "plain_log_axis"]


def _plain(v: float, pos=None) -> str:
    """A log-axis tick as a plain number: 20, 300, 0.05."""
    import math

    if v <= 0 or not math.isfinite(v):
        return ""
    return f"{float(f'{v:.2g}'):g}"


def plain_log_axis(ax, which: str = "y") -> None:
    """Ticks of a log axis labelled as plain numbers ("20, 30, 50", not "2×10¹, 3×10¹").

    Call after the data are drawn: the locator's steps follow the axis' range (1-2-3-5 within
    about a decade, 1-2-5 within three, powers of ten beyond), minor ticks unlabelled.
    """
    import math

    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis = ax.yaxis if which == "y" else ax.xaxis
    lo, hi = ax.get_ylim() if which == "y" else ax.get_xlim()
    if not (lo > 0 and hi > lo):
        return
    if lo < 1e-3 or hi > 1e5:  # many decades, tiny or huge values: powers of ten, all alike
        from matplotlib.ticker import LogFormatterSciNotation

        axis.set_major_locator(LogLocator(base=10, numticks=12))
        axis.set_major_formatter(LogFormatterSciNotation())
        axis.set_minor_formatter(NullFormatter())
        return
    decades = math.log10(hi / lo)
    subs = (1.0, 2.0, 3.0, 5.0) if decades < 1.3 else (1.0, 2.0, 5.0) if decades < 3 else (1.0,)
    axis.set_major_locator(LogLocator(base=10, subs=subs))
    axis.set_major_formatter(FuncFormatter(_plain))
    axis.set_minor_locator(
        LogLocator(base=10, subs=[k for k in range(1, 10) if float(k) not in subs] if decades < 3 else "auto")
    )
    axis.set_minor_formatter(NullFormatter())


def learning_curve(
    po4ao_cum: list[float],
    integrator_cum: list[float],
    warmup_episodes: int,
    path: str | Path,
    title: str = "",
    episode_length: int | None = None,
    po4ao_rms_nm: list[float] | None = None,
    integrator_rms_nm: list[float] | None = None,
) -> Path:
    """Cumulative ‖o‖² per episode for PO4AO and the integrator (the paper's Fig. 4).

    Parameters
    ----------
    po4ao_cum, integrator_cum : list of float
        Σ_t ‖o_t‖² over each episode (normalised DM units²).
    warmup_episodes : int
        A dashed line marks the end of the warm-up.
    path : str or Path
        PNG file to write.
    po4ao_rms_nm, integrator_rms_nm : list of float, optional
        RMS true residual per episode (nm), when the plant reports it: drawn first, in its
        own panel above ‖o‖² (the true residual leads; the WFS measurement can disagree).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if po4ao_rms_nm is not None and integrator_rms_nm is not None:
        fig, (top, ax) = plt.subplots(
            2, 1, figsize=(7, 6.5), dpi=120, sharex=True, gridspec_kw={"height_ratios": [1, 1]}
        )
        top.plot(
            range(1, len(integrator_rms_nm) + 1), integrator_rms_nm, color="tab:blue", label="integrator (best gain)"
        )
        top.plot(range(1, len(po4ao_rms_nm) + 1), po4ao_rms_nm, color="tab:red", label="PO4AO")
        top.axvline(warmup_episodes + 0.5, color="gray", ls="--", lw=1)
        top.set_ylabel("true residual RMS (nm)")
        top.grid(True, alpha=0.3)
        top.legend()
        if title:
            top.set_title(title)
            title = ""
    else:
        fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.semilogy(range(1, len(integrator_cum) + 1), integrator_cum, color="tab:blue", label="integrator (best gain)")
    ax.semilogy(range(1, len(po4ao_cum) + 1), po4ao_cum, color="tab:red", label="PO4AO")
    ax.axvline(warmup_episodes + 0.5, color="gray", ls="--", lw=1, label="end of warm-up")
    xl = "episode" + (f" ({episode_length} frames)" if episode_length else "")
    ax.set_xlabel(xl)
    ax.set_ylabel(r"cumulative $\|o_t\|^2$ per episode")
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    plain_log_axis(ax)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
