"""Training behind one interface: ``sync``, ``thread`` or ``process`` (Algorithm 3 of the paper).

The agent talks to a *training* object and never to a trainer directly:

``pretrain()``
    The end of the warm-up: fix the input scales from the warm-up buffer, run the
    warm-up round (300 dynamics + 150 policy steps in Table 1) and publish the policy.
    The loop waits for it, as in the paper.
``episode_done(n)``
    ``n`` episodes are now complete in the replay buffer.  ``sync`` trains one round
    (K_d dynamics + K_p policy steps) right away; ``thread``/``process`` only tell the
    worker, which trains one round whenever new episodes arrived, on everything
    collected so far.  Returns what the metrics row reports (round statistics, health).
``trainer_state()`` / ``stop()``
    A trainer state for checkpoints; stop the worker (a partial round is never published).

Every mode publishes through the same :class:`~po4ao.agent.slot.WeightSlot` (one flat
float32 vector per version); the agent takes the newest complete version at the next
episode boundary.  Adding a training mode means one class here and one entry in
:func:`make_training`.

The worker (thread or spawned process) owns its own trainer, built by
``TrainingSpec.trainer_factory`` (default :class:`~po4ao.learning.trainer.Trainer`, the
extension point for other training schemes), and reads the agent's replay buffers *in
place*: in ``process`` mode their tensors are moved to shared memory once, episode
completion flags included, so nothing but small messages goes through a queue:

* the control side writes ``EPISODES`` = episodes completed so far at each boundary;
* whenever ``EPISODES`` grew since its last round, the worker trains one round and
  publishes the policy as the next version;
* it reports each round (losses, timings, ``ROUND_EP`` = episodes it trained on) with a
  small message, and every ``snapshot_every`` rounds (and when stopped) a serialised
  trainer snapshot for checkpoints and respawns;
* ``STOP`` = 1 ends it between two gradient steps.

A worker that dies is noticed at the next boundary and respawned from its last snapshot
(``realtime.respawn``, at most ``realtime.max_respawns`` times); control never stops.
"""

from __future__ import annotations

import io
import os
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..learning.replay import ReplayMixture
from ..learning.trainer import Trainer
from .slot import FlatLayout, WeightSlot
from .timing import CorePinning

__all__ = [
    "TrainingSpec",
    "SyncTraining",
    "ParallelTraining",
    "TrainingWorker",
    "make_training",
    "serialise",
    "deserialise",
]

STOP, EPISODES, ROUNDS, ROUND_EP, BUSY, FAILED, PID, HEARTBEAT = range(8)
N_CTRL = 8

ROUND_KEYS = ("dynamics_loss", "policy_loss", "dynamics_s", "policy_s", "train_s", "dynamics_steps", "policy_steps")
"""Statistics of one training round (:meth:`Trainer.train_round`), copied into metrics rows."""


