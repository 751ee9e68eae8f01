"""``po4ao rtc selftest``: the integrator through shared memory against the same integrator in-process.

A user's first check on a new RTC machine: an emulator process (:mod:`po4ao.rtc.emulator`)
behind ImageStreamIO (or DAO) streams in a temporary directory, the best-gain-free integrator
(fixed gain) through :class:`~po4ao.rtc.plant.RTCPlant` and in-process on the same seed,
compared frame by frame.
"""

from __future__ import annotations

__all__ = ["selftest"]


def _percentile_us(x, q):
    import numpy as np

    x = x[np.isfinite(x)]
    return float(np.percentile(x, q) * 1e6) if x.size else None


def selftest(
    frames: int = 2000,
    scenario: str = "tiny",
    overrides=(),
    seed: int = 0,
    gain: float = 0.4,
    leak: float = 0.99,
    fmt: str = "vector",
    spin_us: float = 0.0,
    startup_timeout_s: float = 120.0,
    port: str = "isio",
    log=None,
) -> dict:
    """Run the integrator through an emulator process and in-process on the same seed; compare.

    Parameters
    ----------
    port : {"isio", "dao"}
        Stream format of the emulator and the plant.

    Returns
    -------
    dict
        ``frames``, ``lost`` (residual frames skipped + DM commands the emulator skipped),
        ``torn`` (frames whose CRC did not match), ``out_of_order``, ``bit_identical``
        (observations and metrics, every frame), ``overhead_p50_us``/``overhead_p99_us``
        (per frame: time from the DM write to the residual read, minus the emulator's
        simulator step), ``inprocess_frame_us``/``shm_frame_us`` (loop wall time per frame).
    """
    import torch

    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop
    from ..rtc.emulator import EmulatorProcess
    from ..rtc.plant import RTCPlant
    from ..sim.scenarios import get_scenario
    from ..sim.system import AOSystem

    log = log or (lambda m: None)
    sc = get_scenario(scenario, list(overrides))
    emu = EmulatorProcess(
        scenario,
        overrides,
        seed=seed,
        port=port,
        fmt=fmt,
        spin_us=spin_us,
        idle_timeout_s=30,
        startup_timeout_s=startup_timeout_s,
    )
    plant = None
    try:

        def record(store):
            def hook(t, o):
                store[t % frames].copy_(o[0])

            return hook

        emu.launch()  # the emulator starts while the in-process reference runs
        # in-process reference (built while the emulator starts)
        ref_plant = AOSystem(sc)
        shape = ref_plant.grid.shape
        ref_obs = torch.zeros((frames,) + tuple(shape))
        loop = ControlLoop(ref_plant, leak=leak)
        ref_o0 = loop.reset(seed).clone()
        ref = loop.run(IntegratorController(gain), frames, frame_hook=record(ref_obs))
        log(f"in-process: {frames} frames, {ref.wall_s / frames * 1e6:.0f} us/frame")
        emu.wait_ready()
        plant = RTCPlant(bench=str(emu.bench), record_timing=frames)
        plant.bench.timeout_s = 10.0
        shm_obs = torch.zeros_like(ref_obs)
        loop2 = ControlLoop(plant, leak=leak)
        o0 = loop2.reset(seed).clone()
        res = loop2.run(IntegratorController(gain), frames, frame_hook=record(shm_obs))
        log(f"shared memory ({port}): {frames} frames, {res.wall_s / frames * 1e6:.0f} us/frame")
        same = bool(
            torch.equal(o0, ref_o0)
            and torch.equal(shm_obs, ref_obs)
            and torch.equal(res.obs_sq, ref.obs_sq)
            and all(
                torch.equal(getattr(res, k), getattr(ref, k)) for k in ("residual_rms_nm", "open_loop_rms_nm", "strehl")
            )
        )
        over = plant.step_s - plant.bench_s
        row = plant.metrics_row()
        st = plant.reader.stats
        out = {
            "frames": frames,
            "lost": int(st.dropped + int(row.get("dm_dropped", 0))),
            "torn": int(plant.stats.torn),
            "out_of_order": int(st.out_of_order),
            "bit_identical": same,
            "overhead_p50_us": _percentile_us(over, 50),
            "overhead_p99_us": _percentile_us(over, 99),
            "inprocess_frame_us": ref.wall_s / frames * 1e6,
            "shm_frame_us": res.wall_s / frames * 1e6,
            "scenario": scenario,
            "seed": seed,
            "gain": gain,
            "format": fmt,
            "spin_us": spin_us,
            "port": port,
            "residual_var_inprocess": ref.summary()["residual_var"],
            "residual_var_shm": res.summary()["residual_var"],
        }
        return out
    finally:
        if plant is not None:
            plant.close()
        emu.stop()
