"""The warm-up's exploration noise: its schedule and the disturbance it is expected to add.

:class:`WarmupSchedule` holds the methods :class:`po4ao.agent.PO4AOAgent` inherits for the
warm-up episodes (the integrator plus modal noise, Table 1 of the paper): the noise RMS of each
episode, bounded by ``safety.warmup_max_ratio``, and the expected excess ‖o‖² over the
integrator that the job prints before the warm-up starts.  They read ``cfg``, ``grid``,
``gain``, ``plant_delay`` and the guard's integrator level (``_integrator_level``).
"""

from __future__ import annotations

from ..control.integrator import noise_gain

__all__ = ["WarmupSchedule"]


class WarmupSchedule:
    """The warm-up noise schedule (mixed into :class:`~po4ao.agent.PO4AOAgent`)."""

    def warmup_sigma(self, episode: int) -> float:
        """Noise RMS (normalised units) of warm-up episode ``episode``: linear from initial to minimum.

        Percent of the stroke (1 in normalised units) or of the integrator's observation RMS
        per valid actuator (``rl.warmup_noise_reference``).
        """
        rl = self.cfg.rl
        w = rl.warmup_episodes
        frac = episode / (w - 1) if w > 1 else 1.0
        pct = rl.warmup_noise_initial_pct + (rl.warmup_noise_min_pct - rl.warmup_noise_initial_pct) * frac
        if rl.warmup_noise_reference == "stroke":
            sigma = pct / 100.0
        elif self._integrator_level is None:
            raise ValueError(
                "rl.warmup_noise_reference = 'integrator' needs the integrator's ‖o‖² level: "
                "call set_guard_reference(level) before the warm-up (the main job does)"
            )
        else:
            sigma = pct / 100.0 * (self._integrator_level / self.grid.n_valid) ** 0.5
        bound = self.cfg.safety.warmup_max_ratio
        if bound > 0 and self._integrator_level is not None:
            # the σ whose predicted excess fills the allowed excess exactly
            g = self._noise_gain()
            sigma = min(sigma, ((bound - 1) * self._integrator_level / (self.grid.n_valid * g)) ** 0.5)
        return sigma

    def _noise_gain(self) -> float:
        return noise_gain(self.gain, self.cfg.integrator.leak, self.plant_delay or 2)

    def warmup_excess(self) -> dict:
        """The warm-up's expected disturbance, before it starts (printed by the job; bounded by ``safety.warmup_max_ratio``).

        Returns
        -------
        dict
            ``sigma_first``, ``sigma_last``: noise RMS per actuator (normalised units) of the
            first and last warm-up episode; ``excess_first``: the expected extra mean ‖o‖² per
            frame of the first one (``σ² n_valid`` times :func:`noise_gain` for this gain, leak
            and delay, 2 frames when the plant does not say); with the integrator's level,
            ``ratio_first``/``ratio_last``: the expected warm-up ‖o‖² over the integrator's.
        """
        w = self.cfg.rl.warmup_episodes
        s0, s1 = self.warmup_sigma(0), self.warmup_sigma(max(w - 1, 0))
        g = self._noise_gain()
        out = {
            "sigma_first": s0,
            "sigma_last": s1,
            "excess_first": s0 * s0 * self.grid.n_valid * g,
            "delay_assumed": self.plant_delay is None,
        }
        if self._integrator_level:
            lvl = self._integrator_level
            out["ratio_first"] = 1 + out["excess_first"] / lvl
            out["ratio_last"] = 1 + s1 * s1 * self.grid.n_valid * g / lvl
        return out
