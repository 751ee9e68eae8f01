"""Slow tier: the full-size ghost-like preset against theory and its documented operating point."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from po4ao.control.integrator import IntegratorController
from po4ao.loop import run_loop
from po4ao.sim import AOSystem, get_scenario
from po4ao.sim.atmosphere import von_karman_structure_function

pytestmark = pytest.mark.slow


def test_ghost_like_open_loop_variance_vs_theory():
    """8 m pupil, r0 = 15 cm, L0 = 30 m: piston-removed variance = ½ <D(|x - x'|)> over the pupil."""
    sc = get_scenario("ghost-like")
    s = AOSystem(sc, batch=8)
    pts = np.stack(np.nonzero(s.pupil), 1)[::3] * s.dx  # every third pupil pixel is plenty for the mean
    d = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    a = sc.atmosphere
    theory = 0.5 * von_karman_structure_function(d, a.r0_m, a.L0_m).mean() * (500 / (2 * math.pi)) ** 2
    var = []
    for seed in range(2):
        s.reset(seed)
        for t in (0.0, 0.5, 1.0):
            var.append(s.atmosphere.phase(t).double().numpy()[:, s.pupil].var(axis=1))
    assert np.concatenate(var).mean() == pytest.approx(theory, rel=0.15)


def test_ghost_like_two_frame_delay_integrator_operating_point():
    """The preset docstring: with 2 frames total delay the best-gain integrator leaves ~220 nm RMS."""
    sc = get_scenario("ghost-like", ["loop.extra_delay_frames=1"])
    assert sc.loop.total_delay == 2
    gains = [0.3, 0.45, 0.6, 0.75, 0.9]
    s = AOSystem(sc, batch=len(gains), identical_batch=True)
    res = run_loop(s, IntegratorController(torch.tensor(gains)), 1000)
    rms = res.residual_rms_nm[200:].double().pow(2).mean(0).sqrt().numpy()
    best = int(np.argmin(rms))
    assert 0 < best < len(gains) - 1, rms
    assert 180 < rms[best] < 260, rms
    ol = float(res.open_loop_rms_nm.double().pow(2).mean().sqrt())
    assert rms[best] < 0.25 * ol
