"""The training worker: Algorithm 3 of the paper next to the control loop.

The worker owns its own :class:`~po4ao.learning.trainer.Trainer` (on the training
device) and reads the agent's replay buffers *in place*: in ``process`` mode their
tensors were moved to shared memory once (``EpisodeBuffer.share_memory``), episode
completion flags included, so nothing but small messages ever goes through a queue.

Protocol (all through the shared ``ctrl`` int64 tensor, indices below):

* the control side writes ``EPISODES`` = episodes completed so far at each boundary;
* whenever ``EPISODES`` grew since its last round, the worker runs one round of
  ``K_d`` dynamics + ``K_p`` policy steps on the data collected so far, then publishes
  the policy into the :class:`~po4ao.realtime.slot.WeightSlot` as the next version;
* it reports each round (losses, timings, ``ROUND_EP`` = episodes it trained on) with a
  small message, and every ``snapshot_every`` rounds (and when stopped) a serialised
  trainer snapshot for checkpoints and respawns;
* ``STOP`` = 1 ends it between two gradient steps (a partial round is not published).

A training window is sampled only from episodes whose ``complete`` flag is still set
*after* the window was gathered (the control side clears the flag before it starts
overwriting a slot), so windows never mix a recycled slot's old and new episode.
"""

from __future__ import annotations

import io
import os
import queue
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field

import torch

from ..learning.replay import Batch, ReplayMixture
from ..learning.trainer import Trainer
from .slot import FlatLayout, WeightSlot

__all__ = ["WorkerSpec", "TrainingWorker", "ConsistentSampler", "serialise", "deserialise"]

STOP, EPISODES, ROUNDS, ROUND_EP, BUSY, FAILED, PID, HEARTBEAT = range(8)
N_CTRL = 8


def serialise(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def deserialise(data: bytes):
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)


@dataclass
class WorkerSpec:
    """Everything a worker needs to build its trainer (picklable for ``spawn``)."""

    cfg: object
    mask: torch.Tensor
    projector: torch.Tensor
    skip_gain: float
    seed: int
    trainer_state: bytes
    first_version: int
    start_episodes: int
    snapshot_every: int = 1
    threads: int = 1
    faults: dict = field(default_factory=dict)
    """Testing: ``{"nan_round": r, "explode_round": r, "crash_round": r, "hang_round": r}``
    (rounds counted from this worker's start)."""


class ConsistentSampler:
    """An :class:`EpisodeBuffer` view whose windows come only from episodes still complete after the gather."""

    def __init__(self, buf, retries: int = 10):
        self.buf = buf
        self.retries = retries

    @property
    def n_complete(self) -> int:
        return self.buf.n_complete

    def sample(self, n: int, generator: torch.Generator, device="cpu") -> Batch:
        b, k = self.buf, self.buf.k
        steps = torch.arange(-k, 1)
        for _ in range(self.retries):
            e, t = b.window_indices(n, generator)
            idx = t[:, None] + steps[None, :]
            obs = b.obs[e[:, None], idx]
            acts = b.act[e[:, None], idx]
            nxt = b.obs[e, t + 1]
            if bool(b.complete[e].all()):  # no slot was recycled while we read it
                states = torch.cat([obs, acts[:, :-1]], dim=1)
                return Batch((states.to(device), acts[:, -1].to(device), nxt.to(device)))
        raise RuntimeError("could not sample a consistent minibatch (episodes recycled too fast)")


def worker_loop(spec: WorkerSpec, warm, replay, slot: WeightSlot, ctrl: torch.Tensor, out) -> None:
    """Train one round per batch of new episodes until ``ctrl[STOP]``; see the module docstring."""
    cfg = spec.cfg
    trainer = Trainer(cfg, spec.mask, spec.projector, skip_gain=spec.skip_gain, seed=spec.seed)
    trainer.load_state_dict(deserialise(spec.trainer_state))
    layout = FlatLayout(trainer.policy)
    flat = torch.empty(layout.numel, dtype=torch.float32)
    data = ReplayMixture(ConsistentSampler(warm), ConsistentSampler(replay), cfg.replay.warmup_fraction)
    sleep = float(cfg.realtime.step_sleep_s)
    faults = spec.faults or {}

    def should_stop() -> bool:
        ctrl[HEARTBEAT] = time.monotonic_ns()
        if sleep:
            end = time.monotonic() + sleep
            while time.monotonic() < end and not int(ctrl[STOP]):
                time.sleep(min(0.01, sleep))
        return bool(int(ctrl[STOP]))

    version = int(spec.first_version)
    last_ep = int(spec.start_episodes)
    n_rounds = 0
    while not int(ctrl[STOP]):
        ep = int(ctrl[EPISODES])
        ctrl[HEARTBEAT] = time.monotonic_ns()
        if ep <= last_ep:
            time.sleep(0.002)
            continue
        last_ep = ep
        ctrl[BUSY] = 1
        t_start = time.monotonic()
        stats = trainer.train_round(data, cfg.training.dynamics_steps, cfg.training.policy_steps, should_stop)
        if int(ctrl[STOP]):
            break
        n_rounds += 1
        if faults.get("crash_round") == n_rounds:
            raise RuntimeError(f"injected trainer failure in round {n_rounds}")
        if faults.get("hang_round") == n_rounds:
            while not int(ctrl[STOP]):
                time.sleep(0.01)
            break
        layout.flatten(trainer.policy, out=flat)
        if faults.get("nan_round") == n_rounds:
            flat[layout.param_mask.nonzero()[0]] = float("nan")
        if faults.get("explode_round") == n_rounds:
            flat[layout.param_mask] *= 1e4
        version += 1
        slot.write(flat, version)
        ctrl[ROUNDS] += 1
        ctrl[ROUND_EP] = ep
        ctrl[BUSY] = 0
        t_end = time.monotonic()
        out.put({"kind": "round", "version": version, "episodes_seen": ep, "t_start": t_start, "t_end": t_end,
                 **stats})
        if spec.snapshot_every and n_rounds % spec.snapshot_every == 0:
            out.put({"kind": "snapshot", "version": version, "trainer": serialise(trainer.state_dict())})
    ctrl[BUSY] = 0
    out.put({"kind": "snapshot", "version": version, "trainer": serialise(trainer.state_dict()), "final": True})


