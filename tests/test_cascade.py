"""Two-stage cascade: preset, on-disk cache, bit-identical replay, regeneration on change."""

import pytest
import torch

from po4ao.backends import make_plant
from po4ao.config import ConfigError
from po4ao.pipeline import PipelineError, check_pipeline
from po4ao.sim import cascade
from po4ao.sim.scenarios import CascadeConfig, get_scenario

SMALL = CascadeConfig(n_act=13, frame_rate_hz=250.0, n_modes=60, px_per_subap=2, replay_frames=120,
                      settle_frames=40)


def small(**kw):
    """tiny (8x8, 500 Hz) as the second stage behind a 13x13 first stage at 250 Hz."""
    import dataclasses

    return get_scenario("tiny").replace(cascade=dataclasses.replace(SMALL, **kw))


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PO4AO_CACHE", str(tmp_path))
    return tmp_path


def test_preset():
    s = get_scenario("ghost-cascade")
    assert s.cascade.n_act == 41 and s.cascade.n_modes == 900 and s.cascade.gain == 0.5
    assert s.cascade.delay_frames == 2
    assert s.loop.frame_rate_hz == 2 * s.cascade.frame_rate_hz == 2000.0
    assert s.dm.n_act == 24
    with pytest.raises(ConfigError, match="loop.frame_rate_hz"):
        get_scenario("ghost-cascade", ["loop.frame_rate_hz=350.0"])
    s2 = get_scenario("ghost-cascade", ["cascade.gain=0.4"])
    assert s2.cascade.gain == 0.4


def test_embedded_rejects_pyramid():
    with pytest.raises(PipelineError, match="wfs.kind"):
        make_plant(get_scenario("tiny", ["wfs.kind=pyramid"]), "embedded")


def test_replay_deterministic_and_cached(cache):
    sc = small()
    a = make_plant(sc, "embedded")
    path, _ = cascade.cache_path(sc, a.n_px)
    assert path.exists() and path.parent == cache / "cascade"
    mtime = path.stat().st_mtime_ns
    b = make_plant(sc, "embedded")  # from the cache
    assert path.stat().st_mtime_ns == mtime
    check_pipeline(a)
    for p in (a, b):
        p.reset(3)
    zero = torch.zeros((1,) + a.grid.shape)
    for _ in range(30):
        oa, ob = a.step(zero), b.step(zero)
        assert torch.equal(oa, ob)
    # the replayed disturbance is the cached file, bit for bit, and loops
    frames = torch.load(path, weights_only=True)["frames"]
    d = a.atmosphere
    assert torch.equal(d.phase(5 / d.frame_rate)[0], frames[5].float())
    assert torch.equal(d.phase(d.n_frames / d.frame_rate)[0], frames[0].float())
    # the first stage corrects: the second stage sees much less than the raw atmosphere
    raw = make_plant(get_scenario("tiny"), "embedded")
    raw.reset(0)
    a.reset(0)
    ol_raw = torch.stack([raw.step(zero) * 0 + raw.metrics()["open_loop_rms_nm"] for _ in range(20)]).mean()
    ol_cas = torch.stack([a.step(zero) * 0 + a.metrics()["open_loop_rms_nm"] for _ in range(20)]).mean()
    assert float(ol_cas) < 0.5 * float(ol_raw)


def test_cache_regenerated_on_change(cache):
    s1, s2 = small(), small(gain=0.3)
    p1 = make_plant(s1, "embedded")
    p2 = make_plant(s2, "embedded")
    f1, _ = cascade.cache_path(s1, p1.n_px)
    f2, _ = cascade.cache_path(s2, p2.n_px)
    assert f1 != f2 and f1.exists() and f2.exists()
    assert not torch.equal(p1.atmosphere.frames, p2.atmosphere.frames)
    # a stale file under the right name (parameters do not match) is rebuilt
    torch.save({"params_json": "{}", "frames": torch.zeros(3, 2, 2)}, f1)
    p3 = make_plant(s1, "embedded")
    assert torch.equal(p3.atmosphere.frames, p1.atmosphere.frames)


def test_oopao_second_stage():
    pytest.importorskip("OOPAO")
    p = make_plant(small(), "oopao")
    check_pipeline(p, n_steps=3)


def test_batched_second_stage():
    p = make_plant(small(), "embedded", batch=3, identical_batch=True)
    assert p.batch == 3
    check_pipeline(p, n_steps=3)
    p.reset(0)
    p.step(torch.zeros((3,) + p.grid.shape))
    ol = p.metrics()["open_loop_rms_nm"]
    assert torch.equal(ol, ol[:1].expand(3))  # the same replayed first-stage residual for every system
