"""What the main job asks of the machine: the memory check, the heap freeze, the progress bars."""

from __future__ import annotations

import math
import sys

from ..config import ConfigError
from ..learning.config import PO4AOConfig

__all__ = ["check_memory", "freeze_heap", "progress_bar"]


def freeze_heap(collect: bool) -> None:
    """Keep what lives now out of the garbage collector's full passes (``gc.freeze``).

    A full collection walks every tracked object while holding the GIL: with torch, the
    models and matplotlib loaded that took 0.2-0.45 s on the 2-core machine, during which
    neither the control loop nor the integrator bridging a bench's loop can run (the bench
    keeps its clock: tens of late frames).  Frozen objects are still freed when their last
    reference goes; only reference cycles among them are no longer collected until the job
    ends and unfreezes them (``gc.unfreeze``: a process may run many jobs).  The main job
    freezes only for a plant on its own clock (a bench), before its first frame.  ``collect``:
    collect first (a pause, taken before po4ao writes the DM).
    """
    import gc

    if collect:
        gc.collect()
    gc.freeze()


def check_memory(pc: PO4AOConfig, grid_shape: tuple, n_ref: int) -> None:
    """Refuse, before any work, a budget whose preallocated buffers cannot fit in this machine's memory."""
    import os

    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    px = math.prod(grid_shape)
    T = pc.rl.episode_length
    n_buf = pc.replay.replay_episodes + pc.replay.warmup_buffer_episodes
    buffers = n_buf * (2 * T + 1) * px * 4  # observations and actions, float32
    reference = n_ref * T * 4 * 4  # the integrator reference's per-frame metrics
    if buffers + reference <= ram:
        return
    gb = 1e9
    shape = "x".join(map(str, grid_shape))
    raise ConfigError(
        "",
        f"the budget does not fit in this machine's {ram / gb:.3g} GB of memory: replay buffers of "
        f"{pc.replay.replay_episodes} + {pc.replay.warmup_buffer_episodes} episodes "
        f"(replay.replay_episodes, replay.warmup_buffer_episodes) x {T} frames (rl.episode_length) "
        f"on a {shape} grid need {buffers / gb:.3g} GB, the integrator reference over {n_ref} "
        f"episodes (rl.episodes + rl.warmup_episodes) {reference / gb:.3g} GB",
    )


def progress_bar(total, desc, enabled):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None, leave=False)
