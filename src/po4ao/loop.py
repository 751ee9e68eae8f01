"""The one control loop used by warm-up, integrator runs and PO4AO episodes.

Per frame ``t`` (see docs/architecture.md)::

    a_t = controller.act(history)          # integrator | policy | integrator + noise
    v_t = clip(l v_{t-1} + a_t)            # CommandIntegrator
    plant.write_command(copy of v_t)       # only a plant with the optional split (docs/plants.md); v_t if it copies
    controller.after_write(history, a_t)   # only a controller that has it: off the critical path
    o_{t+1} = plant.read_observation()     # or plant.step(copy of v_t): the pipeline contract
    history.push(a_t, o_{t+1}); recorder.append(a_t, o_{t+1}); metrics; frame_hook

``after_write`` runs once the command is written and before the history receives a_t and
o_{t+1}: for a plant with ``write_command``/``read_observation`` (a real RTC,
:class:`po4ao.rtc.plant.RTCPlant`) between the DM write and the wait for the next
measurement; for a plant with ``step`` only (an in-process simulator, whose ``step`` is
both the hand-over and the wait) just before ``step``.  Either way it is never between a
measurement and the command computed from it.

An optional stamper (:class:`po4ao.agent.timing.LatencyRecorder`) timestamps the stages
of every frame in the same loop.

The loop keeps its state (history, command, time) between :meth:`ControlLoop.run`
calls, so consecutive episodes continue the same closed loop.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field

import torch

from .control.history import CommandIntegrator, History
from .pipeline import PipelineError, check_observation

__all__ = ["ControlLoop", "LoopResult", "LoopBridge", "run_loop", "settle_frames", "plant_clock", "release_plant"]

CLOCKS = ("lockstep", "free")


def plant_clock(plant) -> str:
    """``"free"`` for a plant that runs on its own clock, ``"lockstep"`` for one that waits for each command.

    The contract's optional ``clock`` attribute (docs/plants.md).  A plant without it is
    ``"lockstep"`` (every simulator waits for ``step``); a real RTC declares ``"free"``:
    its camera runs whether or not a command came, so a loop that pauses leaves the DM
    frozen and a command that is late is applied late or not at all.
    """
    c = getattr(plant, "clock", "lockstep")
    if c not in CLOCKS:
        raise PipelineError(f"{type(plant).__name__}.clock is {c!r}: expected one of {', '.join(CLOCKS)}")
    return c


def settle_frames(frames: int) -> int:
    """Frames discarded as loop settling: 20% of the run, at most 200."""
    return min(200, frames // 5)


@dataclass
class LoopResult:
    """Per-frame metrics of one :meth:`ControlLoop.run` call (tensors on the CPU).

    Attributes
    ----------
    obs_sq : torch.Tensor
        ``(frames, batch)`` ‖o_{t+1}‖² (normalised units²), the paper's negative reward.
    residual_rms_nm, open_loop_rms_nm, strehl : torch.Tensor or None
        ``(frames, batch)`` plant metrics when the plant provides ``metrics()``.
    wall_s : float
        Wall time of the run.
    """

    obs_sq: torch.Tensor
    residual_rms_nm: torch.Tensor | None = None
    open_loop_rms_nm: torch.Tensor | None = None
    strehl: torch.Tensor | None = None
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(self.obs_sq.shape[0])

    def residual_var_per_system(self, settle: int | None = None) -> torch.Tensor:
        """Mean ‖o‖² per frame after ``settle`` frames (default :func:`settle_frames`), ``(batch,)``.

        A diverged (non-finite) system reports ``inf``.
        """
        s = settle_frames(self.frames) if settle is None else settle
        v = self.obs_sq[s:].double().mean(0)
        return torch.where(torch.isfinite(v), v, torch.full_like(v, float("inf")))

    def summary(self, settle: int | None = None) -> dict:
        """Scalar summary of system 0 after settling."""
        s = settle_frames(self.frames) if settle is None else settle
        out = {"frames": self.frames, "residual_var": float(self.residual_var_per_system(s)[0])}
        # RMS of a residual over the run = sqrt(mean variance)
        if self.residual_rms_nm is not None:
            out["residual_rms_nm"] = float(self.residual_rms_nm[s:, 0].double().pow(2).mean().sqrt())
        if self.open_loop_rms_nm is not None:
            out["open_loop_rms_nm"] = float(self.open_loop_rms_nm[:, 0].double().pow(2).mean().sqrt())
        if self.strehl is not None:
            out["strehl"] = float(self.strehl[s:, 0].double().mean())
        out["wall_s"] = self.wall_s
        return out


class _FrameMetrics:
    """Preallocated per-frame ‖o‖² and the plant metrics it reports (each key optional)."""

    KEYS = ("residual_rms_nm", "open_loop_rms_nm", "strehl")

    def __init__(self, frames: int, batch: int, device, plant=None):
        self.obs_sq = torch.zeros((frames, batch), device=device)
        self.frames, self.batch, self.device = frames, batch, device
        self.plant = plant
        self.cols: dict[str, torch.Tensor] | None = None  # allocated at the first frame, for the keys present

    def record(self, i: int, o: torch.Tensor) -> None:
        torch.sum(o * o, dim=(1, 2), out=self.obs_sq[i])
        if self.plant is not None:
            m = self.plant.metrics()
            if self.cols is None:
                self.cols = {k: torch.zeros((self.frames, self.batch), device=self.device) for k in self.KEYS if k in m}
            for k, col in self.cols.items():
                col[i] = m[k]

    def result(self, wall: float) -> LoopResult:
        if not bool(torch.isfinite(self.obs_sq).all()):
            raise PipelineError("non-finite observation norm in the loop (NaN/Inf from the plant or controller)")
        res = LoopResult(obs_sq=self.obs_sq.cpu(), wall_s=wall)
        for k, col in (self.cols or {}).items():
            setattr(res, k, col.cpu())
        return res


class ControlLoop:
    """Closed loop around one pipeline: history, command integrator and time.

    Parameters
    ----------
    plant : Pipeline
        Anything implementing the pipeline contract.
    k : int
        History length kept for controllers that need it (the integrator needs 1).
    leak : float
        Leak of the command integrator.
    device : str or torch.device, optional
        Device of history and commands (the inference device); default: the plant's.
    validate : bool
        Check every observation against the contract (shape, dtype, NaN, mask); cheap
        checks that turn a broken RTC stream into a clear error.
    """

    def __init__(self, plant, k: int = 1, leak: float = 0.99, device=None, validate: bool = False):
        self.plant = plant
        self.grid = plant.grid
        self.batch = plant.batch
        self.device = torch.device(device) if device is not None else torch.device(getattr(plant, "device", "cpu"))
        self.history = History(self.batch, self.grid.shape, k, device=self.device)
        self.command = CommandIntegrator(self.grid.mask, self.batch, leak, device=self.device)
        # controllers that read the DM command (the policy's level path) find it beside the state
        self.history.command = self.command.command
        self.validate = validate
        self.t = 0
        self._has_metrics = callable(getattr(plant, "metrics", None))
        # the optional write_command/read_observation split of the contract (docs/plants.md): both or neither
        self._split = all(callable(getattr(plant, m, None)) for m in ("write_command", "read_observation"))
        # a plant that copies the command inside write_command gets the loop's own tensor (docs/plants.md)
        self._pass_command = self._split and bool(getattr(plant, "copies_command", False))

    def reset(self, seed: int | None = 0) -> torch.Tensor:
        """Reset plant, history and command; returns o_0."""
        o = self.plant.reset(seed)
        if self.validate:
            check_observation(o, self.grid, self.batch, "reset() observation")
        self.command.reset()
        self.history.reset(o.to(self.device))
        self.t = 0
        return o

    def get_state(self) -> dict:
        """Loop state (history, command, time, and the plant's if it can be checkpointed)."""
        d = {"history": self.history.get_state(), "command": self.command.command.cpu().clone(), "t": self.t}
        if callable(getattr(self.plant, "get_state", None)):
            d["plant"] = self.plant.get_state()
        return d

    def set_state(self, d: dict) -> None:
        """Restore :meth:`get_state`; a plant that cannot be checkpointed is reset instead."""
        if "plant" in d and callable(getattr(self.plant, "set_state", None)):
            self.plant.set_state(d["plant"])
        self.history.set_state(d["history"])
        self.command.command.copy_(d["command"])
        self.t = int(d["t"])

    @property
    def latest_obs(self) -> torch.Tensor:
        """o_t, ``(batch, n_act, n_act)`` (a view into the history)."""
        return self.history.latest_obs

    def run(
        self,
        controller,
        frames: int,
        recorder=None,
        progress=None,
        metrics: bool = True,
        frame_hook=None,
        stamper=None,
        tap=None,
    ) -> LoopResult:
        """Run ``frames`` frames with ``controller``; state carries over between calls.

        Parameters
        ----------
        controller : Controller
            ``act(history) -> (batch, n_act, n_act)`` action (:mod:`po4ao.control.controller`).
        recorder : optional
            Object with ``append(action, next_obs)`` called every frame (replay buffer);
            ``append(action, next_obs, command)`` (v_t) if its ``records_command`` is true.
        progress : optional
            Object with ``update(n)`` (e.g. a tqdm bar).
        metrics : bool
            Record the plant's per-frame metrics (the keys it reports).
        frame_hook : callable, optional
            ``frame_hook(t, obs)`` after each frame (safety guards, schedules, pacing).
        stamper : po4ao.agent.timing.LatencyRecorder, optional
            Stamp every frame's stages (inference, command written to host memory,
            after-write precompute, measurement available, state updated, data saved);
            off by default.
        tap : po4ao.telemetry.TelemetryTap, optional
            Telemetry of every frame (``a_t``, ``v_t``, ``o_{t+1}``, read time, guard), copied
            once the command is written: outside the end-to-end latency, like ``after_write``.
            ‖o‖², the metrics and the stamps are copied from this run's own arrays once per
            chunk.  It never waits for its writer (:mod:`po4ao.telemetry.tap`).

        Notes
        -----
        The plant receives a fresh copy of the command each frame, so a plant may keep
        it (e.g. in its own delay line) without seeing later frames overwrite it.  A
        non-finite observation (NaN/Inf from the plant, or after a NaN command) stops the
        loop with a :class:`~po4ao.pipeline.PipelineError` at once: checked every frame on
        the CPU, every 50 frames on other devices (a host synchronisation).

        A controller with ``after_write(history, action)`` (the policy's incremental step,
        :class:`po4ao.agent.inference.PolicyController`) gets it called every frame once the
        command is written, before the plant's next measurement is read (module docstring).
        """
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        b = self.batch
        fm = _FrameMetrics(frames, b, self.device, self.plant if metrics and self._has_metrics else None)
        hist, cmd, plant, validate = self.history, self.command, self.plant, self.validate
        timed = stamper is not None
        every = 1 if self.device.type == "cpu" else 50
        obs_sq = fm.obs_sq
        after_write = getattr(controller, "after_write", None)
        after_write = after_write if callable(after_write) else None
        split, pass_command = self._split, self._pass_command
        rec_cmd = recorder is not None and bool(getattr(recorder, "records_command", False))
        if timed:
            host = stamper.host_buffer(cmd.command)
            pc = time.perf_counter_ns
            if self.device.type == "cuda":
                sync = lambda: torch.cuda.synchronize(self.device)  # noqa: E731
            else:
                sync = lambda: None  # noqa: E731
        tapped = tap is not None and tap.run_begin(self, fm, stamper)
        if tapped:
            tap_frame, time_ns = tap.frame, time.time_ns
            t_obs = done = 0
        t0 = time.perf_counter()
        with torch.inference_mode(), _tap_end(tap if tapped else None, hist, lambda: (done, t_obs)):
            for i in range(frames):
                if timed:
                    t_start = pc()
                a = controller.act(hist)
                if timed:
                    sync()
                    t_inf = pc()
                v = cmd.update(a)
                if timed:
                    host.copy_(v)  # the command written to host memory (the DM's shared buffer)
                    t_cmd = pc()
                if split:
                    plant.write_command(v if pass_command else v.clone())
                if after_write is not None:
                    if timed:
                        t_pre = pc()
                    after_write(hist, a)
                    if timed:
                        sync()
                        t_pre_end = pc()
                elif timed:
                    t_pre = t_pre_end = 0
                if tapped:  # after the write, before the next measurement: outside the end to end
                    tap_frame(i, a, v, hist.latest_obs, t_obs)
                o = plant.read_observation() if split else plant.step(v.clone())
                if timed:
                    t_avail = pc()
                if tapped:
                    t_obs = time_ns()
                if validate:
                    check_observation(o, self.grid, b, f"observation at frame {self.t + 1}")
                if o.device != self.device:
                    o = o.to(self.device)
                hist.push_action(a)
                hist.push_obs(o)
                if timed:
                    sync()
                    t_state = pc()
                if rec_cmd:
                    recorder.append(a, o, v)
                elif recorder is not None:
                    recorder.append(a, o)
                if timed:
                    if recorder is not None:
                        sync()
                    stamper.stamp(i, t_avail, t_start, t_inf, t_cmd, t_state, pc(), t_pre, t_pre_end)
                fm.record(i, o)
                self.t += 1
                if tapped:
                    done = i + 1
                if i % every == 0 and not math.isfinite(float(obs_sq[i].sum())):
                    raise PipelineError(
                        f"non-finite observation at frame {self.t} (NaN/Inf from the plant, or "
                        "after a NaN command): the loop stopped"
                    )
                if frame_hook is not None:
                    frame_hook(self.t, o)
                if progress is not None and (i + 1) % 100 == 0:
                    progress.update(100)
        if progress is not None and frames % 100:
            progress.update(frames % 100)
        return fm.result(time.perf_counter() - t0)


class _tap_end:
    """At the end of a run (also one that raised): the tap gets the last complete frame."""

    __slots__ = ("tap", "hist", "state")

    def __init__(self, tap, hist, state):
        self.tap, self.hist, self.state = tap, hist, state

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.tap is not None:
            n, t = self.state()
            self.tap.run_end(n, self.hist.latest_obs, t)
        return False


def release_plant(plant, how: str = "zero") -> str | None:
    """Leave a bench's DM in the safe state once po4ao stops controlling it (``safety.dm_on_exit``).

    Parameters
    ----------
    plant : Pipeline
        A plant that is not ``reproducible`` (hardware); a simulator is left alone.
    how : {"zero", "hold"}
        ``"zero"`` writes one zero command (``write_command`` when the plant has the split,
        so nothing waits for a frame; ``step`` otherwise); ``"hold"`` writes nothing.

    Returns
    -------
    str or None
        What the DM now holds, for the log; None for a reproducible plant.
    """
    if bool(getattr(plant, "reproducible", True)):
        return None
    if how == "hold":
        return "the DM holds po4ao's last command (safety.dm_on_exit = 'hold')"
    if how != "zero":
        raise ValueError(f"safety.dm_on_exit {how!r}: expected 'zero' or 'hold'")
    zero = torch.zeros((plant.batch,) + tuple(plant.grid.shape))
    with torch.inference_mode():
        if callable(getattr(plant, "write_command", None)):
            plant.write_command(zero)
        else:
            plant.step(zero)
    return "the DM was set to a zero command (safety.dm_on_exit = 'zero')"


class LoopBridge:
    """Keep a free-running plant's loop closed with ``controller`` while the calling thread works.

    A real RTC does not wait while po4ao trains, saves a checkpoint or pre-trains: without
    a controller the DM stays frozen on its last command while the turbulence moves on.
    Inside ``with LoopBridge(loop, integrator):`` a thread runs ``loop`` in chunks of
    ``chunk`` frames (nothing recorded into a replay buffer) until the block ends and at
    least ``min_frames`` frames ran, so the history the next episode starts from is
    fresh.  With ``enabled=False`` (a lockstep plant: it waits, and sync mode stays
    bit-identical) it does nothing.

    Parameters
    ----------
    loop : ControlLoop
        The loop to keep running (nothing else may use it inside the block).
    controller : Controller
        What closes the loop meanwhile (the best-gain integrator).
    min_frames : int
        Frames run at least, however short the block: ``k + 1`` or more refills a
        history of length ``k``.
    chunk : int
        Frames per :meth:`ControlLoop.run` call: the block's end waits at most one chunk.
    enabled : bool
        False: a no-op context.
    switch_s : float
        The interpreter's thread switch interval while the bridge runs (``sys.setswitchinterval``,
        restored after): how long the bridge may wait for the GIL while the caller works in Python.

    Telemetry: :meth:`record` before :meth:`start` makes the bridge's thread record its frames
    as one episode of the ``"bridge"`` stream (phase ``"bridge"``, policy version -1), closed by
    :meth:`stop`; the thread owns the telemetry tap in between.

    Attributes
    ----------
    frames : int
        Frames run by the bridge.
    wall_s : float
        Its wall time (s).
    mean_obs_sq, residual_rms_nm : float or None
        Mean ‖o‖² per frame and RMS true residual (nm, when the plant reports it) over those frames.

    Raises
    ------
    Exception
        Whatever the plant raised in the bridge's thread (a stream timeout, a NaN frame),
        re-raised when the block ends (unless the block itself raised).
    """

    def __init__(
        self,
        loop: ControlLoop,
        controller,
        min_frames: int = 0,
        chunk: int = 10,
        enabled: bool = True,
        switch_s: float = 0.0005,
    ):
        self.loop, self.controller = loop, controller
        self.switch_s = float(switch_s)
        self._switch = sys.getswitchinterval()
        self.min_frames, self.chunk, self.enabled = int(min_frames), max(1, int(chunk)), bool(enabled)
        self.frames = 0
        self.wall_s = 0.0
        self.mean_obs_sq: float | None = None
        self.residual_rms_nm: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._sums = [0.0, 0.0, 0]  # sum of ‖o‖², sum of residual², frames with a residual
        self._tel = None  # (telemetry, episode, label, capacity, close_first) from record()
        self._recording = False  # the bridge's telemetry episode is open

    def record(self, telemetry, episode: int, label: str, capacity: int, close_first: bool = False) -> LoopBridge:
        """Record the bridge's frames into ``telemetry`` (:class:`po4ao.telemetry.Telemetry`); returns ``self``.

        Parameters
        ----------
        telemetry : Telemetry or None
            None: record nothing.
        episode : int
            The bridge episode's number in the ``"bridge"`` stream (the main episode it follows).
        label : str
            Why the integrator holds the loop (``"training"``, ``"end of training"``), kept in the index entry.
        capacity : int
            Frames recorded at most; the index entry's ``frames_run`` counts all the bridge ran.
        close_first : bool
            The bridge's thread first closes the telemetry episode still open (the one whose
            last frame the bridge follows), so the loop is never left without a controller meanwhile.
        """
        if telemetry is not None and self.enabled:
            self._tel = (telemetry, int(episode), str(label), max(1, int(capacity)), bool(close_first))
        return self

    def _begin_recording(self):
        tel, episode, _, capacity, close_first = self._tel
        if close_first:
            tel.end_episode(complete=True)
        tel.begin_episode(episode, "bridge", capacity, self.loop.t, policy_version=-1, stream="bridge")
        self._recording = True
        return tel.tap

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            tap = self._begin_recording() if self._tel is not None else None
            while not self._stop.is_set() or self.frames < self.min_frames:
                # once told to stop, only the frames still owed to min_frames
                n = self.chunk if not self._stop.is_set() else min(self.chunk, self.min_frames - self.frames)
                res = self.loop.run(self.controller, n, tap=tap)
                self.frames += n
                self._sums[0] += float(res.obs_sq[:, 0].double().sum())
                if res.residual_rms_nm is not None:
                    self._sums[1] += float(res.residual_rms_nm[:, 0].double().pow(2).sum())
                    self._sums[2] += n
        except BaseException as e:  # noqa: BLE001 - handed to the calling thread
            self._error = e
        finally:
            self.wall_s = time.perf_counter() - t0

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop` of an enabled bridge."""
        return self._thread is not None

    def start(self) -> LoopBridge:
        """Start closing the loop in the bridge's thread (a no-op when disabled); returns ``self``."""
        if self.enabled and self._thread is None:
            # the caller's Python work (a training round) and the bridge share the GIL: a thread that
            # wants it waits up to the switch interval (5 ms by default, a frame at 200 Hz) each time
            self._switch = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch, self.switch_s))
            self._thread = threading.Thread(target=self._run, name="po4ao-loop-bridge", daemon=True)
            self._thread.start()
        return self

    def stop(self, raise_error: bool = True) -> LoopBridge:
        """Stop after the frames still owed to ``min_frames``; the loop is the caller's again.

        Re-raises what the plant raised in the bridge's thread unless ``raise_error`` is False
        (the caller is already handling an error).
        """
        if self._thread is None:
            return self
        self._stop.set()
        self._thread.join()
        self._thread = None
        sys.setswitchinterval(self._switch)
        if self._recording:
            self._recording = False
            self._tel[0].end_episode(complete=self._error is None, frames_run=self.frames, label=self._tel[2])
        if self.frames:
            self.mean_obs_sq = self._sums[0] / self.frames
        if self._sums[2]:
            self.residual_rms_nm = math.sqrt(self._sums[1] / self._sums[2])
        if self._error is not None and raise_error:
            raise self._error
        return self

    def __enter__(self) -> LoopBridge:
        return self.start()

    def __exit__(self, et, ev, tb) -> None:
        self.stop(raise_error=et is None)

    def stats(self) -> dict:
        """``bridge_frames``, ``bridge_s``, ``bridge_mean_obs_sq`` (and ``bridge_residual_rms_nm``); ``{}`` if disabled."""
        if not self.enabled:
            return {}
        d = {"bridge_frames": self.frames, "bridge_s": self.wall_s, "bridge_mean_obs_sq": self.mean_obs_sq}
        if self.residual_rms_nm is not None:
            d["bridge_residual_rms_nm"] = self.residual_rms_nm
        return d


def run_loop(
    plant, controller, frames: int, seed: int | None = 0, leak: float = 0.99, k: int = 1, progress=None, tap=None
) -> LoopResult:
    """Reset ``plant`` with ``seed`` and run ``controller`` for ``frames`` frames (``tap``: as :meth:`ControlLoop.run`'s)."""
    loop = ControlLoop(plant, k=k, leak=leak)
    loop.reset(seed)
    return loop.run(controller, frames, progress=progress, tap=tap)
