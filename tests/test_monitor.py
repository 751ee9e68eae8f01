"""The live monitor's server and data layer: read-only, safe binding, never blocked, tolerant of
an empty or half-written run directory.  (The page in a real browser: test_monitor_browser.py.)"""

from __future__ import annotations

import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")
pytest.importorskip("zarr")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _monitor_synth import write_run  # noqa: E402

from po4ao.monitor.data import JsonlTail, RunData  # noqa: E402
from po4ao.monitor.server import STATIC, MonitorError, check_bind, in_thread, is_loopback, make_app  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _get(url, headers=None, timeout=10):
    req = urllib.request.Request(url, headers=headers or {})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return r.status, dict(r.headers), r.read()


def _json(url, **kw):
    return json.loads(_get(url, **kw)[2])


@pytest.fixture
def synth(tmp_path):
    return write_run(tmp_path / "run", partial_line=True)


@pytest.fixture
def server(synth):
    url, stop = in_thread(synth)
    yield url, synth
    stop()


def _tree(path: Path) -> dict:
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(path.rglob("*"))}


# ---------------------------------------------------------------------- data layer
def test_jsonl_tail_keeps_partial_line_and_rereads_a_replaced_file(tmp_path):
    p = tmp_path / "metrics.jsonl"
    t = JsonlTail(p)
    assert not t.poll() and t.rows == []  # no file yet
    p.write_text('{"episode": 0}\n{"episode": 1, "ph')
    assert t.poll() and [r["episode"] for r in t.rows] == [0]
    with open(p, "a") as f:
        f.write('ase": "warmup"}\nnot json\n')
    assert t.poll() and t.rows[-1] == {"episode": 1, "phase": "warmup"} and t.bad_lines == 1
    assert not t.poll()
    p.write_text('{"episode": 7}\n')  # shorter: the run was written again
    assert t.poll() and [r["episode"] for r in t.rows] == [7]


@pytest.mark.parametrize("state", ["missing", "empty", "config-only", "partial-no-telemetry", "telemetry-index-only"])
def test_every_panel_answers_on_an_empty_or_partial_run_dir(tmp_path, state):
    run = tmp_path / "run"
    if state != "missing":
        run.mkdir()
    if state == "config-only":
        (run / "config.toml").write_text("[po4ao.rl]\nepisode_length = 60\n")
        (run / "metrics.jsonl").write_text("")
    if state == "partial-no-telemetry":
        write_run(run, episodes=3, telemetry=False, finished=False, partial_line=True)
    if state == "telemetry-index-only":
        from _monitor_synth import store

        store(run)
        (run / "metrics.jsonl").write_text('{"episode": 0, "phase": "war')
    d = RunData(run)
    for name in RunData.PANELS:
        out = d.panel(name)
        assert "error" not in out, (name, out)
        json.dumps(out, allow_nan=False)  # strict JSON: no NaN reaches the page
    assert d.panel("status")["exists"] is (state != "missing")
    assert d.panel("maps").get("available", False) is False


def test_panels_of_a_finished_synthetic_run(synth):
    d = RunData(synth)
    ep = d.panel("episodes")
    assert [r["episode"] for r in ep["rows"]] == list(range(8)) and ep["next"] == 8
    assert d.panel("episodes", since=6)["rows"][0]["episode"] == 6
    fr = d.panel("frames")
    assert fr["available"] and fr["next"] == 9 * 200 and len(fr["obs_sq"]) == len(fr["x"])
    assert d.panel("frames", since=fr["next"])["x"] == []
    assert d.panel("frames", since=10**6)["reset"]  # ahead of the store: start over
    mp = d.panel("maps")
    assert mp["available"] and mp["n"] == 8 and mp["residual"][0][0] is None  # outside the pupil: null
    md = d.panel("modes")
    assert md["available"] and "KL-like" in md["basis"] and set(md["series"]) == {"integrator", "po4ao"}
    psd = d.panel("psd")
    assert psd["available"] and psd["unit_hz"] and max(psd["f"]) == pytest.approx(175, rel=0.01)
    lat = d.panel("latency")
    assert lat["available"] and 150 < lat["p50_us"] < 600 and len(lat["late"]) == 8
    assert d.panel("camera") == {"available": False, "t_unix": d.panel("camera")["t_unix"]}
    assert d.panel("status")["finished"]


def test_a_basis_in_the_telemetry_meta_is_used(synth):
    import numpy as np

    from po4ao.telemetry import TelemetryStore

    n_valid = int(np.sum(json.loads((synth / "telemetry" / "index.json").read_text())["meta"]["mask"]))
    np.save(synth / "telemetry" / "basis.npy", np.linalg.qr(np.random.default_rng(0).standard_normal((n_valid, 5)))[0])
    TelemetryStore(synth, meta={"basis": "basis.npy"})
    d = RunData(synth)
    md = d.panel("modes")
    assert md["modes"] == 5 and md["basis"] == "the run's KL modes"
    assert d.panel("psd")["modes"] == "modes 1-2 of the run's basis"


