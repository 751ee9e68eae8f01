"""Steps 4-6 of the main job: the summary, the held-out evaluation and the record.

:class:`RecordSteps` holds the methods :class:`po4ao.jobs.main.MainJob` inherits for what comes
after training: PO4AO's episodes scored against the integrator reference (with the learning
curve and the frame accounting), the frozen policy on held-out seeds, and summary.json/summary.md.
They read the job's state (``cfg``, ``rd``, ``ref``, ``plants``, ``agent``, ...) that the earlier
steps set; nothing here writes the DM except through the held-out evaluation's own plants.
"""

from __future__ import annotations

import json
import time

from ..runs import atomic_write_text
from .evaluate import evaluate_frozen_policy, summarise_seeds
from .summary import LATE_WARN, divergent_episodes, frame_accounting, headline, peak_ratio, summarise, summary_md

__all__ = ["RecordSteps"]


class RecordSteps:
    """The main job's steps after training (mixed into :class:`~po4ao.jobs.main.MainJob`)."""

    # ------------------------------------------------------------------ 4. the summary
    def summarise(self) -> dict:
        """PO4AO's episodes scored against the reference, the learning-curve figure, the headline and
        the frame accounting, with their warnings."""
        from ..plots import learning_curve

        pc, ref, plants = self.cfg.po4ao, self.ref, self.plants
        rows = self.rows = self.rd.read_metrics()
        summary = summarise(rows, ref, pc.rl.warmup_episodes, self.first_episode)
        po_cum = [r["cum_obs_sq"] for r in rows]
        has_rms = all("residual_rms_nm" in r for r in rows) and "residual_rms_nm" in ref
        delay = plants.delay
        self.figure = learning_curve(
            po_cum,
            ref["cum_obs_sq"],
            0 if self.pretrained else pc.rl.warmup_episodes,
            self.rd.path / "learning_curve.png",
            title=f"{plants.label}, delay {f'{delay} frames' if delay is not None else 'unknown'}, preset {pc.preset}",
            episode_length=pc.rl.episode_length,
            po4ao_rms_nm=[r["residual_rms_nm"] for r in rows] if has_rms else None,
            integrator_rms_nm=ref["residual_rms_nm"] if has_rms else None,
        )
        if "po4ao_residual_rms_nm" in summary:
            summary["rms_ratio"] = (summary["integrator_residual_rms_nm"] / summary["po4ao_residual_rms_nm"]) ** 2
        summary.update(headline(summary))
        if summary.get("metrics_disagree"):
            self.log(f"warning: {summary['metrics_disagree']}")
        summary.update(frame_accounting(rows))
        if summary.get("late_fraction", 0) > LATE_WARN:
            self.log(
                f"warning: {summary['late_fraction']:.1%} of PO4AO's frames were late on this plant (the bench "
                "applied the previous command): the machine does not keep up with its frame rate; lower the "
                "rate, use --parallel process, or a smaller policy (docs/rtc.md)"
            )
        return summary

    # ------------------------------------------------------------------ 5. the held-out evaluation
    def evaluate_heldout(self) -> dict:
        """The final policy, frozen, against the integrator on held-out seeds (``run.heldout_frames`` > 0 and a
        reproducible plant); the summary's ``heldout_*`` keys."""
        spec, T = self.cfg.run, self.cfg.po4ao.rl.episode_length
        if spec.heldout_frames <= 0:
            return {}
        if not self.replayed:
            self.log(
                "no held-out evaluation: the plant is not reproducible (the same seed does not replay the "
                "same turbulence for both controllers)"
            )
            return {}
        seeds = list(spec.heldout_seeds) or [spec.seed + 1000, spec.seed + 1001]
        self.log(f"held-out evaluation: the final policy, frozen, on seeds {seeds} x {spec.heldout_frames} frames")
        self.agent.take_newest_weights()  # the last round's policy
        pg = self.agent.path_guard
        held = evaluate_frozen_policy(
            self.cfg,
            self.agent.controller.policy,
            lambda: (self.end_hold(), self.plants("held-out"))[1],
            seeds,
            spec.heldout_frames,
            min(T, spec.heldout_frames),
            self.gain,
            path_state=pg.state_dict() if pg is not None else None,
            telemetry=self.telemetry,
            policy_version=self.agent.controller.version,
        )
        hs = summarise_seeds(held)
        return {
            "heldout_seeds": seeds,
            "heldout_frames": spec.heldout_frames,
            "heldout_ratio": hs["ratio_mean"],
            "heldout_ratio_std": hs["ratio_std"],
            "heldout_min_block_ratio": min(r["min_block_ratio"] for r in held),
            "heldout_rms_ratio": hs["rms_ratio_mean"],
            "heldout_guard_trips": sum(
                len(r.get("guard_trip_frames", [])) + len(r.get("path_guard_trip_frames", [])) for r in held
            ),
        }

    # ------------------------------------------------------------------ 6. the record
    def write_summary(self, summary: dict) -> dict:
        """The run's identity and reliability figures added to ``summary``; summary.json and summary.md written."""
        pc, spec, rows, agent = self.cfg.po4ao, self.cfg.run, self.rows, self.agent
        divergent = divergent_episodes(rows)
        summary.update(
            {
                "run_dir": str(self.rd.path),
                "scenario": self.plants.label,
                "backend": self.plants.backend,
                "preset": pc.preset,
                "seed": spec.seed,
                "total_delay_frames": self.plants.delay,
                "episode_length": pc.rl.episode_length,
                "warmup_episodes": 0 if self.pretrained else pc.rl.warmup_episodes,
                "episodes": len(rows),
                "integrator_gain": self.gain,
                "figure": str(self.figure),
                "turbulence_replayed": self.replayed,
                "mode": pc.realtime.mode,
                "guard_trips": sum(len(r.get("guard_trip_frames", [])) for r in rows),
                "divergent_episodes": divergent,
                # the worst short stretch (realtime.guard_fast_frames frames) of any PO4AO episode, and of each
                # divergent one, in units of the guard's integrator level: what a fast guard would have seen
                "peak_ratio_max": peak_ratio(rows, {r["episode"] for r in rows if r.get("phase") == "po4ao"}),
                "divergent_peak_ratios": [peak_ratio(rows, {e}) for e in divergent],
                # the run's largest preallocation (issue 12): warm-up + replay episodes, float32 images
                "replay_buffers_mb": (agent.warmup_buffer.nbytes + agent.replay_buffer.nbytes) / 2**20,
                "wall_s": time.perf_counter() - self.t_start,
            }
        )
        atomic_write_text(self.rd.path / "summary.json", json.dumps(summary, indent=2))
        atomic_write_text(self.rd.path / "summary.md", summary_md(summary))
        return summary
