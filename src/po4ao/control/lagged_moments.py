"""The state-space fit's least-squares moments, held in one ``(f, f)`` array.

:class:`_Dense` holds the moments of a ridge problem (Gram matrix, cross moments, target
energies); :class:`_Lagged` builds them for features that are lagged copies of a few series
(:func:`po4ao.control.state_linear._channels`) without forming the windows, and computes a
held-out set's error from its windows; :func:`_solve_in_place` solves the ridge system with the
Cholesky factor written over the Gram matrix's own other triangle.  Private to
:mod:`po4ao.control.state_linear`, which re-exports the names its tests use.
"""

from __future__ import annotations

import numpy as np
import torch


class _Dense:
    """Moments of a dense least-squares problem (``gram=False``: all but the Gram matrix)."""

    def __init__(self, f: int, q: int, gram: bool = True):
        self.gram = torch.zeros((f, f) if gram else (0, 0), dtype=torch.float64)
        self.cross = torch.zeros((f, q), dtype=torch.float64)
        self.energy = torch.zeros(q, dtype=torch.float64)
        self.star = torch.zeros(q, dtype=torch.float64)
        self.windows = 0

    def add(self, x, y, star) -> None:
        self.gram.addmm_(x.T, x)
        self.cross.addmm_(x.T, y)
        self.energy += y.pow(2).sum(0)
        self.star += star.pow(2).sum(0)
        self.windows += x.shape[0]


class _Lagged:
    """The moments of :class:`_Dense` for features that are lagged copies of a few series
    (:func:`_channels`), without forming the windows.

    Blocks ``(c1, c2)`` with the same two series and the same offset difference lie on one
    diagonal and differ only by a shift of each run's window range: the first block is one
    product over all runs' windows, the next ones add the frame entering each run's range
    and drop the one leaving it (one ``(m, runs) @ (runs, m)`` product per block).  The
    Gram matrix costs ``C' · N · m²`` instead of ``N · (C m)²`` (``N`` windows, ``C`` blocks,
    ``C'`` diagonals: 69 against 35² at k = 32 with 4 levels) and is written once, exact up
    to float64 rounding.  The runs' series are kept until :meth:`dense` (a few MB per episode).
    """

    def __init__(self, chans: list[tuple[int, int]], m: int, gram: bool = True):
        self.chans = chans
        self.m = m
        self.runs: list[tuple[list[torch.Tensor], int]] = []
        self.targets: list[torch.Tensor] = []  # with gram=False: each run's y, for held_out_error
        self.moments = _Dense(len(chans) * m, m, gram)

    def add(self, series: list[torch.Tensor], nw: int, y: torch.Tensor, star: torch.Tensor) -> None:
        """One run: its series (:func:`_channels`), windows and targets (:func:`_targets`)."""
        if nw <= 0:
            return
        m, chans, mo = self.m, self.chans, self.moments
        self.runs.append((series, nw))
        if not mo.gram.numel():
            self.targets.append(y)
        for c, (s_, o_) in enumerate(chans):
            mo.cross[c * m : (c + 1) * m].addmm_(series[s_][o_ : o_ + nw].T, y)
        mo.energy += y.pow(2).sum(0)
        mo.star += star.pow(2).sum(0)
        mo.windows += nw

    def held_out_error(self, wt: torch.Tensor) -> torch.Tensor:
        """Per-mode Σ (y - x W)² over this set's windows, ``(m,)``, for a solution ``wt`` ``(C m, m)``.

        Computed from the windows themselves (each run's series and targets; needs ``gram=False``):
        no Gram matrix of its own, and no cancellation between the moments' large terms.
        """
        m = self.m
        err = torch.zeros(m, dtype=torch.float64)
        for (series, nw), y in zip(self.runs, self.targets):
            r = y.clone()
            for c, (s_, o_) in enumerate(self.chans):
                r.addmm_(series[s_][o_ : o_ + nw], wt[c * m : (c + 1) * m], alpha=-1.0)
            err += r.pow(2).sum(0)
        return err

    def dense(self, into: _Dense | None = None) -> _Dense:
        """The moments with the Gram matrix ``(C m, C m)`` assembled; with ``into``, added to that one's
        (its Gram matrix written block by block, no second ``(C m, C m)`` array) and ``into`` returned."""
        m, chans, mo = self.m, self.chans, self.moments
        if into is not None:
            into.cross += mo.cross
            into.energy += mo.energy
            into.star += mo.star
            into.windows += mo.windows
            mo = into
        if not self.runs:
            return mo
        diagonals: dict[tuple[int, int, int], list[tuple[int, int, int]]] = {}
        for c1, (s1, o1) in enumerate(chans):
            for c2 in range(c1, len(chans)):
                s2, o2 = chans[c2]
                diagonals.setdefault((s1, s2, o2 - o1), []).append((o1, c1, c2))
        for (s1, s2, lag), blocks in diagonals.items():
            blocks.sort()
            q0, q1 = blocks[0][0], blocks[-1][0]
            # run by run into one (m, m) block: no concatenated copy of every run's series (~0.1 GB at
            # ghost-like's size) beside the Gram matrix
            first = torch.zeros(m, m, dtype=torch.float64)
            for z, n in self.runs:
                first.addmm_(z[s1][q0 : q0 + n].T, z[s2][q0 + lag : q0 + lag + n])
            acc = first[None]
            if q1 > q0:  # block at q: the frames q0+n .. q+n-1 of each run enter, q0 .. q-1 leave
                enter1 = torch.stack([z[s1][q0 + n : q1 + n] for z, n in self.runs], dim=1)  # (q1-q0, runs, m)
                enter2 = torch.stack([z[s2][q0 + lag + n : q1 + lag + n] for z, n in self.runs], dim=1)
                leave1 = torch.stack([z[s1][q0:q1] for z, _ in self.runs], dim=1)
                leave2 = torch.stack([z[s2][q0 + lag : q1 + lag] for z, _ in self.runs], dim=1)
                step = enter1.transpose(1, 2) @ enter2 - leave1.transpose(1, 2) @ leave2
                acc = torch.cat([acc, acc + step.cumsum(0)])
            for o1, c1, c2 in blocks:
                b = acc[o1 - q0]
                if into is None:
                    mo.gram[c1 * m : (c1 + 1) * m, c2 * m : (c2 + 1) * m] = b
                    if c2 != c1:
                        mo.gram[c2 * m : (c2 + 1) * m, c1 * m : (c1 + 1) * m] = b.T
                else:
                    mo.gram[c1 * m : (c1 + 1) * m, c2 * m : (c2 + 1) * m] += b
                    if c2 != c1:
                        mo.gram[c2 * m : (c2 + 1) * m, c1 * m : (c1 + 1) * m] += b.T
        return mo


