"""Per-frame latency recording, real-time pacing of the simulated loop, core pinning."""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from ..learning.config import parse_pin_cores

__all__ = ["LatencyRecorder", "Pacer", "CorePinning", "chain_hooks", "latency_stats"]

# columns of LatencyRecorder.ns
AVAIL, START, INFER, CMD, STATE, SAVE, PRE, PRE_END = range(8)


class LatencyRecorder:
    """Timestamps (``perf_counter_ns``) of the stages of every frame, preallocated.

    Passed as ``ControlLoop.run(..., stamper=rec)``; the loop then stamps, per frame:
    measurement available (``plant.step`` returned), start of inference, action ready,
    command written to host memory (``host_command`` copy), state updated (history push),
    data saved (recorder).  On CUDA the loop synchronises at each stamp so that the
    component times are real (end to end needs no extra synchronisation: the copy of
    the command to host memory waits for it).

    Derived per frame (µs): ``state`` = history push, ``inference`` = policy forward,
    ``save`` = replay append, ``end_to_end`` = measurement available -> command written
    (state + save + metrics + hooks + inference + command update + host copy),
    ``after_write`` = the controller's precompute after the write (``after_write``; 0 for a
    controller without it).  The precompute runs after the command is written and before
    the next measurement is read, so it is *not* part of ``end_to_end``; it is reported
    on its own (it has to fit in the time the plant takes to deliver the next measurement).
    """

    def __init__(self, capacity: int, command_shape=None):
        self.capacity = int(capacity)
        self.ns = np.zeros((self.capacity, 8), dtype=np.int64)
        self.e2e_valid = np.zeros(self.capacity, dtype=bool)
        self.n = 0
        self.host_command = torch.zeros(command_shape) if command_shape is not None else None

    def clear(self) -> None:
        self.n = 0
        self.e2e_valid[:] = False

    def stamp(
        self,
        i: int,
        t_avail: int,
        t_start: int,
        t_inf: int,
        t_cmd: int,
        t_state: int,
        t_save: int,
        t_pre: int = 0,
        t_pre_end: int = 0,
    ) -> None:
        """Record frame ``i`` of the current run (ns); end to end is valid from the second frame.

        ``t_pre``, ``t_pre_end``: start and end of the controller's ``after_write`` (equal
        when there is none)."""
        r = self.n
        if r < self.capacity:
            row = self.ns[r]
            row[AVAIL], row[START], row[INFER], row[CMD], row[STATE], row[SAVE], row[PRE], row[PRE_END] = (
                t_avail,
                t_start,
                t_inf,
                t_cmd,
                t_state,
                t_save,
                t_pre,
                t_pre_end,
            )
            self.e2e_valid[r] = i > 0
            self.n = r + 1

    def host_buffer(self, like: torch.Tensor) -> torch.Tensor:
        if self.host_command is None or self.host_command.shape != like.shape:
            pin = like.device.type == "cuda"
            self.host_command = torch.zeros(like.shape, dtype=like.dtype, pin_memory=pin)
        return self.host_command

    def stats(self) -> dict:
        return latency_stats(self)


def _pct(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"p50_us": None, "p99_us": None, "p999_us": None, "max_us": None, "jitter_us": None, "mean_us": None}
    return {
        "p50_us": float(np.percentile(x, 50)),
        "p99_us": float(np.percentile(x, 99)),
        "p999_us": float(np.percentile(x, 99.9)),
        "max_us": float(x.max()),
        "jitter_us": float(x.std()),
        "mean_us": float(x.mean()),
    }


def latency_stats(rec: LatencyRecorder, skip: int = 0) -> dict:
    """p50/p99/p99.9/max/std of the end-to-end latency; mean, p50 and p99 of each component (µs).

    Components: ``inference``, ``command``, ``state``, ``save`` (parts of the end to end) and
    ``after_write`` (the precompute after the write, not part of it)."""
    n = rec.n
    ns = rec.ns[skip:n].astype(np.float64)
    valid = rec.e2e_valid[skip:n]
    # end to end of frame i: command written in frame i - measurement available from frame i-1
    avail_prev = np.empty(len(ns))
    if len(ns):
        avail_prev[1:] = ns[:-1, AVAIL]
        avail_prev[0] = np.nan
    e2e = (ns[:, CMD] - avail_prev)[valid] / 1e3
    out = {"frames": int(len(ns)), "e2e_frames": int(valid.sum()), **_pct(e2e)}
    for name, a, b in (
        ("inference", START, INFER),
        ("command", INFER, CMD),
        ("state", AVAIL, STATE),
        ("save", STATE, SAVE),
        ("after_write", PRE, PRE_END),
    ):
        d = (ns[:, b] - ns[:, a]) / 1e3
        out[f"{name}_us"] = float(d.mean()) if len(d) else None
        out[f"{name}_p50_us"] = float(np.median(d)) if len(d) else None
        out[f"{name}_p99_us"] = float(np.percentile(d, 99)) if len(d) else None
    return out


