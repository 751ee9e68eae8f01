"""Helpers of the stream-port tests (tests/test_rtc_isio.py, tests/test_dao.py): the other process
of a stream, and reading a writer's frames while checking each one."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

SRC = str(Path(__file__).resolve().parents[1] / "src")


def child(code: str, *args, env: dict | None = None, stdin: bool = False) -> subprocess.Popen:
    """Run ``code`` (dedented) with ``args`` in a new Python that imports this checkout's po4ao.

    ``env``: variables to set on top of this process's; stdout and stderr are text pipes,
    stdin one too if ``stdin``.
    """
    full = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    full.update({k: str(v) for k, v in (env or {}).items()})
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
        env=full,
        stdin=subprocess.PIPE if stdin else None,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@contextmanager
def reaped(p: subprocess.Popen):
    """Kill ``p`` on the way out if it is still running (a failed assertion must not leave it behind)."""
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()


def wait_file(path: Path, p: subprocess.Popen, timeout: float = 30) -> None:
    """Wait until child ``p`` has created ``path`` (its stream); fails with its stderr if it died."""
    t0 = time.monotonic()
    while not path.exists():
        assert p.poll() is None, p.stderr.read()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.01)


def whole(f) -> bool:
    """Every element of the frame is its ``cnt0`` (what the free-running writers write)."""
    return bool(np.all(f.data == f.cnt0))


def signed(f) -> bool:
    """The first element is ``-cnt0``, the others ``cnt0`` (the lockstep writers' frames): a torn
    copy mixes two frames."""
    v, k = f.data.ravel(), f.cnt0
    return bool(v[0] == -k and np.all(v[1:] == k))


def receive(reader, n: int, timeout_s: float, good=whole, answer=None) -> tuple[int, int]:
    """Take frames from a :class:`~po4ao.rtc.stream.FrameReader` until one with ``cnt0 >= n``.

    Asserts that ``cnt0`` increases from frame to frame.

    Parameters
    ----------
    reader : FrameReader
    n : int
        ``cnt0`` of the writer's last frame.
    timeout_s : float
        Longest wait for each frame.
    good : callable
        ``good(frame) -> bool``: the frame's data is what its writer wrote for its ``cnt0``.
    answer : callable, optional
        Called with each frame once checked (a lockstep reader acknowledges it).

    Returns
    -------
    (int, int)
        Frames taken, and how many of them were not ``good`` (torn or wrong).
    """
    frames = bad = prev = 0
    while prev < n:
        f = reader.next(timeout_s)
        assert f.cnt0 > prev, f"cnt0 {f.cnt0} after {prev}"
        prev = f.cnt0
        bad += not good(f)
        frames += 1
        if answer is not None:
            answer(f)
    return frames, bad
