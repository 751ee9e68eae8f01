"""A complete user plant for PO4AO: numpy inside, torch only at the boundary.

A 12x12 DM (the actuators inside the circular pupil, no KL modes: zonal control), a
frozen-flow disturbance made of low-order spatial modes blowing across the pupil, a
2-frame loop delay and a noisy linear sensor.  Units: normalised DM commands (±1 =
full stroke); ``stroke_nm`` converts to nm for ``metrics()``.  See docs/plants.md::

    import po4ao                          # with examples/ on sys.path
    from numpy_plant import NumpyPlant
    print(po4ao.check_pipeline(NumpyPlant()))   # delay 2 frame(s), sign OK, gain 1

Run as a script (``python examples/numpy_plant.py [PRESET [OUT]]``, about 10 s with the
default ``tiny`` preset) it checks the plant, runs the best-gain integrator and PO4AO on
it and prints both controllers' mean ‖o‖² and their ratio.
"""

import numpy as np
import torch

from po4ao.geometry import ActuatorGrid, circular_actuator_mask


class NumpyPlant:
    """``o_{t+1} = gain * (d_t - a_t) + noise``, ``a_t`` the command of ``delay - 1`` steps before."""

    reproducible = True  # reset(seed) replays the same disturbance and noise

    def __init__(
        self,
        scenario=None,
        batch=1,
        device="cpu",
        n_act=12,
        delay=2,
        rms=0.1,
        wind=0.3,
        noise=0.01,
        gain=1.0,
        n_waves=40,
        frame_rate_hz=1000.0,
        stroke_nm=1000.0,
    ):
        mask = circular_actuator_mask(n_act)
        self.grid = ActuatorGrid(mask=torch.from_numpy(mask), frame_rate_hz=frame_rate_hz, stroke_nm=stroke_nm)
        self.batch, self.device, self.total_delay = batch, "cpu", delay  # the scenario is not used
        self.rms, self.wind, self.noise, self.gain, self.n_waves = rms, wind, noise, gain, n_waves
        self._mask = mask
        self._xy = np.argwhere(mask).astype(np.float64)  # (n_valid, 2) actuator coordinates (pitches)

    def reset(self, seed=0):
        """New disturbance from ``seed``; ``seed=None`` draws fresh entropy (not reproducible)."""
        rng = self._rng = np.random.default_rng(seed)
        b, j = self.batch, self.n_waves
        f = rng.uniform(1 / 24, 1 / 4, (b, j))  # spatial frequency (cycles per pitch): low order
        ang, wdir = rng.uniform(0, 2 * np.pi, (b, j)), rng.uniform(0, 2 * np.pi, (b, 1))
        k = f[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)  # (b, j, 2)
        amp = f ** (-11 / 6)
        self._amp = amp * self.rms * np.sqrt(2 / (amp**2).sum(1, keepdims=True))  # total RMS = rms
        self._base = 2 * np.pi * k @ self._xy.T + rng.uniform(0, 2 * np.pi, (b, j, 1))  # (b, j, n_valid)
        wind = self.wind * np.concatenate([np.cos(wdir), np.sin(wdir)], -1)  # (b, 2) pitches per frame
        self._omega = 2 * np.pi * np.einsum("bjx,bx->bj", k, wind)  # frozen flow: phase drift per frame
        self._ring = np.zeros((self.total_delay, b, len(self._xy)))
        self.t = 0
        return self._measure(self._ring[0])

    def step(self, command):
        v = command.detach().cpu().numpy().astype(np.float64).reshape(self.batch, -1)  # astype copies: keep no view
        self._ring[self.t % self.total_delay] = np.clip(v[:, self._mask.ravel()], -1, 1)
        self.t += 1
        return self._measure(self._ring[self.t % self.total_delay])  # the command sent delay - 1 steps ago

    def _measure(self, applied):
        d = np.einsum("bj,bjn->bn", self._amp, np.cos(self._base - self._omega[..., None] * self.t))
        self._res = d - applied
        # sign convention: o is the command change that cancels the residual (+δ on the DM -> -δ in o)
        o = self.gain * self._res + self.noise * self._rng.standard_normal(self._res.shape)
        img = np.zeros((self.batch,) + self._mask.shape, dtype=np.float32)
        img[:, self._mask] = o
        return torch.from_numpy(img)

    def metrics(self):
        """Only ``residual_rms_nm`` (piston removed); every key of po4ao.pipeline.METRIC_KEYS is optional."""
        return {"residual_rms_nm": torch.from_numpy(self._res.std(1) * self.grid.stroke_nm).float()}


def main(preset: str = "tiny", out: str | None = None) -> dict:
    """Check the plant, then run the main job on it (best-gain integrator vs PO4AO) and print both."""
    import tempfile

    import po4ao

    plant = NumpyPlant()
    print("check_pipeline:", po4ao.check_pipeline(plant))
    out = out or tempfile.mkdtemp(prefix="po4ao-numpy-plant-")
    s = po4ao.run(plant, preset=preset, out=out, progress=False, heldout_frames=1000, log=lambda m: None)
    print(
        f"PO4AO (preset {preset}, {s['episodes']} episodes) vs the best-gain integrator (gain "
        f"{s['integrator_gain']:.2f}) on NumpyPlant, mean ||o||^2 per frame:"
    )
    print(
        f"  integrator {s['integrator_residual']:.4g}   PO4AO {s['po4ao_residual']:.4g}   "
        f"ratio {s['ratio']:.2f} (> 1: PO4AO better)"
    )
    if s.get("heldout_ratio") is not None:
        print(f"  frozen final policy on held-out seeds {s['heldout_seeds']}: ratio {s['heldout_ratio']:.2f}")
    print(f"run directory: {s['run_dir']} (summary.md, learning_curve.png)")
    return s


if __name__ == "__main__":  # python examples/numpy_plant.py [PRESET [OUT]]
    import sys

    main(*sys.argv[1:3])
