"""make_plant: two-stage cascade as a disturbance (preset, cache, bit-identical replay), plugin backends."""

import importlib.metadata
import sys
import textwrap

import pytest
import torch

from po4ao.backends import make_plant
from po4ao.config import ConfigError
from po4ao.pipeline import PipelineError
from po4ao.pipeline_check import check_pipeline
from po4ao.sim import cascade
from po4ao.sim.scenarios import CascadeConfig, get_scenario

SMALL = CascadeConfig(
    n_act=13, frame_rate_hz=250.0, n_modes=60, px_per_subap=2, replay_frames=120, settle_frames=40, mode="replay"
)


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
    d = p.disturbance  # on the OOPAO pupil grid, on the CPU, one system
    assert isinstance(d, cascade.ReplayDisturbance)
    assert d.frames.shape[1:] == (p.n_px, p.n_px) and d.frames.device.type == "cpu" and d.batch == 1


def test_batched_second_stage():
    p = make_plant(small(), "embedded", batch=3, identical_batch=True)
    assert p.batch == 3
    check_pipeline(p, n_steps=3)
    p.reset(0)
    p.step(torch.zeros((3,) + p.grid.shape))
    ol = p.metrics()["open_loop_rms_nm"]
    # the same replayed first-stage residual for every system: equal to float32 rounding (the batched
    # reduction's summation order depends on the row on some CPUs: 1.5e-5 nm of 194.5 on an AMD EPYC VM)
    torch.testing.assert_close(ol, ol[:1].expand(3), rtol=1e-6, atol=0.0)


# --------------------------------------------------------------------------- plugins
PLUGIN = """
import torch

from po4ao.geometry import ActuatorGrid, circular_actuator_mask


class TinyPlant:
    \"\"\"Minimal pipeline (a DM seen one frame later, o = -v); records the keywords make_plant passed.\"\"\"

    def __init__(self, scenario, batch=1, disturbance=None):  # no device=, no identical_batch=
        self.kwargs = {"batch": batch, "disturbance": disturbance}
        self.batch = batch
        self.disturbance = disturbance
        self.grid = ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(scenario.dm.n_act)))

    def reset(self, seed=0):
        return torch.zeros((self.batch,) + self.grid.shape)

    def step(self, command):
        return -command.clamp(-1.0, 1.0) * self.grid.mask


class GridPlant(TinyPlant):
    @staticmethod
    def pupil_px(scenario):
        return 10


def anything(scenario, **kwargs):
    p = TinyPlant(scenario, batch=kwargs["batch"], disturbance=kwargs["disturbance"])
    p.kwargs = kwargs
    return p


NOT_CALLABLE = 3
"""


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    name = "po4ao_test_plugin_backend"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    return name


def test_plugin_module_factory_gets_only_the_keywords_it_accepts(plugin):
    p = make_plant(get_scenario("tiny"), f"{plugin}:TinyPlant", batch=2, device="cpu", identical_batch=True)
    assert type(p).__name__ == "TinyPlant" and type(p).__module__ == plugin
    assert p.kwargs == {"batch": 2, "disturbance": None}
    check_pipeline(p)
    q = make_plant(get_scenario("tiny"), f"{plugin}:anything", batch=3, device="cpu", identical_batch=True)
    assert q.kwargs == {"batch": 3, "device": "cpu", "identical_batch": True, "disturbance": None}


def test_plugin_receives_the_cascade_disturbance(plugin):
    sc = small()
    p = make_plant(sc, f"{plugin}:TinyPlant", batch=2)
    d = p.disturbance
    n_px = (sc.dm.n_act - 1) * sc.wfs.px_per_subap  # default grid
    assert isinstance(d, cascade.ReplayDisturbance) and d.batch == 2
    assert d.phase(0.0).shape == (2, n_px, n_px)
    # the same replayed frames as the embedded simulator's
    emb = make_plant(sc, "embedded")
    assert torch.equal(d.frames, emb.atmosphere.frames)
    # a factory may name its own pupil grid
    g = make_plant(sc, f"{plugin}:GridPlant")
    assert g.disturbance.frames.shape[1:] == (10, 10)