def test_camera_files_are_shown(synth):
    """A science-camera exposure (po4ao.sim.camera's FITS file) in the run directory: PSF and contrast."""
    pytest.importorskip("astropy")
    import numpy as np
    import torch

    from po4ao.sim.camera import ScienceCamera

    yy, xx = np.mgrid[0:32, 0:32] - 15.5
    cam = ScienceCamera(np.hypot(xx, yy) < 15, 1650.0, coronagraph="lyot")
    cam.add(torch.zeros((1, 32, 32), dtype=torch.float64))
    cam.save_fits(synth / "psf_po4ao.fits", controller="po4ao", episodes=(3, 8))
    cam = RunData(synth).panel("camera")
    assert cam["available"], cam
    im = cam["images"][0]
    assert im["name"] == "po4ao" and im["episodes"] == [3, 8] and len(im["contrast"]) == len(im["radius"]) > 3
    assert max(len(im["log10_psf"]), len(im["log10_psf"][0])) <= 192


def test_a_failing_panel_is_an_error_answer_and_the_cache_shares_reads(synth, monkeypatch):
    d = RunData(synth, ttl_s=30)
    monkeypatch.setattr(RunData, "p_maps", lambda self: 1 / 0)
    assert d.panel("maps")["error"].startswith("ZeroDivisionError")
    assert "error" not in d.panel("episodes")
    before = d.reads
    for _ in range(20):  # twenty browsers within the TTL: one read
        d.panel("status")
    assert d.reads == before + 1


# ---------------------------------------------------------------------- server
def test_only_get_routes_and_every_write_method_is_refused(server):
    url, run = server
    app = make_app(run)
    for r in app.app.routes:
        assert not (getattr(r, "methods", None) or set()) - {"GET", "HEAD"}, r
    before = _tree(run)
    for path in ("", "api/status", "api/episodes", "static/monitor.js", "healthz", "api/nope"):
        for method in ("POST", "PUT", "PATCH", "DELETE"):
            req = urllib.request.Request(url + path, data=b"{}", method=method)
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(req, timeout=10)
            assert e.value.code == 405, (method, path)
    for name in RunData.PANELS:  # reading every panel leaves the run directory as it was
        _json(url + f"api/{name}")
    assert _tree(run) == before


def test_page_and_assets_are_served_by_the_package_no_cdn(server):
    url, _ = server
    status, headers, body = _get(url)
    html = body.decode()
    assert status == 200 and "http://" not in html and "https://" not in html
    assert "default-src 'self'" in headers["content-security-policy"]
    for asset in (
        "static/vendor/uPlot.iife.min.js",
        "static/vendor/uPlot.min.css",
        "static/monitor.js",
        "static/monitor.css",
    ):
        assert asset in html and _get(url + asset)[0] == 200
    assert (STATIC / "vendor" / "uPlot.LICENSE").read_text().startswith("The MIT License")
    js = (STATIC / "monitor.js").read_text()
    assert "http://" not in js and "https://" not in js and "POST" not in js


def test_loopback_server_refuses_a_foreign_host_header(server):
    url, _ = server
    port = int(url.rsplit(":", 1)[1].strip("/"))
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", "/api/status", headers={"Host": "attacker.example:80"})
    assert c.getresponse().status == 403  # DNS rebinding
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", "/api/status", headers={"Host": f"localhost:{port}"})
    assert c.getresponse().status == 200


def test_bind_rule_off_loopback_needs_a_token():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1") and not is_loopback("0.0.0.0")
    check_bind("127.0.0.1", None)
    with pytest.raises(MonitorError, match="needs a token"):
        check_bind("0.0.0.0", None)
    with pytest.raises(MonitorError, match="16 characters"):
        check_bind("0.0.0.0", "short")
    check_bind("0.0.0.0", "x" * 20)


def test_token_is_required_on_every_request_and_sets_a_cookie(synth):
    token = "t" * 24
    url, stop = in_thread(synth, host="0.0.0.0", token=token)
    try:
        base = url.split("?")[0].replace("0.0.0.0", "127.0.0.1")
        assert url.endswith(f"?token={token}")
        for path in ("", "api/status", "static/monitor.js"):
            with pytest.raises(urllib.error.HTTPError) as e:
                _get(base + path)
            assert e.value.code == 401
        with pytest.raises(urllib.error.HTTPError):
            _get(base + "api/status?token=" + "u" * 24)
        status, headers, _ = _get(base + f"?token={token}")
        assert status == 200 and "HttpOnly" in headers["set-cookie"] and "SameSite=Strict" in headers["set-cookie"]
        cookie = headers["set-cookie"].split(";")[0]
        assert _get(base + "static/monitor.js", headers={"Cookie": cookie})[0] == 200
        assert _get(base + "api/status", headers={"Authorization": f"Bearer {token}"})[0] == 200
        # off loopback, any Host header is fine (the token is the check)
        assert _get(base.replace("127.0.0.1", "localhost") + f"api/status?token={token}")[0] == 200
    finally:
        stop()