class Pacer:
    """Holds the loop to ``hz`` frames per second (sleep, then a short spin).

    :meth:`start` (re)starts the schedule (each episode: the boundary pause is not
    counted); :meth:`frame_hook` waits for the next frame's deadline.  A frame that
    ends after its deadline counts in ``late_frames``; after a long stall the schedule
    restarts from now instead of racing to catch up.
    """

    def __init__(self, hz: float, spin_s: float = 2e-4):
        if hz <= 0:
            raise ValueError(f"hz must be > 0, got {hz}")
        self.hz = float(hz)
        self.period = 1.0 / self.hz
        self.spin_s = float(spin_s)
        self.late_frames = 0
        self.frames = 0
        self._next = None

    def start(self) -> None:
        self._next = time.perf_counter() + self.period
        self.late_frames = 0
        self.frames = 0

    def frame_hook(self, t: int, obs) -> None:
        if self._next is None:
            self.start()
        now = time.perf_counter()
        self.frames += 1
        if now > self._next:
            self.late_frames += 1
            if now > self._next + self.period:
                self._next = now  # stall: do not burst to catch up
        else:
            rest = self._next - now
            if rest > self.spin_s:
                time.sleep(rest - self.spin_s)
            while time.perf_counter() < self._next:
                pass
        self._next += self.period


def chain_hooks(*hooks):
    """One ``frame_hook(t, obs)`` calling every non-None hook in order (None if there is none)."""
    hs = [h for h in hooks if h is not None]
    if not hs:
        return None
    if len(hs) == 1:
        return hs[0]

    def hook(t, obs):
        for h in hs:
            h(t, obs)

    return hook


def _available_cores() -> set[int] | None:
    """Cores this process may run on (None where affinity cannot be set: not Linux)."""
    if not (hasattr(os, "sched_getaffinity") and hasattr(os, "sched_setaffinity")):
        return None
    return set(os.sched_getaffinity(0))


class CorePinning:
    """The control thread on one core, the training worker on the others (``realtime.pin_cores``).

    Parameters
    ----------
    spec : str
        ``"auto"``: the first core this process may use for control and the others for
        training, when there are at least 2 (otherwise, or where affinity cannot be set,
        nothing is pinned); ``"off"``; ``"C:T[,T...]"``: those cores, which must be
        available to the process.
    available : set of int, optional
        The cores to choose from (default: the process's affinity, ``os.sched_getaffinity``).

    Attributes
    ----------
    control : int or None
        The control thread's core (None: no pinning).
    training : tuple of int or None
        The training worker's cores.

    Raises
    ------
    ValueError
        Naming ``realtime.pin_cores``: a malformed spec, or cores the process may not use.

    Notes
    -----
    ``os.sched_setaffinity(0, ...)`` applies to the calling *thread* on Linux, so
    :meth:`pin_control` pins the thread that calls it (the loop's) and
    :meth:`pin_training` is called first thing in the worker thread or process, before
    its torch thread pool exists (threads inherit the affinity of their creator).
    """

    def __init__(self, spec: str = "auto", available: set[int] | None = None):
        try:
            parsed = parse_pin_cores(spec)
        except ValueError as e:
            raise ValueError(f"realtime.pin_cores: {e}") from None
        avail = _available_cores() if available is None else set(available)
        self.spec = spec
        self.control: int | None = None
        self.training: tuple[int, ...] | None = None
        self._saved: set[int] | None = None
        if parsed == "off":
            return
        if parsed == "auto":
            if avail is None or len(avail) < 2:
                return  # one core (or no affinity API): nothing to separate
            cores = sorted(avail)
            self.control, self.training = cores[0], tuple(cores[1:])
            return
        if avail is None:
            raise ValueError(
                f"realtime.pin_cores = {spec!r}: core pinning needs os.sched_setaffinity (Linux); use 'auto' or 'off'"
            )
        c, t = parsed
        missing = sorted({c, *t} - avail)
        if missing:
            raise ValueError(
                f"realtime.pin_cores = {spec!r}: core(s) {missing} not available to this process "
                f"(available: {sorted(avail)})"
            )
        self.control, self.training = c, t

    @property
    def active(self) -> bool:
        """Cores were chosen (the option is on and applies here)."""
        return self.control is not None

    @property
    def pinned(self) -> bool:
        """:meth:`pin_control` ran and :meth:`restore` has not yet."""
        return self._saved is not None

    def pin_control(self) -> None:
        """Pin the calling thread to the control core (remembering its affinity for :meth:`restore`)."""
        if self.control is None:
            return
        if self._saved is None:
            self._saved = set(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {self.control})

    def restore(self) -> None:
        """Give the thread that called :meth:`pin_control` its previous affinity back."""
        if self._saved is not None:
            os.sched_setaffinity(0, self._saved)
            self._saved = None

    def pin_training(self) -> None:
        """Pin the calling thread (the training worker's) to the training cores."""
        if self.training is not None:
            os.sched_setaffinity(0, set(self.training))

    def describe(self) -> str:
        if self.control is None:
            return "no core pinning"
        return f"control thread on core {self.control}, training worker on core(s) {list(self.training)}"
