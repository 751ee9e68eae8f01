"""The one versioned slot through which policy weights go from the trainer to the controller.

Every training mode publishes here (``sync`` too), and the agent reads it at episode
boundaries only.

The weights travel as one flat float32 vector (:class:`FlatLayout`).  The slot is a
double buffer with a sequence counter per buffer (a seqlock):

* the single writer always fills the buffer that is *not* the latest one: it makes the
  buffer's sequence number odd, copies the weights and the version, makes it even
  again, and only then points ``latest`` at it;
* a reader copies the latest buffer and keeps the copy only if that buffer's sequence
  number was even and unchanged across the copy.

So a reader never takes a half-written set, whatever the timing, and a writer that dies
mid-write leaves an odd sequence number that no reader accepts; the previous complete
version stays readable in the other buffer.  All fields are tensors, so
``share_memory()`` makes the slot usable across processes (x86 stores are seen in
program order; every field is a single aligned 8-byte word).
"""

from __future__ import annotations

import torch

__all__ = ["FlatLayout", "WeightSlot"]

_SEQ0, _SEQ1, _LATEST, _VER0, _VER1, _WRITES = range(6)


class FlatLayout:
    """Order, shapes and offsets of a module's state dict in one flat float32 vector.

    ``param_mask`` marks the entries that are trainable parameters (norm checks use
    those; buffers such as the modal projector would dominate the norm).  Parameters a
    module lists in ``norm_exempt`` are left out too: the policy's fitted linear path,
    whose one-off fit is not a training step the norm check should judge.
    """

    def __init__(self, module: torch.nn.Module):
        sd = module.state_dict()
        exempt = set(getattr(module, "norm_exempt", ()))
        params = {n for n, _ in module.named_parameters() if n not in exempt}
        self.names, self.shapes, self.offsets = [], [], []
        off = 0
        for name, t in sd.items():
            if not t.is_floating_point():
                raise TypeError(f"{name}: only floating-point state can be flattened")
            self.names.append(name)
            self.shapes.append(tuple(t.shape))
            self.offsets.append(off)
            off += t.numel()
        self.numel = off
        self.param_mask = torch.zeros(off, dtype=torch.bool)
        for name, shape, o in zip(self.names, self.shapes, self.offsets):
            if name in params:
                self.param_mask[o : o + _numel(shape)] = True

    def flatten(self, module_or_sd, out: torch.Tensor | None = None) -> torch.Tensor:
        sd = module_or_sd.state_dict() if isinstance(module_or_sd, torch.nn.Module) else module_or_sd
        out = torch.empty(self.numel, dtype=torch.float32) if out is None else out
        with torch.no_grad():
            for name, shape, o in zip(self.names, self.shapes, self.offsets):
                out[o : o + _numel(shape)].copy_(sd[name].detach().reshape(-1))
        return out

    def unflatten(self, flat: torch.Tensor) -> dict:
        """State dict of views into ``flat``."""
        return {
            name: flat[o : o + _numel(shape)].view(shape)
            for name, shape, o in zip(self.names, self.shapes, self.offsets)
        }

    def copy_into(self, module: torch.nn.Module, flat: torch.Tensor) -> None:
        """Write ``flat`` into ``module``'s parameters and buffers in place (same storage)."""
        sd = module.state_dict()
        with torch.no_grad():
            for name, shape, o in zip(self.names, self.shapes, self.offsets):
                sd[name].copy_(flat[o : o + _numel(shape)].view(shape), non_blocking=False)


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n


class WeightSlot:
    """Double-buffered, versioned weight slot (one writer, any number of readers).

    Parameters
    ----------
    numel : int
        Length of the flat weight vector.
    shared : bool
        Put the storage in shared memory (process worker).
    """

    def __init__(self, numel: int, shared: bool = False):
        self.numel = int(numel)
        self.buf = torch.zeros((2, self.numel), dtype=torch.float32)
        self.meta = torch.zeros(6, dtype=torch.int64)
        self.meta[_LATEST] = -1
        if shared:
            self.buf.share_memory_()
            self.meta.share_memory_()

    def share_memory(self) -> WeightSlot:
        """Move the storage to shared memory (a training process), keeping the content."""
        self.buf.share_memory_()
        self.meta.share_memory_()
        return self

    def state_dict(self) -> dict:
        """The latest complete set and its version (checkpoints)."""
        i = int(self.meta[_LATEST])
        return {"version": self.version, "flat": self.buf[i].clone() if i >= 0 else None}

    def load_state_dict(self, d: dict) -> None:
        """Publish a checkpoint's latest set again (nothing if it had none)."""
        if d.get("flat") is not None and int(d["version"]) > 0:
            self.write(d["flat"], int(d["version"]))

    # ---------------------------------------------------------------- writer
    def write(self, flat: torch.Tensor, version: int) -> None:
        """Publish a complete weight set as ``version`` (> every earlier version)."""
        m = self.meta
        latest = int(m[_LATEST])
        i = 0 if latest != 0 else 1
        if int(m[_SEQ0 + i]) & 1:  # left odd by a writer that died mid-write: close it first
            m[_SEQ0 + i] += 1
        m[_SEQ0 + i] += 1  # odd: being written
        self.buf[i].copy_(flat)
        m[_VER0 + i] = int(version)
        m[_SEQ0 + i] += 1  # even: complete
        m[_LATEST] = i
        m[_WRITES] += 1

    # ---------------------------------------------------------------- readers
    @property
    def version(self) -> int:
        """Version of the latest complete set (0 when none was published)."""
        i = int(self.meta[_LATEST])
        if i < 0:
            return 0
        return int(self.meta[_VER0 + i])

    @property
    def writes(self) -> int:
        return int(self.meta[_WRITES])

    def read(self, out: torch.Tensor, newer_than: int = 0, retries: int = 3) -> int | None:
        """Copy the latest complete set into ``out`` if its version is > ``newer_than``.

        Returns the version copied, or None (nothing newer, or only torn reads).
        """
        m = self.meta
        for _ in range(retries):
            i = int(m[_LATEST])
            if i < 0:
                return None
            s1 = int(m[_SEQ0 + i])
            if s1 & 1:
                continue
            v = int(m[_VER0 + i])
            if v <= newer_than:
                return None
            out.copy_(self.buf[i])
            if int(m[_SEQ0 + i]) == s1:  # unchanged across the copy: a complete set
                return v
        return None
