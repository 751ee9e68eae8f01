"""The monitor's chunk cache (po4ao.monitor.chunks.ChunkCache): the same answers as an uncached read, live."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("zarr")

from _monitor_synth import N_ACT, frames, store, write_run  # noqa: E402

import po4ao.monitor.chunks as chunks  # noqa: E402
import po4ao.monitor.data as data  # noqa: E402
from po4ao.monitor.data import ChunkCache, RunData  # noqa: E402
from po4ao.telemetry.store import TelemetryReader  # noqa: E402


def _chunk_data(rng, n: int, ep: int) -> dict:
    d = frames(rng, n, 1.0)
    d["policy_version"] = np.full(n, ep, "i4")
    d["guard"] = (rng.random(n) < 0.1).astype("i1")
    d["residual_rms_nm"] = rng.random((n, 1)).astype("f4")
    return d


def _begin(st, ep: int, capacity: int, chunk: int, phase: str = "po4ao"):
    fields = ["obs", "command", "obs_sq", "latency_ns", "t_ns", "policy_version", "guard", "residual_rms_nm"]
    return st.begin_episode(ep, phase, capacity=capacity, batch=1, n_act=N_ACT, fields=fields, chunk_frames=chunk)


def _same(a, b):
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a, b)  # NaN == NaN here: the fill of a dropped chunk


def _strip(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "t_unix"}


def test_cache_reads_equal_the_store_reads_as_frames_arrive(tmp_path):
    """Every field, ranges across chunk edges, a partly committed chunk that fills later, a chunk the
    writer dropped (committed as fill, no file), and a new chunk: each read equals TelemetryReader.read."""
    rng = np.random.default_rng(1)
    st = store(tmp_path)
    w = _begin(st, 0, capacity=250, chunk=40)
    tel, cache = TelemetryReader(tmp_path), ChunkCache()
    ranges = [(0, None), (0, 1), (39, 41), (5, 117), (70, 71), (0, 10_000), (200, 10), (-5, 3)]

    def check():
        tel.refresh()
        e = tel.episodes()[0]
        for field in e["fields"]:
            for lo, hi in ranges:
                _same(cache.read(tel, e, field, lo, hi), tel.read(e, field, lo, hi))
            f = e["frames"]
            if f:
                _same(cache.read(tel, e, field, f - 1, f), tel.read(e, field, f - 1, f))  # the newest frame

    check()  # nothing committed yet
    for n in (25, 30, 7, 18):  # commits that end inside chunks: the partial chunk is read again when it grows
        w.write(_chunk_data(rng, n, 0))
        check()
    w.entry["frames"] += 40  # a chunk the writer dropped: committed, never written (fill values)
    st.commit()
    check()
    w.write(_chunk_data(rng, 50, 0))  # a new chunk after it
    check()
    assert cache.direct > 0 and cache.hits > 0  # the files were decoded directly, and reused


def test_a_layout_zarr_must_read_and_a_bad_chunk_file_fall_back_to_zarr(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    st = store(tmp_path)
    w = _begin(st, 0, capacity=200, chunk=50)
    w.write(_chunk_data(rng, 120, 0))
    tel = TelemetryReader(tmp_path)
    e = tel.episodes()[0]
    with monkeypatch.context() as m:
        m.setattr(chunks, "_direct_layout", lambda meta, d: False)
        cache = ChunkCache()
        for field in e["fields"]:
            _same(cache.read(tel, e, field, 10, 110), tel.read(e, field, 10, 110))
        assert cache.direct == 0
    cache = ChunkCache()
    (tmp_path / "telemetry" / e["group"] / "obs" / "c" / "1" / "0" / "0" / "0").write_bytes(b"short")
    with pytest.raises(Exception):  # noqa: B017 - zarr cannot read it either (its own error): the panel says so
        tel.read(e, "obs", 0, 120)
    with pytest.raises(Exception):  # noqa: B017
        cache.read(tel, e, "obs", 0, 120)
    _same(cache.read(tel, e, "obs", 0, 50), tel.read(e, "obs", 0, 50))  # the good chunk still reads


def test_the_cache_stays_within_its_bound(tmp_path):
    rng = np.random.default_rng(3)
    st = store(tmp_path)
    w = _begin(st, 0, capacity=400, chunk=20)
    w.write(_chunk_data(rng, 400, 0))
    tel = TelemetryReader(tmp_path)
    e = tel.episodes()[0]
    one = 20 * N_ACT * N_ACT * 4  # bytes of an obs chunk
    cache = ChunkCache(max_bytes=3 * one)
    for lo in range(0, 400, 20):
        _same(cache.read(tel, e, "obs", 0, lo + 20), tel.read(e, "obs", 0, lo + 20))
        assert cache.bytes <= 3 * one
    assert len(cache._chunks) == 3


def test_a_run_written_again_is_not_answered_from_the_old_run(tmp_path):
    """The same group name (ep000000) after --overwrite: another t_start_unix, so other cache entries."""
    rng = np.random.default_rng(4)
    d = RunData(tmp_path / "run", ttl_s=0)
    st = store(tmp_path / "run")
    w = _begin(st, 0, capacity=100, chunk=50)
    w.write(_chunk_data(rng, 100, 0))
    first = d.panel("maps")["residual"]
    import shutil

    shutil.rmtree(tmp_path / "run" / "telemetry")
    st = store(tmp_path / "run")
    w = _begin(st, 0, capacity=100, chunk=50)
    w.write(_chunk_data(rng, 100, 0))
    tel = TelemetryReader(tmp_path / "run")
    e = tel.episodes()[0]
    second = d.panel("maps")["residual"]
    assert second != first
    mask = np.asarray(tel.meta["mask"], bool)
    want = np.where(mask, tel.read(e, "obs", 99, 100)[0, 0], np.nan)
    assert second == data._arr(want, 4)


def _uncached(monkeypatch):
    monkeypatch.setattr(
        ChunkCache, "read", lambda self, tel, e, field, start=0, stop=None: tel.read(e, field, start, stop)
    )
    monkeypatch.setattr(ChunkCache, "tail", lambda self, tel, field, n, phases=None: tel.tail(field, n, phases=phases))


def test_every_panel_answers_as_without_the_cache_while_the_run_writes(tmp_path, monkeypatch):
    """A synthetic run plus a live episode growing chunk by chunk: each panel's answer (JSON) through the
    cache equals the answer of reads straight from the store, and the new frames appear in it."""
    run = write_run(tmp_path / "run", episodes=6, frames_per_ep=150, finished=False)
    st = store(run)
    w = _begin(st, 6, capacity=400, chunk=64)
    rng = np.random.default_rng(5)
    cached = RunData(run, ttl_s=0)
    cached.HEAVY = {}  # every answer computed afresh (no 1 s floor for modes and psd)
    cursor, seen = 0, []
    for n in (0, 64, 30, 100, 120):
        if n:
            w.write(_chunk_data(rng, n, 6))
        got = {p: _strip(json.loads(cached.panel_json(p))) for p in ("status", "frames", "maps", "modes", "psd")}
        got["latency"] = _strip(json.loads(cached.panel_json("latency")))
        inc = _strip(json.loads(cached.panel_json("frames", since=cursor)))
        with monkeypatch.context() as m:
            _uncached(m)
            plain = RunData(run, ttl_s=0)
            plain.HEAVY = {}
            for p, answer in got.items():
                assert answer == _strip(json.loads(plain.panel_json(p))), p
            assert inc == _strip(json.loads(plain.panel_json("frames", since=cursor)))
        assert all("error" not in a for a in got.values())
        cursor = inc["next"]
        seen.append((got["frames"]["next"], got["maps"]["episode"], got["maps"]["frame"]))
    assert seen[-1] == (7 * 150 + 314, 6, 313)  # 6 episodes + the integrator reference + the live one
    assert [s[0] for s in seen] == [1050, 1114, 1144, 1244, 1364]
    assert cached.chunks.hits > 0


def test_the_index_is_read_again_only_when_replaced(tmp_path, monkeypatch):
    run = write_run(tmp_path / "run", episodes=3, frames_per_ep=60, finished=False)
    d = RunData(run, ttl_s=0)
    tel = d.telemetry()
    calls = []
    orig = type(tel).refresh
    monkeypatch.setattr(type(tel), "refresh", lambda self: calls.append(1) or orig(self))
    for _ in range(5):
        d.telemetry()
    assert calls == []
    st = store(run)
    w = _begin(st, 3, capacity=50, chunk=25)
    w.write(_chunk_data(np.random.default_rng(6), 25, 3))
    assert d.telemetry().episodes()[-1]["frames"] == 25 and len(calls) == 1
