"""The live monitor in a real browser: headless Chromium (the distribution's) driven by Selenium.

A short run (``po4ao run --preset tiny ... --monitor``) serves its monitor; the page must show
new episodes arriving in the learning curve, draw the maps, and log no console error.  Then the
finished run is replayed by ``python -m po4ao.monitor RUN`` (``po4ao monitor RUN`` without the torch import).  Screenshots go to ``tmp_path``, or to
``$PO4AO_MONITOR_SCREENSHOTS`` (e.g. ``docs/figures``) when set: ``monitor-live.png`` and
``monitor-replay.png``.

The frame-level telemetry is the run's own (``po4ao run --telemetry``); with ``RECORDER = False``
:class:`tests._monitor_synth.TelemetryFeeder` writes synthetic telemetry for each episode row instead.

Skipped when Chromium, chromedriver or selenium is missing -- except under CI (``$CI`` set),
where ``scripts/setup.sh`` installs them (extra ``browser``), so there it fails instead.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

RECORDER = True  # the run records its own telemetry (`po4ao run --telemetry`); False: a synthetic feeder writes it

CHROMIUM = next(
    (
        p
        for p in ("/usr/bin/chromium", shutil.which("chromium") or "", shutil.which("chromium-browser") or "")
        if p and os.path.exists(p)
    ),
    None,
)
CHROMEDRIVER = next(
    (p for p in ("/usr/bin/chromedriver", shutil.which("chromedriver") or "") if p and os.path.exists(p)), None
)


def _need(what: str, ok: bool):
    if not ok:
        msg = f"{what} is not installed (PO4AO_EXTRAS=...,browser bash scripts/setup.sh installs it)"
        if os.environ.get("CI"):
            pytest.fail(msg + " -- under CI the browser test must run")
        pytest.skip(msg)


@pytest.fixture(scope="module")
def browser():
    _need("chromium", CHROMIUM is not None)
    _need("chromedriver (chromium-driver)", CHROMEDRIVER is not None)
    try:
        from selenium import webdriver
    except ImportError:
        _need("selenium (the browser extra)", False)
    for mod in ("starlette", "uvicorn", "zarr"):
        try:
            __import__(mod)
        except ImportError:
            _need(f"{mod} (the monitor/telemetry extras)", False)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1900",
        "--hide-scrollbars",
        "--force-device-scale-factor=1",
        "--no-first-run",
        "--disable-extensions",
    ):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _start(cmd, url_pattern=r"(http://127\.0\.0\.1:\d+/\S*)"):
    """Start ``cmd``; a thread collects its output lines; returns (process, lines, url event holder)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, found = [], {}
    ev = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            m = re.search(url_pattern, line)
            if m and "url" not in found:
                found["url"] = m.group(1)
                ev.set()
        ev.set()

    threading.Thread(target=read, daemon=True).start()
    return proc, lines, found, ev


def _wait(driver, js: str, timeout: float, what: str, output=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = driver.execute_script(js)
        if v:
            return v
        time.sleep(0.2)
    state = driver.execute_script(
        "const m = window.po4aoMonitor; m.errors = m.errors.slice(-3); return JSON.stringify(m)"
    )
    tail = "".join((output or [])[-25:])
    raise AssertionError(
        f"timed out after {timeout:.0f} s waiting for {what}; page state: {state}\nthe command's last lines:\n{tail}"
    )


NONBLANK = """
const c = document.querySelector(arguments[0]);
if (!c) return false;
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
const seen = new Set();
for (let i = 0; i < d.length; i += 16) { seen.add(d[i] * 65536 + d[i + 1] * 256 + d[i + 2]); if (seen.size > 3) return true; }
return false;
"""


def _severe(driver) -> list:
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def _screenshot(driver, name: str, tmp_path: Path) -> Path:
    out = Path(os.environ.get("PO4AO_MONITOR_SCREENSHOTS") or tmp_path)
    out = out if out.is_absolute() else ROOT / out
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    h = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1400, min(max(int(h) + 20, 900), 2600))
    driver.save_screenshot(str(path))
    try:  # palette PNG: the docs' screenshots stay small
        from PIL import Image

        Image.open(path).convert("RGB").quantize(colors=128).save(path, optimize=True)
    except Exception:
        pass
    return path


