"""Compiled per-frame kernels of the embedded simulator (optional, numba).

At ~2 000 frames/s a simulator frame is ~90 library calls of 3-5 µs each: the dispatch, not
the arithmetic (~3.4 MFLOP a frame), sets the frame rate.  These kernels do one frame's
extrusion and window sampling (:class:`po4ao.sim.atmosphere.FrozenFlowAtmosphere`) and its
measurement chain (:class:`po4ao.sim.system.AOSystem`) in one compiled call each, with the
same operations as the torch/numpy path in another summation order (equal to float32
rounding; tests/test_sim_kernels.py).

numba is an optional dependency (``pip install po4ao[fast]``, also pulled in by OOPAO).
Nothing is imported or compiled at import time: :func:`load` imports numba and compiles
the kernels on first use (cached on disk by numba where it can write), and returns None
when numba is missing, in which case the simulator keeps its torch/numpy path.
"""

from __future__ import annotations

import functools
import os
import warnings

KERNEL_CHOICES = ("auto", "numba", "torch")
"""Values of the simulator's ``kernel`` argument: ``auto`` = numba when importable."""


@functools.lru_cache(maxsize=1)
def load():
    """The compiled kernels as a namespace, or None without numba (or with ``PO4AO_NO_NUMBA=1``).

    The kernels are compiled here, on tiny inputs of the simulator's argument types, so that
    no frame of a run waits for the compiler (~9 s the first time on the project's VM, ~1-3 s
    from numba's disk cache).  A numba that cannot compile them gives a warning and None (the
    torch path).
    """
    if os.environ.get("PO4AO_NO_NUMBA", "") not in ("", "0"):
        return None
    try:
        import numba  # noqa: F401
    except ImportError:
        return None
    try:
        ns = _build()
        _warm(ns)
    except Exception as e:  # an incompatible numba/LLVM: the torch path still works
        warnings.warn(
            f"po4ao.sim.kernels: numba could not compile the simulator's frame "
            f"({type(e).__name__}: {e}); using the torch path",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    return ns


def _warm(ns) -> None:
    """Compile every kernel for the argument types the simulator passes (tiny, in-bounds inputs)."""
    import numpy as np

    f32, i64 = np.float32, np.int64
    corner = np.zeros((1, 2), dtype=i64)
    target, frac = np.zeros((1, 2), dtype=i64), np.zeros((1, 2))
    ns.atmosphere_plan(np.ones((1, 2)), 0.0, 1.0, 1, 2, corner, target, frac)
    # one layer, a 4 x 4 buffer, lines of 2, a 1-pixel pupil; no step (target == corner)
    ns.atmosphere_frame(
        np.zeros((1, 16), dtype=f32),
        np.zeros((1, 2), dtype=i64),
        corner,
        corner.copy(),
        np.zeros((3, 2), dtype=f32),
        np.zeros((4, 3), dtype=i64),
        np.ones(1, dtype=f32),
        np.zeros((1, 0, 2), dtype=f32),
        4,
        2,
        1,
        1,
        frac,
        1,
        np.zeros((1, 2), dtype=f32),
    )
    # a 1-pixel pupil (rows padded to 2), one actuator, one slope
    for slopes in (np.zeros((0, 0), dtype=f32), np.zeros((1, 1), dtype=f32)):
        ns.measure_frame(
            np.ones((1, 2), dtype=f32),
            np.ones((1, 1, 1), dtype=f32),
            np.ones((1, 1), dtype=f32),
            np.ones((1, 2), dtype=f32),
            np.array([0, 1], dtype=i64),
            np.zeros(1, dtype=i64),
            np.ones(1, dtype=f32),
            np.zeros((1, 1), dtype=f32),
            1.0,
            np.ones((1, 1), dtype=f32),
            np.zeros(1, dtype=i64),
            np.array([1.0, 0.0], dtype=f32),
            1.0,
            np.zeros((1, 2), dtype=f32),
            np.zeros((1, 1), dtype=f32),
            slopes,
            np.zeros((1, 3), dtype=f32),
        )


def resolve(kernel: str) -> str:
    """``"numba"`` or ``"torch"`` for a requested kernel (``auto``, ``numba``, ``torch``).

    Raises
    ------
    ValueError
        An unknown name, or ``numba`` requested where it is not importable.
    """
    if kernel not in KERNEL_CHOICES:
        raise ValueError(f"kernel={kernel!r}: must be one of {KERNEL_CHOICES}")
    if kernel == "torch":
        return "torch"
    if load() is None:
        if kernel == "numba":
            raise ValueError(
                "kernel='numba': numba is not importable (pip install 'po4ao[fast]'), or PO4AO_NO_NUMBA is set"
            )
        return "torch"
    return "numba"


def _build():
    import types

    import numba as nb
    import numpy as np

    # reassociation lets LLVM vectorise the reductions; no 'nnan'/'ninf': NaN must propagate
    fm = {"reassoc", "contract"}
    jit = functools.partial(nb.njit, cache=True, fastmath=fm, nogil=True)

    @jit
    def atmosphere_plan(neg_velocity, st, dx, guard, room, corner, target, frac):
        """Each layer's screen corner for time ``st`` (s, wind-scaled): writes ``target`` (L, 2)
        int64 and the sub-pixel ``frac`` (L, 2); returns the number of lines to extrude, or -1
        when a step is larger than ``room`` would allow (the caller then extrudes in parts)."""
        total, fits = 0, True
        for l in range(neg_velocity.shape[0]):
            for a in range(2):
                sh = (neg_velocity[l, a] * st) / dx  # the numpy path's float64 operations
                c = np.floor(sh)
                frac[l, a] = sh - c
                target[l, a] = np.int64(c) - guard
                d = abs(target[l, a] - corner[l, a])
                total += d
                fits = fits and d <= room
        return total if fits else -1

    @jit
    def atmosphere_frame(flat, origin, corner, target, ab, zw_off, sqrt_f, noise, m, n, nz, guard, frac, n_px, out):
        """Extrude every layer to ``target``, then sample the pupil into ``out``.

        flat (nb, L*m*m) f32 screens; origin, corner, target (L, 2) int64 (origin and corner
        updated); ab (nz+n, n) f32 = [A B]^T; zw_off (4, nz+n) int64 flat offsets of the
        stencil and new line per edge; sqrt_f (L,) f32; noise (nb, total, n) f32, one row
        per extruded line in (round, layer) order; frac (L, 2) f64 sub-pixel shifts (x, y);
        out (>= nb, n_px*(n_px+1)) f32, rows padded by one (zero) column.  Every step must
        fit the buffer (|step| <= m - n): the caller handles larger jumps.
        """
        nbat = flat.shape[0]
        n_l = origin.shape[0]
        room, mm = m - n, m * m
        start = np.zeros(n_l + 1, dtype=np.int64)
        total = 0
        for l in range(n_l):
            total += abs(target[l, 0] - corner[l, 0]) + abs(target[l, 1] - corner[l, 1])
        edge = np.empty(total, dtype=np.int64)
        base = np.empty(total, dtype=np.int64)
        block = np.empty((n, n), dtype=flat.dtype)  # a screen being moved inside its buffer
        cnt = 0
        for l in range(n_l):  # a layer's column steps are its rounds 0.., then its row steps
            start[l] = cnt
            dx = target[l, 0] - corner[l, 0]
            dy = target[l, 1] - corner[l, 1]
            if dx == 0 and dy == 0:
                continue
            for axis in range(2):  # no room on the leading side: copy the screen to the buffer's other end
                d = dx if axis == 0 else dy
                if (d > 0 and origin[l, axis] + d > room) or (d < 0 and origin[l, axis] + d < 0):
                    x0, y0 = origin[l, 0], origin[l, 1]
                    origin[l, axis] = 0 if d > 0 else room
                    x1, y1 = origin[l, 0], origin[l, 1]
                    for b in range(nbat):
                        fb = flat[b]
                        for i in range(n):
                            r = l * mm + (y0 + i) * m + x0
                            block[i, :] = fb[r : r + n]
                        for i in range(n):
                            r = l * mm + (y1 + i) * m + x1
                            fb[r : r + n] = block[i, :]
            b0 = l * mm + origin[l, 1] * m + origin[l, 0]
            if dx != 0:
                e, s = (1, 1) if dx > 0 else (0, -1)
                for j in range(abs(dx)):
                    edge[cnt] = e
                    base[cnt] = b0 + s * j
                    cnt += 1
                b0 += dx
            if dy != 0:
                e, s = (3, m) if dy > 0 else (2, -m)
                for j in range(abs(dy)):
                    edge[cnt] = e
                    base[cnt] = b0 + s * j
                    cnt += 1
            origin[l, 0] += dx
            origin[l, 1] += dy
            corner[l, 0] += dx
            corner[l, 1] += dy
        start[n_l] = cnt
        rounds = 0
        for l in range(n_l):
            rounds = max(rounds, start[l + 1] - start[l])
        # the innovation noise waits in each new line's pixels, in (round, layer) order
        q = 0
        for r in range(rounds):
            for l in range(n_l):
                if r < start[l + 1] - start[l]:
                    i = start[l] + r
                    for b in range(nbat):
                        for j in range(n):
                            flat[b, zw_off[edge[i], nz + j] + base[i]] = noise[b, q, j] * sqrt_f[l]
                    q += 1
        # loops over 1-D slices (row views): LLVM vectorises those, not the 2-D indexing
        z = np.empty(nz + n, dtype=flat.dtype)
        acc = np.empty(n, dtype=flat.dtype)
        for r in range(rounds):  # a round's lines are of different layers: independent
            for l in range(n_l):
                if r < start[l + 1] - start[l]:
                    i = start[l] + r
                    off = zw_off[edge[i]]
                    bi = base[i]
                    for b in range(nbat):
                        fb = flat[b]
                        for p in range(nz + n):
                            z[p] = fb[off[p] + bi]
                        acc[:] = 0.0
                        p = 0
                        while p + 4 <= nz + n:  # four rows a pass: a quarter of the loads and stores of acc
                            z0, z1, z2, z3 = z[p], z[p + 1], z[p + 2], z[p + 3]
                            a0, a1, a2, a3 = ab[p], ab[p + 1], ab[p + 2], ab[p + 3]
                            for j in range(n):
                                acc[j] += z0 * a0[j] + z1 * a1[j] + z2 * a2[j] + z3 * a3[j]
                            p += 4
                        while p < nz + n:
                            zp, a0 = z[p], ab[p]
                            for j in range(n):
                                acc[j] += zp * a0[j]
                            p += 1
                        for j in range(n):
                            fb[off[nz + j] + bi] = acc[j]
        n1 = n_px + 1
        for b in range(nbat):
            fb = flat[b]
            ob = out[b]
            ob[: n_px * n1] = 0.0
            for l in range(n_l):
                fx, fy = frac[l, 0], frac[l, 1]  # bilinear weights of the four corners, float64 -> float32
                w0 = np.float32((1 - fx) * (1 - fy))
                w1 = np.float32(fx * (1 - fy))
                w2 = np.float32((1 - fx) * fy)
                w3 = np.float32(fx * fy)
                s0 = l * mm + (origin[l, 1] + guard) * m + origin[l, 0] + guard
                for i in range(n_px):
                    a = fb[s0 + i * m : s0 + i * m + n1]
                    c = fb[s0 + (i + 1) * m : s0 + (i + 1) * m + n1]
                    o = ob[i * n1 : i * n1 + n_px]
                    for j in range(n_px):
                        o[j] += w0 * a[j] + w1 * a[j + 1] + w2 * c[j] + w3 * c[j + 1]

    @jit
    def measure_frame(
        atm, v, gy, gxt, crow, col, val, noise, noise_nm, rec, rec_cols, w, k_strehl, res, obs, slopes, metrics
    ):
        """One frame's residual, slopes, noise, reconstruction and metrics.

        atm (nb, n_px*(n_px+1)) f32 disturbance OPD, rows padded by one column; v (nb, n_act,
        n_act) f32 applied command; gy (n_px, n_act), gxt (n_act, n_px+1) f32 separable DM
        (stroke in gx, pad column zero); crow, col, val: the padded slope operator in CSR;
        noise (nb, n_slopes) f32 unit normals (ignored when noise_nm == 0); rec (n_slopes,
        n_c) f32: the reconstructor's non-zero columns ``rec_cols`` (n_c,) of the observation
        image; w (n_px*(n_px+1),) f32 pupil weights (zero on the pad); k_strehl = (2 pi /
        lambda_sci)^2.  Writes res (nb, n_px*(n_px+1)) = atm - DM(v), obs (nb, n_act*n_act)
        (zero outside rec_cols) and metrics (nb, 3) f32: residual RMS, open-loop RMS (nm,
        piston removed, from float64 moments) and the Marechal Strehl.  With ``slopes`` of
        shape (nb, n_slopes) the noisy slopes go there instead and ``obs`` is not written
        (a batch reconstructs in one matrix product, which reads ``rec`` once); pass a
        (0, 0) array to reconstruct here.
        """
        nbat, n_px, n_act = atm.shape[0], gy.shape[0], gy.shape[1]
        n1 = n_px + 1
        n_s, n_c = rec.shape[0], rec.shape[1]
        t = np.empty(n_act, dtype=atm.dtype)
        s = np.empty(n_s, dtype=atm.dtype)
        u = np.empty(n_c, dtype=atm.dtype)
        for b in range(nbat):
            ab, rb, vb = atm[b], res[b], v[b]
            for i in range(n_px):  # res row i = atm row i - (gy[i] V) Gx^T
                g = gy[i]
                t[:] = 0.0
                for k in range(n_act):
                    gk, vk = g[k], vb[k]
                    for j in range(n_act):
                        t[j] += gk * vk[j]
                r = rb[i * n1 : (i + 1) * n1]
                r[:] = ab[i * n1 : (i + 1) * n1]
                k = 0
                while k + 4 <= n_act:
                    t0, t1, t2, t3 = t[k], t[k + 1], t[k + 2], t[k + 3]
                    g0, g1, g2, g3 = gxt[k], gxt[k + 1], gxt[k + 2], gxt[k + 3]
                    for j in range(n1):
                        r[j] -= t0 * g0[j] + t1 * g1[j] + t2 * g2[j] + t3 * g3[j]
                    k += 4
                while k < n_act:
                    t0, g0 = t[k], gxt[k]
                    for j in range(n1):
                        r[j] -= t0 * g0[j]
                    k += 1
            for q in range(n_s):  # sparse slopes (16 pixels each at most)
                acc = np.float32(0.0)
                for e in range(crow[q], crow[q + 1]):
                    acc += val[e] * rb[col[e]]
                s[q] = acc
            if noise_nm != 0.0:
                nq = noise[b]
                for q in range(n_s):
                    s[q] += np.float32(noise_nm) * nq[q]
            if slopes.shape[0] > 0:
                slopes[b, :] = s
                n_c = 0  # no reconstruction here (u, obs untouched)
            u[:] = 0.0
            q = 0
            while q + 4 <= n_s:  # four rows a pass
                s0, s1, s2, s3 = s[q], s[q + 1], s[q + 2], s[q + 3]
                r0, r1, r2, r3 = rec[q], rec[q + 1], rec[q + 2], rec[q + 3]
                for j in range(n_c):
                    u[j] += s0 * r0[j] + s1 * r1[j] + s2 * r2[j] + s3 * r3[j]
                q += 4
            while q < n_s:
                s0, r0 = s[q], rec[q]
                for j in range(n_c):
                    u[j] += s0 * r0[j]
                q += 1
            if slopes.shape[0] == 0:
                o = obs[b]
                o[:] = 0.0
                for j in range(n_c):
                    o[rec_cols[j]] = u[j]
            m1r = m2r = m1a = m2a = 0.0  # float64 sums
            for p in range(n_px * n1):
                wp = np.float64(w[p])
                x = np.float64(rb[p])
                y = np.float64(ab[p])
                m1r += wp * x
                m2r += wp * x * x
                m1a += wp * y
                m2a += wp * y * y
            var_r = max(m2r - m1r * m1r, 0.0)
            var_a = max(m2a - m1a * m1a, 0.0)
            metrics[b, 0] = np.sqrt(var_r)
            metrics[b, 1] = np.sqrt(var_a)
            metrics[b, 2] = np.exp(-k_strehl * var_r)

    return types.SimpleNamespace(
        atmosphere_plan=atmosphere_plan, atmosphere_frame=atmosphere_frame, measure_frame=measure_frame
    )
