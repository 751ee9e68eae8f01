"""The static figures read as a talk would need them (issue 29 item 5): plain log-axis labels,
a contrast figure whose curves and legend do not cover each other, PSF panels without empty margins."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.experiments import plots as ep


@pytest.fixture
def figs(monkeypatch, tmp_path):
    """The figure objects the plot functions make (drawn, saved, kept open)."""
    kept = []

    def save(fig, path):
        fig.savefig(path)
        kept.append(fig)
        return path

    monkeypatch.setattr(ep, "_save", save)
    yield kept
    import matplotlib.pyplot as plt

    for f in kept:
        plt.close(f)


def _labels(axis) -> list[str]:
    return [t.get_text() for t in axis.get_ticklabels() if t.get_text()]


def test_learning_curve_log_axis_reads_plain_numbers(figs, tmp_path):
    po = list(np.geomspace(60, 18, 30))
    ep.learning_curves([{"title": "t", "po4ao": po, "integrator": [40.0] * 30, "warmup": 5}], tmp_path / "a.png")
    ax = figs[0].axes[0]
    labels = _labels(ax.yaxis)
    assert {"20", "30", "50"} <= set(labels), labels
    assert not any("times" in s or "^" in s for s in labels), labels
    assert all(float(t).is_integer() for t in ax.get_xticks()), ax.get_xticks()  # whole episodes


def test_main_job_learning_curve_too(tmp_path):
    import matplotlib.pyplot as plt

    from po4ao import plots

    seen = {}
    real = plt.Figure.savefig

    def grab(self, *a, **k):
        seen["fig"] = self
        return real(self, *a, **k)

    plt.Figure.savefig = grab
    try:
        plots.learning_curve(list(np.geomspace(60, 18, 20)), [40.0] * 20, 3, tmp_path / "lc.png")
    finally:
        plt.Figure.savefig = real
    labels = _labels(seen["fig"].axes[-1].yaxis)
    assert "20" in labels and not any("times" in s for s in labels), labels


def _curves():
    r = np.linspace(0, 20, 60)
    out = []
    for d in range(3):
        for name, color, f in (("integrator (best gain)", "tab:blue", 3.0), ("PO4AO", "tab:red", 1.0)):
            out.append(
                {
                    "radius": r,
                    "contrast": f * (d + 1) * 1e-4 * np.exp(-r / 8),
                    "color": color,
                    "label": name,
                    "group": f"extra delay {d}",
                }
            )
    out.append({"radius": r, "contrast": 1e-6 * np.exp(-r / 8), "color": "0.5", "label": "flat DM, no turbulence"})
    out.append({"radius": r, "contrast": 3e-2 * np.exp(-r / 8), "color": "k", "ls": "--", "label": "open loop"})
    return out


def test_history_curves_log_axis_reads_plain_numbers(figs, tmp_path):
    # Fig. 9 (one curve per history length): the same plain labels as the learning curves
    curves = [{"label": "integrator (best gain)", "color": "tab:blue", "values": [310.0] * 50}]
    curves += [
        {"label": f"PO4AO k = {k}", "color": "tab:red", "values": list(np.geomspace(200, 90, 50))} for k in (4, 8)
    ]
    ep.history_curves(curves, tmp_path / "h.png", "history", 500, 10)
    labels = _labels(figs[0].axes[0].yaxis)
    assert {"100", "200", "300"} <= set(labels), labels
    assert not any("times" in s or "^" in s for s in labels), labels


def test_learning_curve_legend_is_outside_the_panels(figs, tmp_path):
    # the low-flux figure (Fig. 7): the warm-up's curve starts high, top left, where a legend inside would sit
    po = [1200.0 - 30 * i for i in range(10)] + [850.0] * 40
    floor = [{"label": "turbulence off, loop open", "values": [430.0] * 50, "color": "tab:green"}]
    ep.learning_curves(
        [{"title": "faint", "po4ao": po, "integrator": [1040.0] * 50, "warmup": 10}], tmp_path / "f.png", floor=floor
    )
    fig = figs[0]
    fig.canvas.draw()
    assert not fig.axes[0].get_legend() and len(fig.legends) == 1
    assert len(fig.legends[0].get_texts()) == 4  # integrator, PO4AO, the floor, end of warm-up
    assert not fig.legends[0].get_window_extent().overlaps(fig.axes[0].get_window_extent())


def test_contrast_figure_with_8_curves_small_multiples_legend_outside(figs, tmp_path):
    ep.contrast_curves(_curves(), tmp_path / "c.png", control_radius=11.5, title="contrast")
    fig = figs[0]
    axes = [a for a in fig.axes if a.get_visible()]
    assert len(axes) == 3 and [a.get_title() for a in axes] == [f"extra delay {d}" for d in range(3)]
    assert all(len(a.get_lines()) == 5 for a in axes)  # 2 controllers + 2 references + control radius
    fig.canvas.draw()
    leg = fig.legends[0].get_window_extent()
    for a in axes:
        assert not leg.overlaps(a.get_window_extent()), "the legend covers a panel"
    assert len(fig.legends[0].get_texts()) == 5  # one entry per kind, not per panel


def test_psf_grid_is_cropped_to_the_core_with_tight_margins(figs, tmp_path):
    yy, xx = np.mgrid[-75:75, -75:75]
    img = np.exp(-np.hypot(xx, yy) / 10.0) + 1e-7
    ep.psf_grid(
        [[img, img, img], [img, img, img]],
        ["integrator", "PO4AO"],
        ["0", "1", "2"],
        tmp_path / "p.png",
        sampling=3.0,
        control_radius=11.5,
        title="PSFs",
    )
    fig = figs[0]
    fig.canvas.draw()
    panels = [a for a in fig.axes if a.get_images()]
    assert len(panels) == 6
    assert panels[0].get_xlim() == pytest.approx((-1.25 * 11.5, 1.25 * 11.5))
    w, h = fig.bbox.width, fig.bbox.height
    boxes = [a.get_window_extent() for a in panels]
    x0, x1 = min(b.x0 for b in boxes), max(b.x1 for b in boxes)
    y0, y1 = min(b.y0 for b in boxes), max(b.y1 for b in boxes)
    assert (x1 - x0) / w > 0.7 and (y1 - y0) / h > 0.75, ((x1 - x0) / w, (y1 - y0) / h)
