"""The policy controller: PO4AO's policy on the inference device, weights swapped in place.

Per frame: ``history.state()`` assembles the CNN input into the history's preallocated
buffer (one copy), the policy runs under ``torch.inference_mode`` (the loop's), and the
action tensor goes to the command integrator.  Nothing of ours is allocated per frame
and nothing synchronises with the host.  Options:

``compile="script"``   a TorchScript trace (shares the module's parameters);
``compile="compile"``  ``torch.compile`` (falls back to eager, with a warning, if it fails);
``cuda_graph=True``    on a CUDA inference device the forward pass is captured once as a
                       CUDA graph and replayed each frame from a static input buffer.
``incremental=True``   (default) the history off the critical path, below.

Incremental control step.  The first convolution is linear in its ``2k + 1`` input
channels and at frame t only o_t is new, so ``conv1(s_t) = conv(o_t, w_latest) + P_t``
where ``P_t`` (bias included) depends only on o_{t-k..t-1} and a_{t-k..t-1}.
:class:`po4ao.loop.ControlLoop` calls :meth:`PolicyController.after_write` once the
command v_t is written and before o_{t+1} is read (between the plant's
``write_command`` and ``read_observation``, or before ``step``), so ``P_{t+1}`` is
computed off the critical path; the next
:meth:`~PolicyController.act` then runs one 1-channel convolution of o_t, adds ``P_t``
and runs the remaining layers (:meth:`po4ao.learning.models.Policy.head`, shared with
the full forward, so the skip, bound and modal filter are the same code).  ``act``
uses ``P_t`` only if the history advanced by exactly one frame since, with the action
and observation it was computed from (checks of O(1) cost); otherwise (no
``after_write``, a reset, ``set_state``, new weights) it computes ``P_t`` itself first,
with the same operations, so the action never depends on whether ``after_write`` ran.
It equals the full forward up to float32 rounding (``tests/test_incremental_policy.py``)
and applies to :class:`~po4ao.learning.models.Policy` (or a subclass that keeps its
``forward``) in eager mode on the CPU; other cases run the full forward.

New weights are copied *in place* into the existing parameters at an episode boundary,
so traced, compiled and captured versions stay valid (the addresses never change).
"""

from __future__ import annotations

import copy
import warnings

import torch

from ..learning.models import Policy
from .slot import FlatLayout

__all__ = ["PolicyController", "IncrementalStep"]


def _versions(history) -> tuple[int, int] | None:
    """Version counters of the history's observation and action rings (None: not tracked)."""
    try:
        return history.obs_window()._version, history.act_window()._version
    except RuntimeError:  # inference tensors (a history built under torch.inference_mode)
        return None


