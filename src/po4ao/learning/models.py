"""Neural networks of PO4AO: the dynamics ensemble and the policy with its modal filter.

Both are 3-layer fully-convolutional networks (3x3 kernels, LeakyReLU, no up/down
sampling) on the actuator image, as in Fig. 3 of the paper.  Inputs are the state
image ``s_t`` of :class:`po4ao.control.history.History`:
``[o_{t-k} ... o_t, a_{t-k} ... a_{t-1}]`` (``2k + 1`` channels).

Observations and actions are normalised inside the networks by fixed scales measured
on the warm-up data (``obs_scale``, ``act_scale``, normalised DM units), so the
networks see O(1) inputs whatever the turbulence strength.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["EnsembleDynamics", "Policy", "shift_state"]


def shift_state(state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, k: int) -> torch.Tensor:
    """s_{t+1} from s_t, the new observation o_{t+1} and the action a_t (differentiable).

    Parameters
    ----------
    state : ``(..., 2k + 1, H, W)``
    obs, act : ``(..., H, W)``
    """
    o = state[..., : k + 1, :, :]
    a = state[..., k + 1 :, :, :]
    return torch.cat([o[..., 1:, :, :], obs.unsqueeze(-3), a[..., 1:, :, :], act.unsqueeze(-3)], dim=-3)


_CL = torch.channels_last


class _Scaled(nn.Module):
    """Common buffers: valid mask, history length and input scales.

    Convolutions run in channels-last memory format: on CPU the grouped 3x3
    convolutions of the ensemble are ~30x faster than in NCHW (oneDNN), and the plain
    ones ~2x.
    """

    def __init__(self, mask: torch.Tensor, k: int):
        super().__init__()
        self.k = int(k)
        self.register_buffer("mask", mask.to(torch.float32).clone())
        self.register_buffer("obs_scale", torch.tensor(1.0))
        self.register_buffer("act_scale", torch.tensor(1.0))

    def set_scales(self, obs_scale: float, act_scale: float) -> None:
        """Fix the normalisation (RMS of warm-up observations and actions per valid actuator)."""
        self.obs_scale.fill_(max(float(obs_scale), 1e-12))
        self.act_scale.fill_(max(float(act_scale), 1e-12))

    def _normalise_state(self, state: torch.Tensor) -> torch.Tensor:
        k = self.k
        return torch.cat([state[..., : k + 1, :, :] / self.obs_scale, state[..., k + 1 :, :, :] / self.act_scale], dim=-3)


class EnsembleDynamics(_Scaled):
    """Ensemble of M dynamics CNNs p̂(s_t, a_t) -> o_{t+1}, evaluated as one grouped convolution.

    Member ``m`` owns channel group ``m`` of every layer (``groups=M``), so the whole
    ensemble is one batched operation.

    Parameters
    ----------
    mask : ``(H, W)`` valid actuators; the prediction is zero outside.
    k : history length.
    members : ensemble size M.
    filters : hidden channels per member.
    leaky_slope : LeakyReLU slope.
    predict_delta : predict o_{t+1} - o_t and add o_t back.
    """

    def __init__(self, mask: torch.Tensor, k: int, members: int = 5, filters: int = 64,
                 leaky_slope: float = 0.01, predict_delta: bool = True):
        super().__init__(mask, k)
        self.members = int(members)
        self.c_in = 2 * k + 2
        self.filters = int(filters)
        self.leaky_slope = float(leaky_slope)
        self.predict_delta = bool(predict_delta)
        m, f = self.members, self.filters
        self.conv1 = nn.Conv2d(m * self.c_in, m * f, 3, padding=1, groups=m)
        self.conv2 = nn.Conv2d(m * f, m * f, 3, padding=1, groups=m)
        self.conv3 = nn.Conv2d(m * f, m, 3, padding=1, groups=m)
        self.member_loop = False  # benchmark switch: evaluate members one by one
        self.to(memory_format=_CL)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predict o_{t+1} for every member.

        Parameters
        ----------
        state : ``(B, 2k+1, H, W)`` shared by all members, or ``(B, M, 2k+1, H, W)`` one per member.
        action : ``(B, H, W)`` or ``(B, M, H, W)``.

        Returns
        -------
        torch.Tensor
            ``(B, M, H, W)`` predictions in normalised DM units, zero outside the mask.
        """
        if self.member_loop:
            return self.forward_loop(state, action)
        x = torch.cat([self._normalise_state(state), (action / self.act_scale).unsqueeze(-3)], dim=-3)
        b = x.shape[0]
        h, w = x.shape[-2:]
        if x.ndim == 4:
            x = x.repeat(1, self.members, 1, 1)
        else:
            x = x.reshape(b, self.members * self.c_in, h, w)
        x = x.contiguous(memory_format=_CL)
        s = self.leaky_slope
        y = F.leaky_relu(self.conv1(x), s)
        y = F.leaky_relu(self.conv2(y), s)
        y = self.conv3(y) * self.obs_scale  # (B, M, H, W)
        if self.predict_delta:
            o_t = state[..., self.k, :, :]
            y = y + (o_t.unsqueeze(1) if o_t.ndim == 3 else o_t)
        return y * self.mask

    def forward_loop(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`forward`, with a Python loop over the members.

        Only for the ``ensemble_speedup`` benchmark (``po4ao bench train``): it shows
        what evaluating the ensemble as one grouped convolution saves.
        """
        x = torch.cat([self._normalise_state(state), (action / self.act_scale).unsqueeze(-3)], dim=-3)
        s, f = self.leaky_slope, self.filters
        outs = []
        for i in range(self.members):
            xi = (x if x.ndim == 4 else x[:, i]).contiguous(memory_format=_CL)
            y = F.leaky_relu(F.conv2d(xi, self.conv1.weight[i * f:(i + 1) * f], self.conv1.bias[i * f:(i + 1) * f], padding=1), s)
            y = F.leaky_relu(F.conv2d(y, self.conv2.weight[i * f:(i + 1) * f], self.conv2.bias[i * f:(i + 1) * f], padding=1), s)
            outs.append(F.conv2d(y, self.conv3.weight[i:i + 1], self.conv3.bias[i:i + 1], padding=1))
        y = torch.cat(outs, 1) * self.obs_scale
        if self.predict_delta:
            o_t = state[..., self.k, :, :]
            y = y + (o_t.unsqueeze(1) if o_t.ndim == 3 else o_t)
        return y * self.mask


class Policy(_Scaled):
    """π(s_t) = P_m [ b tanh( (F_θ(s_t) + g o_t) / b ) ]: a CNN, a bound and the KL modal filter.

    Parameters
    ----------
    mask : ``(H, W)`` valid actuators.
    k : history length.
    projector : ``(n_valid, n_valid)`` modal projector P_m on command vectors.
    filters : hidden channels.
    bound : output bound b (normalised DM units per frame) before the modal filter.
    skip_gain : initial value of the learnable integrator skip g, or None for none.
    leaky_slope : LeakyReLU slope.
    """

    def __init__(self, mask: torch.Tensor, k: int, projector: torch.Tensor, filters: int = 64,
                 bound: float = 0.2, skip_gain: float | None = None, leaky_slope: float = 0.01):
        super().__init__(mask, k)
        self.c_in = 2 * k + 1
        self.bound = float(bound)
        self.leaky_slope = float(leaky_slope)
        self.conv1 = nn.Conv2d(self.c_in, filters, 3, padding=1)
        self.conv2 = nn.Conv2d(filters, filters, 3, padding=1)
        self.conv3 = nn.Conv2d(filters, 1, 3, padding=1)
        n = mask.numel()
        idx = torch.nonzero(mask.flatten()).squeeze(1)
        p_img = torch.zeros((n, n), dtype=torch.float32)
        p_img[idx[:, None], idx[None, :]] = projector.to(torch.float32)
        self.register_buffer("projector_img", p_img)  # image-space P_m, zero outside the mask
        if skip_gain is not None:
            self.skip = nn.Parameter(torch.tensor(float(skip_gain)))
            # the untrained policy is the integrator: the CNN correction starts at zero
            nn.init.zeros_(self.conv3.weight)
            nn.init.zeros_(self.conv3.bias)
        else:
            self.skip = None
        self.to(memory_format=_CL)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Action a_t ``(..., H, W)`` for states ``(..., 2k+1, H, W)``."""
        lead = state.shape[:-3]
        x = self._normalise_state(state).reshape((-1,) + state.shape[-3:]).contiguous(memory_format=_CL)
        s = self.leaky_slope
        y = F.leaky_relu(self.conv1(x), s)
        y = F.leaky_relu(self.conv2(y), s)
        y = self.conv3(y)[:, 0] * self.act_scale
        if self.skip is not None:
            y = y + self.skip * state.reshape(x.shape)[:, self.k]
        y = self.bound * torch.tanh(y / self.bound)
        a = (y.flatten(1) @ self.projector_img).view(y.shape)
        return a.reshape(lead + a.shape[-2:])