def serialise(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def deserialise(data: bytes):
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


@dataclass
class TrainingSpec:
    """Everything needed to build a trainer (picklable for ``spawn``)."""

    cfg: Any
    """The run's :class:`~po4ao.learning.config.PO4AOConfig`."""
    mask: torch.Tensor
    """``(H, W)`` valid-actuator mask."""
    projector: torch.Tensor
    """``(n_valid, n_valid)`` modal projector P_m."""
    skip_gain: float
    """Initial integrator skip of the policy."""
    seed: int
    """Seeds initialisation and minibatch sampling."""
    trainer_factory: Callable = Trainer
    """``factory(cfg, mask, projector, skip_gain=..., seed=...)`` -> trainer; a module-level
    callable (``process`` mode pickles it)."""
    modes: torch.Tensor | None = None
    """``(n_valid, m)`` controlled modes for ``nn.modal_gain`` (passed as ``modes=`` when set)."""
    delay: int | None = None
    """The plant's total delay (frames), passed as ``delay=`` with ``nn.linear_path`` (its fit)."""

    def build(self, state: dict | None = None):
        extra = {} if self.modes is None else {"modes": self.modes}
        if self.cfg.nn.linear_path:
            extra["delay"] = self.delay
        tr = self.trainer_factory(
            self.cfg, self.mask, self.projector, skip_gain=self.skip_gain, seed=self.seed, **extra
        )
        if state is not None:
            tr.load_state_dict(state)
        return tr


# ------------------------------------------------------------------------ sync
class SyncTraining:
    """Train between episodes in the calling thread: reproducible bit for bit."""

    mode = "sync"

    def __init__(self, spec: TrainingSpec, warm, replay, log=None):
        self.spec = spec
        self.warm = warm
        self.data = ReplayMixture(warm, replay, spec.cfg.replay.warmup_fraction)
        self.trainer = spec.build()
        self.policy_template = self.trainer.policy
        self._layout = FlatLayout(self.trainer.policy)
        self.slot = WeightSlot(self._layout.numel)
        self._flat = torch.empty(self._layout.numel, dtype=torch.float32)
        self.min_version = 0  # versions at or below this were taken or rejected: never reuse a number
        self.snapshot_every = 1

    def _publish(self) -> int:
        v = max(self.slot.version, self.min_version) + 1
        self.slot.write(self._layout.flatten(self.trainer.policy, out=self._flat), v)
        return v

    def pretrain(self) -> dict:
        stats = self.trainer.pretrain(self.warm, self.data)
        stats["train_version"] = self._publish()
        return stats

    def episode_done(self, episodes_done: int) -> dict:
        stats = self.trainer.episode_round(self.data)
        stats["train_version"] = self._publish()
        return stats

    def trainer_state(self) -> dict:
        return self.trainer.state_dict()

    def load_trainer_state(self, state: dict) -> None:
        self.trainer.load_state_dict(state)

    def stop(self) -> None:
        pass


# -------------------------------------------------------------------- worker
@dataclass
class _WorkerArgs:
    spec: TrainingSpec
    trainer_state: bytes | None
    first_version: int
    start_episodes: int
    pretrain: bool
    snapshot_every: int = 1
    threads: int = 1
    cores: tuple[int, ...] | None = None
    """Pin the worker to these cores first thing (``realtime.pin_cores``); None: no pinning."""
    nice: int = 0
    """Niceness the worker adds to itself first thing (``realtime.worker_nice``)."""


def worker_loop(args: _WorkerArgs, warm, replay, slot: WeightSlot, ctrl: torch.Tensor, out) -> None:
    """Pre-train if asked, then one round per batch of new episodes until ``ctrl[STOP]``."""
    spec = args.spec
    cfg = spec.cfg
    trainer = spec.build(deserialise(args.trainer_state) if args.trainer_state is not None else None)
    layout = FlatLayout(trainer.policy)
    flat = torch.empty(layout.numel, dtype=torch.float32)
    data = ReplayMixture(warm, replay, cfg.replay.warmup_fraction)

    def should_stop() -> bool:
        ctrl[HEARTBEAT] = time.monotonic_ns()
        return bool(int(ctrl[STOP]))

    version = int(args.first_version)
    last_ep = int(args.start_episodes)
    n_rounds = 0

    def publish(stats: dict, ep: int, t_start: float, pretrain: bool) -> None:
        nonlocal version, n_rounds
        layout.flatten(trainer.policy, out=flat)
        version += 1
        slot.write(flat, version)
        n_rounds += 1
        ctrl[ROUNDS] += 1
        ctrl[ROUND_EP] = ep
        ctrl[BUSY] = 0
        out.put(
            {
                "kind": "round",
                "version": version,
                "episodes_seen": ep,
                "t_start": t_start,
                "t_end": time.monotonic(),
                "pretrain": pretrain,
                **stats,
            }
        )
        if args.snapshot_every and n_rounds % args.snapshot_every == 0:
            out.put({"kind": "snapshot", "version": version, "trainer": serialise(trainer.state_dict())})

    if args.pretrain:
        ctrl[BUSY] = 1
        t_start = time.monotonic()
        stats = trainer.pretrain(warm, data, should_stop)
        if not int(ctrl[STOP]):
            publish(stats, last_ep, t_start, True)
    while not int(ctrl[STOP]):
        ep = int(ctrl[EPISODES])
        ctrl[HEARTBEAT] = time.monotonic_ns()
        if ep <= last_ep:
            time.sleep(0.002)
            continue
        last_ep = ep
        ctrl[BUSY] = 1
        t_start = time.monotonic()
        stats = trainer.episode_round(data, should_stop)
        if int(ctrl[STOP]):
            break
        publish(stats, ep, t_start, False)
    ctrl[BUSY] = 0
    out.put({"kind": "snapshot", "version": version, "trainer": serialise(trainer.state_dict()), "final": True})


def _entry(args, warm, replay, slot, ctrl, out, in_process: bool) -> None:
    if args.cores is not None:  # before the worker's torch thread pool exists (its threads inherit it)
        try:
            os.sched_setaffinity(0, set(args.cores))
        except OSError:  # cores gone since the control side checked: run unpinned
            pass
    if args.nice > 0 and hasattr(os, "setpriority"):
        # Linux: the calling thread only (the worker thread, or the worker process's main thread, whose
        # torch threads inherit it); the control loop keeps its priority
        try:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + args.nice))
        except OSError:
            pass
    if in_process:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the control side stops us (Ctrl-C reaches the group)
        if args.threads:
            torch.set_num_threads(args.threads)
    ctrl[PID] = os.getpid()
    try:
        worker_loop(args, warm, replay, slot, ctrl, out)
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
    """A training worker in a thread or a spawned process (never blocks the caller)."""

    def __init__(self, mode: str, args: _WorkerArgs, warm, replay, slot: WeightSlot):
        if mode not in ("thread", "process"):
            raise ValueError(f"worker mode must be 'thread' or 'process', got {mode!r}")
        self.mode = mode
        self.ctrl = torch.zeros(N_CTRL, dtype=torch.int64)
        self.ctrl[EPISODES] = args.start_episodes
        self.ctrl[ROUND_EP] = args.start_episodes
        if mode == "process":
            self.ctrl.share_memory_()
            ctx = torch.multiprocessing.get_context("spawn")
            self.queue = ctx.Queue()
            self._handle = ctx.Process(
                target=_entry,
                args=(args, warm, replay, slot, self.ctrl, self.queue, True),
                name="po4ao-trainer",
                daemon=True,
            )
        else:
            self.queue = queue.Queue()
            self._handle = threading.Thread(
                target=_entry,
                args=(args, warm, replay, slot, self.ctrl, self.queue, False),
                name="po4ao-trainer",
                daemon=True,
            )
        self.stopping = False

    def start(self) -> TrainingWorker:
        self._handle.start()
        return self

    def notify(self, episodes_done: int) -> None:
        """Tell the worker how many episodes are complete (new data)."""
        self.ctrl[EPISODES] = int(episodes_done)

    def poll(self, timeout: float | None = None) -> list[dict]:
        """Messages received so far (non-blocking; with ``timeout``, wait that long for the first)."""
        msgs = []
        if timeout is not None:
            try:
                msgs.append(self.queue.get(timeout=timeout))
            except queue.Empty:
                return msgs
            except Exception as e:
                return [{"kind": "error", "message": f"unreadable worker message ({type(e).__name__}: {e})"}]
        while True:
            try:
                msgs.append(self.queue.get_nowait())
            except queue.Empty:
                return msgs
            except Exception as e:  # a message that cannot be unpickled: report it, keep going
                msgs.append({"kind": "error", "message": f"unreadable worker message ({type(e).__name__}: {e})"})
                return msgs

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
    def exitcode(self) -> int | None:
        return getattr(self._handle, "exitcode", None)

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
        return self._handle.pid if self.mode == "process" else None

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


