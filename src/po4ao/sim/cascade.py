"""Two-stage (cascade) AO: a first stage simulated once, its residuals replayed for the second.

As on GHOST (paper Sect. 2 and Table 2), the first stage is a classical system — a 41x41
DM, 900 KL modes, an integrator of gain 0.5 at 1 kHz with 2 frames of delay — that sees
the atmosphere sampled at 2 kHz; the DM is updated every second atmosphere frame and
the WFS integrates over both.  Its residual OPD, sampled at 2 kHz, is computed once with
the embedded simulator, stored in an on-disk cache and replayed *bit-identically* as the
disturbance of the second stage (the scenario's own 24x24 DM and WFS) running at 2 kHz,
for every controller and every seed (the seed changes only the second stage's noise).

This module only builds the disturbance (:func:`replay_disturbance`, a
:class:`ReplayDisturbance`); it knows no backend.  :func:`po4ao.backends.make_plant`
builds it when ``scenario.cascade`` is set and hands it, as ``disturbance=``, to
whichever plant it builds, on that plant's pupil grid.

Cache
-----
``$PO4AO_CACHE/cascade/stage1-<hash>.pt`` (default ``~/.cache/po4ao``); the hash covers
every parameter that changes the residuals (the cascade section, atmosphere, telescope,
the second stage's pupil sampling and a format version), so a changed parameter
regenerates the file and a stale file is never used.  Frames are stored as float16 OPD
(nm, piston removed over the pupil; < 0.5 nm rounding for residuals below ~1 µm):
``cascade.replay_frames`` frames (default 4000 = 2 s at 2 kHz, ~68 MB at 92x92 pixels).
The replay loops when it runs past the last frame.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..config import ConfigError

__all__ = [
    "CACHE_VERSION", "cache_dir", "cache_path", "stage1_scenario", "simulate_first_stage",
    "load_or_build_residuals", "ReplayDisturbance", "replay_disturbance",
]

CACHE_VERSION = 1
"""Bumped whenever the first-stage simulation changes (invalidates every cache file)."""


def cache_dir() -> Path:
    """``$PO4AO_CACHE`` or ``~/.cache/po4ao``, with a ``cascade`` sub-folder."""
    root = os.environ.get("PO4AO_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "po4ao")
    return Path(root) / "cascade"


def _params(scenario, n_px_out: int) -> dict:
    c = scenario.cascade
    return {
        "version": CACHE_VERSION,
        "cascade": dataclasses.asdict(c),
        "atmosphere": dataclasses.asdict(scenario.atmosphere),
        "telescope": dataclasses.asdict(scenario.telescope),
        "stage1_wfs_wavelength_nm": scenario.wfs.wavelength_nm,
        "stage1_read_noise_e": scenario.wfs.read_noise_e,
        "dm_coupling": scenario.dm.coupling,
        "n_px_out": int(n_px_out),
    }


def cache_path(scenario, n_px_out: int) -> tuple[Path, dict]:
    """Cache file for ``scenario``'s first stage rendered on ``n_px_out`` pixels, and its parameters."""
    params = _params(scenario, n_px_out)
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir() / f"stage1-{h}.pt", params


def stage1_scenario(scenario):
    """The first stage as a single-stage scenario at the atmosphere rate (2 x cascade rate)."""
    c = scenario.cascade
    s = copy.deepcopy(scenario)
    s.name = f"{scenario.name}-stage1"
    s.cascade = None
    s.dm.n_act = c.n_act
    s.dm.mask_radius_pitch = 0.0
    s.dm.shift_x_pitch = s.dm.shift_y_pitch = s.dm.rotation_deg = 0.0
    s.wfs.kind = "shack-hartmann"
    s.wfs.px_per_subap = c.px_per_subap
    s.wfs.photons_per_frame = c.photons_per_frame
    s.loop.frame_rate_hz = 2 * c.frame_rate_hz
    s.loop.delay_frames = 1
    s.loop.extra_delay_frames = 0
    s.control.n_modes = c.n_modes
    return s