def _solve_in_place(mo: _Dense, lam: float) -> torch.Tensor:
    """``K`` ``(f, m)`` of the ridge ``(G + λ diag(G)) K = X^T Y`` without a second ``(f, f)`` array.

    The Cholesky factor is written over one triangle of ``G`` itself (LAPACK ``dpotrf`` with
    the other triangle left as it is); the solve reads the factor, and the triangle and the
    diagonal are then restored from the untouched triangle and a saved copy: ``G`` comes back
    bit for bit (it is exactly symmetric by construction, :meth:`_Lagged.dense`).  Peak memory
    is ``G`` alone, where a factor beside it (and the column-major copy ``torch.linalg.cholesky``
    makes of a row-major input) took two more.
    """
    from scipy.linalg import lapack

    g = mo.gram
    f = g.shape[0]
    d0 = torch.diagonal(g).clone()
    a = g.numpy().T  # column-major view of the same memory: LAPACK works on it in place
    try:
        for jitter in (0.0, 1e-10):
            dg = torch.diagonal(g)
            dg.copy_(d0 + lam * d0.clamp_min(1e-300))
            if jitter:  # not positive definite in floating point: add a relative jitter
                dg += jitter * float(dg.mean())
            c, info = lapack.dpotrf(a, lower=1, clean=0, overwrite_a=1)
            if not np.shares_memory(c, a):  # a LAPACK wrapper that copied: nothing of G was touched
                raise RuntimeError("dpotrf did not factor in place")
            if info == 0:
                break
            _restore_triangle(g, d0)
        else:
            raise torch.linalg.LinAlgError(f"ridge system of {f} features is not positive definite (info {info})")
        x, info = lapack.dpotrs(c, mo.cross.numpy(), lower=1)
        if info != 0:
            raise torch.linalg.LinAlgError(f"dpotrs failed (info {info})")
        return torch.from_numpy(x)
    finally:
        _restore_triangle(g, d0)


def _restore_triangle(g: torch.Tensor, d0: torch.Tensor, block: int = 1024) -> None:
    """``g``'s upper triangle (row-major; the factor's) copied back from its strict lower one, its diagonal from ``d0``."""
    f = g.shape[0]
    for r0 in range(0, f, block):
        r1 = min(r0 + block, f)
        g[r0:r1, r1:] = g[r1:, r0:r1].T
        blk = g[r0:r1, r0:r1]
        low = torch.tril(blk, -1)
        blk.copy_(low + low.T)
    torch.diagonal(g).copy_(d0)