def test_monitor_in_chromium_live_then_replay(browser, tmp_path):
    t_start = time.monotonic()
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "po4ao",
        "run",
        "--preset",
        "tiny",
        "--out",
        str(run),
        "--episodes",
        "8",
        "--heldout-frames",
        "0",
        "--set",
        "integrator.gain=1.5",
        "--realtime",
        "250",
        "--latency",
        "--monitor",
        "--monitor-port",
        "0",
    ]
    if RECORDER:
        cmd.append("--telemetry")
    proc, lines, found, ev = _start(cmd)
    feeder = None
    if not RECORDER:
        from _monitor_synth import TelemetryFeeder

        feeder = TelemetryFeeder(run, frames_per_ep=60)
        feeder.start()
    try:
        assert ev.wait(30) and "url" in found, "po4ao run --monitor printed no URL:\n" + "".join(lines)
        browser.get(found["url"])
        n0 = _wait(
            browser,
            "const m = window.po4aoMonitor; return m && m.episodes >= 1 && m.episodes",
            40,
            "the first episodes in the learning curve",
            lines,
        )
        n1 = _wait(
            browser,
            f"const m = window.po4aoMonitor; return m.episodes > {n0} && m.episodes",
            40,
            "new episodes arriving in the learning curve",
            lines,
        )
        assert n1 > n0
        _wait(
            browser,
            "const d = window.po4aoMonitor.drawn; return d['map-residual'] && d['map-command'] && "
            "d['plot-learning'] && d['plot-frames']",
            20,
            "the maps and plots",
            lines,
        )
        for sel in ("#map-residual", "#map-command", "#plot-learning canvas"):
            assert browser.execute_script(NONBLANK, sel), f"{sel} is blank"
        assert proc.poll() is None or n1 >= 2, "the run ended before the page saw it live"
        assert not _severe(browser), _severe(browser)
        t_soft = time.monotonic()  # the screenshot a little later, PO4AO's episodes under way (not required)
        while (
            time.monotonic() - t_soft < 12
            and proc.poll() is None
            and not browser.execute_script(
                "const m = window.po4aoMonitor; return m.episodes >= 6 && m.drawn['plot-modes'] && "
                "m.drawn['plot-latency']"
            )
        ):
            time.sleep(0.3)
        _screenshot(browser, "monitor-live.png", tmp_path)
        late = _severe(browser)
        refused = bool(late) and all("ERR_CONNECTION_REFUSED" in e["message"] for e in late)
        if refused:  # the run is ending: it stops its monitor just before it exits, and the polls find the port closed
            proc.wait(60)
        assert not late or (refused and proc.poll() is not None), late
        assert not browser.execute_script("return window.po4aoMonitor.errors"), browser.execute_script(
            "return window.po4aoMonitor.errors"
        )
        t_live = time.monotonic() - t_start
        browser.get("about:blank")  # the run's monitor stops with the run: no polling of a closed port
        assert proc.wait(60) == 0, "".join(lines[-30:])
        t_run = time.monotonic() - t_start
    finally:
        if proc.poll() is None:
            proc.kill()
        if feeder is not None:
            feeder.stop.set()
            feeder.join(5)
    assert feeder is None or feeder.error is None, feeder.error
    # the finished run, replayed by `po4ao monitor`
    mon, mlines, mfound, mev = _start(
        [sys.executable, "-m", "po4ao.monitor", str(run), "--port", "0"]
    )  # = po4ao monitor
    try:
        assert mev.wait(20) and "url" in mfound, "".join(mlines)
        browser.get_log("browser")  # drained: what follows is the replay's
        browser.get(mfound["url"])
        _wait(browser, "return document.querySelector('#status .done') !== null", 20, "the run shown as finished")
        _wait(
            browser,
            "const d = window.po4aoMonitor.drawn; return d['plot-learning'] && d['map-residual'] && "
            "d['plot-modes'] && d['plot-psd'] && d['plot-latency'] && d['plot-training']",
            20,
            "every panel drawn in the replay",
        )
        eps = browser.execute_script("return window.po4aoMonitor.episodes")
        assert eps == len((run / "metrics.jsonl").read_text().splitlines())
        assert not browser.execute_script("return window.po4aoMonitor.errors"), "the page caught errors"
        _screenshot(browser, "monitor-replay.png", tmp_path)
        assert not _severe(browser), _severe(browser)
    finally:
        mon.terminate()
        mon.wait(10)
    print(
        f"browser test: live page checked at {t_live:.1f} s, run ended at {t_run:.1f} s, "
        f"replay checked at {time.monotonic() - t_start:.1f} s"
    )
