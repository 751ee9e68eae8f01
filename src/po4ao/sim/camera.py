"""Science camera: long-exposure PSFs, coronagraphs and contrast curves from the residual OPD.

The embedded simulator's residual pupil OPD (nm, ``AOSystem._last[0]``) is turned into a
focal-plane image at the science wavelength (default H band, ``scenario.science.wavelength_nm``
= 1650 nm), as on GHOST's science channel (paper, Sec. "GHOST"): a camera sampling the PSF at
~3 px per λ/D, optionally behind a classical Lyot coronagraph.

Optics (Fraunhofer, monochromatic; x in units of D, u in units of λ/D)::

    E(x)    = P(x) exp(2πi OPD(x) / λ)                          pupil field, P the pupil (0/1)
    none    : I = |FFT_N(E)|²                                   zero-padded FFT, N = round(q n_D)
    lyot    : E_L = S (E - MFT⁻¹[M · MFT(E)]),  I = |FFT_N(E_L)|²
    perfect : E_c = E - P <E>_P,                I = |FFT_N(E_c)|²

* Sampling: the pupil (``n_D`` pixels across D) is zero-padded to ``N = round(q n_D)`` pixels,
  so the image has ``N / n_D`` (≈ q) pixels per λ/D; pixel ``(N//2, N//2)`` is the optical axis.
  FFTs are orthonormal (``norm="ortho"``): the image of every frame holds exactly the energy
  of the field in the last pupil plane (Parseval).
* Classical Lyot coronagraph: an opaque focal-plane disc ``M`` of radius
  ``mask_radius_lambda_over_d`` followed by a circular Lyot stop ``S`` of diameter
  ``lyot_stop`` × D, centred on the pupil.  The paper's GHOST coronagraph has a *4 λ/D
  diameter* mask and a stop undersized to 85 % (the defaults: radius 2 λ/D, 0.85; pass
  ``mask_radius_lambda_over_d=4`` for a 4 λ/D radius).  The mask is applied by Babinet's
  principle with matrix Fourier transforms (Soummer et al. 2007): the field that the mask
  removes is transformed at 32 samples per λ/D over the mask only and back, so the Lyot plane
  has no FFT wrap-around.
* Perfect coronagraph (Cavarroc et al. 2006): from the field of every frame the coherent part
  is removed, the pupil-averaged complex field ``<E>_P = Σ_P E / Σ_P 1`` times the pupil, i.e.
  the Airy pattern of the best-fitting flat wavefront; no Lyot stop.  A flat wavefront gives an
  image of exactly 0 (to rounding); an aberrated one keeps ``1 - |<E>_P|²`` ≈ ``1 - S`` of the
  flux, all of it speckles.

Normalisation conventions:

* ``psf("peak")`` (default, also written to FITS): the mean image per sampled frame divided by
  the peak of the *diffraction-limited reference*: a flat wavefront through the same optics
  without the focal-plane mask (through the Lyot stop for ``lyot``, the full pupil otherwise).
  For ``none`` its on-axis value is the Strehl ratio.
* ``psf("flux")``: the mean image divided by the energy entering the pupil (Σ_P 1): a
  non-coronagraphic image sums to 1 (up to the light outside the cropped field).
* ``contrast_curve()`` (default ``normalization="exposure"``): the azimuthal average of the
  image divided by the peak (maximum) of the image *without the focal-plane mask* taken from
  the *same* frames through the *same* Lyot stop (the "PSF with the Lyot mask removed" of the
  paper); so the Lyot-stop throughput cancels and the curve of ``none`` peaks at 1.
  ``normalization="diffraction"`` divides by the diffraction-limited reference peak instead.

The DM control radius is ``D / (2 pitch)`` λ/D, the highest spatial frequency a DM of pitch
``pitch`` makes; in the Fried geometry of :class:`~po4ao.sim.AOSystem` the pitch is
``D / (n_act - 1)``, so ``(n_act - 1) / 2`` λ/D: 11.5 λ/D for the 24x24 ghost-like DM (the
paper: "around 11 λ/D is the correction area of the DM-492").  Along the diagonals of the
square actuator grid the dark hole extends √2 further.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "ScienceCamera",
    "CORONAGRAPHS",
    "control_radius",
    "residual_opd",
    "bench_limit",
    "open_loop",
    "read_fits",
]

CORONAGRAPHS = ("none", "lyot", "perfect")
"""Coronagraph types of :class:`ScienceCamera`."""

_MASK_SAMPLES_PER_LD = 32
"""Samples per λ/D of the focal-plane mask's matrix Fourier transforms."""


