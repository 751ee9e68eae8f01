"""The main job's telemetry: the run's constants for the store's index, and the recorder started for PO4AO's loop."""

from __future__ import annotations

from .rundir import RunConfig

__all__ = ["start_run_telemetry", "telemetry_meta"]


def start_run_telemetry(cfg: RunConfig, rd, po_plant, plants, gain: float | None, resume_at: int | None, log):
    """The run's telemetry, or None when ``[telemetry]`` is off.

    The store in RUN/telemetry with the run's constants (:func:`telemetry_meta`), its writer
    (a child process or a thread, off the control core when ``realtime.mode`` pins it), for
    the tap of PO4AO's loop.  ``resume_at``: the checkpoint's episode on resume (the re-run
    episodes supersede theirs), None for a new run.
    """
    tc = cfg.po4ao.telemetry
    if not tc.enabled:
        return None
    from ..loop import plant_clock
    from ..telemetry import Telemetry

    meta, basis = telemetry_meta(cfg, po_plant, plants, gain)
    rt = cfg.po4ao.realtime
    cores = None
    if rt.mode != "sync":  # the control core is pinned then (realtime.pin_cores): the writer keeps off it
        from ..agent.timing import CorePinning

        cores = CorePinning(rt.pin_cores).training
    tel = Telemetry(
        rd.path,
        tc,
        po_plant.batch,
        po_plant.grid.n_act,
        meta=meta,
        basis=basis,
        nice=rt.worker_nice,
        log=log,
        clock=plant_clock(po_plant),
        cores=cores,
    )
    if resume_at is not None:
        tel.resume_from(resume_at)
    if not tel.sync(60):  # the writer answers before the loop starts, or the run says so (and goes on)
        log(
            f"warning: the telemetry writer ({tc.writer}) did not answer within 60 s: frames will be dropped "
            "(telemetry.writer = 'thread' avoids a child process)"
        )
    log(
        f"telemetry: every frame into {tel.root} (chunks of {tc.chunk_frames} frames, "
        f"{'at most ' + format(tc.max_gb, 'g') + ' GB' if tc.max_gb > 0 else 'no size bound'}"
        f"{f', the last {tc.keep_episodes} episodes' if tc.keep_episodes else ''}; when the writer is "
        f"behind: {tel.when_behind}; writer: {tc.writer})"
    )
    return tel


def telemetry_meta(cfg: RunConfig, plant, plants, gain: float | None) -> tuple[dict, object]:
    """The run constants the telemetry index holds (what a monitor and the AOT export need), and the modal basis.

    Returns
    -------
    meta : dict
        ``n_act``, ``batch``, ``mask`` (``n_act`` lists of 0/1: the valid actuators), ``n_valid``,
        ``frame_s`` (s; from ``realtime.hz`` or the grid's frame rate, None if unknown),
        ``delay_frames``, ``plant``, ``backend``, ``integrator_gain``, ``leak``, ``n_modes``,
        ``episode_length``, ``warmup_episodes``, ``preset``, ``seed``, ``clock``, ``units``.
    basis : numpy.ndarray or None
        ``(n_valid, n_modes)`` float32: the grid's KL modes the policy controls (None: zonal).
    """
    from ..loop import plant_clock

    grid, pc = plant.grid, cfg.po4ao
    rate = pc.realtime.hz if pc.realtime.hz > 0 else float(getattr(grid, "frame_rate_hz", 0) or 0)
    n_modes = plants.n_modes
    basis = None
    if grid.modes is not None:
        basis = grid.modes[:, :n_modes].detach().cpu().float().numpy()
    meta = {
        "n_act": int(grid.n_act),
        "batch": int(plant.batch),
        "mask": grid.mask.int().tolist(),
        "n_valid": int(grid.n_valid),
        "frame_s": 1.0 / rate if rate > 0 else None,
        "frame_rate_hz": rate or None,
        "delay_frames": plants.delay,
        "plant": plants.label,
        "backend": cfg.run.backend,
        "integrator_gain": gain,
        "leak": pc.integrator.leak,
        "n_modes": n_modes,
        "episode_length": pc.rl.episode_length,
        "warmup_episodes": pc.rl.warmup_episodes,
        "preset": pc.preset,
        "seed": cfg.run.seed,
        "clock": plant_clock(plant),
        "stroke_nm": float(getattr(grid, "stroke_nm", 0) or 0) or None,
        "units": {
            "obs": "normalised residual on the actuator grid (command units: 1 = the DM stroke)",
            "action": "normalised command units",
            "command": "normalised command units",
            "obs_sq": "normalised units^2 (sum over the grid)",
            "residual_rms_nm": "nm",
            "open_loop_rms_nm": "nm",
            "strehl": "1",
            "t_ns": "ns since the Unix epoch (time.time_ns)",
            "latency_ns": "ns, time.perf_counter_ns",
            "basis": "command units per unit mode coefficient",
        },
    }
    return meta, basis
