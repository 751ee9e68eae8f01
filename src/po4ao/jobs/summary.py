"""The main job's summary: PO4AO's episodes scored against the integrator reference.

:func:`summarise` (the ratio while training, frames to beat the integrator), :func:`headline`
(which figure leads), :func:`frame_accounting` (late and dropped frames of a bench) and
:func:`summary_md` (summary.md).  Pure functions of the metrics rows and the reference.
"""

from __future__ import annotations

import math

from ..agent.frames import COUNTER_KEYS

__all__ = [
    "summarise",
    "headline",
    "frame_accounting",
    "divergent_episodes",
    "peak_ratio",
    "summary_md",
    "delay_text",
    "LATE_WARN",
]


def summarise(rows: list[dict], ref: dict, warmup_episodes: int, first_episode: int = 0) -> dict:
    """Compare PO4AO episodes with the integrator on the same episodes.

    ``po4ao_residual`` and ``integrator_residual`` are mean ‖o‖² per frame over the last
    20% of the PO4AO episodes; ``frames_to_beat_integrator`` is the frame count (warm-up
    included) at the end of the first PO4AO episode below the integrator on the same
    turbulence; ``frames_to_90pct`` the same for 90% of the final gain.
    """
    po = [r for r in rows if r["phase"] in ("po4ao", "integrator")]
    if not po:
        return {"po4ao_episodes": 0}
    iv = ref["mean_obs_sq"]

    def ref_of(r):
        return iv[r["episode"] - first_episode]

    n_last = max(1, math.ceil(0.2 * len(po)))
    last = po[-n_last:]
    po_res = sum(r["mean_obs_sq"] for r in last) / n_last
    int_res = sum(ref_of(r) for r in last) / n_last
    final_gain = int_res - po_res
    beat = next((r["frames_total"] for r in po if r["mean_obs_sq"] < ref_of(r)), None)
    p90 = None
    if final_gain > 0:
        p90 = next((r["frames_total"] for r in po if ref_of(r) - r["mean_obs_sq"] >= 0.9 * final_gain), None)
    first = po[0]
    out = {
        "po4ao_episodes": len(po),
        "last_episodes_scored": n_last,
        "integrator_residual": int_res,
        "po4ao_residual": po_res,
        "ratio": int_res / po_res if po_res > 0 else float("inf"),
        "first_episode_ratio": ref_of(first) / first["mean_obs_sq"] if first["mean_obs_sq"] > 0 else None,
        "frames_to_beat_integrator": beat,
        "frames_to_90pct": p90,
        "train_s_per_episode": sum(r.get("train_s", 0.0) for r in po) / len(po),
    }
    if "residual_rms_nm" in last[0] and "residual_rms_nm" in ref:
        out["po4ao_residual_rms_nm"] = math.sqrt(sum(r["residual_rms_nm"] ** 2 for r in last) / n_last)
        out["integrator_residual_rms_nm"] = math.sqrt(
            sum(ref["residual_rms_nm"][r["episode"] - first_episode] ** 2 for r in last) / n_last
        )
    if "strehl" in last[0] and "strehl" in ref:
        out["po4ao_strehl"] = sum(r["strehl"] for r in last) / n_last
        out["integrator_strehl"] = sum(ref["strehl"][r["episode"] - first_episode] for r in last) / n_last
    return out


LATE_WARN = 0.05
"""Fraction of late PO4AO frames above which the job says the machine does not keep up."""


def headline(summary: dict) -> dict:
    """Which figure leads (the true residual wherever the plant reports it) and whether ‖o‖² disagrees with it.

    Returns ``headline_metric`` (``"true_residual"`` or ``"obs_sq"``), ``headline_ratio``
    (the integrator's residual variance over PO4AO's, or the ‖o‖² ratio) and, when the two
    ratios fall on opposite sides of 1 or differ by more than a factor 1.5,
    ``metrics_disagree``: a sentence saying so.
    """
    ratio, rms = summary.get("ratio"), summary.get("rms_ratio")
    if rms is None or ratio is None:
        return {"headline_metric": "obs_sq", "headline_ratio": ratio}
    out = {"headline_metric": "true_residual", "headline_ratio": rms}
    opposite = (ratio > 1) != (rms > 1)
    if opposite or max(ratio, rms) > 1.5 * min(ratio, rms):
        out["metrics_disagree"] = (
            f"the ‖o‖² ratio ({ratio:.2f}) and the true-residual variance ratio ({rms:.2f}) "
            + ("disagree on which controller is better" if opposite else "differ by more than 1.5x")
            + ": the WFS measurement is not the residual here (noise, aliasing, "
            "late frames, a misregistered DM); trust the true residual"
        )
    return out


def frame_accounting(rows: list[dict]) -> dict:
    """Run totals of the per-episode frame accounting (a plant with ``frame_counters``), PO4AO episodes apart.

    Keys: each counter summed over all episodes, ``late_fraction`` (late PO4AO frames over
    PO4AO frames), ``bridge_frames`` (frames the integrator closed
    the loop between episodes) and ``frame_jitter_us`` (mean over episodes).
    """
    out: dict = {}
    for k in COUNTER_KEYS + ("bridge_frames",):
        if any(k in r for r in rows):
            out[k] = sum(int(r.get(k, 0)) for r in rows)
    po = [r for r in rows if r.get("phase") != "warmup" and "late_fraction" in r]
    if po:  # every episode has T frames: the mean of the fractions is the fraction of frames
        out["late_fraction"] = sum(r["late_fraction"] for r in po) / len(po)
    jit = [r["frame_jitter_us"] for r in rows if "frame_jitter_us" in r]
    if jit:
        out["frame_jitter_us"] = sum(jit) / len(jit)
    return out


