"""Two-stage (cascade) AO: the first stage's residuals as the disturbance of the second.

As on GHOST (paper Sect. 2 and Table 2), the first stage is a classical system — a 41x41
DM, 900 KL modes, an integrator of gain 0.5 at 1 kHz with 2 frames of delay — that sees
the atmosphere sampled at 2 kHz; the DM is updated every second atmosphere frame and
the WFS integrates over both.  Its residual OPD, sampled at 2 kHz, is the disturbance of
the second stage (the scenario's own 24x24 DM and WFS) running at 2 kHz.  Two modes
(``cascade.mode``):

``"live"`` (default)
    :class:`LiveCascade` runs the first stage beside the second, one tick per frame, on
    extruded (never repeating) turbulence and noise drawn from the run's seed, so
    held-out seeds see unseen turbulence.  Costs about one first-stage tick per frame
    (~1 ms at 41x41 on one core).
``"replay"``
    :class:`ReplayDisturbance` replays ``cascade.replay_frames`` cached frames of seed
    ``cascade.seed`` *bit-identically* for every controller and seed, looping past the
    last frame (a bench replaying a recorded sequence; the seed changes only the second
    stage's noise).

This module only builds the disturbance (:func:`make_disturbance`); it knows no backend.
:func:`po4ao.backends.make_plant` builds it when ``scenario.cascade`` is set and hands it,
as ``disturbance=``, to whichever plant it builds, on that plant's pupil grid.

Cache
-----
``$PO4AO_CACHE/cascade/`` (default ``~/.cache/po4ao``): ``stage1cal-<hash>.pt``, the first
stage's calibration (both modes; ~20 s to build at 41x41), and ``stage1-<hash>.pt``, the
replayed frames.  The hashes cover every parameter that changes the content (the cascade
section, atmosphere, telescope, the second stage's pupil sampling and a format version),
so a changed parameter regenerates the file and a stale file is never used.  Replayed
frames are stored as float16 OPD (nm, piston removed over the pupil; < 0.5 nm rounding
for residuals below ~1 µm): ``cascade.replay_frames`` frames (default 4000 = 2 s at
2 kHz, ~68 MB at 92x92 pixels).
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
    "CACHE_VERSION",
    "cache_dir",
    "cache_path",
    "stage1_scenario",
    "FirstStage",
    "simulate_first_stage",
    "load_or_build_residuals",
    "load_or_build_calibration",
    "ReplayDisturbance",
    "replay_disturbance",
    "LiveCascade",
    "make_disturbance",
]

CACHE_VERSION = 2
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


class FirstStage:
    """The cascade's first stage, one atmosphere tick at a time (batched).

    Atmosphere tick ``k`` (rate ``2 f``): residual ``r_k = atm_k - DM_k``.  WFS frame ``j``
    integrates ticks ``2j`` and ``2j + 1`` (mean slopes, plus the first stage's noise);
    the integrator command computed from frame ``j`` is on the DM from tick ``2 (j + d)``
    (``d = cascade.delay_frames``), the embedded simulator's delay convention.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        A cascade scenario (``scenario.cascade`` set).
    n_px_out : int
        Pupil pixels across of the second stage's phase grid.
    batch : int
        Independent first stages (own turbulence and noise each).
    calibration : dict, optional
        :meth:`AOSystem.calibration_state` of the first stage (skips its calibration).
    """

    def __init__(self, scenario, n_px_out: int, batch: int = 1, calibration: dict | None = None):
        from .system import AOSystem

        self.cascade = c = scenario.cascade
        s1 = stage1_scenario(scenario)
        self.system = AOSystem(s1, batch=batch, calibration=calibration)
        self.batch = int(batch)
        self.rate = s1.loop.frame_rate_hz
        self.wind_scale = s1.atmosphere.wind_scale
        self.n_px_out = int(n_px_out)
        pupil_out = _pupil(self.n_px_out, scenario.telescope.obstruction)
        self._w_out = torch.from_numpy(pupil_out.ravel() / pupil_out.sum()).float()
        self._gain, self._leak, self._delay = c.gain, c.leak, c.delay_frames
        self.k = None

    def reset(self, seed: int) -> None:
        """New first-stage turbulence and noise from ``seed``; flat DM, tick 0 next."""
        sys1 = self.system
        sys1.reset(seed)
        self._gen = torch.Generator().manual_seed(int(seed) + 7919)
        self._v = torch.zeros((self.batch, sys1.n_act, sys1.n_act))
        self._applied = torch.zeros_like(self._v)
        self._pending: list[tuple[int, torch.Tensor]] = []  # (first tick, command)
        self._s_acc = None
        self.k = 0

    def tick(self) -> torch.Tensor:
        """Advance one atmosphere tick; its residual OPD ``(batch, n_px_out, n_px_out)`` float32 (nm, piston-free)."""
        sys1, k = self.system, self.k
        with torch.inference_mode():
            while self._pending and self._pending[0][0] <= k:
                self._applied = self._pending.pop(0)[1]
            res = sys1.atmosphere.phase(k / self.rate, self.wind_scale) - sys1.dm_phase(self._applied)
            r = F.interpolate(
                res.unsqueeze(1),
                size=(self.n_px_out, self.n_px_out),
                mode="bilinear",
                align_corners=False,
                antialias=True,
            )[:, 0]
            r = r - (r.reshape(r.shape[0], -1) @ self._w_out).view(-1, 1, 1)
            sl = sys1.slopes(res)
            self._s_acc = sl if k % 2 == 0 else 0.5 * (self._s_acc + sl)
            if k % 2 == 1:  # end of a first-stage WFS frame j = k // 2
                s = self._s_acc
                if sys1.noise_nm > 0:
                    s = s + sys1.noise_nm * torch.randn(s.shape, generator=self._gen)
                o = sys1.reconstruct(s)
                # the first stage's own integrator: part of the disturbance the second stage sees
                self._v = torch.clamp(self._leak * self._v + self._gain * o, -1.0, 1.0) * sys1.command_mask
                self._pending.append((2 * (k // 2 + self._delay), self._v.clone()))
        self.k = k + 1
        return r

    def get_state(self) -> dict:
        """State to continue bit-identically after :meth:`set_state`."""
        return {
            "system": self.system.get_state(),
            "k": self.k,
            "v": self._v.clone(),
            "applied": self._applied.clone(),
            "pending": [(int(t), c.clone()) for t, c in self._pending],
            "s_acc": None if self._s_acc is None else self._s_acc.clone(),
            "noise": self._gen.get_state(),
        }

    def set_state(self, d: dict) -> None:
        """Restore :meth:`get_state`."""
        self.reset(d["system"]["seed"])
        self.system.set_state(d["system"])
        self.k, self._v, self._applied = int(d["k"]), d["v"].clone(), d["applied"].clone()
        self._pending = [(int(t), c.clone()) for t, c in d["pending"]]
        self._s_acc = None if d["s_acc"] is None else d["s_acc"].clone()
        self._gen.set_state(d["noise"])


def simulate_first_stage(scenario, n_px_out: int, progress: bool = True) -> torch.Tensor:
    """Run the first stage and return its residual OPD ``(replay_frames, n_px_out, n_px_out)`` float16 (nm).

    Seed ``cascade.seed``; ``cascade.settle_frames`` ticks are run before recording.
    """
    c = scenario.cascade
    stage = FirstStage(scenario, n_px_out, calibration=load_or_build_calibration(scenario))
    stage.reset(c.seed)
    n_total = c.settle_frames + c.replay_frames
    out = torch.empty((c.replay_frames, n_px_out, n_px_out), dtype=torch.float16)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc="cascade stage 1", unit="frame", file=sys.stderr, disable=None, leave=False)
    for k in range(n_total):
        r = stage.tick()
        if k >= c.settle_frames:
            out[k - c.settle_frames] = r[0].to(torch.float16)
        if bar is not None and (k + 1) % 100 == 0:
            bar.update(100)
    if bar is not None:
        bar.close()
    return out


def load_or_build_calibration(scenario) -> dict:
    """The first stage's calibration, cached on disk (``stage1cal-<hash>.pt``; ~20 s to build at 41x41)."""
    from .system import AOSystem

    params = _params(scenario, 0)
    params.pop("n_px_out")
    params.pop("stage1_read_noise_e")
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir() / f"stage1cal-{h}.pt"
    if path.exists():
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
            if d.get("params_json") == json.dumps(params, sort_keys=True):
                return d["calibration"]
        except Exception:  # corrupt or foreign file: rebuild it
            pass
    cal = AOSystem(stage1_scenario(scenario)).calibration_state()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save({"params_json": json.dumps(params, sort_keys=True), "calibration": cal}, tmp)
    os.replace(tmp, path)
    return cal


class LiveCascade:
    """The first stage computed live as the second stage's disturbance: never repeats.

    On ``reset(generator)`` the first stage draws its turbulence and noise from the
    plant's generator (so from the run seed) and settles for ``cascade.settle_frames``
    ticks; ``phase(t)`` then returns the residual of tick ``round(t * frame_rate)``,
    advancing the first stage as needed (time only runs forward).  With
    ``identical_batch`` one first stage serves every system.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        A cascade scenario.
    n_px : int
        Pupil pixels across of the second stage's phase grid.
    batch : int
        Systems of the plant that takes the disturbance.
    identical_batch : bool
        One first stage for all systems (gain scans); else one per system.
    device, dtype
        Where and how :meth:`phase` returns the OPD.
    """

    def __init__(
        self, scenario, n_px: int, batch: int = 1, identical_batch: bool = False, device="cpu", dtype=torch.float32
    ):
        self.batch = int(batch)
        self._nb = 1 if identical_batch else self.batch
        self.stage = FirstStage(scenario, n_px, batch=self._nb, calibration=load_or_build_calibration(scenario))
        self.settle = scenario.cascade.settle_frames
        self.frame_rate = float(scenario.loop.frame_rate_hz)
        self.device, self.dtype = torch.device(device), dtype
        self._cur = None

    def reset(self, generator: torch.Generator) -> None:
        """New first-stage turbulence and noise from ``generator``; settle; t = 0 next."""
        self.stage.reset(int(torch.randint(0, 2**62, (1,), generator=generator)))
        for _ in range(self.settle):
            self.stage.tick()
        self._t0 = self.stage.k
        self._cur = self.stage.tick()

    def phase(self, t_s: float, wind_scale: float = 1.0) -> torch.Tensor:
        """OPD (nm) ``(batch, n_px, n_px)`` of tick ``round(t_s * frame_rate)`` after settling."""
        if self._cur is None:
            raise RuntimeError("LiveCascade.reset(generator) must be called first")
        k = self._t0 + int(round(t_s * self.frame_rate))
        if k < self.stage.k - 1:
            raise RuntimeError(
                f"LiveCascade.phase: time runs forward only (tick {k - self._t0} requested, "
                f"{self.stage.k - 1 - self._t0} already passed)"
            )
        while self.stage.k - 1 < k:
            self._cur = self.stage.tick()
        f = self._cur.to(self.device, self.dtype)
        return f.expand(self.batch, -1, -1) if self._nb != self.batch else f

    def get_state(self) -> dict:
        """State to continue bit-identically after :meth:`set_state`."""
        return {"stage": self.stage.get_state(), "t0": self._t0, "cur": self._cur.clone()}

    def set_state(self, d: dict) -> None:
        """Restore :meth:`get_state`."""
        self.stage.set_state(d["stage"])
        self._t0, self._cur = int(d["t0"]), d["cur"].clone()


def make_disturbance(
    scenario,
    n_px: int,
    batch: int = 1,
    identical_batch: bool = False,
    device="cpu",
    dtype=torch.float32,
    progress: bool = True,
):
    """The second stage's disturbance for ``scenario.cascade.mode``: :class:`LiveCascade` or a replay."""
    if scenario.cascade is None:
        raise ConfigError("cascade", f"scenario {scenario.name!r} has no cascade section")
    if scenario.cascade.mode == "live":
        return LiveCascade(scenario, n_px, batch=batch, identical_batch=identical_batch, device=device, dtype=dtype)
    return replay_disturbance(scenario, n_px, batch=batch, device=device, dtype=dtype, progress=progress)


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
    torch.save(
        {
            "params_json": json.dumps(params, sort_keys=True),
            "frames": frames,
            "frame_rate_hz": 2 * scenario.cascade.frame_rate_hz,
            "units": "nm OPD, piston removed",
        },
        tmp,
    )
    os.replace(tmp, path)
    return frames, path


class ReplayDisturbance:
    """Replays cached OPD frames (nm) as a plant disturbance; loops past the last frame.

    The replay always starts at frame 0 on ``reset`` (same residuals for every controller
    and seed); ``wind_scale`` is ignored (the first stage fixed the wind).
    """

    def __init__(self, frames: torch.Tensor, frame_rate_hz: float, batch: int = 1, device="cpu", dtype=torch.float32):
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


def replay_disturbance(
    scenario, n_px: int, batch: int = 1, device="cpu", dtype=torch.float32, progress: bool = True
) -> ReplayDisturbance:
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