def control_radius(system) -> float:
    """DM control radius (λ/D) of ``system``: ``D / (2 pitch)``, ``(n_act - 1) / 2`` in the Fried geometry."""
    return float(system.D / (2 * system.pitch))


def residual_opd(system) -> torch.Tensor:
    """The residual pupil OPD (nm) of ``system``'s last measured frame, ``(batch, n_px, n_px)``.

    Raises
    ------
    RuntimeError
        Before the first ``reset``.
    """
    last = getattr(system, "_last", None)
    if last is None:
        raise RuntimeError("the system has measured no frame yet: call reset(seed) first")
    return last[0]


def _disc(n: int, diameter_px: float, centre: float | None = None) -> np.ndarray:
    """Boolean disc of ``diameter_px`` on an ``n x n`` pixel grid (pixel centres), centred on the grid."""
    c = (n - 1) / 2 if centre is None else centre
    i = np.arange(n) - c
    return np.hypot(i[:, None], i[None, :]) <= diameter_px / 2


class ScienceCamera:
    """Long-exposure science camera on a pupil grid, with an optional coronagraph.

    Parameters
    ----------
    pupil : array_like
        ``(n, n)`` bool pupil on the OPD grid (:attr:`AOSystem.pupil`); its diameter D spans
        ``pupil_diameter_px`` pixels, centred on the grid.
    wavelength_nm : float
        Science wavelength (nm); the phase is ``2π OPD / λ``.
    sampling : float
        Requested pixels per λ/D; the actual value is :attr:`sampling` = ``N / n_D`` with
        ``N = round(sampling n_D)`` the FFT size (≥ n).
    coronagraph : {"none", "lyot", "perfect"}
        See the module docstring.
    every : int
        Compute the image of every ``every``-th frame given to :meth:`add` only (frames
        0, every, 2 every, ... since the last :meth:`clear`); the others only count as exposure.
    mask_radius_lambda_over_d : float
        Lyot: radius of the opaque focal-plane disc (λ/D); default 2 = GHOST's 4 λ/D diameter.
    lyot_stop : float
        Lyot: stop diameter as a fraction of D (GHOST: 0.85).
    field_lambda_over_d : float, optional
        Keep only the image within ±field (λ/D) of the axis (square crop); None keeps the
        whole ±n_D/2 λ/D field of the FFT.
    pupil_diameter_px : float, optional
        Pixels across D; default the grid side n (the :class:`AOSystem` convention).
    control_radius_lambda_over_d : float, optional
        DM control radius (λ/D), for headers and plots (:func:`control_radius`).
    frame_rate_hz : float, optional
        Frame rate (Hz), for the exposure time in the FITS header.

    Attributes
    ----------
    frames : int
        Frames given to :meth:`add` since the last :meth:`clear` (the exposure).
    sampled : int
        Frames whose image was computed and accumulated.
    batch : int or None
        Systems in the exposure (set by the first :meth:`add`).
    """

    def __init__(
        self,
        pupil,
        wavelength_nm: float = 1650.0,
        sampling: float = 3.0,
        coronagraph: str = "none",
        every: int = 1,
        mask_radius_lambda_over_d: float = 2.0,
        lyot_stop: float = 0.85,
        field_lambda_over_d: float | None = None,
        pupil_diameter_px: float | None = None,
        control_radius_lambda_over_d: float | None = None,
        frame_rate_hz: float | None = None,
    ):
        pupil = np.asarray(pupil.cpu() if isinstance(pupil, torch.Tensor) else pupil).astype(bool)
        if pupil.ndim != 2 or pupil.shape[0] != pupil.shape[1]:
            raise ValueError(f"pupil must be a square (n, n) array, got shape {pupil.shape}")
        if not pupil.any():
            raise ValueError("pupil is empty")
        if coronagraph not in CORONAGRAPHS:
            raise ValueError(f"coronagraph must be one of {CORONAGRAPHS}, got {coronagraph!r}")
        if not wavelength_nm > 0:
            raise ValueError(f"wavelength_nm must be > 0, got {wavelength_nm}")
        if int(every) != every or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every}")
        if not 0 < lyot_stop <= 1:
            raise ValueError(f"lyot_stop must be in (0, 1], got {lyot_stop}")
        if coronagraph == "lyot" and not mask_radius_lambda_over_d > 0:
            raise ValueError(f"mask_radius_lambda_over_d must be > 0, got {mask_radius_lambda_over_d}")
        n = pupil.shape[0]
        n_d = float(n if pupil_diameter_px is None else pupil_diameter_px)
        big_n = max(int(round(sampling * n_d)), n)
        if big_n < 2 * n_d - 1e-9:
            raise ValueError(f"sampling={sampling} gives {big_n / n_d:.2f} px per λ/D: the PSF needs >= 2 (Nyquist)")
        self.pupil = pupil
        self.n = n
        self.n_d = n_d
        self.N = big_n
        self.sampling = big_n / n_d
        self.wavelength_nm = float(wavelength_nm)
        self.coronagraph = coronagraph
        self.every = int(every)
        self.mask_radius = float(mask_radius_lambda_over_d)
        self.lyot_stop = float(lyot_stop)
        self.control_radius = None if control_radius_lambda_over_d is None else float(control_radius_lambda_over_d)
        self.frame_rate_hz = None if frame_rate_hz is None else float(frame_rate_hz)
        # crop of the FFT image (the axis stays at the crop's pixel (h, h))
        c = big_n // 2
        h = c if field_lambda_over_d is None else min(c, int(math.ceil(field_lambda_over_d * self.sampling)))
        self._crop = slice(c - h, c + h + (1 if c + h < big_n else 0))
        self.field_lambda_over_d = h / self.sampling
        self.centre = h
        # the last pupil plane's aperture and the mask's MFT matrices
        self._stop = pupil & _disc(n, self.lyot_stop * n_d) if coronagraph == "lyot" else pupil
        self._x = (np.arange(n) + 0.5 - n / 2) / n_d  # pupil pixel centres (units of D)
        if coronagraph == "lyot":
            m = int(math.ceil(2 * self.mask_radius * _MASK_SAMPLES_PER_LD))
            du = 2 * self.mask_radius / m
            u = (np.arange(m) + 0.5 - m / 2) * du
            self._mask = np.hypot(u[:, None], u[None, :]) <= self.mask_radius
            self._mft = np.exp(-2j * np.pi * np.outer(u, self._x)) / n_d  # (m, n): F = A E A^T
            self._imft = np.exp(2j * np.pi * np.outer(self._x, u)) * du  # (n, m): E = B F B^T
        self._t = {}  # torch constants per (device, dtype)
        # the diffraction-limited reference: flat wavefront, same optics, no focal-plane mask
        self.reference_peak = float(self._stop.sum()) ** 2 / big_n**2  # |Σ_S 1 / N|², ortho FFT on axis
        self.pupil_energy = float(pupil.sum())
        self.clear()

    @classmethod
    def for_system(cls, system, **kwargs) -> ScienceCamera:
        """A camera on ``system``'s pupil at its science wavelength, with its control radius and frame rate.

        ``kwargs`` are passed to the constructor and override these.
        """
        kw = dict(
            wavelength_nm=system.scenario.science.wavelength_nm,
            control_radius_lambda_over_d=control_radius(system),
            frame_rate_hz=system.frame_rate,
        )
        kw.update(kwargs)
        return cls(system.pupil, **kw)

    # ------------------------------------------------------------------ accumulation
    def clear(self) -> None:
        """Start a new exposure (no frames)."""
        self.frames = 0
        self.sampled = 0
        self.batch = None  # systems in the exposure, set by the first add()
        self._acc = None  # (B, n_img, n_img) float64: Σ image
        self._acc_nomask = None  # same frames without the focal-plane mask (coronagraphs only)

    def _const(self, device, cdtype):
        key = (str(device), cdtype)
        if key not in self._t:
            rdtype = torch.float64 if cdtype == torch.complex128 else torch.float32
            d = {
                "pupil": torch.from_numpy(self.pupil).to(device),
                "stop": torch.from_numpy(self._stop).to(device),
                "k": 2 * math.pi / self.wavelength_nm,
                "rdtype": rdtype,
            }
            if self.coronagraph == "lyot":
                d["A"] = torch.from_numpy(self._mft).to(device, cdtype)
                d["AT"] = d["A"].T.contiguous()
                d["B"] = torch.from_numpy(self._imft).to(device, cdtype)
                d["BT"] = d["B"].T.contiguous()
                d["M"] = torch.from_numpy(self._mask).to(device, rdtype)
            self._t[key] = d
        return self._t[key]

    def _image(self, field: torch.Tensor) -> torch.Tensor:
        """Cropped ``|FFT_N(field)|²`` (ortho), axis at pixel (centre, centre): ``(B, n_img, n_img)`` float64."""
        f = torch.fft.fftshift(torch.fft.fft2(field, s=(self.N, self.N), norm="ortho"), dim=(-2, -1))
        f = f[:, self._crop, self._crop]
        return (f.real.square() + f.imag.square()).double()

    def fields(self, residual_opd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Last-pupil-plane fields of one frame: with the coronagraph and without the focal-plane mask.

        Parameters
        ----------
        residual_opd : torch.Tensor
            ``(B, n, n)`` (or ``(n, n)``) residual OPD (nm); values outside the pupil are ignored.

        Returns
        -------
        coronagraphic, unmasked : torch.Tensor
            ``(B, n, n)`` complex fields in the plane imaged by the camera (after the Lyot stop
            for ``lyot``); for ``none`` both are the pupil field.
        """
        opd = residual_opd if residual_opd.dim() == 3 else residual_opd.unsqueeze(0)
        if tuple(opd.shape[-2:]) != (self.n, self.n):
            raise ValueError(
                f"residual OPD has shape {tuple(opd.shape)}, the camera's pupil grid is ({self.n}, {self.n})"
            )
        cdtype = torch.complex128 if opd.dtype == torch.float64 else torch.complex64
        c = self._const(opd.device, cdtype)
        phase = opd.to(c["rdtype"]) * c["k"]
        p = c["pupil"]
        e = torch.polar(p.to(c["rdtype"]).expand_as(phase), phase)  # P exp(iφ), zero outside
        if self.coronagraph == "none":
            return e, e
        if self.coronagraph == "perfect":
            mean = e.sum((-2, -1), keepdim=True) / self.pupil_energy
            return e - mean * p, e
        # lyot: the field removed by the mask, by Babinet, with matrix Fourier transforms
        focal = c["A"] @ e @ c["AT"]  # (B, m, m) focal field over the mask (continuous FT, x in D, u in λ/D)
        removed = c["B"] @ (focal * c["M"]) @ c["BT"]  # (B, n, n)
        s = c["stop"]
        return (e - removed) * s, e * s

    def add(self, residual_opd: torch.Tensor) -> None:
        """Add one frame of the exposure.

        Parameters
        ----------
        residual_opd : torch.Tensor
            ``(B, n, n)`` residual OPD (nm) of the B systems of a batch (``(n, n)`` for one);
            each system keeps its own image.  Only every ``every``-th frame is imaged.
        """
        b = 1 if residual_opd.dim() == 2 else residual_opd.shape[0]
        if self.batch is None:
            self.batch = b
        elif b != self.batch:
            raise ValueError(
                f"batch changed within an exposure: {b} systems, the exposure has {self.batch} (call clear() first)"
            )
        take = self.frames % self.every == 0
        self.frames += 1
        if not take:
            return
        with torch.no_grad():
            cor, unmasked = self.fields(residual_opd)
            img = self._image(cor)
            if self._acc is None:
                self._acc = torch.zeros_like(img)
                if self.coronagraph != "none":
                    self._acc_nomask = torch.zeros_like(img)
            self._acc += img
            if self._acc_nomask is not None:
                self._acc_nomask += self._image(unmasked)
        self.sampled += 1

    def frame_hook(self, system):
        """A ``ControlLoop.run(frame_hook=...)`` callable that adds ``system``'s residual of every frame."""

        def hook(t, obs):
            self.add(residual_opd(system))

        return hook

    # ------------------------------------------------------------------ results
    def _mean(self, nomask: bool = False) -> np.ndarray:
        if self.sampled == 0:
            raise RuntimeError("the exposure has no sampled frame: add() some residual OPD first")
        acc = self._acc if not nomask or self._acc_nomask is None else self._acc_nomask
        return (acc / self.sampled).cpu().numpy()

    def _norm(self, normalization: str) -> float:
        if normalization == "peak":
            return self.reference_peak
        if normalization == "flux":
            return self.pupil_energy
        if normalization == "raw":
            return 1.0
        raise ValueError(f"normalization must be 'peak', 'flux' or 'raw', got {normalization!r}")

    def psf(self, normalization: str = "peak") -> np.ndarray:
        """Long-exposure image (through the coronagraph), mean over the sampled frames.

        Parameters
        ----------
        normalization : {"peak", "flux", "raw"}
            "peak": in units of the diffraction-limited reference peak (flat wavefront, same
            optics, no focal-plane mask); "flux": fraction of the pupil energy per pixel;
            "raw": orthonormal-FFT intensity of a unit-amplitude pupil field.

        Returns
        -------
        ndarray
            ``(B, n_img, n_img)`` float64; the optical axis is pixel ``(centre, centre)``, the
            scale :attr:`sampling` pixels per λ/D.
        """
        return self._mean() / self._norm(normalization)

    def unmasked_psf(self, normalization: str = "peak") -> np.ndarray:
        """The same exposure without the focal-plane mask (through the Lyot stop for ``lyot``).

        Returns ``(B, n_img, n_img)`` float64 in the units of :meth:`psf`.
        """
        return self._mean(nomask=True) / self._norm(normalization)

    def strehl(self) -> np.ndarray:
        """Strehl ratio of the exposure, ``(B,)``: on-axis unmasked intensity / diffraction-limited peak.

        For ``lyot`` it is the Strehl ratio over the Lyot stop's aperture.
        """
        return self.unmasked_psf()[:, self.centre, self.centre]

    def radii(self) -> np.ndarray:
        """Distance (λ/D) of every image pixel from the optical axis, ``(n_img, n_img)``."""
        n_img = self._crop.stop - self._crop.start
        i = np.arange(n_img) - self.centre
        return np.hypot(i[:, None], i[None, :]) / self.sampling

    def contrast_curve(
        self, bin_width: float | None = None, normalization: str = "exposure"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Azimuthally averaged contrast of the exposure.

        Parameters
        ----------
        bin_width : float, optional
            Width of the annuli (λ/D); default one pixel (``1 / sampling``).  Annulus k holds the
            pixels at ``(k - 1/2) w <= r < (k + 1/2) w``.
        normalization : {"exposure", "diffraction"}
            Divide by the peak of the same exposure's image without the focal-plane mask
            (through the same Lyot stop), or by the diffraction-limited reference peak.

        Returns
        -------
        radius : ndarray
            ``(n_r,)`` annulus centres (λ/D), out to the largest full circle of the image.
        contrast : ndarray
            ``(B, n_r)`` mean intensity of each annulus over the normalising peak.
        """
        w = 1.0 / self.sampling if bin_width is None else float(bin_width)
        if not w > 0:
            raise ValueError(f"bin_width must be > 0, got {bin_width}")
        img = self.psf("raw")
        if normalization == "exposure":
            peak = self.unmasked_psf("raw").reshape(img.shape[0], -1).max(1)
        elif normalization == "diffraction":
            peak = np.full(img.shape[0], self.reference_peak)
        else:
            raise ValueError(f"normalization must be 'exposure' or 'diffraction', got {normalization!r}")
        r = self.radii()
        k = np.floor(r / w + 0.5).astype(np.int64).ravel()
        n_r = int(np.floor(self.centre / self.sampling / w + 0.5))
        keep = k < n_r
        counts = np.bincount(k[keep], minlength=n_r)
        flat = img.reshape(img.shape[0], -1)[:, keep]
        sums = np.stack([np.bincount(k[keep], weights=row, minlength=n_r) for row in flat])
        radius = np.arange(n_r) * w
        ok = counts > 0
        return radius[ok], sums[:, ok] / counts[ok] / peak[:, None]

    # ------------------------------------------------------------------ FITS
    def header(self, controller: str | None = None, episodes: tuple[int, int] | None = None) -> dict:
        """FITS header cards ``{KEY: (value, comment)}`` describing the exposure."""
        h = {
            "WAVELEN": (self.wavelength_nm, "science wavelength (nm)"),
            "SAMPLING": (self.sampling, "pixels per lambda/D"),
            "PUPILPX": (self.n_d, "pupil diameter (pixels of the OPD grid)"),
            "NFRAMES": (self.frames, "exposure (frames)"),
            "NSAMPLED": (self.sampled, "frames imaged and averaged"),
            "EVERY": (self.every, "one frame imaged every EVERY frames"),
            "CORONAG": (self.coronagraph, "coronagraph: none, lyot or perfect"),
            "CENTRE": (self.centre, "0-based pixel of the optical axis (both axes)"),
            "FIELD": (self.field_lambda_over_d, "half field of view (lambda/D)"),
            "BUNIT": ("peak", "units of the flat-wavefront peak, no focal mask"),
            "NORMPEAK": ("same exposure, focal mask removed", "contrast normalisation"),
        }
        if self.coronagraph == "lyot":
            h["MASKRAD"] = (self.mask_radius, "focal-plane mask radius (lambda/D)")
            h["LYOTSTOP"] = (self.lyot_stop, "Lyot stop diameter / D")
        if self.control_radius is not None:
            h["CTRLRAD"] = (self.control_radius, "DM control radius (lambda/D)")
        if self.frame_rate_hz is not None:
            h["FRAMERAT"] = (self.frame_rate_hz, "frame rate (Hz)")
            h["EXPTIME"] = (self.frames / self.frame_rate_hz, "exposure time (s)")
        if controller is not None:
            h["CONTROLR"] = (str(controller), "controller")
        if episodes is not None:
            first, last = (int(e) for e in episodes)
            h["EPIFIRST"] = (first, "first episode of the exposure")
            h["EPILAST"] = (last, "last episode of the exposure")
        if self.sampled:
            s = self.strehl()
            if len(s) == 1:
                h["STREHL"] = (float(s[0]), "on-axis unmasked / diffraction-limited peak")
        return h

    def save_fits(
        self,
        path,
        header_extra: dict | None = None,
        *,
        controller: str | None = None,
        episodes: tuple[int, int] | None = None,
        overwrite: bool = False,
    ) -> Path:
        """Write the exposure to a FITS file (written to a temporary file, then renamed).

        HDUs: ``PRIMARY`` the image (:meth:`psf` "peak"; ``(n_img, n_img)`` for one system,
        ``(B, n_img, n_img)`` otherwise), ``UNMASKED`` the same exposure without the focal-plane
        mask (coronagraphs only), ``CONTRAST`` a table of ``RADIUS`` (λ/D) and ``CONTRAST``
        (one value per system).

        Parameters
        ----------
        path : str or Path
            Output file.
        header_extra : dict, optional
            More primary-header cards, ``{key: value}`` or ``{key: (value, comment)}``; keys longer
            than 8 characters are written as HIERARCH cards.
        controller : str, optional
            Controller name (card ``CONTROLR``).
        episodes : (int, int), optional
            First and last episode of the exposure (cards ``EPIFIRST``, ``EPILAST``).
        overwrite : bool
            Replace an existing file; otherwise :class:`FileExistsError`.

        Returns
        -------
        Path
            ``path``.
        """
        from astropy.io import fits

        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
        img = self.psf()
        squeeze = img.shape[0] == 1
        primary = fits.PrimaryHDU((img[0] if squeeze else img).astype(np.float32))
        hdr = primary.header
        for k, (v, comment) in self.header(controller, episodes).items():
            hdr[k] = (v, comment)
        for k, v in (header_extra or {}).items():
            v, comment = v if isinstance(v, tuple) else (v, None)
            if not isinstance(v, (str, bool, int, float, np.integer, np.floating)):
                v = str(v)
            key = k if len(k) <= 8 and k.replace("-", "").replace("_", "").isalnum() else f"HIERARCH {k}"
            hdr[key] = (v, comment) if comment else v
        hdus = [primary]
        if self.coronagraph != "none":
            u = self.unmasked_psf()
            hdus.append(fits.ImageHDU((u[0] if squeeze else u).astype(np.float32), name="UNMASKED"))
        r, c = self.contrast_curve()
        cols = [
            fits.Column(name="RADIUS", format="D", unit="lambda/D", array=r),
            fits.Column(name="CONTRAST", format=f"{c.shape[0]}D", array=np.ascontiguousarray(c.T)),
        ]
        hdus.append(fits.BinTableHDU.from_columns(cols, name="CONTRAST"))
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            fits.HDUList(hdus).writeto(tmp, overwrite=True)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path


def read_fits(path) -> dict:
    """Read a file of :meth:`ScienceCamera.save_fits`.

    Returns
    -------
    dict
        ``psf`` (``(n_img, n_img)`` or ``(B, n_img, n_img)``), ``unmasked`` (or None),
        ``radius`` ``(n_r,)``, ``contrast`` ``(B, n_r)``, ``header`` (the primary header).
    """
    from astropy.io import fits

    with fits.open(path) as f:
        out = {
            "psf": np.array(f[0].data),
            "header": f[0].header.copy(),
            "unmasked": np.array(f["UNMASKED"].data) if "UNMASKED" in f else None,
        }
        t = f["CONTRAST"].data
        out["radius"] = np.array(t["RADIUS"])
        c = np.array(t["CONTRAST"])
        out["contrast"] = (c[:, None] if c.ndim == 1 else c).T
    return out


# ---------------------------------------------------------------------- references
def bench_limit(system, **camera_kwargs) -> ScienceCamera:
    """The bench limit: flat DM, no turbulence (nor vibration): the diffraction-limited image.

    The embedded simulator has no non-common-path aberrations, so this is one flat-wavefront
    frame through ``system``'s camera optics (deterministic: one frame is the whole exposure).
    """
    cam = ScienceCamera.for_system(system, **camera_kwargs)
    cam.add(torch.zeros((system.batch, system.n_px, system.n_px), dtype=system.dtype, device=system.device))
    return cam


def open_loop(system, frames: int, seed: int = 0, **camera_kwargs) -> ScienceCamera:
    """Open-loop exposure: the disturbance only (atmosphere, vibration), DM flat, ``frames`` frames.

    Resets ``system`` with ``seed`` (its state is lost) and images the residual of every
    ``step`` of a zero command.
    """
    cam = ScienceCamera.for_system(system, **camera_kwargs)
    o = system.reset(seed)
    zero = torch.zeros_like(o)
    with torch.no_grad():
        for _ in range(int(frames)):
            system.step(zero)
            cam.add(residual_opd(system))
    return cam
