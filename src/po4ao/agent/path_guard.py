"""The path supervisor: a fitted linear path is watched, and the CNN-only policy takes over when its law is wrong.

The policy's linear path (``nn.linear_path``) is the best linear controller of the replay data
(:mod:`po4ao.control.state_linear`): ahead of the CNN alone on the system it was fitted on,
and, like every fitted linear predictor, unstable once the system changes under it (a DM
shifted by a quarter of a pitch after the fit diverges within a few hundred frames, where
the CNN-only policy holds; benchmarks/RESULTS.md).  The supervisor keeps what holds:

* when a swap brings the path's **first** fit, the weights it replaces (the CNN-only policy,
  trained up to then) are kept as the fallback, with their own level: the mean ‖o‖² of the
  last episode they controlled.  With ``nn.linear_path_fallback = "trained"`` the policy holds
  that CNN as :attr:`~po4ao.learning.models.Policy.cnn_fallback`, the trainer keeps training
  it, and every swap brings its newest weights (:meth:`PathSupervisor.refresh`): a snapshot
  taken 30 episodes into a 50-episode run held a DM shifted 120 µm far worse than the same
  CNN trained to the end (docs/notes/2026-12-25-gain-floor.md);
* every frame the path is on, a :class:`~po4ao.agent.safety.DivergenceGuard` with that level
  and ``realtime.path_guard_factor`` (its fast rule, over ``realtime.path_guard_frames``
  frames, and its slow rule over as many) hands control to the CNN-only fallback;
* after a trip, the replay data from the next episode on are the only ones a refit may use
  (:attr:`po4ao.learning.replay.EpisodeBuffer.fit_from`); once ``realtime.path_refit_episodes``
  of them are in, the trainer refits the path, and the swap that brings the new law re-arms
  the supervisor.

The job's divergence guard (fallback: the integrator) stays outside all of this: a
CNN-only fallback that also goes wrong still hands over to the integrator.
"""

from __future__ import annotations

import math

import torch

from .safety import DivergenceGuard, GuardedController

__all__ = ["PathSupervisor", "lin_fits"]


def lin_fits(layout, flat: torch.Tensor) -> int:
    """The number of path fits recorded in a flat weight vector (0 without a linear path)."""
    if "lin_fits" not in layout.names:
        return 0
    i = layout.names.index("lin_fits")
    return int(round(float(flat[layout.offsets[i]])))


