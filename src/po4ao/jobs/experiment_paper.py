"""The paper's statements for each of its experiments, as data (:data:`PAPER`).

Read by the experiments' plans (:mod:`po4ao.jobs.experiment`) and by their reports
(:mod:`po4ao.jobs.experiment_report`), which therefore need not import each other.
"""

from __future__ import annotations

__all__ = ["PAPER"]

PAPER = {
    "delay": {
        "section": "Experiments, subsection \"Time delay experiment\" (sec:delay), Figs. 4-6",
        "quotes": [
            ("ratio", "Converged PO4AO provides around a factor of 3 improvement in reconstructed wavefront "
                      "variance for all delays.", 3.0),
            ("frames_to_beat_integrator", "For time delays, PO4AO outperforms the integrator after the warm-up "
                                          "of 20 episodes (10k frames), and the performance converges at around 80 "
                                          "episodes (40k frames).", 10000),
            ("contrast_gain", "We observe a factor of 1.5 - 3 improvement in contrast (depending on angular "
                              "separation and time delay).", [1.5, 3.0]),
            ("exposure", "the long exposure (~8 sec) science camera images of the integrator and converged PO4AO "
                         "after the first 80 episodes", 8.0),
        ]},
    "flux": {
        "section": "Experiments, subsection \"Low flux experiment\", Figs. 7-8",
        "quotes": [
            ("snr", "we set the light source such that the flux was around 6000 camera counts/frame, while the "
                    "detector noise was around 3000 camera counts/frame(S/N ≈ 2)", 2.0),
            ("episodes", "we fixed the additional control delay to 1 frame, resulting in a typical overall delay "
                         "of slightly over two frames, and ran the algorithm for 140 episodes, including the "
                         "warm-up", 140),
            ("floor", "The cumulative loss here is dominated by photon and sensor noise; hence, we plotted the "
                      "cumulative reward when turbulence is not played. It represents the absolute lower limit for "
                      "the performance.", None),
            ("dark_hole", "PO4AO considerably reduces the photon flux inside the control radius.", None),
        ]},
    "history": {
        "section": "Experiments, subsection \"Vibration reduction and effect of MDP formulation\" (sec:horizon), "
                   "Figs. 9-10",
        "quotes": [
            ("wind", "this test was run with a slower simulated wind profile (effective wind speed 26 m/s ...)", 26.0),
            ("trend", "As a general trend, the PO4AO corrections performance improves with the number of history "
                      "frames considered.", None),
            ("line", "The spike is equally strong for the integrator, and PO4AO with four history frames, but the "
                     "PO4AO with 128 history frames dampens the spike. Also, PO4AO with 32 and 64 could dampen the "
                     "spike to some extent but not all the way as the PO4AO with 128 history frames.", None),
        ]},
    "misregistration": {
        "section": "Experiments, subsection \"Misregistration experiment\", Fig. 11",
        "quotes": [
            ("schedule", "The whole experiment lasts 320 episodes. The first 80 episodes are run with no "
                         "misregistration. [...] The DM actuator spacing is 300 µm, meaning that 120 µm corresponds "
                         "to a 40% shift.", [40, 80, 120]),
            ("stability", "PO4AO is able to obtain stability and performance with dynamic misregistration while "
                          "the integrator gets unstable.", None),
            ("recalibrated", "PO4AO Also outperforms the re-calibrated integrator by a large margin.", None),
            ("spike", "we observed PO4AO some instability when we first moved the mirror (see the spike around "
                      "episode (76)), but PO4AO automatically recovered from this.", None),
        ]},
}
"""The paper's statements for each experiment (quoted from the .tex, TeX markup rendered), keyed to our column."""
