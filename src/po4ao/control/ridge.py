"""Windowed ridge least squares from sufficient statistics: what every fitted linear law here shares.

The MIMO and local linear predictors (:mod:`po4ao.control.linear`) and the state-space law of
the policy's linear path (:mod:`po4ao.control.state_linear`) accumulate the Gram matrix, the
cross terms and the target energy of their windows (:class:`Moments`), choose a ridge per
mode on held-out windows (:func:`held_out_error`) and solve by one Cholesky factor that every
ridge value reuses (:func:`ridge_solve`).
"""

from __future__ import annotations

import operator

import torch

from ..config import ConfigError

__all__ = ["DEFAULT_RIDGE", "Moments", "split_runs", "ridge_solve", "held_out_error", "as_runs", "positive_int"]

DEFAULT_RIDGE = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
"""Relative ridge grid: ``λ`` times each feature's own energy (a standardised ridge).

Chosen per mode on held-out frames.  On ghost-like (24 frames x 300 modes) every value
of 1e-5..1e-2 is picked by some modes, and at +2 frames 71 modes picked 1e-2, the top
of the grid then, hence 1e-1."""


def positive_int(value, key: str, minimum: int = 1) -> int:
    """``value`` as an int ``>= minimum``, else :class:`ConfigError` naming ``key``."""
    try:
        v = operator.index(value) if not isinstance(value, bool) else None
    except TypeError:
        v = None
    if v is None or v < minimum:
        raise ConfigError(key, f"must be an int >= {minimum}, got {value!r}")
    return int(v)


def as_runs(pol) -> list[torch.Tensor]:
    if isinstance(pol, torch.Tensor):
        pol = [pol] if pol.ndim == 2 else list(pol.unbind(0))
    runs = [torch.as_tensor(r).detach().cpu().double() for r in pol]
    if not runs or any(r.ndim != 2 for r in runs) or len({r.shape[1] for r in runs}) != 1:
        raise ConfigError(
            "pol",
            "expects (runs, frames, m) or a list of (frames, m) POL runs with the same m, got "
            + ", ".join(str(tuple(r.shape)) for r in runs),
        )
    return runs


class Moments:
    """Sufficient statistics of windowed least squares: feature Gram, cross terms, target energy.

    For a POL run ``c`` ``(T, R, f)`` (``R`` rows of ``f`` features per frame: ``R = 1``,
    ``f = m`` modes for the MIMO predictor; ``R`` actuators and ``f`` patch pixels for the
    local one) and windows of ``L = n + d`` frames starting at ``s = 0 .. S - 1``
    (``S = T - L + 1``), the lagged blocks ``G_ij = Σ_s c_{s+i}^T c_{s+j}`` give the feature
    Gram (``i, j < n``), the cross terms with the targets (columns ``target`` of frame
    ``L - 1``) and the target energy.  Along each diagonal ``j - i = k`` only the first
    block is a GEMM; the others follow from the shift recursion
    ``G_ij = G_{i-1,j-1} - c_{i-1}^T c_{j-1} + c_{S+i-1}^T c_{S+j-1}``, so the cost is
    ``L · S · R · f²`` instead of ``L² · S · R · f²``, with one block in memory at a time.
    """

    def __init__(self, n: int, f: int, target=None):
        self.n, self.f = n, f
        self.target = torch.arange(f) if target is None else torch.as_tensor(target).flatten()
        q = int(self.target.numel())
        self.gram = torch.zeros((n * f, n * f), dtype=torch.float64)
        self.cross = torch.zeros((n * f, q), dtype=torch.float64)
        self.energy = torch.zeros(q, dtype=torch.float64)  # Σ y²
        self.persist = torch.zeros(q, dtype=torch.float64)  # Σ (y - c_t)²
        self.windows = 0

    def add(self, c: torch.Tensor, d: int) -> None:
        if c.ndim == 2:
            c = c[:, None, :]
        n, f, tg = self.n, self.f, self.target
        length = n + d
        s_n = c.shape[0] - length + 1
        if s_n < 1:
            return
        rows = c.shape[1]
        flat = c.reshape(-1, f)
        xx = xy = yy = None
        for k in range(length):
            blk = flat[: s_n * rows].T @ flat[k * rows : (k + s_n) * rows]
            for i in range(length - k):
                j = i + k
                if i > 0:
                    blk.addmm_(c[i - 1].T, c[j - 1], alpha=-1.0).addmm_(c[s_n + i - 1].T, c[s_n + j - 1])
                if j < n:
                    self.gram[i * f : (i + 1) * f, j * f : (j + 1) * f] += blk
                    if k:
                        self.gram[j * f : (j + 1) * f, i * f : (i + 1) * f] += blk.T
                elif j == length - 1 and i < n:
                    self.cross[i * f : (i + 1) * f] += blk[:, tg]
                if k == 0 and i == n - 1:
                    xx = torch.diagonal(blk)[tg].clone()
                if k == 0 and i == length - 1:
                    yy = torch.diagonal(blk)[tg].clone()
                if k == d and i == n - 1:
                    xy = torch.diagonal(blk)[tg].clone()
        self.energy += yy
        self.persist += yy + xx - 2 * xy
        self.windows += s_n * rows

    def merge(self, other: Moments) -> None:
        """Add ``other``'s statistics in place."""
        self.gram += other.gram
        self.cross += other.cross
        self.energy += other.energy
        self.persist += other.persist
        self.windows += other.windows


def split_runs(runs, single: bool, val_fraction: float):
    """(fit runs, validation runs): the last training seed held out to choose the ridge (the end
    of the only run when there is one); nothing held out for a single ridge value (a refit)."""
    if single:
        return runs, []
    if len(runs) >= 2:
        return runs[:-1], runs[-1:]
    cut = int(round(runs[0].shape[0] * (1 - val_fraction)))
    return [runs[0][:cut]], [runs[0][cut:]]


def ridge_solve(mo: Moments, lam: float, work: torch.Tensor | None = None) -> torch.Tensor:
    """``W^T`` ``(n·m, m)`` of the standardised ridge ``(G + λ diag(G)) W^T = X^T Y``.

    The ridge is added to ``G``'s diagonal in place and the diagonal restored afterwards
    (bit for bit), so the only ``(f, f)`` allocation is the Cholesky factor; pass ``work``
    (``(f, f)`` float64) to reuse one across solves.
    """
    g = mo.gram
    dg = torch.diagonal(g)
    d0 = dg.clone()
    out = (work if work is not None else torch.empty_like(g), torch.empty((), dtype=torch.int32))
    try:
        dg += lam * d0.clamp_min(1e-300)
        chol, info = torch.linalg.cholesky_ex(g, out=out)
        if int(info) != 0:  # not positive definite in floating point: add a relative jitter
            dg += 1e-10 * float(dg.mean())
            chol = torch.linalg.cholesky(g, out=out[0])
    finally:
        dg.copy_(d0)
    return torch.cholesky_solve(mo.cross, chol)


def held_out_error(wt: torch.Tensor, val: Moments) -> torch.Tensor:
    """Per-mode Σ (y - W x)² on the held-out windows, from their moments alone."""
    return val.energy - 2 * (wt * val.cross).sum(0) + (wt * (val.gram @ wt)).sum(0)