class IncrementalStep:
    """The policy's control step with the first layer's history part precomputed.

    Parameters
    ----------
    policy : po4ao.learning.models.Policy
        The policy (shared, not copied); call :meth:`refresh` after its weights change.

    Attributes
    ----------
    precomputed, caught_up : int
        Frames that used a partial sum from :meth:`after_write`, and frames that had to
        compute it in :meth:`act` (on the critical path).

    Notes
    -----
    Expected call order per frame t (the order of :class:`po4ao.loop.ControlLoop`)::

        a_t = act(history)              # o_t: 1-channel conv + P_t, remaining layers
        write v_t = clip(l v_{t-1} + a_t)   # plant.write_command(v_t) with the split
        after_write(history, a_t)       # P_{t+1} from o_{t-k+1..t}, a_{t-k+1..t}
        o_{t+1} = plant.read_observation()  # or plant.step(v_t)
        history.push_action(a_t); history.push_obs(o_{t+1})

    ``P_{t+1}`` is used by the next :meth:`act` only when the history is the same object,
    both rings advanced by exactly one push (one push writes a ring twice: its version
    counter rises by 2), the newest action equals ``a_t`` and the newest-but-one
    observation equals ``o_t``.
    """

    #: version-counter increments of each ring for one push (History's double write)
    PUSH_WRITES = 2

    def __init__(self, policy: Policy):
        self.policy = policy
        self.k = int(policy.k)
        self.precomputed = 0
        self.caught_up = 0
        self._known = None  # (B, 2k, H, W) channels-last: un-normalised known channels of the next frame
        self._partial = None  # (B, filters, H, W) their contribution + bias
        self._token = None  # (history, obs version, act version) the partial is valid for
        self.refresh()

    @staticmethod
    def supports(policy: torch.nn.Module) -> bool:
        """Whether ``policy``'s structure allows the split (a :class:`Policy` with its forward)."""
        if not isinstance(policy, Policy) or type(policy).forward is not Policy.forward:
            return False
        c = policy.conv1
        if getattr(policy, "arx_weight", None) is not None or getattr(policy, "lin_weight", None) is not None:
            return False  # their linear paths read the whole state
        return (
            type(c) is torch.nn.Conv2d
            and c.groups == 1
            and c.padding_mode == "zeros"
            and c.in_channels == policy.layout.channels
            and c.bias is not None
        )

    def refresh(self) -> None:
        """Re-derive the split weights from the policy (after a weight or scale change)."""
        with torch.no_grad():
            self._w_latest, self._w_known, self._bias = self.policy.split_first_layer()
        self._token = None

    def _buffer(self, history) -> torch.Tensor:
        shape = (history.batch, 2 * self.k) + tuple(history.shape)
        o = history.latest_obs
        if self._known is None or self._known.shape != shape or self._known.device != o.device:
            with torch.inference_mode(False):  # a normal tensor: writable in and out of inference mode
                self._known = torch.zeros(shape, dtype=o.dtype, device=o.device).contiguous(
                    memory_format=torch.channels_last
                )
        return self._known

    def _compute_partial(self) -> None:
        self._partial = self.policy.first_layer_part(self._known, self._w_known, self._bias)

    def after_write(self, history, action: torch.Tensor) -> None:
        """Precompute ``P_{t+1}`` once a_t is written (before the history receives it and o_{t+1}).

        Parameters
        ----------
        history : po4ao.control.history.History
            The history as seen by ``act`` at frame t (o_{t-k..t}, a_{t-k..t-1}).
        action : ``(batch, H, W)``
            a_t, the action that will be pushed into ``history``.
        """
        k = self.k
        known = self._buffer(history)
        with torch.no_grad():
            known[:, :k].copy_(history.obs_window()[:, 1:])
            known[:, k : 2 * k - 1].copy_(history.act_window()[:, 1:])
            known[:, 2 * k - 1].copy_(action)
            self._compute_partial()
        v = _versions(history)
        w = self.PUSH_WRITES
        self._token = None if v is None else (history, v[0] + w, v[1] + w)

    def _valid(self, history) -> bool:
        tok = self._token
        if tok is None or tok[0] is not history or _versions(history) != tok[1:]:
            return False
        k, known = self.k, self._known
        return torch.equal(history.act_window()[:, k - 1], known[:, 2 * k - 1]) and torch.equal(
            history.obs_window()[:, k - 1], known[:, k - 1]
        )

    def act(self, history) -> torch.Tensor:
        """a_t ``(batch, H, W)`` from the history at frame t."""
        with torch.no_grad():
            if self._valid(history):
                self.precomputed += 1
            else:  # compute P_t now, with the same operations
                k = self.k
                known = self._buffer(history)
                known[:, :k].copy_(history.obs_window()[:, :k])
                known[:, k:].copy_(history.act_window())
                self._compute_partial()
                self.caught_up += 1
            self._token = None  # one use
            o = history.latest_obs
            z = self.policy.first_layer_part(o.unsqueeze(1), self._w_latest)
            return self.policy.head(z.add_(self._partial), o)


