"""Safety at swap time and while the loop runs.

* :func:`check_weights` rejects a new weight set with NaN/Inf or with a parameter norm
  above ``max_norm_factor`` x the current one;
* :class:`DivergenceGuard` watches ‖o‖² and trips when it exceeds ``factor`` x the
  integrator's level for ``frames`` consecutive frames, or (optional fast rule) when its
  mean over the last ``fast_frames`` frames exceeds ``fast_factor`` x that level;
  :class:`GuardedController`
  then hands control to the integrator until the guard is re-armed (the next accepted
  weight swap, i.e. after retraining).
"""

from __future__ import annotations

import math

import torch

__all__ = ["check_weights", "DivergenceGuard", "GuardedController"]


def check_weights(
    new: torch.Tensor,
    current: torch.Tensor | None,
    param_mask: torch.Tensor | None = None,
    max_norm_factor: float = 10.0,
) -> str | None:
    """Why the flat weight vector ``new`` must be rejected, or None if it is acceptable."""
    if not bool(torch.isfinite(new).all()):
        n_bad = int((~torch.isfinite(new)).sum())
        return f"non-finite weights ({n_bad} NaN/Inf entries)"
    if current is not None and max_norm_factor > 0:
        sel_new = new[param_mask] if param_mask is not None else new
        sel_cur = current[param_mask] if param_mask is not None else current
        n_new, n_cur = float(sel_new.double().norm()), float(sel_cur.double().norm())
        if n_new > max_norm_factor * max(n_cur, 1e-6):
            return f"parameter norm {n_new:.4g} > {max_norm_factor:g} x current {n_cur:.4g}"
    return None


