"""Synthetic run directories for the monitor's tests: metrics rows and a telemetry store.

:func:`write_run` builds a whole (finished or partial) run; :class:`TelemetryFeeder` follows a
real run's ``metrics.jsonl`` from a thread and writes a synthetic telemetry episode for each
episode row that appears (what ``po4ao run --telemetry`` will write itself once the recorder is
on this branch).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

N_ACT = 8
REFERENCE_EPISODE = 100_000  # the integrator reference episode (a number of its own: the store supersedes repeats)


def pupil_mask(n: int = N_ACT) -> np.ndarray:
    yy, xx = np.mgrid[0:n, 0:n] - (n - 1) / 2
    r = np.hypot(xx, yy)
    return (r <= n / 2) & (r >= 0.8)


def frames(rng, n_frames: int, gain: float, n: int = N_ACT):
    """obs/command/latency of ``n_frames`` frames: AR(1) turbulence-like residual with a tip line."""
    mask = pupil_mask(n)
    yy, xx = np.mgrid[0:n, 0:n].astype("f4")
    t = np.arange(n_frames, dtype="f4")
    tip = (0.3 * np.sin(2 * np.pi * 0.07 * t) * gain)[:, None, None] * (xx - xx.mean())[None] / n
    noise = rng.standard_normal((n_frames, n, n)).astype("f4") * 0.1 * gain
    obs = (tip + noise) * mask
    cmd = np.cumsum(obs, axis=0) * 0.05
    lat = np.zeros((n_frames, 8), "i8")
    base = time.perf_counter_ns()
    lat[:, 0] = base + np.arange(n_frames) * 3_000_000
    lat[:, 3] = lat[:, 0] + (180_000 + rng.gamma(4.0, 15_000, n_frames)).astype("i8")
    return {
        "obs": obs[:, None],
        "command": cmd[:, None].astype("f4"),
        "obs_sq": np.sum(obs**2, axis=(1, 2))[:, None].astype("f4"),
        "latency_ns": lat,
        "t_ns": (time.time_ns() + np.arange(n_frames) * 3_000_000).astype("i8"),
    }


def store(run_dir, n: int = N_ACT):
    from po4ao.telemetry import TelemetryStore

    return TelemetryStore(
        run_dir,
        meta={
            "n_act": n,
            "batch": 1,
            "mask": pupil_mask(n).astype(int).tolist(),
            "frame_s": 1 / 350,
            "delay_frames": 2,
        },
    )


def write_episode(
    st,
    rng,
    episode: int,
    phase: str,
    n_frames: int,
    policy_version: int = -1,
    guard_from: int | None = None,
    chunk: int = 50,
):
    gain = {"integrator": 1.0, "warmup": 1.3}.get(phase, 0.6)
    d = frames(rng, n_frames, gain)
    d["policy_version"] = np.full(n_frames, policy_version, "i4")
    d["guard"] = np.zeros(n_frames, "i1")
    if guard_from is not None:
        d["guard"][guard_from:] = 1
    w = st.begin_episode(
        episode,
        phase,
        capacity=n_frames,
        batch=1,
        n_act=N_ACT,
        fields=sorted(d),
        policy_version=policy_version,
        chunk_frames=chunk,
    )
    for a in range(0, n_frames, chunk):
        w.write({k: v[a : a + chunk] for k, v in d.items()})
    w.close()


def metrics_row(episode: int, phase: str, frames_per_ep: int, policy_version=None, tripped: bool = False) -> dict:
    m = 0.5 * 0.93**episode + 0.1
    row = {
        "episode": episode,
        "phase": phase,
        "frames_total": (episode + 1) * frames_per_ep,
        "cum_obs_sq": m * frames_per_ep,
        "mean_obs_sq": m,
        "residual_rms_nm": 100 + 300 * m,
        "control_s": 0.2,
        "late_frames": episode % 3,
        "dropped_frames": 0,
        "episode_period_s": 0.6,
        "latency_p99_us": 300.0,
    }
    if episode > 0:
        row.update(train_s=0.3 + 0.02 * episode, train_version=episode, train_fit=True)
    if policy_version is not None:
        row["policy_version"] = policy_version
    if phase == "po4ao":
        row["guard_tripped"] = tripped
        if tripped:
            row["guard_trip_frames"] = 12
    return row


def write_run(
    run_dir,
    episodes: int = 8,
    warmup: int = 2,
    frames_per_ep: int = 200,
    telemetry: bool = True,
    finished: bool = True,
    partial_line: bool = False,
    seed: int = 0,
) -> Path:
    """A synthetic run directory (config, integrator reference, metrics, telemetry, summary)."""
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.toml").write_text(
        f'[run]\nscenario = "synthetic"\n[po4ao]\npreset = "synthetic"\n'
        f"[po4ao.rl]\nepisode_length = {frames_per_ep}\nwarmup_episodes = {warmup}\n"
        f"episodes = {episodes - warmup}\n"
    )
    ref = [0.3 * frames_per_ep] * episodes
    (run / "integrator.json").write_text(
        json.dumps({"gain": 0.5, "cum_obs_sq": ref, "mean_obs_sq": [v / frames_per_ep for v in ref]})
    )
    rng = np.random.default_rng(seed)
    st = store(run) if telemetry else None
    if st is not None:
        write_episode(st, rng, REFERENCE_EPISODE, "integrator", frames_per_ep)
    with open(run / "metrics.jsonl", "w") as f:
        for ep in range(episodes):
            phase = "warmup" if ep < warmup else "po4ao"
            pv = None if ep < warmup else ep - warmup + 1
            tripped = ep == episodes - 2
            f.write(json.dumps(metrics_row(ep, phase, frames_per_ep, pv, tripped)) + "\n")
            if st is not None:
                write_episode(
                    st,
                    rng,
                    ep,
                    phase,
                    frames_per_ep,
                    -1 if pv is None else pv,
                    guard_from=frames_per_ep - 12 if tripped else None,
                )
        if partial_line:
            f.write('{"episode": 99, "phase": "po4')
    if finished:
        (run / "summary.json").write_text(json.dumps({"ratio": 0.5, "scenario": "synthetic", "preset": "synthetic"}))
    return run


class TelemetryFeeder(threading.Thread):
    """Follows ``run_dir/metrics.jsonl`` and writes a synthetic telemetry episode per new row.

    It stands in for the recorder of ``po4ao run --telemetry`` (not on this branch yet); the
    browser test swaps it for that flag in one line.
    """

    def __init__(self, run_dir, frames_per_ep: int = 60):
        super().__init__(daemon=True)
        self.run_dir, self.frames_per_ep = Path(run_dir), frames_per_ep
        self.stop = threading.Event()
        self.written = 0
        self.error = None

    def run(self):
        try:
            rng = np.random.default_rng(0)
            st, offset, buf, ref_done = None, 0, b"", False
            path = self.run_dir / "metrics.jsonl"
            while not self.stop.is_set():
                if st is None and (self.run_dir / "integrator.json").exists():
                    st = store(self.run_dir)
                if st is not None and not ref_done:
                    write_episode(st, rng, REFERENCE_EPISODE, "integrator", self.frames_per_ep)
                    ref_done = True
                if st is not None and path.exists():
                    with open(path, "rb") as f:
                        f.seek(offset)
                        data = f.read()
                    offset += len(data)
                    *lines, buf = (buf + data).split(b"\n")
                    for line in lines:
                        if line.strip():
                            r = json.loads(line)
                            pv = r.get("policy_version")
                            write_episode(
                                st, rng, r["episode"], r["phase"], self.frames_per_ep, -1 if pv is None else int(pv)
                            )
                            self.written += 1
                time.sleep(0.05)
        except Exception as e:  # reported by the test
            self.error = e