class PolicyController:
    """Policy inference on ``device`` with in-place weight swaps.

    Parameters
    ----------
    policy : torch.nn.Module
        The policy (copied; the copy lives on ``device``).
    device : str or torch.device
        Inference device (cpu, cuda:0, ...).
    compile : {"none", "script", "compile"}
    cuda_graph : bool
        Capture a CUDA graph when ``device`` is CUDA.
    incremental : bool
        Use the incremental control step (:class:`IncrementalStep`, module docstring) where
        it applies: a supported policy, ``compile="none"``, a CPU device.  ``False``: the
        full forward on ``history.state()`` every frame.

    Attributes
    ----------
    incremental : IncrementalStep or None
        The incremental step in use, None for the full forward.
    """

    def __init__(
        self,
        policy: torch.nn.Module,
        device="cpu",
        compile: str = "none",
        cuda_graph: bool = True,
        incremental: bool = True,
    ):
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"inference device {self.device} requested but CUDA is not available")
        self.policy = copy.deepcopy(policy).to(self.device).eval()
        self.policy.requires_grad_(False)
        self.layout = FlatLayout(self.policy)
        self.flat = self.layout.flatten(self.policy).cpu()  # host copy of the current weights (checks)
        self.version = 0
        self.compile = compile
        self.use_graph = bool(cuda_graph) and self.device.type == "cuda"
        self._fn = None
        self._graph = None
        self._static_in = None
        self._static_out = None
        self.backend = "eager"
        use_inc = (
            incremental and compile == "none" and self.device.type == "cpu" and IncrementalStep.supports(self.policy)
        )
        self.incremental = IncrementalStep(self.policy) if use_inc else None
        self._reads_command = bool(getattr(self.policy, "lin_command", False))  # fixed: not looked up per frame
        if use_inc:
            self.backend = "eager+incremental"

    # ------------------------------------------------------------------ weights
    def load(self, state_dict: dict, version: int | None = None) -> None:
        """Install a complete state dict (in place)."""
        self.load_flat(self.layout.flatten(state_dict), version)

    def load_flat(self, flat: torch.Tensor, version: int | None = None) -> None:
        """Install a complete flat weight vector (in place; call between frames)."""
        self.layout.copy_into(self.policy, flat.to(self.device))
        self.flat.copy_(flat)
        if self.incremental is not None:
            self.incremental.refresh()
        self.version = self.version + 1 if version is None else int(version)

    # ---------------------------------------------------------------- inference
    def _build(self, state: torch.Tensor) -> None:
        fn = self.policy
        if self.compile == "script":
            with torch.no_grad():
                fn = torch.jit.trace(self.policy, state.clone(), check_trace=False)
            self.backend = "torchscript"
        elif self.compile == "compile":
            try:
                cand = torch.compile(self.policy, dynamic=False)
                cand(state.clone())  # compile now, not in the middle of an episode
                fn = cand
                self.backend = "torch.compile"
            except Exception as e:  # no compiler toolchain, unsupported backend, ...
                warnings.warn(f"torch.compile unavailable ({type(e).__name__}: {e}); using eager inference")
        self._fn = fn
        if self.use_graph:
            self._capture(state)

    def _capture(self, state: torch.Tensor) -> None:
        """Capture the forward pass as a CUDA graph (static input/output buffers)."""
        self._static_in = state.detach().clone()
        side = torch.cuda.Stream(device=self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for _ in range(3):  # warm-up: cuDNN algorithm selection, allocator
                self._fn(self._static_in)
        torch.cuda.current_stream(self.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self._static_out = self._fn(self._static_in)
        self._graph = graph
        self.backend += "+cudagraph"

    def after_write(self, history, action: torch.Tensor) -> None:
        """Precompute the next frame's history part (call right after the command is written).

        Parameters
        ----------
        history : po4ao.control.history.History
            The history ``act`` saw this frame, before ``action`` and o_{t+1} are pushed.
        action : ``(batch, H, W)``
            The action just returned by :meth:`act`.

        A no-op for the full forward; skipping it never changes the actions, only when the
        work is done (:class:`IncrementalStep`).
        """
        if self.incremental is not None:
            self.incremental.after_write(history, action)

    def act(self, history) -> torch.Tensor:
        """a_t ``(batch, H, W)`` from the history at frame t (may be a reused buffer).

        A policy whose linear path reads the DM command (``nn.linear_path_levels``) gets
        ``history.command`` (attached by :class:`po4ao.loop.ControlLoop`) and runs eager.
        """
        if self.incremental is not None:
            return self.incremental.act(history)
        s = history.state()
        if self._reads_command:
            if history.command is None:
                raise RuntimeError(
                    "the policy's linear path reads the DM command: run it in a ControlLoop (history.command is None)"
                )
            return self.policy(s, history.command)
        if self._fn is None:
            self._build(s)
        if self._graph is not None:
            self._static_in.copy_(s)
            self._graph.replay()
            return self._static_out  # overwritten next frame: every consumer copies it
        return self._fn(s)
