"""Figures like the paper's (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["learning_curve"]


def learning_curve(po4ao_cum: list[float], integrator_cum: list[float], warmup_episodes: int, path: str | Path,
                   title: str = "", episode_length: int | None = None) -> Path:
    """Cumulative ‖o‖² per episode for PO4AO and the integrator (the paper's Fig. 4).

    Parameters
    ----------
    po4ao_cum, integrator_cum : list of float
        Σ_t ‖o_t‖² over each episode (normalised DM units²).
    warmup_episodes : int
        A dashed line marks the end of the warm-up.
    path : str or Path
        PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