def test_plugin_entry_point(plugin, monkeypatch):
    ep = importlib.metadata.EntryPoint(name="tinyplug", value=f"{plugin}:TinyPlant", group="po4ao.backends")
    real = importlib.metadata.entry_points

    def fake(**kw):
        return [ep] if kw.get("group") == "po4ao.backends" else real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    p = make_plant(get_scenario("tiny"), "tinyplug", batch=2)
    assert type(p).__name__ == "TinyPlant" and p.batch == 2
    with pytest.raises(ValueError, match="tinyplug"):  # the known names include entry points
        make_plant(get_scenario("tiny"), "no-such-backend")


def test_unknown_backend_lists_the_known_ones():
    with pytest.raises(ValueError, match="backend") as e:
        make_plant(get_scenario("tiny"), "nope")
    assert "'nope'" in str(e.value) and "embedded" in str(e.value) and "oopao" in str(e.value)


def test_plugin_import_failures_name_the_module(plugin):
    with pytest.raises(RuntimeError, match="po4ao_no_such_module_xyz"):
        make_plant(get_scenario("tiny"), "po4ao_no_such_module_xyz:Factory")
    with pytest.raises(RuntimeError, match=f"{plugin}.*Missing"):
        make_plant(get_scenario("tiny"), f"{plugin}:Missing")
    with pytest.raises(RuntimeError, match="not callable"):
        make_plant(get_scenario("tiny"), f"{plugin}:NOT_CALLABLE")


# --------------------------------------------------------------------------- live first stage
def test_live_cascade_is_seeded_reproducible_and_never_loops(cache):
    sc = small(mode="live")
    p = make_plant(sc, "embedded")
    d = p.atmosphere
    assert isinstance(d, cascade.LiveCascade)
    assert list((cache / "cascade").glob("stage1cal-*.pt"))  # the first stage's calibration is cached

    def run(plant, seed, n):
        plant.reset(seed)
        zero = torch.zeros((1,) + plant.grid.shape)
        out = []
        for _ in range(n):
            plant.step(zero)
            out.append(plant.metrics()["open_loop_rms_nm"].clone())
        return torch.cat(out)

    a, b = run(p, 5, 300), run(make_plant(sc, "embedded"), 5, 300)
    assert torch.equal(a, b)  # same seed, same first-stage turbulence and noise
    c = run(p, 6, 300)
    assert not torch.allclose(a, c)  # another seed, other turbulence (the replay gives the same for all)
    # the replayed sequence loops after replay_frames (120 ticks); the live one does not
    rep = make_plant(small(), "embedded")
    r = run(rep, 5, 300)
    assert torch.equal(r[:60], r[120:180])
    assert not torch.allclose(a[:60], a[120:180])
    # both are the same physics: a first-stage residual of similar size
    assert float(a.mean()) == pytest.approx(float(r.mean()), rel=0.35)


def test_live_cascade_state_round_trip_and_batches(cache):
    sc = small(mode="live")
    p = make_plant(sc, "embedded", batch=2)
    p.reset(3)
    zero = torch.zeros((2,) + p.grid.shape)
    for _ in range(50):
        p.step(zero)
    state = p.get_state()
    ref = [p.step(zero).clone() for _ in range(40)]
    q = make_plant(sc, "embedded", batch=2)
    q.set_state(state)
    assert all(torch.equal(x, q.step(zero)) for x in ref)
    ol = p.metrics()["open_loop_rms_nm"]
    assert not torch.equal(ol[0], ol[1])  # one first stage per system
    same = make_plant(sc, "embedded", batch=3, identical_batch=True)
    same.reset(0)
    same.step(torch.zeros((3,) + same.grid.shape))
    ol = same.metrics()["open_loop_rms_nm"]
    assert torch.equal(ol, ol[:1].expand(3))  # gain scans: one first stage for all
    with pytest.raises(RuntimeError, match="forward"):
        same.atmosphere.phase(0.0)


def test_cascade_mode_is_validated():
    from po4ao.config import ConfigError

    with pytest.raises(ConfigError, match="cascade.mode"):
        get_scenario("ghost-cascade", ["cascade.mode=loop"])
    assert get_scenario("ghost-cascade").cascade.mode == "live"