class PathSupervisor:
    """Watches the policy's linear path; the CNN-only policy of before its first fit is the fallback.

    Parameters
    ----------
    controller : po4ao.agent.inference.PolicyController
        The control-side policy (its template builds the fallback's copy).
    factor : float
        ``realtime.path_guard_factor`` (> 1).
    frames : int
        ``realtime.path_guard_frames``.
    settle : int
        Loop frames after a reset that the fast rule does not judge and the slow rule judges for
        growth only (``realtime.guard_settle``; :class:`~po4ao.agent.safety.DivergenceGuard`'s ``settle_growth``).
    log : callable, optional

    Attributes
    ----------
    fallback : PolicyController or None
        The CNN-only policy, once the first fit came.
    guard : DivergenceGuard or None
        The rule on the path's frames (reference: the fallback's level).
    """

    def __init__(self, controller, factor: float, frames: int, settle: int = 0, log=None):
        self.controller = controller
        self.layout = controller.layout
        self.factor, self.frames, self.settle = float(factor), int(frames), int(settle)
        self.log = log or (lambda msg: None)
        self.fallback = None
        self.fallback_version = None
        self.guard = None
        self.level = None  # mean ‖o‖² of the CNN-only policy's last episode
        self._last_level = None  # of the last episode any policy controlled
        self.path_off = False  # the trainer took the path off (after a trip): nothing to supervise until the refit

    @property
    def tripped(self) -> bool:
        return self.guard is not None and self.guard.tripped

    @property
    def trained(self) -> bool:
        """Whether the fallback is the policy's own CNN-only fallback trained on beside it
        (``nn.linear_path_fallback = "trained"``: :attr:`Policy.cnn_fallback`), refreshed at every swap."""
        return getattr(self.controller.policy, "cnn_fallback", None) is not None

    def _fallback_flat(self, flat: torch.Tensor) -> torch.Tensor:
        """The fallback's weights in a flat vector of the controller's layout (its own layout's vector)."""
        if not self.trained:
            return flat.clone()
        return flat[self.controller.policy.fallback_slice(self.layout)].clone()

    def refresh(self, flat: torch.Tensor, version: int) -> None:
        """With a trained fallback, take its weights from ``flat`` (the controller's layout); else nothing."""
        if self.trained and self.fallback is not None:
            self.fallback.load_flat(self._fallback_flat(flat), version)
            self.fallback_version = int(version)

    def _make_fallback(self, flat: torch.Tensor, version: int) -> None:
        """The fallback controller from ``flat``, a vector of its own layout (:meth:`_fallback_flat`)."""
        from .inference import PolicyController

        c = self.controller
        template = c.policy.cnn_fallback if self.trained else c.policy
        fb = PolicyController(template, c.device, compile="none", cuda_graph=False)
        fb.load_flat(flat.clone(), version)
        self.fallback, self.fallback_version = fb, int(version)
        self.guard = DivergenceGuard(
            self.level,
            self.factor,
            self.frames,
            device=c.device,
            fast_factor=self.factor,
            fast_frames=self.frames,
            settle=self.settle,
            # a reset from a flat DM (an evaluation's seed, a resumed run) is not a changed system: during
            # the settle frames only growth above the open-loop level counts (a false trip there cost a
            # held-out seed 32 % of its ratio: docs/notes/2026-12-25-soak-tap-fit-memory.md)
            settle_growth=True,
        )

    def on_swap(self, new_flat: torch.Tensor, episode: int, version: int | None = None) -> dict:
        """Call before the controller loads ``new_flat`` (of ``version``); returns events for the episode row."""
        old, new = lin_fits(self.layout, self.controller.flat), lin_fits(self.layout, new_flat)
        if version is not None:
            self.refresh(new_flat, version)  # a trained fallback follows the policy's (no-op for a snapshot)
        if new < old and self.fallback is not None:
            # the trainer took the path off after the change: the CNN-only policy, learning on, controls
            # (the divergence guard still watches it; this supervisor's level is the old system's)
            self.guard.rearm()
            self.path_off = True
            self.log(f"episode {episode}: the CNN-only policy learns on the changed system until the path's refit")
            return {"path_reset": True}
        if new <= old:
            return {}
        if self.fallback is None:
            level = self._last_level
            if level is None or not (math.isfinite(level) and level > 0):
                self.log(
                    f"episode {episode}: the linear path's first fit came before any policy episode: "
                    "no CNN-only level to supervise it with (path supervisor off)"
                )
                return {}
            self.level = level
            if self.trained:  # the policy's CNN-only fallback: at the first fit, the CNN that controlled so far
                self._make_fallback(
                    self._fallback_flat(new_flat), self.controller.version if version is None else version
                )
            else:
                self._make_fallback(self.controller.flat, self.controller.version)
            self.log(
                f"episode {episode}: the linear path is on; the CNN-only policy (version "
                f"{self.fallback_version}, mean |o|^2 {level:.4g}) takes over if the mean |o|^2 over "
                f"{self.frames} frames exceeds {self.factor:g} x that"
            )
            return {"path_guard_level": level, "path_fit": new}
        was = self.guard.tripped
        self.guard.rearm()
        self.path_off = False
        if was:
            self.log(f"episode {episode}: the linear path is back on with its refit law (fit {new})")
        return {"path_fit": new, **({"path_guard_rearmed": True} if was else {})}

    def wrap(self, policy_controller):
        """The controller of an episode: the path's policy, or the CNN-only fallback once tripped."""
        if self.fallback is None or self.path_off:
            return policy_controller
        return GuardedController(policy_controller, self.fallback, self.guard)

    def frame_hook(self):
        return self.guard.frame_hook if self.guard is not None and not self.path_off else None

    def end_episode(self, mean_obs_sq: float, replay, episode: int, first_frame: int) -> dict:
        """After a policy episode: the CNN level while the path is off; a new trip marks the replay."""
        if self.fallback is None:
            self._last_level = float(mean_obs_sq)
            return {}
        if self.path_off:
            return {"path_off": True}
        self.guard.sync()
        info = {"path_guard_tripped": self.guard.tripped}
        new = [t for t in self.guard.trips if t > first_frame]
        if new:
            # the refit may use the episodes from the next one on: all of them after the change
            replay.fit_from.fill_(int(replay.count))
            info["path_guard_trip_frames"] = new
            self.log(
                f"episode {episode}: the linear path's law went wrong (mean |o|^2 over {self.frames} frames "
                f"> {self.factor:g} x {self.level:.4g}) at frame {new[0]}: the CNN-only policy is in "
                "control until a refit on the data from here on"
            )
        return info

    def state_dict(self) -> dict | None:
        if self.fallback is None:
            return {"last_level": self._last_level}
        return {
            "last_level": self._last_level,
            "level": self.level,
            "flat": self.fallback.flat.clone(),
            "version": self.fallback_version,
            "guard": self.guard.state_dict(),
            "path_off": self.path_off,
        }

    def load_state_dict(self, d: dict | None) -> None:
        if not d:
            return
        self._last_level = d.get("last_level")
        if "flat" in d:
            self.level = float(d["level"])
            self._make_fallback(d["flat"], int(d["version"]))
            self.guard.load_state_dict(d["guard"])
            self.path_off = bool(d.get("path_off", False))