def divergent_episodes(rows: list[dict], factor: float = 1.5) -> list[int]:
    """PO4AO episodes whose mean ‖o‖² exceeds ``factor`` x the previous episode's (issue 9's definition)."""
    out = []
    for prev, r in zip(rows, rows[1:]):
        if (
            r.get("phase") != "warmup"
            and prev.get("mean_obs_sq", 0) > 0
            and r.get("mean_obs_sq", 0) > factor * prev["mean_obs_sq"]
        ):
            out.append(int(r["episode"]))
    return out


def peak_ratio(rows: list[dict], episodes: set[int]) -> float | None:
    """Highest ``peak_obs_sq / guard_reference`` over ``episodes`` (None without the fields)."""
    vals = [
        r["peak_obs_sq"] / r["guard_reference"]
        for r in rows
        if r["episode"] in episodes and r.get("peak_obs_sq") is not None and 0 < r.get("guard_reference", 0) < math.inf
    ]
    return max(vals) if vals else None


def delay_text(delay) -> str:
    """``"2 frames"``, or ``"unknown"`` for a plant that does not know its delay (a bench: po4ao rtc check)."""
    return f"{delay} frames" if delay is not None else "unknown (po4ao rtc check measures it)"


def summary_md(s: dict) -> str:
    """summary.md of a run: the table of both controllers and the headline bullets, from :func:`summarise`'s summary."""

    def f(v, fmt="{:.4g}"):
        return "n/a" if v is None else fmt.format(v)

    lines = [
        f"# PO4AO vs best-gain integrator: {s['scenario']} ({s['backend']}), preset {s['preset']}",
        "",
        f"Total delay {delay_text(s['total_delay_frames'])}, seed {s['seed']}, {s['episodes']} episodes of "
        f"{s['episode_length']} frames ({s['warmup_episodes']} warm-up).",
        "",
        "| | integrator (gain {:.2f}) | PO4AO |".format(s["integrator_gain"]),
        "|---|---|---|",
        f"| mean ‖o‖² per frame (last {s.get('last_episodes_scored')} episodes) | "
        f"{f(s.get('integrator_residual'))} | {f(s.get('po4ao_residual'))} |",
    ]
    if "po4ao_residual_rms_nm" in s:
        lines.append(
            f"| residual RMS (nm) | {f(s['integrator_residual_rms_nm'], '{:.1f}')} | "
            f"{f(s['po4ao_residual_rms_nm'], '{:.1f}')} |"
        )
    if "po4ao_strehl" in s:
        lines.append(
            f"| Strehl (Maréchal) | {f(s['integrator_strehl'], '{:.3f}')} | {f(s['po4ao_strehl'], '{:.3f}')} |"
        )
    lead = []
    if s.get("headline_metric") == "true_residual":
        lead.append(
            f"- true-residual variance ratio integrator / PO4AO: **{f(s.get('rms_ratio'), '{:.2f}')}** "
            f"while training (mode {s.get('mode')})"
        )
    if s.get("metrics_disagree"):
        lead.append(f"- **warning**: {s['metrics_disagree']}")
    if "late_fraction" in s or "bridge_frames" in s:
        lead.append(
            f"- frame accounting: late fraction of PO4AO frames {f(s.get('late_fraction'), '{:.1%}')}, "
            f"late frames {s.get('late_frames', 'n/a')}, dropped DM commands {s.get('dropped_commands', 'n/a')}, "
            f"stale frames {s.get('stale_frames', 'n/a')}, frame jitter "
            f"{f(s.get('frame_jitter_us'), '{:.0f}')} µs; frames closed by the integrator between "
            f"episodes {s.get('bridge_frames', 0)}"
        )
    lines += [
        "",
        *lead,
        f"- ratio integrator / PO4AO (‖o‖²): **{f(s.get('ratio'), '{:.2f}')}** while training (mode {s.get('mode')})",
        *(
            [
                f"- frozen final policy on held-out seeds {s['heldout_seeds']} ({s['heldout_frames']} frames each): "
                f"ratio {f(s.get('heldout_ratio'), '{:.2f}')} ± {f(s.get('heldout_ratio_std'), '{:.2f}')}, worst block "
                f"{f(s.get('heldout_min_block_ratio'), '{:.2f}')}, true-residual ratio "
                f"{f(s.get('heldout_rms_ratio'), '{:.2f}')}"
            ]
            if "heldout_ratio" in s
            else []
        ),
        f"- frames to beat the integrator: {s.get('frames_to_beat_integrator')}",
        f"- frames to 90% of the final gain: {s.get('frames_to_90pct')}",
        f"- first PO4AO episode ratio {f(s.get('first_episode_ratio'), '{:.2f}')}; guard trips "
        f"{s.get('guard_trips')}; divergent episodes (> 1.5x the previous one's ‖o‖²): "
        f"{s.get('divergent_episodes') or 'none'}; worst short stretch of a PO4AO episode "
        f"{f(s.get('peak_ratio_max'), '{:.2f}')}x the integrator's level",
        f"- training time per episode: {f(s.get('train_s_per_episode'), '{:.2f}')} s; wall time {s['wall_s']:.0f} s; "
        f"replay buffers {f(s.get('replay_buffers_mb'), '{:.0f}')} MB",
        "",
        "![learning curve](learning_curve.png)",
        "",
    ]
    return "\n".join(lines)