def _entry(spec, warm, replay, slot, ctrl, out, in_process: bool) -> None:
    if in_process:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the control side stops us (Ctrl-C reaches the group)
        if spec.threads:
            torch.set_num_threads(spec.threads)
    ctrl[PID] = os.getpid()
    try:
        worker_loop(spec, warm, replay, slot, ctrl, out)
    except BaseException as e:  # report, then die: the control side notices and may respawn
        ctrl[FAILED] = 1
        ctrl[BUSY] = 0
        try:
            out.put({"kind": "error", "message": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()})
        except Exception:
            pass
        if in_process:
            raise SystemExit(1) from None


class TrainingWorker:
    """A training worker in a thread or a spawned process (never blocks the caller).

    Parameters
    ----------
    mode : {"thread", "process"}
    spec : WorkerSpec
    warm, replay : EpisodeBuffer
        The agent's buffers (``process``: already in shared memory).
    slot : WeightSlot
        Where new weights are published (``process``: in shared memory).
    """

    def __init__(self, mode: str, spec: WorkerSpec, warm, replay, slot: WeightSlot):
        if mode not in ("thread", "process"):
            raise ValueError(f"worker mode must be 'thread' or 'process', got {mode!r}")
        self.mode = mode
        self.spec = spec
        self.ctrl = torch.zeros(N_CTRL, dtype=torch.int64)
        self.ctrl[EPISODES] = spec.start_episodes
        self.ctrl[ROUND_EP] = spec.start_episodes
        if mode == "process":
            self.ctrl.share_memory_()
            ctx = torch.multiprocessing.get_context("spawn")
            self.queue = ctx.Queue()
            self._handle = ctx.Process(target=_entry, args=(spec, warm, replay, slot, self.ctrl, self.queue, True),
                                       name="po4ao-trainer", daemon=True)
        else:
            self.queue = queue.Queue()
            self._handle = threading.Thread(target=_entry, args=(spec, warm, replay, slot, self.ctrl, self.queue, False),
                                            name="po4ao-trainer", daemon=True)
        self.stopping = False

    def start(self) -> "TrainingWorker":
        self._handle.start()
        return self

    # ------------------------------------------------------------ control side
    def notify(self, episodes_done: int) -> None:
        """Tell the worker how many episodes are complete (new data)."""
        self.ctrl[EPISODES] = int(episodes_done)

    def poll(self) -> list[dict]:
        """Messages received so far (non-blocking)."""
        msgs = []
        while True:
            try:
                msgs.append(self.queue.get_nowait())
            except queue.Empty:
                return msgs
            except Exception as e:  # a message that cannot be unpickled: report it, keep going
                msgs.append({"kind": "error", "message": f"unreadable worker message ({type(e).__name__}: {e})"})
                return msgs

    def alive(self) -> bool:
        return self._handle.is_alive()

    @property
    def failed(self) -> bool:
        """The worker died without being asked to stop."""
        if self.stopping:
            return False
        if bool(int(self.ctrl[FAILED])):
            return True
        if self.mode == "process":
            return self._handle.exitcode is not None
        return not self._handle.is_alive()

    @property
    def busy(self) -> bool:
        return bool(int(self.ctrl[BUSY]))

    @property
    def rounds(self) -> int:
        return int(self.ctrl[ROUNDS])

    @property
    def round_episodes(self) -> int:
        """Episodes the last completed round trained on."""
        return int(self.ctrl[ROUND_EP])

    @property
    def pid(self) -> int | None:
        if self.mode == "process":
            return self._handle.pid
        return None

    def stop(self, timeout: float = 30.0) -> list[dict]:
        """Ask the worker to stop, wait for it (its final snapshot included), return its last messages."""
        self.stopping = True
        self.ctrl[STOP] = 1
        msgs = []
        deadline = time.monotonic() + timeout
        got_final = False
        while time.monotonic() < deadline:
            try:
                m = self.queue.get(timeout=0.05)
                msgs.append(m)
                if m.get("final") or m.get("kind") == "error":
                    got_final = True
                    break
            except queue.Empty:
                if not self._handle.is_alive():
                    break
            except Exception:
                break
        msgs.extend(self.poll())
        self._handle.join(timeout=max(0.1, deadline - time.monotonic()) if not got_final else 5.0)
        if self.mode == "process" and self._handle.is_alive():
            self._handle.terminate()
            self._handle.join(timeout=5.0)
        if self.mode == "process":
            self.queue.close()
        return msgs

    def kill(self) -> None:
        """Testing: kill the worker process abruptly (SIGKILL)."""
        if self.mode != "process":
            raise RuntimeError("only a process worker can be killed")
        os.kill(self._handle.pid, signal.SIGKILL)