class DivergenceGuard:
    """Trips when ‖o_t‖² > ``factor`` x ``reference`` for ``frames`` consecutive frames, or
    when the mean of ‖o‖² over the last ``fast_frames`` frames exceeds ``fast_factor`` x
    ``reference`` (``fast_factor`` 0: that rule is off).  A non-finite ‖o‖² counts as over
    both thresholds.

    The slow rule tolerates anything shorter than ``frames`` frames (a new policy's first
    frames can be far above the integrator and settle); the fast rule acts within
    ``fast_frames`` frames on any stretch whose mean is worse than ``fast_factor`` x the
    integrator, transients included.  Its window restarts at :meth:`rearm`, so that a new
    policy is judged on its own frames, and it ignores loop frames ``t <= settle`` (the loop
    closing after a reset from a flat DM, where no controller is at the integrator's
    closed-loop level).  With ``settle_growth`` the slow rule judges those frames too, but
    against growth: its threshold there is the larger of ``factor`` x ``reference`` and
    ``factor`` x the run's first ‖o‖² (the open-loop level the loop closes from), so a law that
    explodes from a reset trips within ``frames`` frames while a loop that closes does not.

    A third rule, ``min_gain`` (0: off), judges the controller's *value*, not a divergence: it
    trips when the mean ‖o‖² over the last ``min_gain_frames`` frames (after ``settle``) exceeds
    ``reference / min_gain``, i.e. when the policy's gain over the integrator's level has fallen
    below ``min_gain``.  Under a DM misregistration a policy whose ‖o‖² is only about the
    integrator's was measured *worse* than the integrator in true residual (modes the shifted
    DM makes and the WFS barely sees), which the other two rules cannot see.

    Use :meth:`frame_hook` as (part of) the loop's ``frame_hook``.  On the CPU the test
    is a Python scalar comparison per frame; on other devices it stays on the device
    (no host synchronisation) and the controller blends actions with ``torch.where``.

    Attributes
    ----------
    tripped : bool
        The fallback is active (CPU; see :meth:`is_tripped` for any device).
    trips : list of int
        Loop frame counts at which the guard tripped.
    reasons : dict
        Which rule tripped at each of ``trips`` (``"slow"``, ``"fast"``, ``"gain floor"``, or the
        caller's reason of :meth:`trip`); known on the CPU only.
    """

    def __init__(
        self,
        reference: float,
        factor: float = 10.0,
        frames: int = 50,
        device="cpu",
        fast_factor: float = 0.0,
        fast_frames: int = 10,
        settle: int = 0,
        settle_growth: bool = False,
        min_gain: float = 0.0,
        min_gain_frames: int = 500,
    ):
        self.reference = float(reference)
        self.min_gain = float(min_gain)
        self.min_gain_frames = int(min_gain_frames)
        if self.min_gain < 0 or self.min_gain_frames < 1:
            raise ValueError(f"min_gain must be >= 0 and min_gain_frames >= 1, got {min_gain}, {min_gain_frames}")
        self.settle_growth = bool(settle_growth)
        self._start_sq = math.inf  # ‖o‖² of the first frame after the last reset (settle_growth)
        self._last_t = None
        self.factor = float(factor)
        self.frames = int(frames)
        self.fast_factor = float(fast_factor)
        self.fast_frames = int(fast_frames)
        if self.fast_frames < 1:
            raise ValueError(f"fast_frames must be >= 1, got {fast_frames}")
        self.settle = int(settle)
        if self.settle < 0:
            raise ValueError(f"settle must be >= 0, got {settle}")
        self.device = torch.device(device)
        self.on_cpu = self.device.type == "cpu"
        self.trips: list[int] = []
        self.reasons: dict[int, str] = {}
        self._run = 0
        self.tripped = False
        self._win = [0.0] * self.fast_frames  # the last fast_frames values of ‖o‖² (ring)
        self._n_win = 0  # frames seen since the last rearm
        self._gwin = [0.0] * (self.min_gain_frames if self.min_gain > 0 else 0)  # min_gain's ring
        self._gsum = 0.0  # its running sum (recomputed once per pass round the ring: no drift)
        self._n_g = 0
        if not self.on_cpu:
            self._run_t = torch.zeros((), dtype=torch.int64, device=self.device)
            self._tripped_t = torch.zeros((), dtype=torch.bool, device=self.device)
            self._trip_frame_t = torch.full((), -1, dtype=torch.int64, device=self.device)
            self._win_t = torch.zeros(self.fast_frames, dtype=torch.float32, device=self.device)
            self._n_win_t = torch.zeros((), dtype=torch.int64, device=self.device)
            if self.min_gain > 0:
                self._gwin_t = torch.zeros(self.min_gain_frames, dtype=torch.float64, device=self.device)
                self._n_g_t = torch.zeros((), dtype=torch.int64, device=self.device)

    @property
    def threshold(self) -> float:
        """‖o‖² level of the slow rule."""
        return self.factor * self.reference

    @property
    def fast_threshold(self) -> float:
        """Mean ‖o‖² level of the fast rule (inf when it is off)."""
        return self.fast_factor * self.reference if self.fast_factor > 0 else math.inf

    @property
    def gain_threshold(self) -> float:
        """Mean ‖o‖² level of the ``min_gain`` rule (inf when it is off)."""
        return self.reference / self.min_gain if self.min_gain > 0 else math.inf

    def describe(self) -> str:
        """The rules in words (for log lines)."""
        s = f"|o|^2 > {self.factor:g} x {self.reference:.4g} for {self.frames} frames"
        if self.fast_factor > 0:
            s += f", or its mean over {self.fast_frames} frames > {self.fast_factor:g} x {self.reference:.4g}"
        if self.min_gain > 0:
            s += f", or its mean over {self.min_gain_frames} frames > {self.reference:.4g} / {self.min_gain:g}"
        return s

    def set_reference(self, reference: float) -> None:
        if math.isfinite(reference) and reference > 0:
            self.reference = float(reference)

    def frame_hook(self, t: int, obs: torch.Tensor) -> None:
        fast = self.fast_factor > 0 and t > self.settle
        growth = restart = False
        if self.settle_growth:  # only the path supervisor's guard: no extra work per frame for the others
            growth = t <= self.settle  # the loop closing after a reset: judge growth only
            restart = self._last_t is None or t <= self._last_t  # the loop was reset (or its first frame)
            self._last_t = t
        if self.on_cpu:
            sq = float(torch.sum(obs * obs))
            finite = math.isfinite(sq)
            if growth and restart:
                self._start_sq = sq if finite else math.inf
            thr = max(self.threshold, self.factor * self._start_sq) if growth else self.threshold
            if sq > thr or not finite:
                self._run += 1
            else:
                self._run = 0
            why = "slow" if self._run >= self.frames else None
            if fast:
                self._win[self._n_win % self.fast_frames] = sq if finite else math.inf
                self._n_win += 1
                if self._n_win >= self.fast_frames and sum(self._win) > self.fast_frames * self.fast_threshold:
                    why = why or "fast"
            if self.min_gain > 0 and t > self.settle:
                n, i = self.min_gain_frames, self._n_g % self.min_gain_frames
                v = sq if finite else math.inf
                self._gsum += v - self._gwin[i]
                self._gwin[i] = v
                self._n_g += 1
                if i == n - 1:
                    self._gsum = math.fsum(self._gwin)
                if self._n_g >= n and not self._gsum <= n * self.gain_threshold:
                    why = why or "gain floor"
            if why is not None and not self.tripped:
                self.tripped = True
                self.trips.append(t)
                self.reasons[t] = why
        else:
            sq = torch.sum(obs * obs)
            bad = ~torch.isfinite(sq)
            if growth:
                if restart:
                    self._start_sq_t = torch.where(bad, torch.inf, sq)
                over = (sq > torch.clamp(self.factor * self._start_sq_t, min=self.threshold)) | bad
            else:
                over = (sq > self.threshold) | bad
            self._run_t.add_(1).mul_(over)
            trip = self._run_t >= self.frames
            if fast:
                self._win_t[t % self.fast_frames] = torch.where(bad, torch.inf, sq)
                self._n_win_t.add_(1)
                trip = trip | (
                    (self._n_win_t >= self.fast_frames) & (self._win_t.sum() > self.fast_frames * self.fast_threshold)
                )
            if self.min_gain > 0 and t > self.settle:
                self._gwin_t[t % self.min_gain_frames] = torch.where(bad, torch.inf, sq.double())
                self._n_g_t.add_(1)
                n = self.min_gain_frames
                trip = trip | ((self._n_g_t >= n) & ~(self._gwin_t.sum() <= n * self.gain_threshold))
            newly = trip & ~self._tripped_t
            self._trip_frame_t.masked_fill_(newly, t)
            self._tripped_t |= trip

    def explain(self, t: int) -> str:
        """The rule that tripped at frame ``t``, in words (every rule where it is not known: a device guard)."""
        why = self.reasons.get(t)
        ref = f"{self.reference:.4g}"
        if why == "slow":
            return f"|o|^2 > {self.factor:g} x {ref} for {self.frames} frames"
        if why == "fast":
            return f"mean |o|^2 over {self.fast_frames} frames > {self.fast_factor:g} x {ref}"
        if why == "gain floor":
            return (
                f"gain floor: mean |o|^2 over {self.min_gain_frames} frames > {ref} / {self.min_gain:g}, "
                f"PO4AO's gain over the integrator below {self.min_gain:g}"
            )
        return why or self.describe()

    def trip(self, t: int, reason: str | None = None) -> None:
        """Hand control to the fallback now, at loop frame ``t``, for a reason of the caller's (a late loop)."""
        if reason and not self.tripped:
            self.reasons[t] = reason  # explain(t) says it (a device guard's trip frame reaches trips at sync)
        if self.on_cpu:
            if not self.tripped:
                self.tripped = True
                self.trips.append(t)
        else:
            self._trip_frame_t.masked_fill_(~self._tripped_t, t)
            self._tripped_t.fill_(True)

    def select(self, policy_action: torch.Tensor, fallback_action: torch.Tensor) -> torch.Tensor:
        """The fallback's action where the guard tripped, the policy's elsewhere (on the device)."""
        return torch.where(self._tripped_t, fallback_action, policy_action)

    def sync(self) -> None:
        """Bring device-side state to the host (call between episodes)."""
        if not self.on_cpu:
            tf = int(self._trip_frame_t)
            if tf >= 0 and (not self.trips or self.trips[-1] != tf):
                self.trips.append(tf)
            self.tripped = bool(self._tripped_t)

    def rearm(self) -> None:
        """Give control back to the policy (after an accepted swap)."""
        self.tripped = False
        self._run = 0
        self._n_win = 0
        self._n_g, self._gsum = 0, 0.0
        self._gwin = [0.0] * len(self._gwin)
        if not self.on_cpu:
            self._run_t.zero_()
            self._n_win_t.zero_()
            if self.min_gain > 0:
                self._n_g_t.zero_()
                self._gwin_t.zero_()
            self._tripped_t.zero_()
            self._trip_frame_t.fill_(-1)

    def state_dict(self) -> dict:
        self.sync()
        return {"reference": self.reference, "tripped": self.tripped, "trips": list(self.trips)}

    def load_state_dict(self, d: dict) -> None:
        self.reference = float(d["reference"])
        self.trips = list(d.get("trips", []))
        self.rearm()
        if d.get("tripped"):
            self.tripped = True
            if not self.on_cpu:
                self._tripped_t.fill_(True)


