"""Frame accounting on a plant that counts its frames (``frame_counters()``, docs/plants.md).

Per episode, the differences of the plant's counters; the late fraction over the frames the
bench published; and the divergence guard's late rule, which hands over to the integrator
when po4ao does not keep up with a free-running bench.
"""

from __future__ import annotations

import math

__all__ = ["COUNTER_KEYS", "late_and_published", "frame_accounting", "late_hook"]

COUNTER_KEYS = (
    "late_frames",
    "dropped_commands",
    "late_commands",
    "stale_frames",
    "dropped_frames",
    "torn_frames",
    "timeouts",
)
"""Per-episode frame accounting copied from the plant's optional ``frame_counters()`` (differences)."""


def late_and_published(c0: dict, c1: dict, frames: int) -> tuple[float | None, float]:
    """Late frames between two ``frame_counters()`` readings, and the bench frames published meanwhile.

    The bench published the ``frames`` po4ao read plus those it passed over (``stale_frames``)
    or never saw (``dropped_frames``); ``late_frames`` (the bench's count) or po4ao's own
    ``late_commands`` counts those without a new command.  The late fraction is their ratio.
    """
    key = "late_frames" if "late_frames" in c1 else "late_commands" if "late_commands" in c1 else None
    if key is None or key not in c0:
        return None, float(frames)
    published = frames + sum(c1.get(k, 0) - c0.get(k, 0) for k in ("stale_frames", "dropped_frames"))
    return c1[key] - c0[key], float(max(published, 1))


def frame_accounting(c0: dict, c1: dict, frames: int) -> dict:
    """Per-episode differences of the plant's ``frame_counters()``, the late fraction and the frame jitter."""
    out = {k: int(round(c1[k] - c0[k])) for k in COUNTER_KEYS if k in c0 and k in c1}
    late, published = late_and_published(c0, c1, frames)
    if late is not None:
        out["late_fraction"] = late / published
    n = c1.get("frame_intervals", 0) - c0.get("frame_intervals", 0)
    if n > 1:
        m = (c1["frame_interval_sum_s"] - c0["frame_interval_sum_s"]) / n
        var = (c1["frame_interval_sumsq_s2"] - c0["frame_interval_sumsq_s2"]) / n - m * m
        out["frame_interval_us"] = m * 1e6
        out["frame_jitter_us"] = math.sqrt(max(var, 0.0)) * 1e6
    return out


def late_hook(counters, guard, window: int, limit: float, on_trip):
    """The guard's late rule on a free-running plant: ``frame_hook(t, obs)`` that trips ``guard``
    when more than ``limit`` of the bench's frames over ``window`` frames came without a new
    command (``realtime.guard_late_fraction``/``guard_late_window``); ``on_trip(t)`` then."""
    state = {"n": 0, "c": counters()}

    def hook(t, obs):
        state["n"] += 1
        if state["n"] < window:
            return
        c0, c1 = state["c"], counters()
        state["n"], state["c"] = 0, c1
        late, published = late_and_published(c0, c1, window)
        if late is not None and late > limit * published and not guard.tripped:
            guard.trip(
                t,
                reason=f"more than {limit:.0%} of the bench's frames late over {window} frames: po4ao does not keep up",
            )
            on_trip(t)

    return hook
