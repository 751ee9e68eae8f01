"""The controller side of the seam: what the control loop asks of a controller."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["Controller"]


@runtime_checkable
class Controller(Protocol):
    """Anything that maps the telemetry history to the next action.

    ``act(history) -> a_t`` receives the loop's :class:`~po4ao.control.history.History`
    (``history.latest_obs`` is o_t, ``history.state()`` the MDP state image) and returns
    the action ``(batch, n_act, n_act)`` in normalised DM units, zero outside the valid
    mask.  The loop integrates it, ``v_t = clip(l v_{t-1} + a_t)``, and sends ``v_t`` to
    the plant (:mod:`po4ao.pipeline`).  The returned tensor may be a reused buffer: the
    loop copies what it keeps.  Integrators, the PO4AO policy, a linear predictor and the
    divergence guard's wrapper all implement this.
    """

    def act(self, history) -> torch.Tensor: ...
