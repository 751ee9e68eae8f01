"""Steps 1-2 of the main job: the best-gain integrator and its reference run.

:class:`ReferenceSteps` holds the methods :class:`po4ao.jobs.main.MainJob` inherits for the
baseline every PO4AO number is compared with: the integrator gain scanned for this exact case,
the bench's loop held closed by that integrator until the reference starts, and the reference
itself on the same turbulence as PO4AO (or its cached copy).
"""

from __future__ import annotations

import json

from ..runs import atomic_write_text
from .gain_scan import best_gain_scan, integrator_reference, scan_record
from .plant_factory import hold_loop
from .resources import progress_bar
from .rundir import gain_scan_case, reference_key, reference_problem

__all__ = ["ReferenceSteps"]


class ReferenceSteps:
    """The main job's integrator steps (mixed into :class:`~po4ao.jobs.main.MainJob`)."""

    # ------------------------------------------------------------------ 1. the best-gain integrator
    def write_pending_scan(self) -> None:
        """A resume's new gain scan, into ``gain_scan.json`` now that the checkpoint was accepted."""
        if self.pending_scan is not None:
            atomic_write_text(self.rd.path / "gain_scan.json", self.pending_scan)
            self.pending_scan = None

    def best_gain(self) -> None:
        """The integrator gain of the reference: scanned for this exact case unless ``integrator.gain`` is set.

        A gain that a scan found for another seed or case (a run's config.toml given to
        ``--config``) is scanned again; ``--set integrator.gain=G`` keeps a gain as given.
        """
        pc, spec, plants = self.cfg.po4ao, self.cfg.run, self.plants
        case = gain_scan_case(self.cfg, plants.label)
        if (
            pc.integrator.gain > 0
            and spec.gain_scan_seed >= 0
            and (spec.gain_scan_seed != spec.seed or spec.gain_scan_case != case)
        ):
            other = (
                f"seed {spec.gain_scan_seed}, not this run's {spec.seed}"
                if spec.gain_scan_seed != spec.seed
                else "the same seed"
            )
            if spec.gain_scan_case != case:
                other += ", and other physics, plant, leak or scan frames"
            self.log(
                f"integrator.gain {pc.integrator.gain:g} was scanned for another case ({other}): scanning "
                f"again (--set integrator.gain={pc.integrator.gain:g} keeps it)"
            )
            pc.integrator.gain = 0.0
        if pc.integrator.gain <= 0:
            self.log(
                f"gain scan on {plants.label} ({'user plant' if plants.user_plant else spec.backend}, "
                f"{pc.integrator.scan_frames} frames per gain)..."
            )
            batched = plants.scans_in_batch  # all gains side by side, same turbulence
            scan = best_gain_scan(
                lambda b: plants("gain scan", b if batched else 1, identical=True),
                pc.integrator.scan_frames,
                spec.seed,
                pc.integrator.leak,
                plants.label,
                # one gain at a time (a bench): each gain's frames recorded; a resume starts its telemetry
                # only once the checkpoint is accepted (nothing in the directory changes before)
                telemetry=None if batched or self.resume else self._scan_telemetry,
            )
            pc.integrator.gain = scan.best_gain
            if self.telemetry is not None:
                self.telemetry.update_meta(integrator_gain=scan.best_gain)
            spec.gain_scan_seed, spec.gain_scan_case = spec.seed, case
            record = json.dumps(scan_record(scan, spec.seed, pc.integrator.scan_frames))
            if self.resume:  # the old run's scan stays until its checkpoint is known to fit (start_agent)
                self.pending_scan = record
            else:
                atomic_write_text(self.rd.path / "gain_scan.json", record)
            self.log(f"best integrator gain {scan.best_gain:.2f}")
            if pc.realtime.keep_closed:
                self.hold = hold_loop(
                    plants.built,
                    "gain scan",
                    scan.best_gain,
                    pc.integrator.leak,
                    # bridge episode -2: before the reference, as "before training" (-1) is after it
                    record=(self.telemetry, -2, "after gain scan", 100 * pc.rl.episode_length),
                )
            if self.hold is not None:
                self.log("on the bench the best-gain integrator keeps the loop closed until the integrator reference")
            plants.finished("gain scan")
            if not self.resume:
                self._write_config()
        self.gain = pc.integrator.gain

    def _scan_telemetry(self, plant):
        """The run's telemetry started from the gain scan's first plant (a plugin's names itself first)."""
        self.plants.learn_from(plant)
        return self.start_telemetry(plant)

    # ------------------------------------------------------------------ 2. the integrator reference
    def integrator_reference(self) -> None:
        """The best-gain integrator on the same turbulence as PO4AO (same seed, same frames), or its cached copy."""
        rd, pc, plants, agent = self.rd, self.cfg.po4ao, self.plants, self.agent
        key = reference_key(self.cfg, plants.label, self.gain, self.n_ref, self.first_episode)
        ref, why = rd.read_cache("integrator.json", lambda d: reference_problem(d, key, self.n_ref))
        if why:
            self.log(f"{why}: recomputing the integrator reference")
        if ref is None:
            T = pc.rl.episode_length
            bar = progress_bar(self.n_ref * T, "integrator", self.progress)
            plant = plants("integrator")
            self.end_hold()  # the reference's loop writes the DM from here
            if self.telemetry is not None:  # a new reference: none of an earlier one's episodes belongs to it
                # (after the hold, whose thread used the tap; handed over only: the DM does not wait for the disk)
                self.telemetry.resume_from(0, stream="reference", wait=False)
            ref, closed = integrator_reference(
                plant,
                self.gain,
                pc.integrator.leak,
                self.cfg.run.seed,
                self.n_ref,
                T,
                bar,
                telemetry=self.telemetry,
                first_episode=self.first_episode,
            )
            resumed = self.resume and self.ck_episode is not None
            if plants.user_plant:  # one plant object: the reference ran on it after PO4AO's reset
                if resumed:
                    agent.load_checkpoint(rd.checkpoint_path, resume=True)
                else:
                    agent.reset()
            elif not self.replayed and not resumed:
                agent.reset()  # a live bench moved on meanwhile: PO4AO's history starts from its frame of now
            # a bench's loop stays closed until PO4AO's first episode (a no-op on a plant that waits)
            agent.hold_loop("before training")
            if bar is not None:
                bar.close()
            if not closed:
                raise RuntimeError(
                    f"the integrator (gain {self.gain:g}, leak {pc.integrator.leak:g}) does not close "
                    f"the loop on {plants.label}: it is no baseline, and a ratio against it would be "
                    "meaningless (set integrator.gain=0 to scan for the best gain)"
                )
            ref["key"] = key
            atomic_write_text(rd.path / "integrator.json", json.dumps(ref))
            plants.finished("integrator")
        else:  # the cached reference: the gain scan's hold hands over to the agent's
            self.end_hold()
            agent.hold_loop("before training")
        self.ref = ref

    def end_hold(self, raise_error: bool = True) -> None:
        """Stop the integrator that kept the bench's loop closed since the gain scan (if it runs)."""
        hold, self.hold = self.hold, None
        if hold is not None:
            hold.stop(raise_error=raise_error)