class GuardedController:
    """The policy while the guard is armed, the fallback (integrator) once it tripped."""

    def __init__(self, policy, fallback, guard: DivergenceGuard):
        self.policy = policy
        self.fallback = fallback
        self.guard = guard

    @property
    def version(self) -> int:
        return self.policy.version

    def after_write(self, history, action: torch.Tensor) -> None:
        """Forward the loop's ``after_write`` to the policy (and to a fallback that has one).

        On the CPU a tripped guard skips the policy's precompute: the policy does not act
        again before the next accepted swap, which invalidates the precompute anyway; and an
        armed one skips the fallback's (a CNN-only fallback, :mod:`po4ao.agent.path_guard`):
        the frame it takes over, it computes its step in full.
        """
        g = self.guard
        cpu_tripped = g.on_cpu and g.tripped
        if not cpu_tripped:
            f = getattr(self.policy, "after_write", None)
            if f is not None:
                f(history, action)
        if cpu_tripped or not g.on_cpu:
            f = getattr(self.fallback, "after_write", None)
            if f is not None:
                f(history, action)

    def act(self, history) -> torch.Tensor:
        g = self.guard
        if g.on_cpu:
            return self.fallback.act(history) if g.tripped else self.policy.act(history)
        return g.select(self.policy.act(history), self.fallback.act(history))