def simulate_first_stage(scenario, n_px_out: int, progress: bool = True) -> torch.Tensor:
    """Run the first stage and return its residual OPD ``(replay_frames, n_px_out, n_px_out)`` float16 (nm).

    Atmosphere tick ``k`` (rate ``2 f``): residual ``r_k = atm_k - DM_k``.  WFS frame ``j``
    integrates ticks ``2j`` and ``2j + 1`` (mean slopes, plus the first stage's noise);
    the integrator command computed from frame ``j`` is on the DM from tick ``2 (j + d)``
    (``d = cascade.delay_frames``), the embedded simulator's delay convention.
    """
    from .system import AOSystem

    c = scenario.cascade
    s1 = stage1_scenario(scenario)
    sys1 = AOSystem(s1, batch=1)
    gen = torch.Generator().manual_seed(c.seed + 7919)
    sys1.reset(c.seed)
    rate = s1.loop.frame_rate_hz
    ws = s1.atmosphere.wind_scale
    pupil_out = _pupil(n_px_out, scenario.telescope.obstruction)
    w_out = torch.from_numpy(pupil_out.ravel() / pupil_out.sum()).float()
    v = torch.zeros((1, sys1.n_act, sys1.n_act))
    pending: list[tuple[int, torch.Tensor]] = []  # (first tick, command)
    applied = torch.zeros_like(v)
    s_acc = None
    n_total = c.settle_frames + c.replay_frames
    out = torch.empty((c.replay_frames, n_px_out, n_px_out), dtype=torch.float16)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc="cascade stage 1", unit="frame", file=sys.stderr, disable=None, leave=False)
    with torch.inference_mode():
        for k in range(n_total):
            while pending and pending[0][0] <= k:
                applied = pending.pop(0)[1]
            atm = sys1.atmosphere.phase(k / rate, ws)
            res = atm - sys1.dm_phase(applied)
            if k >= c.settle_frames:
                r = F.interpolate(res.unsqueeze(1), size=(n_px_out, n_px_out), mode="bilinear",
                                  align_corners=False, antialias=True)[0, 0]
                r = r - (r.flatten() @ w_out)
                out[k - c.settle_frames] = r.to(torch.float16)
            sl = sys1.slopes(res)
            s_acc = sl if k % 2 == 0 else 0.5 * (s_acc + sl)
            if k % 2 == 1:  # end of a first-stage WFS frame j = k // 2
                s = s_acc
                if sys1.noise_nm > 0:
                    s = s + sys1.noise_nm * torch.randn(s.shape, generator=gen)
                o = sys1.reconstruct(s)
                # the first stage's own integrator: part of the disturbance the second stage sees
                v = torch.clamp(c.leak * v + c.gain * o, -1.0, 1.0) * sys1.command_mask
                pending.append((2 * (k // 2 + c.delay_frames), v.clone()))
            if bar is not None and (k + 1) % 100 == 0:
                bar.update(100)
    if bar is not None:
        bar.close()
    return out


def _pupil(n_px: int, obstruction: float) -> np.ndarray:
    c = (np.arange(n_px) + 0.5) / n_px - 0.5
    yy, xx = np.meshgrid(c, c, indexing="ij")
    rr = np.hypot(xx, yy)
    return (rr <= 0.5) & (rr >= obstruction * 0.5)


def load_or_build_residuals(scenario, n_px_out: int, progress: bool = True) -> tuple[torch.Tensor, Path]:
    """Cached first-stage residuals for ``scenario`` (simulated and saved on a cache miss)."""
    if scenario.cascade is None:
        raise ConfigError("cascade", f"scenario {scenario.name!r} has no cascade section")
    path, params = cache_path(scenario, n_px_out)
    if path.exists():
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
            if d.get("params_json") == json.dumps(params, sort_keys=True):
                return d["frames"], path
        except Exception:  # corrupt or foreign file: rebuild it
            pass
    frames = simulate_first_stage(scenario, n_px_out, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save({"params_json": json.dumps(params, sort_keys=True), "frames": frames,
                "frame_rate_hz": 2 * scenario.cascade.frame_rate_hz, "units": "nm OPD, piston removed"}, tmp)
    os.replace(tmp, path)
    return frames, path


class ReplayDisturbance:
    """Replays cached OPD frames (nm) as a plant disturbance; loops past the last frame.

    The replay always starts at frame 0 on ``reset`` (same residuals for every controller
    and seed); ``wind_scale`` is ignored (the first stage fixed the wind).
    """

    def __init__(self, frames: torch.Tensor, frame_rate_hz: float, batch: int = 1, device="cpu",
                 dtype=torch.float32):
        self.frames = frames.to(device)
        self.frame_rate = float(frame_rate_hz)
        self.batch = int(batch)
        self.dtype = dtype
        self.n_frames = int(frames.shape[0])

    def reset(self, generator=None) -> None:
        """Nothing random: the replay restarts at frame 0 (t = 0)."""

    def phase(self, t_s: float, wind_scale: float = 1.0) -> torch.Tensor:
        """OPD (nm) ``(batch, n_px, n_px)`` of frame ``round(t_s * frame_rate)`` (modulo the frame count)."""
        k = int(round(t_s * self.frame_rate)) % self.n_frames
        f = self.frames[k].to(self.dtype)
        return f.unsqueeze(0).expand(self.batch, -1, -1).contiguous()


def replay_disturbance(scenario, n_px: int, batch: int = 1, device="cpu", dtype=torch.float32,
                       progress: bool = True) -> ReplayDisturbance:
    """The second stage's disturbance: the cached first-stage residuals, replayed.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        A cascade scenario (``scenario.cascade`` set).
    n_px : int
        Pupil pixels across of the plant that takes the disturbance (its phase grid).
    batch : int
        Systems of that plant (every one sees the same replayed frames).
    device, dtype
        Where and how :meth:`ReplayDisturbance.phase` returns the OPD.
    progress : bool
        Progress bar while the first stage is simulated (cache miss only).

    Returns
    -------
    ReplayDisturbance
        ``phase(t_s) -> (batch, n_px, n_px)`` OPD (nm) at the second stage's frame rate.
    """
    if scenario.cascade is None:
        raise ConfigError("cascade", f"scenario {scenario.name!r} has no cascade section")
    frames, _ = load_or_build_residuals(scenario, n_px, progress=progress)
    return ReplayDisturbance(frames, scenario.loop.frame_rate_hz, batch=batch, device=device, dtype=dtype)
