"""Named, documented scenario presets for the simulated AO systems.

A :class:`Scenario` holds every physical parameter of a simulated single-stage AO loop.
Presets:

``ghost-like`` (default)
    Table 2 atmosphere of the paper (8 m telescope, r0 = 15 cm at 500 nm, L0 = 30 m,
    9 frozen-flow layers, effective wind 34 m/s) seen through a 24x24 DM (484 valid
    actuators, close to GHOST's DM-492) and a 23x23 Shack-Hartmann, 300 KL modes, at
    GHOST's 350 Hz: with 2 frames total delay the best-gain integrator leaves ~220 nm
    RMS, of which ~195 nm is servo-lag (the frozen-wind floor of fitting, aliasing and
    noise is ~110 nm).
    Bright source (1.87e5 photons per WFS frame, S/N ~ 20 per subaperture).
``ghost-like-bright``
    Same, very bright (1e8 photons/frame, noise negligible).
``ghost-like-faint``
    Same with 6e3 photons per frame and 1 e- read noise per pixel: S/N ~ 2 per
    subaperture, the paper's low-flux experiment.
``ghost-cascade``
    Paper Table 2 two-stage system: a first stage (41x41 DM, 900 KL modes, integrator
    gain 0.5, 1 kHz, 2 frames delay, atmosphere sampled at 2 kHz) simulated once, its
    residual OPD cached on disk (:mod:`po4ao.sim.cascade`) and replayed bit-identically
    as the disturbance of the ghost-like 24x24 second stage running at 2 kHz.
``ghost-like-vibration``
    The history/vibration experiment of the paper (Sec. "Vibration reduction"): ghost-like
    with the slower wind profile (every layer scaled so that the effective wind speed is
    26 m/s) and the 16 Hz vibration line seen in the PSD of mode #1 (tip in the direction
    of the dominant, ground-layer wind: +x).  The paper gives no amplitude; 20 nm RMS on
    the pupil is our choice (2.1 mas RMS on the 8 m pupil, 0.05 λ/D in H): a clear spike in
    the residual PSD of the tip mode, which an integrator only attenuates at 16 Hz (error
    transfer 0.4-0.9 for gains 0.3-0.7 at 350 Hz, 1-2 frames delay), and small beside the
    ~220 nm RMS integrator residual.  The paper's experiment also added one frame of
    delay (``loop.extra_delay_frames=1``), not part of this preset.  See
    :mod:`po4ao.sim.vibration`.
``tiny``
    A 2 m telescope with an 8x8 DM, 2 layers, 20 KL modes; for tests (thousands of
    frames per second).  Its residual phase is dominated by the fitting error of the
    coarse DM (~140 nm), but what the WFS sees, ‖o‖², is dominated by servo-lag, so a
    predictive controller has something to learn.

The base ``loop.delay_frames`` is 1 (the unavoidable frame: WFS integration plus DM
hold, as on GHOST); ``loop.extra_delay_frames`` adds the paper's external buffer.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Literal

from ..config import ConfigError, apply_overrides, check, validate

__all__ = [
    "TelescopeConfig",
    "AtmosphereConfig",
    "DMConfig",
    "WFSConfig",
    "LoopConfig",
    "ControlConfig",
    "ScienceConfig",
    "VibrationConfig",
    "CascadeConfig",
    "Scenario",
    "SCENARIOS",
    "get_scenario",
    "effective_wind_speed",
]


@dataclass
class TelescopeConfig:
    """Telescope pupil."""

    diameter_m: float = 8.0
    """Pupil diameter (m)."""
    obstruction: float = 0.0
    """Central obstruction diameter as a fraction of the pupil diameter."""

    def validate(self, key: str) -> None:
        check(self.diameter_m > 0, f"{key}.diameter_m", f"must be > 0, got {self.diameter_m}")
        check(0 <= self.obstruction < 0.9, f"{key}.obstruction", f"must be in [0, 0.9), got {self.obstruction}")


@dataclass
class AtmosphereConfig:
    """Multi-layer frozen-flow Von Kármán atmosphere."""

    r0_m: float = 0.15
    """Fried parameter at 500 nm (m)."""
    L0_m: float = 30.0
    """Outer scale (m)."""
    cn2_fractions: tuple[float, ...] = (0.50, 0.10, 0.08, 0.07, 0.06, 0.05, 0.05, 0.05, 0.04)
    """Fraction of the turbulence strength in each layer (sums to 1)."""
    wind_speed_mps: tuple[float, ...] = (15.2, 22.8, 30.4, 38.0, 45.7, 60.9, 76.1, 68.5, 53.3)
    """Wind speed of each layer (m/s)."""
    wind_dir_deg: tuple[float, ...] = (0.0, 40.0, 80.0, 120.0, 160.0, 200.0, 240.0, 280.0, 320.0)
    """Wind direction of each layer (degrees, 0 = +x, counter-clockwise)."""
    wind_scale: float = 1.0
    """Multiplier applied to every wind speed (servo-lag experiments)."""
    screen_size_m: float = 64.0
    """Side of the FFT phase screen drawn at reset (m): the period of the flow with
    ``screens="periodic"``, the screen the first extruded window is cut from otherwise."""
    screens: str = "extruded"
    """``"extruded"``: screens extruded line by line as the wind moves them, never repeating
    (default); ``"periodic"``: the ``screen_size_m`` FFT screen wraps around."""
    enabled: bool = True
    """False gives no turbulence at all (calibration, tests)."""

    def validate(self, key: str) -> None:
        n = len(self.cn2_fractions)
        check(self.r0_m > 0, f"{key}.r0_m", f"must be > 0, got {self.r0_m}")
        check(self.L0_m > 0, f"{key}.L0_m", f"must be > 0, got {self.L0_m}")
        check(n >= 1, f"{key}.cn2_fractions", "needs at least one layer")
        check(all(c >= 0 for c in self.cn2_fractions), f"{key}.cn2_fractions", "fractions must be >= 0")
        check(
            abs(sum(self.cn2_fractions) - 1) < 1e-3,
            f"{key}.cn2_fractions",
            f"must sum to 1, sums to {sum(self.cn2_fractions):.4f}",
        )
        check(len(self.wind_speed_mps) == n, f"{key}.wind_speed_mps", f"needs {n} values (one per layer)")
        check(len(self.wind_dir_deg) == n, f"{key}.wind_dir_deg", f"needs {n} values (one per layer)")
        check(all(v >= 0 for v in self.wind_speed_mps), f"{key}.wind_speed_mps", "speeds must be >= 0")
        check(self.wind_scale >= 0, f"{key}.wind_scale", f"must be >= 0, got {self.wind_scale}")
        check(self.screen_size_m > 0, f"{key}.screen_size_m", "must be > 0")
        check(
            self.screens in ("extruded", "periodic"),
            f"{key}.screens",
            f"must be 'extruded' or 'periodic', got {self.screens!r}",
        )


@dataclass
class DMConfig:
    """Deformable mirror with Gaussian influence functions."""

    n_act: int = 24
    """Actuators across the grid (Fried geometry: n_act - 1 subapertures across)."""
    coupling: float = 0.3
    """Influence function value at the neighbouring actuator (0-1)."""
    stroke_nm: float = 3500.0
    """Optical path difference (nm) for a unit normalised command; ±1 is the full stroke."""
    mask_radius_pitch: float = 0.0
    """Radius (pitches) of the valid-actuator disc; 0 means n_act/2 + 0.5."""
    shift_x_pitch: float = 0.0
    """Misregistration: DM shift along x (fraction of the pitch)."""
    shift_y_pitch: float = 0.0
    """Misregistration: DM shift along y (fraction of the pitch)."""
    rotation_deg: float = 0.0
    """Misregistration: DM rotation about the pupil centre (degrees)."""

    def validate(self, key: str) -> None:
        check(self.n_act >= 3, f"{key}.n_act", f"must be >= 3, got {self.n_act}")
        check(0 < self.coupling < 1, f"{key}.coupling", f"must be in (0, 1), got {self.coupling}")
        check(self.stroke_nm > 0, f"{key}.stroke_nm", f"must be > 0, got {self.stroke_nm}")
        check(self.mask_radius_pitch >= 0, f"{key}.mask_radius_pitch", "must be >= 0")
        for f in ("shift_x_pitch", "shift_y_pitch"):
            check(abs(getattr(self, f)) <= 2, f"{key}.{f}", "must be within ±2 pitches")


@dataclass
class WFSConfig:
    """Shack-Hartmann wavefront sensor (geometric slope model with detector noise)."""

    kind: Literal["shack-hartmann", "pyramid"] = "shack-hartmann"
    """Sensor type; the embedded simulator has only "shack-hartmann", the OOPAO backend also "pyramid"."""
    px_per_subap: int = 4
    """Phase-screen pixels across one subaperture (pupil sampling)."""
    wavelength_nm: float = 770.0
    """Sensing wavelength (nm), used for the noise model."""
    photons_per_frame: float = 1.87e5
    """Photons detected per frame over all valid subapertures."""
    read_noise_e: float = 0.0
    """Detector read-out noise per pixel (e- RMS)."""
    detector_px_per_subap: int = 6
    """Detector pixels across one subaperture used by the centroider (read-noise term)."""
    spot_fwhm_px: float = 2.0
    """Spot FWHM on the detector (pixels)."""
    noise: bool = True
    """False disables photon and read-out noise."""
    min_illumination: float = 0.5
    """A subaperture is valid when at least this fraction of it is inside the pupil."""
    modulation_lambda_over_d: float = 4.0
    """Pyramid only (OOPAO backend): tip-tilt modulation radius (λ/D at the sensing wavelength); GHOST uses 4."""
    pyramid_px_per_subap: int = 2
    """Pyramid only (OOPAO backend): pupil pixels per subaperture (2 keeps OOPAO fast)."""

    def validate(self, key: str) -> None:
        check(self.modulation_lambda_over_d >= 0, f"{key}.modulation_lambda_over_d", "must be >= 0")
        check(
            self.pyramid_px_per_subap >= 1 and (self.pyramid_px_per_subap == 1 or self.pyramid_px_per_subap % 2 == 0),
            f"{key}.pyramid_px_per_subap",
            f"must be 1 or even, got {self.pyramid_px_per_subap}",
        )
        check(self.px_per_subap >= 2, f"{key}.px_per_subap", f"must be >= 2, got {self.px_per_subap}")
        check(self.wavelength_nm > 0, f"{key}.wavelength_nm", "must be > 0")
        check(self.photons_per_frame > 0, f"{key}.photons_per_frame", f"must be > 0, got {self.photons_per_frame}")
        check(self.read_noise_e >= 0, f"{key}.read_noise_e", "must be >= 0")
        check(self.detector_px_per_subap >= 2, f"{key}.detector_px_per_subap", "must be >= 2")
        check(self.spot_fwhm_px > 0, f"{key}.spot_fwhm_px", "must be > 0")
        check(0 < self.min_illumination <= 1, f"{key}.min_illumination", "must be in (0, 1]")


MAX_DELAY_FRAMES = 10_000
"""Longest ``loop.delay_frames`` / ``loop.extra_delay_frames`` accepted (the delay line holds that many commands)."""


@dataclass
class LoopConfig:
    """Loop timing."""

    frame_rate_hz: float = 350.0
    """Loop frame rate (Hz); GHOST ran at 350 Hz."""
    delay_frames: int = 1
    """Natural total loop delay (frames, >= 1): a command sent after measurement t is first seen by measurement t + delay."""
    extra_delay_frames: int = 0
    """Extra delay unknown to the controller (the paper's external buffer), added to delay_frames."""

    def validate(self, key: str) -> None:
        check(self.frame_rate_hz > 0, f"{key}.frame_rate_hz", f"must be > 0, got {self.frame_rate_hz}")
        check(
            1 <= self.delay_frames <= MAX_DELAY_FRAMES,
            f"{key}.delay_frames",
            f"must be in 1..{MAX_DELAY_FRAMES}, got {self.delay_frames}",
        )
        check(
            0 <= self.extra_delay_frames <= MAX_DELAY_FRAMES,
            f"{key}.extra_delay_frames",
            f"must be in 0..{MAX_DELAY_FRAMES}, got {self.extra_delay_frames}",
        )

    @property
    def total_delay(self) -> int:
        """Total delay in frames."""
        return self.delay_frames + self.extra_delay_frames


@dataclass
class ControlConfig:
    """The RTC's modal reconstruction (controller gains and leaks live with the controllers)."""

    n_modes: int = 300
    """KL modes controlled (m in C_m = (D P_m)^†, and PO4AO's modal filter P_m)."""
    poke_amplitude: float = 0.01
    """Push-pull amplitude for the interaction matrix (normalised units)."""

    def validate(self, key: str) -> None:
        check(self.n_modes >= 1, f"{key}.n_modes", f"must be >= 1, got {self.n_modes}")
        check(0 < self.poke_amplitude <= 0.5, f"{key}.poke_amplitude", "must be in (0, 0.5]")


@dataclass
class ScienceConfig:
    """Science channel for the Strehl estimate."""

    wavelength_nm: float = 1650.0
    """Science wavelength (nm), H band by default."""

    def validate(self, key: str) -> None:
        check(self.wavelength_nm > 0, f"{key}.wavelength_nm", "must be > 0")


@dataclass
class VibrationConfig:
    """Vibration lines added to the disturbance OPD (:mod:`po4ao.sim.vibration`).

    Each line is a sinusoid of one pupil-plane mode (unit RMS over the pupil, piston
    removed) whose coefficient has RMS ``amplitude_nm``: ``√2 a sin(φ_t)``, with the phase
    advancing by ``2π (f + δf_t)/frame_rate`` per frame.  The optional frequency jitter
    ``δf_t`` is a random walk pulled back to 0 (Ornstein-Uhlenbeck) with RMS ``jitter_hz``
    and correlation time ``jitter_time_s``.  Random phases and jitter are drawn from the
    run seed (an independent stream: the same seed gives the same vibration whatever the
    noise and turbulence settings).
    """

    lines: tuple[tuple[float, ...], ...] = ()
    """Lines ``(frequency_hz, amplitude_nm[, jitter_hz[, phase_deg]])``: frequency (Hz, 0 < f < frame_rate/2),
    RMS amplitude on the pupil (nm), RMS frequency jitter (Hz, default 0), initial phase (degrees; default: drawn
    from the seed, independently for every system of a batch)."""
    mode: Literal["tip", "tilt", "kl"] = "tip"
    """Mode that vibrates: "tip" (OPD ∝ x, the direction of wind_dir_deg = 0), "tilt" (∝ y) or "kl" (the
    controller's KL mode ``kl_index``, as the centred DM makes it)."""
    kl_index: int = 0
    """0-based KL mode index when ``mode = "kl"`` (must be < control.n_modes)."""
    jitter_time_s: float = 1.0
    """Correlation time (s) of the frequency random walk (lines with jitter_hz > 0)."""

    def validate(self, key: str) -> None:
        for i, line in enumerate(self.lines):
            k = f"{key}.lines[{i}]"
            check(
                2 <= len(line) <= 4,
                k,
                f"a line is (frequency_hz, amplitude_nm[, jitter_hz[, phase_deg]]), got {len(line)} values",
            )
            check(all(math.isfinite(v) for v in line), k, f"values must be finite, got {list(line)}")
            check(line[0] > 0, k, f"frequency_hz must be > 0, got {line[0]}")
            check(line[1] >= 0, k, f"amplitude_nm must be >= 0, got {line[1]}")
            check(len(line) < 3 or line[2] >= 0, k, f"jitter_hz must be >= 0, got {line[2] if len(line) > 2 else 0}")
        check(self.kl_index >= 0, f"{key}.kl_index", f"must be >= 0, got {self.kl_index}")
        check(self.jitter_time_s > 0, f"{key}.jitter_time_s", f"must be > 0, got {self.jitter_time_s}")


@dataclass
class CascadeConfig:
    """First stage of a two-stage (cascade) system; see :mod:`po4ao.sim.cascade`.

    The first stage (embedded simulator, integrator) sees the scenario's atmosphere
    sampled at ``2 x frame_rate_hz``; its residual OPD is the disturbance of the second
    stage (the scenario's own DM and WFS), which runs at the atmosphere rate
    (``loop.frame_rate_hz`` must equal ``2 x frame_rate_hz``): computed live (default) or
    cached on disk and replayed (``mode``).
    """

    n_act: int = 41
    """First-stage DM actuators across (paper Table 2: 41)."""
    frame_rate_hz: float = 1000.0
    """First-stage loop (DM) rate (Hz); the atmosphere is sampled at twice this rate."""
    delay_frames: int = 2
    """First-stage total delay in first-stage frames."""
    gain: float = 0.5
    """First-stage integrator gain."""
    leak: float = 0.99
    """First-stage integrator leak."""
    n_modes: int = 900
    """First-stage controlled KL modes (paper: 900)."""
    px_per_subap: int = 4
    """First-stage pupil pixels per subaperture."""
    photons_per_frame: float = 1e7
    """First-stage WFS photons per first-stage frame (bright NGS)."""
    replay_frames: int = 4000
    """Residual frames cached (at the atmosphere rate); the replay loops when exhausted."""
    settle_frames: int = 200
    """Atmosphere-rate frames run before recording (first-stage loop settling)."""
    seed: int = 1
    """Seed of the replayed first stage's turbulence and noise (``mode="replay"`` only)."""
    mode: str = "live"
    """``"live"``: the first stage runs beside the second, one atmosphere tick per frame, on
    turbulence and noise drawn from the run's seed (never repeats, differs between seeds);
    ``"replay"``: ``replay_frames`` cached frames of seed ``seed``, the same for every run,
    looped (fast, like a bench replaying a recorded sequence)."""

    def validate(self, key: str) -> None:
        check(self.n_act >= 3, f"{key}.n_act", f"must be >= 3, got {self.n_act}")
        check(self.frame_rate_hz > 0, f"{key}.frame_rate_hz", "must be > 0")
        check(self.delay_frames >= 1, f"{key}.delay_frames", "must be >= 1")
        check(self.gain >= 0, f"{key}.gain", "must be >= 0")
        check(0 < self.leak <= 1, f"{key}.leak", "must be in (0, 1]")
        check(self.n_modes >= 1, f"{key}.n_modes", "must be >= 1")
        check(self.px_per_subap >= 2, f"{key}.px_per_subap", "must be >= 2")
        check(self.photons_per_frame > 0, f"{key}.photons_per_frame", "must be > 0")
        check(self.replay_frames >= 1, f"{key}.replay_frames", "must be >= 1")
        check(self.settle_frames >= 0, f"{key}.settle_frames", "must be >= 0")
        check(self.mode in ("live", "replay"), f"{key}.mode", f"must be 'live' or 'replay', got {self.mode!r}")


@dataclass
class Scenario:
    """Every physical parameter of a simulated AO loop."""

    name: str = "ghost-like"
    """Preset name (informational)."""
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    cascade: CascadeConfig | None = None
    """Two-stage system: the first stage whose cached residuals are this scenario's disturbance."""
    vibration: VibrationConfig = field(default_factory=VibrationConfig)
    """Vibration lines added to the disturbance (default: no lines, no vibration)."""

    def validate(self, key: str) -> None:
        n_sub = self.dm.n_act - 1
        max_modes = int(round(math.pi * (self.dm.n_act / 2) ** 2 * 1.2))
        check(
            self.control.n_modes <= max_modes,
            "control.n_modes",
            f"{self.control.n_modes} modes exceed what a {self.dm.n_act}x{self.dm.n_act} DM can make",
        )
        check(n_sub >= 2, "dm.n_act", "needs at least 2 subapertures across")
        if self.cascade is not None:
            check(
                abs(self.loop.frame_rate_hz - 2 * self.cascade.frame_rate_hz) < 1e-6,
                "loop.frame_rate_hz",
                f"a cascade second stage runs at twice the first stage's rate "
                f"(2 x cascade.frame_rate_hz = {2 * self.cascade.frame_rate_hz:g} Hz), got {self.loop.frame_rate_hz:g}",
            )
        if self.vibration.lines:
            nyquist = self.loop.frame_rate_hz / 2
            for i, line in enumerate(self.vibration.lines):
                check(
                    line[0] < nyquist,
                    f"vibration.lines[{i}]",
                    f"frequency_hz {line[0]:g} must be below the Nyquist frequency {nyquist:g} Hz "
                    f"(loop.frame_rate_hz / 2)",
                )
            if self.vibration.mode == "kl":
                check(
                    self.vibration.kl_index < self.control.n_modes,
                    "vibration.kl_index",
                    f"{self.vibration.kl_index} is not a controlled KL mode (control.n_modes = {self.control.n_modes})",
                )

    def replace(self, overrides: list[str] | None = None, **sections) -> Scenario:
        """Copy with ``section.key=value`` overrides applied and validated."""
        new = copy.deepcopy(self)
        for k, v in sections.items():
            setattr(new, k, v)
        return apply_overrides(new, overrides) if overrides else (validate(new) or new)


def effective_wind_speed(atm: AtmosphereConfig) -> float:
    """Turbulence-weighted effective wind speed ``(Σ c_l v_l^{5/3})^{3/5}`` (m/s)."""
    s = sum(c * (v * atm.wind_scale) ** (5 / 3) for c, v in zip(atm.cn2_fractions, atm.wind_speed_mps))
    return s**0.6


def _ghost_like() -> Scenario:
    return Scenario(name="ghost-like")


def _ghost_like_bright() -> Scenario:
    s = Scenario(name="ghost-like-bright")
    s.wfs.photons_per_frame = 1e8
    return s


def _ghost_like_faint() -> Scenario:
    s = Scenario(name="ghost-like-faint")
    s.wfs.photons_per_frame = 6e3
    s.wfs.read_noise_e = 1.0
    return s


def _ghost_cascade() -> Scenario:
    s = Scenario(name="ghost-cascade")
    s.cascade = CascadeConfig()
    s.loop.frame_rate_hz = 2 * s.cascade.frame_rate_hz
    return s


GHOST_VIBRATION_HZ = 16.0
"""The vibration line of the paper's history experiment (PSD of mode #1, tip)."""
GHOST_VIBRATION_NM = 20.0
"""Its RMS amplitude on the pupil (nm): not given in the paper, chosen (see ``ghost-like-vibration``)."""
GHOST_VIBRATION_WIND_MPS = 26.0
"""Effective wind speed of the paper's history experiment (m/s)."""


def _ghost_like_vibration() -> Scenario:
    s = Scenario(name="ghost-like-vibration")
    s.atmosphere.wind_scale = GHOST_VIBRATION_WIND_MPS / effective_wind_speed(s.atmosphere)
    s.vibration = VibrationConfig(lines=((GHOST_VIBRATION_HZ, GHOST_VIBRATION_NM),), mode="tip")
    return s


def _tiny() -> Scenario:
    return Scenario(
        name="tiny",
        telescope=TelescopeConfig(diameter_m=2.0),
        atmosphere=AtmosphereConfig(
            r0_m=0.12,
            L0_m=20.0,
            cn2_fractions=(0.7, 0.3),
            wind_speed_mps=(15.0, 25.0),
            wind_dir_deg=(0.0, 60.0),
            screen_size_m=24.0,
        ),
        dm=DMConfig(n_act=8),
        wfs=WFSConfig(px_per_subap=4, photons_per_frame=1e6),
        loop=LoopConfig(frame_rate_hz=500.0),
        control=ControlConfig(n_modes=20),
    )


SCENARIOS = {
    "ghost-like": _ghost_like,
    "ghost-like-bright": _ghost_like_bright,
    "ghost-like-faint": _ghost_like_faint,
    "ghost-cascade": _ghost_cascade,
    "ghost-like-vibration": _ghost_like_vibration,
    "tiny": _tiny,
}
"""Preset name -> factory returning a fresh :class:`Scenario`."""


def get_scenario(name: str, overrides: list[str] | None = None) -> Scenario:
    """Return preset ``name`` with ``section.key=value`` overrides applied and validated.

    Raises
    ------
    ConfigError
        Unknown preset name (key ``scenario``) or an invalid override.
    """
    if name not in SCENARIOS:
        raise ConfigError("scenario", f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    s = SCENARIOS[name]()
    validate(s)
    return apply_overrides(s, overrides) if overrides else s
