"""Von Kármán phase screens and multi-layer frozen-flow turbulence.

Two kinds of layer screens (``AtmosphereConfig.screens``):

``"extruded"`` (default)
    A screen just larger than the pupil that is *extruded* line by line as the wind
    moves it (conditional Gaussian extrusion, after Assémat et al. 2006, with our own
    stencil): the turbulence never repeats, however long the run.
``"periodic"``
    A large periodic FFT screen translated by the wind; it repeats every
    ``screen_size_m / v`` seconds.

All phases are optical path differences in nm.  The Fried parameter is given at
500 nm; because OPD is achromatic the screens are valid at every wavelength.  The
Von Kármán PSD, covariance and structure function are defined in
:mod:`po4ao.turbulence` and re-exported here; the screen generators
(:func:`fft_phase_screens`, :class:`ExtrusionOperator`) are :mod:`po4ao.sim.screens`'s, re-exported
here too.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# the pure statistics live in po4ao.turbulence (shared with the calibration); re-exported here
from ..turbulence import von_karman_covariance, von_karman_psd, von_karman_structure_function
from .kernels import load as load_kernels
from .kernels import resolve as resolve_kernel
from .screens import ExtrusionOperator, fft_phase_screens

__all__ = [
    "von_karman_psd",
    "von_karman_structure_function",
    "von_karman_covariance",
    "fft_phase_screens",
    "ExtrusionOperator",
    "FrozenFlowAtmosphere",
    "SCREEN_KINDS",
]

SCREEN_KINDS = ("extruded", "periodic")
"""Values of ``AtmosphereConfig.screens``."""


class FrozenFlowAtmosphere:
    """Layers of Von Kármán screens translated by the wind (Taylor hypothesis).

    The phase in the pupil at time ``t`` is ``Σ_l screen_l(x - v_l t)``, sampled with
    bilinear interpolation for sub-pixel translations.  With ``screens="extruded"`` each
    layer keeps a screen of ``n_px + 3`` pixels that follows the pupil: whenever the
    wind has moved it by a whole pixel a new line is extruded on the upwind edge
    (:class:`ExtrusionOperator`) and the downwind line is dropped, so the flow never
    repeats.  The first screen is cut from a ``screen_size_m`` FFT screen.  With
    ``screens="periodic"`` the ``screen_size_m`` FFT screen itself wraps around.

    Extruded screens depend on the order of calls: ``phase`` extrudes from the last
    position it was called at (any direction, any step).  :meth:`get_state` /
    :meth:`set_state` carry the screens and the generator so that a restored run
    continues bit-identically.

    Parameters
    ----------
    batch : int
        Independent systems (each gets its own screens).
    n_px : int
        Pupil-plane grid side (pixels).
    dx : float
        Pixel size (m).
    r0, L0 : float
        Fried parameter at 500 nm and outer scale (m).
    cn2_fractions, wind_speed_mps, wind_dir_deg : sequence of float
        Per-layer turbulence fraction, speed (m/s) and direction (degrees).
    screen_size_m : float
        Side of the FFT screen drawn at reset (m); rounded up to an even pixel count.
        For periodic screens it is the period of the flow.
    dtype, device
        Dtype of the returned phase and device of all tensors.  Extruded screens are
        float32 numpy arrays on the host (the extrusion is many small products; its
        operator has row sums |A| < 3, so float32 rounding does not build up).
    identical_batch : bool
        Draw one set of screens and give it to every system of the batch.
    screens : {"extruded", "periodic"}
        Kind of layer screen.
    kernel : {"auto", "numba", "torch"}
        Extrusion and sampling of extruded float32 screens on the CPU in one compiled call
        per frame (:mod:`po4ao.sim.kernels`; ``auto``: when numba is importable), or the
        numpy/torch path.  The two agree to float32 rounding and draw the same random
        stream.  :attr:`kernel` is the one in use.
    """

    def __init__(
        self,
        batch,
        n_px,
        dx,
        r0,
        L0,
        cn2_fractions,
        wind_speed_mps,
        wind_dir_deg,
        screen_size_m,
        dtype=torch.float32,
        device="cpu",
        identical_batch=False,
        screens="extruded",
        kernel="auto",
    ):
        if screens not in SCREEN_KINDS:
            raise ValueError(f"screens={screens!r}: must be one of {SCREEN_KINDS}")
        kernel = resolve_kernel(kernel)
        self.kind = screens
        self.identical_batch = bool(identical_batch)
        self.batch = int(batch)
        self.n_px = int(n_px)
        self.dx = float(dx)
        self.r0 = float(r0)
        self.L0 = float(L0)
        self.fractions = np.asarray(cn2_fractions, dtype=float)
        speeds = np.asarray(wind_speed_mps, dtype=float)
        ang = np.deg2rad(np.asarray(wind_dir_deg, dtype=float))
        self.velocity = np.stack([speeds * np.cos(ang), speeds * np.sin(ang)], axis=1)  # (L, 2) m/s (x, y)
        self.n_layers = len(self.fractions)
        size = max(int(math.ceil(screen_size_m / dx)), self.n_px + 4)
        self.size = size + (size % 2)
        self.dtype = dtype
        self.device = torch.device(device)
        self.screens = None
        self._np_screens = None
        self._nb = 1 if self.identical_batch else self.batch
        n1 = self.n_px + 1
        if self.kind == "periodic":
            self.pad = self.size + n1
        else:
            # logical screen: the (n_px+1)^2 window and one guard pixel on each side, in a
            # buffer twice as large so that a step is a write and, every n steps, one copy
            self.guard = 1
            self.n_ext = n1 + 2 * self.guard
            self.buf_side = 2 * self.n_ext
            n = self.n_ext
            self.operator = ExtrusionOperator(n, self.dx, self.r0, self.L0)
            op = self.operator
            # [A B]ᵀ: a new line is one product of its gathered [stencil, noise] with this
            self._AB_t = torch.from_numpy(np.ascontiguousarray(np.concatenate([op.A.T, op.B.T]), dtype=np.float32))
            self._sqrt_f = np.sqrt(self.fractions).astype(np.float32)
            # one system: a round's [stencil, noise] rows and new lines in fixed buffers, as numpy and
            # torch views of the first k rows (k <= L: one line per layer and round), no allocation
            zb = torch.empty((self.n_layers, op.depth.size + n), dtype=torch.float32)
            xb = torch.empty((self.n_layers, n), dtype=torch.float32)
            self._round_bufs = [None] + [
                (zb[:k].numpy(), zb[:k], xb[:k], xb[:k].numpy()) for k in range(1, self.n_layers + 1)
            ]
            self._rngs = None
            # flat offsets (from a screen's [0, 0] in the buffer) of the stencil and of the new
            # line, for the four edges 2 * axis + (step > 0): x-, x+, y-, y+
            m, z_off, w_off = self.buf_side, [], []
            for ax in (0, 1):
                for s in (-1, 1):
                    line = n if s > 0 else -1
                    along, across = line - s * op.depth, op.pos
                    span = np.arange(n)
                    if ax == 0:  # a new column: along = x
                        z_off.append(across * m + along)
                        w_off.append(span * m + line)
                    else:
                        z_off.append(along * m + across)
                        w_off.append(line * m + span)
            self._zw_off = np.concatenate([np.stack(z_off), np.stack(w_off)], axis=1)  # (4 edges, n_z + n)
        # the compiled frame applies to extruded float32 screens sampled on the CPU
        use = kernel == "numba" and self.kind == "extruded" and dtype == torch.float32 and self.device.type == "cpu"
        self.kernel = "numba" if use else "torch"
        self._kern = load_kernels() if use else None
        if use:
            self._neg_velocity = -self.velocity
            self._AB_np = self._AB_t.numpy()
            self._n_z = int(self.operator.depth.size)
            self._target = np.zeros((self.n_layers, 2), dtype=np.int64)  # scratch of the plan
            self._frac = np.zeros((self.n_layers, 2))

    # ------------------------------------------------------------------ reset
    def reset(self, generator: torch.Generator) -> None:
        """Draw new screens for every system and layer from ``generator``."""
        # identical systems share one set of screens: memory does not grow with the batch
        nb = self._nb
        # drawn first: the extrusion seed must not depend on how many screens the batch draws
        ext_seed = int(torch.randint(0, 2**62, (1,), generator=generator)) if self.kind == "extruded" else None
        # one FFT screen at a time (peak memory of one, ~30 MB at 64 m / 8.7 cm), cropped at once
        # to the extruded screen: only the periodic kind keeps the whole screen
        keep = self.size if self.kind == "periodic" else self.n_ext
        scr = torch.stack(
            [
                fft_phase_screens(1, self.size, self.dx, self.r0, self.L0, generator)[0, :keep, :keep]
                for _ in range(nb * self.n_layers)
            ]
        ).view(nb, self.n_layers, keep, keep)
        scr = scr * torch.from_numpy(np.sqrt(self.fractions)).view(1, -1, 1, 1)  # r0_l = r0 f_l^{-3/5}
        n1 = self.n_px + 1
        if self.kind == "periodic":
            # pad by wrapping so that any window of n_px+1 pixels starting inside [0, size) is contiguous
            idx = torch.arange(self.pad) % self.size
            scr = scr[:, :, idx][:, :, :, idx]
            self.screens = scr.to(self.dtype).to(self.device).contiguous()  # (B, L, pad, pad)
            store = self.screens
        else:
            # the extrusion is many tiny steps: it runs in numpy on the host, on any device
            n, m = self.n_ext, self.buf_side
            self._np_screens = np.zeros((nb, self.n_layers, m, m), dtype=np.float32)
            self._np_screens[:, :, :n, :n] = scr[:, :, :n, :n].numpy()
            self._flat = self._np_screens.reshape(nb, -1)
            self.screens = torch.from_numpy(self._np_screens)
            self._origin = [[0, 0] for _ in range(self.n_layers)]  # buffer index (x, y) of each screen's [0, 0]
            self._corner = [[-self.guard, -self.guard] for _ in range(self.n_layers)]  # its content coordinate
            if self._kern is not None:  # the compiled frame updates them in place
                self._origin = np.array(self._origin, dtype=np.int64)
                self._corner = np.array(self._corner, dtype=np.int64)
            # one generator per system, so that system b of a batch sees the turbulence of a batch-1
            # run with the same seed whatever the batch size (independent streams of one seed)
            self._rngs = [np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(ext_seed).spawn(nb)]
            store = self.screens
        # the layers' windows, flat, with one spare (zero) element so that all four corners of
        # the bilinear interpolation are slices of one length
        self._win = torch.zeros((nb, self.n_layers, n1 * n1 + 1), dtype=self.dtype, device=self.device)
        self._np_dtype = torch.empty(0, dtype=self.dtype).numpy().dtype
        if self.device.type == "cpu" or self.kind == "extruded":
            self._np_screens = store.numpy()
            if self.device.type != "cpu":
                self._win = torch.zeros((nb, self.n_layers, n1 * n1 + 1), dtype=self.dtype)
            self._np_win4 = self._win.numpy()[..., : n1 * n1].reshape(nb, self.n_layers, n1, n1)

    # ------------------------------------------------------------------ extrusion
    def _extrude(self, target) -> None:
        """Extrude every layer until its screen corner sits at ``target`` ((L, 2) int content px, array or pairs).

        Each layer takes its column steps, then its row steps; round ``r`` makes the
        ``r``-th step of every layer that has one, as one gather of ``[z, w]`` (stencil and
        innovation noise), one product with ``[A B]ᵀ`` and one scatter.  The bookkeeping of
        the whole frame comes first (plain Python on a few ints: room in the buffers, the
        order of the lines), then one array operation gives the flat indices of every
        stencil and new line, and one draw the noise of every line of the frame, in the
        order (round, layer) of the lines: the random stream is that of one line at a time.
        """
        n, m = self.n_ext, self.buf_side
        room, mm = m - n, m * m
        corner, origin = self._corner, self._origin  # lists of [x, y]: content / buffer index of [0, 0]
        if isinstance(target, np.ndarray):
            target = target.tolist()
        steps = [(tx - c[0], ty - c[1]) for (tx, ty), c in zip(target, corner)]
        if not all(-room <= dx <= room and -room <= dy <= room for dx, dy in steps):
            for l, (dx, dy) in enumerate(steps):  # a jump far beyond the screen: extrude the new place afresh
                c = corner[l]
                if abs(dx) > 2 * n:
                    c[0] += dx - (2 * n if dx > 0 else -2 * n)
                if abs(dy) > 2 * n:
                    c[1] += dy - (2 * n if dy > 0 else -2 * n)
            # more steps than a buffer has room for: in parts
            self._extrude(
                np.array(
                    [
                        [c[0] + max(-room, min(room, tx - c[0])), c[1] + max(-room, min(room, ty - c[1]))]
                        for (tx, ty), c in zip(target, corner)
                    ]
                )
            )
            return self._extrude(target)
        lines = []  # (round, layer, edge 2 * axis + (step > 0), flat index of the screen's [0, 0] before the step)
        for l, (dx, dy) in enumerate(steps):
            if not (dx or dy):
                continue
            o = origin[l]
            if dx > 0 and o[0] + dx > room or dx < 0 and o[0] + dx < 0:  # room on the leading side
                self._move(l, 0, 0 if dx > 0 else room)
            if dy > 0 and o[1] + dy > room or dy < 0 and o[1] + dy < 0:
                self._move(l, 1, 0 if dy > 0 else room)
            b = l * mm + o[1] * m + o[0]
            ax = abs(dx)
            if dx:
                e, s = (1, 1) if dx > 0 else (0, -1)
                lines += [(j, l, e, b + s * j) for j in range(ax)]
                b += dx
            if dy:
                e, s = (3, m) if dy > 0 else (2, -m)
                lines += [(ax + j, l, e, b + s * j) for j in range(abs(dy))]
            o[0] += dx
            o[1] += dy
            c = corner[l]
            c[0] += dx
            c[1] += dy
        if not lines:
            return
        lines.sort()  # round-major: round r, then the layers that have an r-th step
        rr, lay, edges, bases = zip(*lines)
        rounds = rr[-1] + 1
        bounds = [0] * (rounds + 1)
        for r in rr:
            bounds[r + 1] += 1
        for r in range(rounds):
            bounds[r + 1] += bounds[r]
        total, nb, nz, flat = len(lines), self._nb, self.operator.depth.size, self._flat
        idx = self._zw_off[edges,] + np.array(bases)[:, None]  # (total, n_z + n): stencil, then new line
        # Each line's innovation noise waits in the line's own (not yet extruded) pixels, so that one
        # gather per round fetches [stencil, noise] and one product with [A B]ᵀ gives the line.  No
        # stencil of an earlier round reaches them: stencils lie behind their line, and a layer's
        # rows lie outside the columns it extrudes first.
        if nb == 1:
            noise = self._rngs[0].standard_normal((total, n), dtype=np.float32)  # one draw per frame
        else:
            noise = np.stack([g.standard_normal((total, n), dtype=np.float32) for g in self._rngs])
        noise *= self._sqrt_f[lay,][:, None]
        new = idx[:, nz:]
        # products in torch: numpy's BLAS would start its own threads for the batched ones
        AB = self._AB_t
        if nb == 1:
            flat = flat[0]
            flat[new] = noise
            bufs = self._round_bufs
            for r in range(rounds):
                a, b = bounds[r], bounds[r + 1]
                i = idx[a:b]
                z_np, z_t, x_t, x_np = bufs[b - a]
                flat.take(i, out=z_np, mode="clip")  # indices in range by construction: no checks
                torch.mm(z_t, AB, out=x_t)
                flat[i[:, nz:]] = x_np
        else:
            flat[:, new] = noise
            for r in range(rounds):
                a, b = bounds[r], bounds[r + 1]
                z = torch.from_numpy(flat.take(idx[a:b], axis=1)).view(nb * (b - a), nz + n)
                flat[:, idx[a:b, nz:]] = torch.mm(z, AB).view(nb, b - a, n).numpy()

    def _move(self, l: int, axis: int, to: int) -> None:
        """Copy layer ``l``'s screen inside its buffer so that it starts at ``to`` along ``axis``."""
        n, o = self.n_ext, self._origin[l]
        x0, y0 = o
        block = self._np_screens[:, l, y0 : y0 + n, x0 : x0 + n].copy()
        o[axis] = to
        x0, y0 = o
        self._np_screens[:, l, y0 : y0 + n, x0 : x0 + n] = block

    def screen(self) -> tuple[torch.Tensor, np.ndarray]:
        """The current screens and their content coordinates.

        Returns
        -------
        screens : torch.Tensor
            ``(nb, L, n, n)`` OPD (nm), ``nb`` = 1 with ``identical_batch``; for extruded
            screens a view of the live screen (the next call to :meth:`phase` may change it).
        corner : ndarray
            ``(L, 2)`` int content coordinate (x, y) of pixel ``[0, 0]`` of each layer's
            screen, in the frame in which layer ``l``'s window at time ``t`` starts at
            ``-v_l t / dx``.
        """
        if self.screens is None:
            raise RuntimeError("atmosphere.reset(generator) must be called first")
        if self.kind == "periodic":
            return self.screens[:, :, : self.size, : self.size], np.zeros((self.n_layers, 2), dtype=np.int64)
        n = self.n_ext
        views = [self._np_screens[:, l, y : y + n, x : x + n] for l, (x, y) in enumerate(self._origin)]
        return torch.from_numpy(np.stack(views, axis=1)), np.array(self._corner, dtype=np.int64)

    # ------------------------------------------------------------------ sampling
    def phase(self, t: float, wind_scale: float = 1.0, out: torch.Tensor | None = None) -> torch.Tensor:
        """Pupil-plane OPD (nm) at time ``t`` (s), ``(batch, n_px, n_px)``.

        ``out``, if given, is a ``(batch, n_px, n_px + 1)`` tensor of the atmosphere's dtype
        and device (rows padded by one column): the OPD is written into ``out[..., :n_px]``
        (the pad column gets finite filler) and that view is returned.  Without it a new
        padded tensor is allocated; either way the result is a view with row stride
        ``n_px + 1``.
        """
        if self.screens is None:
            raise RuntimeError("atmosphere.reset(generator) must be called first")
        if self._kern is not None:
            return self._phase_compiled(t, wind_scale, out)
        if self.kind == "periodic":
            shift = -self.velocity * (t * wind_scale) / self.dx  # (L, 2) px; content moves along +v
            start = np.mod(shift, self.size)
            i0 = np.minimum(np.floor(start).astype(np.int64), self.size - 1)
            fx, fy = (start - i0).T
            i0 = i0.tolist()
            gx, gy = 1 - fx, 1 - fy
            w = torch.from_numpy(np.array([gx * gy, fx * gy, gx * fy, fx * fy], dtype=self._np_dtype))  # (4, L)
        else:
            # the arithmetic of the periodic branch in plain Python (the same float64 operations):
            # a few layers, and a dozen small array calls saved per frame
            st, dx, g = t * wind_scale, self.dx, self.guard
            shift = [(-vx * st / dx, -vy * st / dx) for vx, vy in self.velocity.tolist()]
            cell = [(math.floor(sx), math.floor(sy)) for sx, sy in shift]
            self._extrude([(cx - g, cy - g) for cx, cy in cell])
            i0 = [(x + g, y + g) for x, y in self._origin]  # buffer index of each window
            fr = [(sx - cx, sy - cy) for (sx, sy), (cx, cy) in zip(shift, cell)]
            w = [((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy) for fx, fy in fr]
            w = torch.from_numpy(np.array(w, dtype=self._np_dtype).T)  # (4, L) bilinear weights of the corners
        n, n1, nb = self.n_px, self.n_px + 1, self._nb
        # One (n+1)^2 window per layer is copied (flat, one spare element at the end); a single
        # (4, L) @ (L, N) product applies the bilinear weights of the four corners and sums the
        # layers; the corners are then flat slices of its four rows, shifted by 0, 1, n+1 and
        # n+2, summed straight into rows of n+1 pixels (the last one is the pad column).
        cpu = self.device.type == "cpu"
        if self._np_screens is not None:  # numpy slicing into a preallocated buffer is cheapest
            scr, win4 = self._np_screens, self._np_win4
            for l, (x, y) in enumerate(i0):
                win4[:, l] = scr[:, l, y : y + n1, x : x + n1]
            win = self._win if cpu else self._win.to(self.device)
        else:
            self._win[..., : n1 * n1].view(nb, self.n_layers, n1, n1).copy_(
                torch.stack([self.screens[:, l, y : y + n1, x : x + n1] for l, (x, y) in enumerate(i0)], dim=1)
            )
            win = self._win
        if out is None:
            out = torch.empty((self.batch, n, n1), dtype=self.dtype, device=self.device)
        span = n * n1
        if cpu:  # the shifted sums in numpy: a few microseconds less per operation than torch
            r = (torch.mm(w, win[0]) if nb == 1 else torch.matmul(w, win)).numpy().reshape(nb, 4, -1)
            o = out.numpy().reshape(self.batch, span)[:nb]
            np.add(r[:, 0, :span], r[:, 1, 1 : 1 + span], out=o)
        else:
            r = torch.matmul(w.to(self.device), win)  # (nb, 4, n1 * n1 + 1)
            o = out[:nb].view(nb, span)
            torch.add(r[:, 0, :span], r[:, 1, 1 : 1 + span], out=o)
        o += r[:, 2, n1 : n1 + span]
        o += r[:, 3, n1 + 1 : n1 + 1 + span]
        if nb != self.batch:  # the systems share their screens
            out[nb:] = out[:1]
        return out[..., :n]

    def _phase_compiled(self, t: float, wind_scale: float, out: torch.Tensor | None) -> torch.Tensor:
        """:meth:`phase` of extruded screens with the compiled frame (:mod:`po4ao.sim.kernels`).

        The numpy path's arithmetic on (L, 2) arrays (the same float64 operations), its
        random stream, and its bookkeeping; ``_origin`` and ``_corner`` are int64 arrays here.
        """
        g, room = self.guard, self.buf_side - self.n_ext
        target, frac = self._target, self._frac
        total = self._kern.atmosphere_plan(
            self._neg_velocity, t * wind_scale, self.dx, g, room, self._corner, target, frac
        )
        if total < 0:
            self._extrude(target.copy())  # a jump beyond the buffer: in parts, as the numpy path does
            total = 0
        n, nb = self.n_ext, self._nb
        if nb == 1:  # one draw per frame, the lines in (round, layer) order: the numpy path's stream
            noise = self._rngs[0].standard_normal((total, n), dtype=np.float32)[None]
        else:
            noise = np.stack([r.standard_normal((total, n), dtype=np.float32) for r in self._rngs])
        n_px = self.n_px
        if out is None:
            out = torch.empty((self.batch, n_px, n_px + 1), dtype=self.dtype)
        elif not out.is_contiguous():
            raise ValueError("phase(out=...): out must be a contiguous (batch, n_px, n_px + 1) tensor")
        self._kern.atmosphere_frame(
            self._flat,
            self._origin,
            self._corner,
            target,
            self._AB_np,
            self._zw_off,
            self._sqrt_f,
            noise,
            self.buf_side,
            n,
            self._n_z,
            g,
            frac,
            n_px,
            out.numpy().reshape(self.batch, -1),
        )
        if nb != self.batch:  # the systems share their screens
            out[nb:] = out[:1]
        return out[..., :n_px]

    # ------------------------------------------------------------------ checkpoints
    def get_state(self) -> dict | None:
        """State that a restored run needs to continue bit-identically (None for periodic screens).

        Periodic screens are a function of the seed alone; extruded screens carry their
        current screens (``(nb, L, n, n)`` float32), corners and extrusion generators.
        """
        if self.kind == "periodic" or self.screens is None:
            return None
        scr, corner = self.screen()
        return {
            "screens": scr,
            "corner": torch.from_numpy(corner),
            "generators": [r.bit_generator.state for r in self._rngs],
        }

    def set_state(self, state: dict | None) -> None:
        """Restore :meth:`get_state` after :meth:`reset` (same configuration)."""
        if state is None or self.kind == "periodic":
            return
        scr = state["screens"]
        n = self.n_ext
        if tuple(scr.shape) != (self._nb, self.n_layers, n, n):
            raise ValueError(
                f"atmosphere state has screens of shape {tuple(scr.shape)}, expected {(self._nb, self.n_layers, n, n)}"
            )
        self._np_screens[...] = 0.0
        self._np_screens[:, :, :n, :n] = scr.float().numpy()
        self._origin = [[0, 0] for _ in range(self.n_layers)]
        self._corner = [[int(x), int(y)] for x, y in np.asarray(state["corner"])]
        if self._kern is not None:
            self._origin = np.array(self._origin, dtype=np.int64)
            self._corner = np.array(self._corner, dtype=np.int64)
        for r, g in zip(self._rngs, state["generators"], strict=True):
            r.bit_generator.state = g