def _cli(*args, timeout=20):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    return subprocess.Popen(
        [sys.executable, "-m", "po4ao.monitor", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_cli_refuses_another_interface_without_token_and_prints_the_token(synth):
    p = _cli(str(synth), "--host", "0.0.0.0", "--no-token", "--port", "0")
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "needs a token" in err
    p = _cli(str(synth), "--host", "0.0.0.0", "--port", "0")
    try:
        line = p.stdout.readline()
        assert "?token=" in line, line
        url = line.split(" at ", 1)[1].strip().replace("0.0.0.0", "127.0.0.1")
        token = url.split("token=")[1]
        assert len(token) >= 16
        with pytest.raises(urllib.error.HTTPError):
            _get(url.split("?")[0] + "api/status")
        assert _json(url.split("?")[0] + f"api/status?token={token}")["exists"]
    finally:
        p.terminate()
        p.wait(10)
    p = _cli(str(synth), "--port", "0")  # loopback: no token, and the URL says 127.0.0.1
    try:
        line = p.stdout.readline()
        assert "http://127.0.0.1:" in line and "token" not in line
    finally:
        p.terminate()
        p.wait(10)


def test_a_stalled_client_blocks_neither_other_clients_nor_a_slow_panel_the_rest(synth, monkeypatch):
    slow_started = threading.Event()

    def slow_psd(self):
        slow_started.set()
        time.sleep(4)
        return {"available": False}

    monkeypatch.setattr(RunData, "p_psd", slow_psd)
    url, stop = in_thread(synth)
    port = int(url.rsplit(":", 1)[1].strip("/"))
    stalled = []
    try:
        # a dead browser: a connection that sends half a request and then nothing
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"GET /api/frames HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        stalled.append(s)
        # a slow browser: asks for the biggest answer and never reads it
        for _ in range(3):
            s = socket.create_connection(("127.0.0.1", port))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
            s.sendall(b"GET /api/frames HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            stalled.append(s)
        # a slow panel, computing in a worker thread
        t = threading.Thread(target=lambda: _get(url + "api/psd", timeout=20), daemon=True)
        t.start()
        assert slow_started.wait(10)
        t0 = time.monotonic()
        for name in ("status", "episodes", "maps", "latency"):
            assert "error" not in _json(url + f"api/{name}", timeout=5)
        assert _get(url, timeout=5)[0] == 200
        assert time.monotonic() - t0 < 3.5  # served while the panel sleeps 4 s and the sockets stall
    finally:
        for s in stalled:
            s.close()
        stop()


def test_run_monitor_flag_is_parsed():
    from po4ao.cli import build_parser

    a = build_parser().parse_args(["run", "--preset", "tiny", "--monitor", "--monitor-port", "0"])
    assert a.monitor and a.monitor_port == 0 and a.monitor_host == "127.0.0.1"
    m = build_parser().parse_args(["monitor", "RUN", "--host", "0.0.0.0", "--port", "9000"])
    assert m.run_dir == "RUN" and m.port == 9000 and m.token is None


def test_a_server_on_a_run_dir_that_does_not_exist_yet_answers_every_panel(tmp_path):
    run = tmp_path / "not-yet"
    url, stop = in_thread(run)
    try:
        for name in RunData.PANELS:
            j = _json(url + f"api/{name}")
            assert "error" not in j, (name, j)
        assert _json(url + "api/status")["exists"] is False
        run.mkdir()
        write_run(run, episodes=3, finished=False)
        time.sleep(0.5)  # past the cache's TTL
        assert len(_json(url + "api/episodes?since=0")["rows"]) == 3
        with pytest.raises(urllib.error.HTTPError) as e:
            _get(url + "api/episodes?since=abc")
        assert e.value.code == 400
        assert not run.joinpath("monitor").exists() and "lock" not in " ".join(p.name for p in run.iterdir())
    finally:
        stop()


def test_the_page_ships_as_package_data():
    import fnmatch
    import tomllib

    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["po4ao"]
    for f in STATIC.rglob("*"):
        if f.is_file():
            rel = f.relative_to(ROOT / "src" / "po4ao").as_posix()
            assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} is not package data"


def test_an_unchanged_run_is_computed_once_a_changed_one_again(synth):
    d = RunData(synth, ttl_s=0.05)
    d.panel("modes")
    n = d.reads
    time.sleep(1.1)  # past the heavy panel's interval: the files are unchanged, the answer is reused
    d.panel("modes")
    assert d.reads == n
    with open(synth / "metrics.jsonl", "a") as f:
        f.write("\n")
    d.panel("modes")
    assert d.reads == n + 1


def test_a_raising_panel_answers_an_error_over_http_and_the_server_goes_on(synth, monkeypatch):
    monkeypatch.setattr(RunData, "p_maps", lambda self: {}["no such key"])
    url, stop = in_thread(synth)
    try:
        j = _json(url + "api/maps")
        assert j["error"].startswith("KeyError")
        assert "error" not in _json(url + "api/status") and _get(url)[0] == 200
    finally:
        stop()