class ParallelTraining:
    """Training in a worker thread or process next to the loop, with respawn on failure.

    With ``realtime.pin_cores`` (default ``auto``: on with at least 2 cores) the thread that
    starts the worker (the loop's) is pinned to the control core and the worker to the
    training cores (:class:`~po4ao.agent.timing.CorePinning`); :meth:`stop` restores the
    loop thread's affinity.
    """

    def __init__(self, mode: str, spec: TrainingSpec, warm, replay, log=None):
        self.mode = mode
        self.spec = spec
        self.warm, self.replay = warm, replay
        self.rt = spec.cfg.realtime
        self.log = log or (lambda m: None)
        self.pinning = CorePinning(getattr(self.rt, "pin_cores", "auto"))  # a bad core list fails here, clearly
        self.worker: TrainingWorker | None = None
        initial = spec.build()  # the worker starts from this state (same seed, same networks as sync)
        self.policy_template = initial.policy
        self.slot = WeightSlot(FlatLayout(initial.policy).numel)
        self.snapshot: bytes = serialise(initial.state_dict())  # the newest trainer state known on this side
        self.snapshot_every = 1
        self.failures = 0
        self.respawns = 0
        self.off = False
        self._shared = False
        self._last_round: dict | None = None
        self._last_error: str | None = None
        self._requested: int | None = None
        self._episodes = 0
        self.min_version = 0  # versions at or below this are taken (never reuse a number)

    # ------------------------------------------------------------- helpers
    def _start(self, pretrain: bool) -> None:
        if self.mode == "process" and not self._shared:
            self.warm.share_memory()  # one copy into shared memory, then in place forever
            self.replay.share_memory()
            self.slot.share_memory()
            self._shared = True
        if self.pinning.active and not self.pinning.pinned:
            self.pinning.pin_control()  # the calling thread runs the loop; restored by stop()
            self.log(f"core pinning: {self.pinning.describe()}")
        args = _WorkerArgs(
            spec=self.spec,
            trainer_state=self.snapshot,
            first_version=max(self.slot.version, self.min_version),
            start_episodes=self._episodes,
            pretrain=pretrain,
            snapshot_every=self.snapshot_every,
            threads=self.rt.worker_threads,
            cores=self.pinning.training,
            nice=int(getattr(self.rt, "worker_nice", 0)),
        )
        self.worker = TrainingWorker(self.mode, args, self.warm, self.replay, self.slot).start()
        self._requested = None
        self._last_round = None

    def _handle(self, msgs) -> None:
        for m in msgs:
            kind = m.get("kind")
            if kind == "round":
                self._last_round = m
            elif kind == "snapshot":
                self.snapshot = m["trainer"]
            elif kind == "error":
                self._last_error = m["message"]
                self.log(f"training worker error: {m['message']}\n{m.get('traceback', '')}".rstrip())

    def _check_health(self, info: dict) -> None:
        w = self.worker
        if w is None or not w.failed:
            return
        self._handle(w.poll())
        msg = self._last_error or f"worker exited (exit code {w.exitcode})"
        self.failures += 1
        info["trainer_failure"] = msg
        self.log(f"training worker died ({msg}); control continues with the current policy")
        self._handle(w.stop(timeout=2.0))
        self.worker = None
        self._last_error = None
        if self.rt.respawn and self.respawns < self.rt.max_respawns:
            self.respawns += 1
            info["trainer_respawn"] = self.respawns
            self.log(f"respawning the training worker ({self.respawns}/{self.rt.max_respawns}) at the next boundary")
        else:
            self.off = True
            self.log("no more worker restarts: training is off, control continues")

    # ----------------------------------------------------------- interface
    def pretrain(self) -> dict:
        """Start the worker, let it pre-train, wait for the published policy (the loop waits)."""
        self._start(pretrain=True)
        while True:
            for m in self.worker.poll(timeout=0.05):
                self._handle([m])
                if m.get("kind") == "round" and m.get("pretrain"):
                    self._last_round = None
                    return {k: m.get(k) for k in ROUND_KEYS} | {"train_version": m["version"]}
            if self.worker.failed:
                self._handle(self.worker.poll())
                err = self._last_error or f"exit code {self.worker.exitcode}"
                self.worker.stop(timeout=2.0)
                self.worker = None
                raise RuntimeError(f"the training worker failed during the warm-up training: {err}")

    def episode_done(self, episodes_done: int) -> dict:
        self._episodes = int(episodes_done)
        info: dict = {}
        if self.worker is None and not self.off:
            self._start(pretrain=False)  # first episode after a resume, or a respawn
        fit = None
        if self.worker is not None:
            self.worker.notify(episodes_done)  # this episode's data is complete: train on it
            if self._requested is not None:
                fit = self.worker.round_episodes >= self._requested
            self._requested = episodes_done
            self._handle(self.worker.poll())
            self._check_health(info)
        lr, self._last_round = self._last_round, None  # only a round that finished during this episode
        if lr is not None:
            info.update({k: lr.get(k) for k in ROUND_KEYS})
            info["train_version"] = lr["version"]
        info["train_fit"] = fit
        info["rounds_done"] = self.worker.rounds if self.worker is not None else None
        info["trainer_alive"] = self.worker is not None and not self.worker.failed
        info["trainer_failures"] = self.failures
        info["trainer_respawns"] = self.respawns
        return info

    def trainer_state(self) -> dict:
        return deserialise(self.snapshot)

    def load_trainer_state(self, state: dict) -> None:
        self.snapshot = serialise(state)

    def stop(self) -> None:
        if self.worker is not None:
            self._handle(self.worker.stop())
            self.worker = None
        self.pinning.restore()


def make_training(mode: str, spec: TrainingSpec, warm, replay, log=None):
    """The training object of ``mode`` (``realtime.mode``); it owns the weight slot it publishes to."""
    if mode == "sync":
        return SyncTraining(spec, warm, replay, log)
    if mode in ("thread", "process"):
        return ParallelTraining(mode, spec, warm, replay, log)
    raise ValueError(f"realtime.mode: unknown training mode {mode!r} (known: sync, thread, process)")
