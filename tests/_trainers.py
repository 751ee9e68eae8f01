"""Trainers with injected faults for the real-time tests (a ``trainer_factory`` each).

Module-level, so a spawned training process can import them too.  Fault injection lives
here, in the tests, not in the production worker.
"""

from __future__ import annotations

import time

import torch

from po4ao.learning.trainer import Trainer


class SlowTrainer(Trainer):
    """Each episode round sleeps ``sleep_s`` per gradient step (an overloaded trainer)."""

    def __init__(self, *args, sleep_s: float = 0.5, **kw):
        super().__init__(*args, **kw)
        self.sleep_s = float(sleep_s)

    def episode_round(self, data, should_stop=None) -> dict:
        def slow_stop():
            end = time.monotonic() + self.sleep_s
            while time.monotonic() < end:
                if should_stop is not None and should_stop():
                    return True
                time.sleep(min(0.01, self.sleep_s))
            return bool(should_stop()) if should_stop is not None else False

        return super().episode_round(data, slow_stop)


class NaNOnceTrainer(Trainer):
    """Publishes NaN policy weights after its first episode round, then trains normally again."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._good = None

    def episode_round(self, data, should_stop=None) -> dict:
        if self._good is not None:  # undo the poisoning: the trainer itself was fine
            self.policy.load_state_dict(self._good)
            self._good = None
        stats = super().episode_round(data, should_stop)  # counts Trainer.rounds
        if self.rounds == 1:
            self._good = {k: v.clone() for k, v in self.policy.state_dict().items()}
            with torch.no_grad():
                self.policy.conv1.weight.fill_(float("nan"))
        return stats


class CrashOnceTrainer(Trainer):
    """Raises in its first episode round, once per process (the respawned worker trains)."""

    crashed = False

    def episode_round(self, data, should_stop=None) -> dict:
        if not CrashOnceTrainer.crashed:
            CrashOnceTrainer.crashed = True
            raise RuntimeError("injected trainer failure in round 1")
        return super().episode_round(data, should_stop)
