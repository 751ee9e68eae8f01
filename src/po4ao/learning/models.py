"""Neural networks of PO4AO: the dynamics ensemble and the policy with its modal filter.

Both are 3-layer fully-convolutional networks (3x3 kernels, LeakyReLU, no up/down
sampling) on the actuator image, as in Fig. 3 of the paper.  Inputs are the state
image ``s_t`` (``2k + 1`` channels) in the layout of
:class:`po4ao.control.state.StateLayout`, available as ``model.layout``.

Observations and actions are normalised inside the networks by fixed scales measured
on the warm-up data (``obs_scale``, ``act_scale``, normalised DM units), so the
networks see O(1) inputs whatever the turbulence strength.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..control.state import StateLayout

__all__ = ["EnsembleDynamics", "Policy"]


_CL = torch.channels_last


class _Scaled(nn.Module):
    """Common buffers: valid mask, history length and input scales.

    Convolutions run in channels-last memory format: on CPU the grouped 3x3
    convolutions of the ensemble are ~30x faster than in NCHW (oneDNN), and the plain
    ones ~2x.
    """

    def __init__(self, mask: torch.Tensor, k: int):
        super().__init__()
        self.layout = StateLayout(k)
        self.k = self.layout.k
        self.register_buffer("mask", mask.to(torch.float32).clone())
        self.register_buffer("obs_scale", torch.tensor(1.0))
        self.register_buffer("act_scale", torch.tensor(1.0))

    def set_scales(self, obs_scale: float, act_scale: float) -> None:
        """Fix the normalisation (RMS of warm-up observations and actions per valid actuator)."""
        self.obs_scale.fill_(max(float(obs_scale), 1e-12))
        self.act_scale.fill_(max(float(act_scale), 1e-12))

    def _normalise_state(self, state: torch.Tensor) -> torch.Tensor:
        return self.layout.normalise(state, self.obs_scale, self.act_scale)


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

    def __init__(
        self,
        mask: torch.Tensor,
        k: int,
        members: int = 5,
        filters: int = 64,
        leaky_slope: float = 0.01,
        predict_delta: bool = True,
    ):
        super().__init__(mask, k)
        self.members = int(members)
        self.c_in = self.layout.channels + 1  # state + action
        self.filters = int(filters)
        self.leaky_slope = float(leaky_slope)
        self.predict_delta = bool(predict_delta)
        m, f = self.members, self.filters
        self.conv1 = nn.Conv2d(m * self.c_in, m * f, 3, padding=1, groups=m)
        self.conv2 = nn.Conv2d(m * f, m * f, 3, padding=1, groups=m)
        self.conv3 = nn.Conv2d(m * f, m, 3, padding=1, groups=m)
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
            o_t = self.layout.latest_obs(state)
            y = y + (o_t.unsqueeze(1) if o_t.ndim == 3 else o_t)
        return y * self.mask


class Policy(_Scaled):
    """π(s_t) = P_m [ bound_b( F_θ(s_t) + g o_t ) (+ M C(s_t) W) ]: a CNN, a bound and the KL modal filter.

    ``bound_b`` is ``b tanh(x / b)`` (``head="tanh"``, smooth) or ``clamp(x, -b, b)``
    (``head="clamp"``, the reference implementation's hard limit); the paper's text gives
    only the CNN and P_m.

    Parameters
    ----------
    mask : ``(H, W)`` valid actuators.
    k : history length.
    projector : ``(n_valid, n_valid)`` modal projector P_m on command vectors.
    filters : hidden channels.
    bound : output bound b (normalised DM units per frame) before the modal filter.
    skip_gain : initial value of the learnable integrator skip g, or None for none.
    leaky_slope : LeakyReLU slope.
    head : ``"tanh"`` or ``"clamp"``: how the bound is applied.
    modes : ``(n_valid, m)`` controlled modes M (command vectors), or None; needed by
        ``mode_gain`` and ``arx`` (and unused without them).
    mode_gain : bool
        The modal filter is ``M diag(g) M^+`` with a learnable gain ``g``
        ``(m,)`` per mode, initialised to 1 (then it equals ``projector`` if that is the
        projector on ``M``).
    arx : bool
        Add a per-mode linear path over the whole state before the bound,
        ``u_j = sum_c W_cj c_j(s_c)`` (``c_j``: mode ``j``'s coefficient of normalised channel
        ``c``), mapped back through ``M``; ``W`` ``(2k+1, m)`` starts at zero.  A temporal
        filter per mode, which the translation-invariant CNN does not have (issue 11).
    linear_path : bool
        Add the dense linear path ``M (C(s_t) W)`` after the bound (:meth:`linear_part`;
        ``W`` ``((2k+1)·m, m)``, zero at the start), which the trainer can set to
        :func:`po4ao.control.state_linear.fit_state_linear`'s law.
    linear_path_command : bool
        The linear path also reads the DM command v_{t-1} (``forward(state, command)``;
        ``W`` gets one more block of ``m`` rows): the law with pseudo-open-loop levels.
    cnn_fallback : bool
        With ``linear_path``: also hold :attr:`cnn_fallback`, a CNN-only policy of the same
        size (no path) that the trainer keeps training beside the path's policy, so that the
        path supervisor's fallback (:mod:`po4ao.agent.path_guard`) is a policy trained to the
        end rather than the snapshot of before the first fit.  It is the module's last
        submodule, so its weights are the tail of the flat vector (:meth:`fallback_slice`);
        :meth:`forward` never reads it.
    """

    norm_exempt = ("lin_weight",)
    """Parameters the swap-time norm check ignores (:class:`po4ao.agent.slot.FlatLayout`): the
    linear path's fit replaces it in one step, by design."""

    def __init__(
        self,
        mask: torch.Tensor,
        k: int,
        projector: torch.Tensor,
        filters: int = 64,
        bound: float = 0.2,
        skip_gain: float | None = None,
        leaky_slope: float = 0.01,
        head: str = "tanh",
        modes: torch.Tensor | None = None,
        mode_gain: bool = False,
        arx: bool = False,
        linear_path: bool = False,
        linear_path_command: bool = False,
        cnn_fallback: bool = False,
    ):
        super().__init__(mask, k)
        if linear_path_command and not linear_path:
            raise ValueError("linear_path_command needs linear_path")
        if cnn_fallback and not linear_path:
            raise ValueError("cnn_fallback needs linear_path")
        self.lin_command = bool(linear_path_command)
        if head not in ("tanh", "clamp"):
            raise ValueError(f"head={head!r}: must be 'tanh' or 'clamp'")
        self.head_kind = head
        self.c_in = self.layout.channels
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
        if modes is not None:
            if modes.ndim != 2 or modes.shape[0] != idx.numel():
                raise ValueError(f"modes: expected (n_valid={idx.numel()}, m), got {tuple(modes.shape)}")
            m = modes.shape[1]
            m_img = torch.zeros((n, m), dtype=torch.float32)
            m_img[idx] = modes.to(torch.float32)
            pinv_img = torch.zeros((m, n), dtype=torch.float32)
            pinv_img[:, idx] = torch.linalg.pinv(modes.double()).to(torch.float32)
            self.mode_gain = None
            if mode_gain:
                self.register_buffer("modes_img", m_img)  # (n, m): coefficients -> image
                self.register_buffer("pinv_img", pinv_img)  # (m, n): image -> coefficients
                self.mode_gain = nn.Parameter(torch.ones(m))
            self.arx_weight = None
            if arx:
                # unit-norm analysis rows and matching synthesis columns: M_n B_n = M B
                norm = pinv_img.norm(dim=1).clamp_min(1e-12)
                self.register_buffer("arx_in", pinv_img / norm[:, None])  # (m, n)
                self.register_buffer("arx_out", m_img * norm[None, :])  # (n, m)
                self.arx_weight = nn.Parameter(torch.zeros(self.c_in, m))
            self.lin_weight = None
            if linear_path:
                self.register_buffer("lin_in", pinv_img)  # (m, n): image -> coefficients
                self.register_buffer("lin_out", m_img)  # (n, m)
                self.lin_weight = nn.Parameter(torch.zeros((self.c_in + self.lin_command) * m, m))
                # fits done so far: travels with the weights, so the control side knows a new law came
                self.register_buffer("lin_fits", torch.zeros(()))
        else:
            if mode_gain or arx or linear_path:
                raise ValueError("modes: needed by mode_gain, arx and linear_path")
            self.mode_gain = None
            self.arx_weight = None
            self.lin_weight = None
        if skip_gain is not None:
            self.skip = nn.Parameter(torch.tensor(float(skip_gain)))
            # the untrained policy is the integrator: the CNN correction starts at zero
            nn.init.zeros_(self.conv3.weight)
            nn.init.zeros_(self.conv3.bias)
        else:
            self.skip = None
        self.cnn_fallback = None
        if cnn_fallback:  # registered last: its state is the tail of the state dict (fallback_slice)
            self.cnn_fallback = Policy(mask, k, projector, filters, bound, skip_gain, leaky_slope, head)
        self.to(memory_format=_CL)

    def set_scales(self, obs_scale: float, act_scale: float) -> None:
        """Fix the normalisation (RMS of warm-up observations and actions per valid actuator); the fallback's too."""
        super().set_scales(obs_scale, act_scale)
        if self.cnn_fallback is not None:
            self.cnn_fallback.set_scales(obs_scale, act_scale)

    def cnn_state(self) -> dict:
        """The CNN-only part of this policy as :attr:`cnn_fallback`'s state dict (copies; no path)."""
        sd = self.state_dict()
        return {n: sd[n].detach().clone() for n in self.cnn_fallback.state_dict()}

    def fallback_slice(self, layout) -> slice:
        """Where :attr:`cnn_fallback`'s weights lie in a flat vector of this policy's ``layout``.

        ``layout``: :class:`po4ao.agent.slot.FlatLayout` of this policy; the slice's entries
        are the fallback's own flat vector (the order of its state dict).
        """
        first = next(i for i, n in enumerate(layout.names) if n.startswith("cnn_fallback."))
        if not all(n.startswith("cnn_fallback.") for n in layout.names[first:]):
            raise RuntimeError("cnn_fallback's state is not the tail of the policy's flat vector")
        return slice(layout.offsets[first], layout.numel)

    def forward(self, state: torch.Tensor, command: torch.Tensor | None = None) -> torch.Tensor:
        """Action a_t ``(..., H, W)`` for states ``(..., 2k+1, H, W)``.

        ``command`` ``(..., H, W)``: the DM command v_{t-1} (un-normalised), read by the
        linear path with ``linear_path_command`` only (and required there).
        """
        lead = state.shape[:-3]
        x = self._normalise_state(state).reshape((-1,) + state.shape[-3:]).contiguous(memory_format=_CL)
        if command is not None:  # linear_part says so when it needs one and gets none
            command = command.reshape((-1,) + state.shape[-2:])
        a = self.head(
            self.conv1(x),
            self.layout.latest_obs(state.reshape(x.shape)),
            x if self.arx_weight is not None or self.lin_weight is not None else None,
            command,
        )
        return a.reshape(lead + a.shape[-2:])

    def head(
        self,
        z1: torch.Tensor,
        o_t: torch.Tensor,
        x: torch.Tensor | None = None,
        command: torch.Tensor | None = None,
        lin: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Everything after the first convolution: activations, layers 2-3, skip, bound, P_m.

        Shared by :meth:`forward` and the incremental control step
        (:class:`po4ao.agent.inference.PolicyController`), so both compute the same function.

        Parameters
        ----------
        z1 : ``(B, filters, H, W)``
            Pre-activation of the first layer, ``conv1(normalised s_t)`` (bias included).
        o_t : ``(B, H, W)``
            The newest observation (un-normalised), for the integrator skip.
        x : ``(B, 2k+1, H, W)``, optional
            The normalised state, for the linear paths (``arx``, ``linear_path``); needed with them.
        command : ``(B, H, W)``, optional
            The DM command v_{t-1}, for the linear path with ``linear_path_command``.
        lin : ``(B, H, W)``, optional
            The linear path's output :meth:`linear_part` computed by the caller (the trainer's
            rollouts roll its coefficients); then ``x`` and ``command`` are not read for it.

        Returns
        -------
        torch.Tensor
            ``(B, H, W)`` action a_t.
        """
        s = self.leaky_slope
        y = F.leaky_relu(z1, s)
        y = F.leaky_relu(self.conv2(y), s)
        y = self.conv3(y)[:, 0]
        if self.arx_weight is not None:
            c = x.flatten(2) @ self.arx_in.T  # (B, 2k+1, m)
            u = (c * self.arx_weight).sum(1)  # (B, m)
            y = y + (u @ self.arx_out.T).view(y.shape)
        y = y * self.act_scale
        if self.skip is not None:
            y = y + self.skip * o_t
        if self.head_kind == "tanh":
            y = self.bound * torch.tanh(y / self.bound)
        else:
            y = y.clamp(-self.bound, self.bound)
        if self.lin_weight is not None:
            y = y + (self.linear_part(x, command) if lin is None else lin)
        if self.mode_gain is not None:
            return (((y.flatten(1) @ self.pinv_img.T) * self.mode_gain) @ self.modes_img.T).view(y.shape)
        return (y.flatten(1) @ self.projector_img).view(y.shape)

    def linear_part(self, x: torch.Tensor, command: torch.Tensor | None = None) -> torch.Tensor:
        """The dense linear path ``M (C(s) @ W)`` ``(B, H, W)`` for normalised states ``x`` ``(B, 2k+1, H, W)``.

        With ``linear_path_command`` the coefficients of ``command`` ``(B, H, W)`` (v_{t-1},
        command units) are the last block of ``C``.
        """
        k = self.k
        c = x.flatten(2) @ self.lin_in.T  # (B, 2k+1, m) normalised coefficients
        scale = torch.cat([self.obs_scale.expand(k + 1), self.act_scale.expand(k)])  # back to command units
        c = c * scale[:, None]
        if self.lin_command:
            if command is None:
                raise ValueError("this policy's linear path reads the DM command: forward(state, command)")
            c = torch.cat([c, (command.reshape(x.shape[0], -1) @ self.lin_in.T).unsqueeze(1)], dim=1)
        u = c.flatten(1) @ self.lin_weight  # (B, m)
        return (u @ self.lin_out.T).view(x.shape[0], *x.shape[-2:])

    def split_first_layer(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The first layer split into the o_t channel and the ``2k`` other ("known") channels.

        ``conv1(normalised s_t) = conv(o_t, w_latest) + conv(known_t, w_known) + bias`` up to
        float rounding, where ``known_t`` is the state without channel ``k``, un-normalised:
        ``[o_{t-k} .. o_{t-1}, a_{t-k} .. a_{t-1}]`` (the input scales are folded into the
        weights).  The tensors are copies: call again after the weights or scales change.

        Returns
        -------
        w_latest : ``(filters, 1, 3, 3)``
        w_known : ``(filters, 2k, 3, 3)``
        bias : ``(filters,)``
        """
        w, k = self.conv1.weight.detach(), self.k
        w_latest = (w[:, k : k + 1] / self.obs_scale).contiguous(memory_format=_CL)
        w_known = torch.cat([w[:, :k] / self.obs_scale, w[:, k + 1 :] / self.act_scale], dim=1)
        return w_latest, w_known.contiguous(memory_format=_CL), self.conv1.bias.detach().clone()

    def first_layer_part(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """``conv1``'s geometry (padding, stride) applied with a slice of its weights.

        Parameters
        ----------
        x : ``(B, C, H, W)``
        weight : ``(filters, C, 3, 3)`` (from :meth:`split_first_layer`)
        bias : ``(filters,)`` or None

        Returns
        -------
        torch.Tensor
            ``(B, filters, H, W)``
        """
        c = self.conv1
        return F.conv2d(x, weight, bias, c.stride, c.padding, c.dilation)
