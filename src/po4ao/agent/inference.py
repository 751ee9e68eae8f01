"""The policy controller: PO4AO's policy on the inference device, weights swapped in place.

Per frame: ``history.state()`` assembles the CNN input into the history's preallocated
buffer (one copy), the policy runs under ``torch.inference_mode`` (the loop's), and the
action tensor goes to the command integrator.  Nothing of ours is allocated per frame
and nothing synchronises with the host.  Options:

``compile="script"``   a TorchScript trace (shares the module's parameters);
``compile="compile"``  ``torch.compile`` (falls back to eager, with a warning, if it fails);
``cuda_graph=True``    on a CUDA inference device the forward pass is captured once as a
                       CUDA graph and replayed each frame from a static input buffer.

New weights are copied *in place* into the existing parameters at an episode boundary,
so traced, compiled and captured versions stay valid (the addresses never change).
"""

from __future__ import annotations

import copy
import warnings

import torch

from .slot import FlatLayout

__all__ = ["PolicyController"]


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
    """

    def __init__(self, policy: torch.nn.Module, device="cpu", compile: str = "none", cuda_graph: bool = True):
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

    # ------------------------------------------------------------------ weights
    def load(self, state_dict: dict, version: int | None = None) -> None:
        """Install a complete state dict (in place)."""
        self.load_flat(self.layout.flatten(state_dict), version)

    def load_flat(self, flat: torch.Tensor, version: int | None = None) -> None:
        """Install a complete flat weight vector (in place; call between frames)."""
        self.layout.copy_into(self.policy, flat.to(self.device))
        self.flat.copy_(flat)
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

    def act(self, history) -> torch.Tensor:
        s = history.state()
        if self._fn is None:
            self._build(s)
        if self._graph is not None:
            self._static_in.copy_(s)
            self._graph.replay()
            return self._static_out  # overwritten next frame: every consumer copies it
        return self._fn(s)
