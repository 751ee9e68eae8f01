"""The telemetry store's layout: committed frames only, resume, eviction, clear errors."""

import json

import numpy as np
import pytest

pytest.importorskip("zarr")

from po4ao.telemetry import TelemetryError, TelemetryReader, TelemetryStore  # noqa: E402


def _chunk(rng, n, b=1, m=6):
    return {
        "obs": rng.standard_normal((n, b, m, m)).astype("f4"),
        "obs_sq": rng.random((n, b)).astype("f4"),
        "t_ns": np.arange(n, dtype="i8"),
        "policy_version": np.full(n, 3, "i4"),
    }


def test_reader_sees_committed_frames_only_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    st = TelemetryStore(tmp_path, meta={"n_act": 6})
    w = st.begin_episode(
        0,
        "warmup",
        capacity=250,
        batch=1,
        n_act=6,
        fields=["obs", "obs_sq", "t_ns", "policy_version"],
        chunk_frames=100,
    )
    c1 = _chunk(rng, 100)
    w.write(c1)
    r = TelemetryReader(tmp_path)
    assert r.exists and r.meta["n_act"] == 6
    assert r.read(0, "obs").shape == (100, 1, 6, 6)
    np.testing.assert_array_equal(r.read(0, "obs"), c1["obs"])
    c2 = _chunk(rng, 50)
    w.write(c2, commit=False)  # written, not committed: invisible
    r.refresh()
    assert r.read(0, "obs_sq").shape == (100, 1)
    st.commit()
    assert r.refresh()
    np.testing.assert_array_equal(r.read(0, "obs_sq")[100:], c2["obs_sq"])
    w.close(complete=True)
    assert r.refresh() and r.episodes()[0]["complete"]
    np.testing.assert_array_equal(r.tail("t_ns", 120), np.r_[np.arange(30, 100), np.arange(50)])
    with pytest.raises(TelemetryError, match="no field 'action'"):
        r.read(0, "action")
    with pytest.raises(TelemetryError, match="capacity"):
        w.write(_chunk(rng, 101))


def test_resumed_episode_supersedes_and_eviction_drops_files(tmp_path):
    rng = np.random.default_rng(1)
    st = TelemetryStore(tmp_path)
    st.begin_episode(4, "po4ao", 100, 1, 6, ["obs"]).write({"obs": _chunk(rng, 30)["obs"]})
    st = TelemetryStore(tmp_path)  # the resumed run's store: appends
    w = st.begin_episode(4, "po4ao", 100, 1, 6, ["obs"])
    assert w.entry["group"] == "ep000004.r1"
    w.write({"obs": _chunk(rng, 100)["obs"]})
    r = TelemetryReader(tmp_path)
    assert [e["group"] for e in r.episodes()] == ["ep000004.r1"]
    assert len(r.episodes(superseded=True)) == 2
    st.evict("ep000004")
    assert not (tmp_path / "telemetry" / "ep000004").exists()
    assert json.loads((tmp_path / "telemetry" / "index.json").read_text())["evicted"][0]["frames"] == 30


def test_bad_index_names_the_file(tmp_path):
    (tmp_path / "telemetry").mkdir()
    (tmp_path / "telemetry" / "index.json").write_text("{not json")
    with pytest.raises(TelemetryError, match="index.json"):
        TelemetryReader(tmp_path)
    assert not TelemetryReader(tmp_path / "nothing").exists
