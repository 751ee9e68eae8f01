// po4ao monitor page: polls the server's JSON panels (GET only) and draws them.
// Plots: uPlot (vendored). Maps: drawn by hand on canvases (the actuator grid).
"use strict";
(function () {
  const PERIOD_MS = 1000;          // every panel, every second (the server computes the heavy ones at most 1/s)
  const SLOW_EVERY = 1;            // the modal, PSD, latency and camera panels: every SLOW_EVERY periods
  const RED = "#d62728", BLUE = "#1f77b4", GREY = "#888", GREEN = "#2ca02c", ORANGE = "#ff7f0e";
  const qs = new URLSearchParams(location.search);
  const token = qs.get("token");
  const state = { episodes: [], integrator: null, warmup: null, epNext: 0,
                  fx: [], fy: [], fguard: [], fNext: 0, fBounds: [], tick: 0, status: null };
  // what the browser test reads
  const mon = window.po4aoMonitor = { ticks: 0, episodes: 0, frames: 0, drawn: {}, errors: [] };

  function url(path, params) {
    const u = new URL(path, location.href);
    for (const [k, v] of Object.entries(params || {})) u.searchParams.set(k, v);
    if (token) u.searchParams.set("token", token);
    return u;
  }
  async function get(panel, params) {
    const r = await fetch(url("api/" + panel, params), { cache: "no-store" });
    const j = await r.json();
    if (!r.ok && !j.error) j.error = "HTTP " + r.status;
    return j;
  }
  function setErr(id, msg) {
    const el = document.querySelector("#" + id + " .err");
    if (el) el.textContent = msg ? "⚠ " + msg : "";
  }
  const fmt = (v, d = 3) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toPrecision(d);

  // ------------------------------------------------------------------ uPlot helpers
  const plots = {};
  function width(id) { return Math.max(300, document.getElementById(id).clientWidth - 4); }
  function vline(xfn, color) {  // a dashed vertical line at x = xfn(u) (null: none)
    return u => {
      const xv = xfn(u);
      if (xv === null || xv === undefined) return;
      const x = u.valToPos(xv, "x", true), ctx = u.ctx;
      ctx.save(); ctx.strokeStyle = color; ctx.setLineDash([6, 4]); ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
      ctx.restore();
    };
  }
  function plot(id, opts, data) {
    const el = document.getElementById(id);
    if (!plots[id]) {
      opts.width = width(id);
      opts.legend = Object.assign({ live: false }, opts.legend || {});  // labels only: no "--" values
      opts.height = opts.height || 230;
      plots[id] = new uPlot(opts, data, el);
    } else {
      plots[id].setData(data);
    }
    mon.drawn[id] = true;
    return plots[id];
  }
  window.addEventListener("resize", () => {
    for (const [id, p] of Object.entries(plots)) p.setSize({ width: width(id), height: p.height });
  });
  const logY = { distr: 3 };
  const INT_INCRS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000];  // whole episodes on x
  const axis = (label, extra) => Object.assign({ label: label, labelSize: 18, size: 52 }, extra || {});
  // plain tick labels on log axes: 0.02, 0.05, 0.1 (not 2e-2)
  const logVals = (u, vals) => vals.map(v => v === null ? "" : (Math.abs(v) >= 1e4 || Math.abs(v) < 1e-3)
    ? v.toExponential(0) : String(+v.toPrecision(2)));

  // ------------------------------------------------------------------ colour maps
  function diverging(t) {  // t in [-1, 1]: blue - white - red
    t = Math.max(-1, Math.min(1, t));
    const a = Math.abs(t);
    const c = t < 0 ? [33, 102, 172] : [178, 24, 43];
    return c.map(ch => Math.round(255 + (ch - 255) * a));
  }
  const INF = [[0, 0, 4], [40, 11, 84], [101, 21, 110], [159, 42, 99], [212, 72, 66], [245, 125, 21],
               [250, 193, 39], [252, 255, 164]];
  function inferno(t) {
    t = Math.max(0, Math.min(1, t)) * (INF.length - 1);
    const i = Math.min(INF.length - 2, Math.floor(t)), f = t - i;
    return INF[i].map((c, k) => Math.round(c + (INF[i + 1][k] - c) * f));
  }
  // draw a 2-D array (rows of numbers / null) on a canvas; null = outside the pupil (grey)
  function drawMap(canvas, grid, cmap, lo, hi) {
    const n = grid.length, m = grid[0].length, ctx = canvas.getContext("2d");
    const img = ctx.createImageData(m, n);
    for (let i = 0; i < n; i++) for (let j = 0; j < m; j++) {
      const v = grid[n - 1 - i][j], k = 4 * (i * m + j);  // row 0 at the bottom (origin lower)
      const c = (v === null) ? [225, 225, 225] : cmap(cmap === diverging ? v / hi : (v - lo) / (hi - lo || 1));
      img.data[k] = c[0]; img.data[k + 1] = c[1]; img.data[k + 2] = c[2]; img.data[k + 3] = 255;
    }
    const off = document.createElement("canvas");
    off.width = m; off.height = n; off.getContext("2d").putImageData(img, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.drawImage(off, 0, 0, canvas.width, canvas.height);
  }
  const absMax = g => { let a = 0; for (const r of g) for (const v of r) if (v !== null) a = Math.max(a, Math.abs(v)); return a || 1; };

  // ------------------------------------------------------------------ panels
  function showStatus(s) {
    state.status = s;
    const el = document.getElementById("status");
    if (s.error) { el.textContent = "status: " + s.error; return; }
    if (!s.exists) { el.innerHTML = "<span class='stale'>waiting</span> for " + s.run_dir + " to appear"; return; }
    const age = s.last_row_unix ? (Date.now() / 1000 - s.last_row_unix) : null;
    const what = s.finished ? "<span class='done'>finished</span> (replay)"
      : (age !== null && age > 120 ? "<span class='stale'>no new episode for " + Math.round(age) + " s</span>"
         : "<span class='live'>running</span>");
    const last = state.episodes[state.episodes.length - 1] || {};
    const pv = (last.policy_version !== undefined && last.policy_version !== null) ? last.policy_version : "–";
    const trips = state.episodes.filter(r => r.guard_tripped).length;
    el.innerHTML = what + " · " + s.run_dir + " · " + (s.scenario || "?") + "/" + (s.preset || "?") +
      " · episode " + Math.max(state.episodes.length, s.episodes_done) + (s.episodes_planned ? " of " + ((s.warmup_episodes || 0) + s.episodes_planned) : "") +
      " · phase " + (last.phase || "–") + " · policy v" + pv + " · guard trips " + trips +
      (s.telemetry ? " · telemetry " + s.telemetry_frames + " frames" : " · no telemetry") +
      (s.finished && s.summary ? " · ratio " + fmt(s.summary.ratio) + " (‖o‖², PO4AO/integrator)" : "");
  }

  function showEpisodes(j) {
    if (j.error) { setErr("p-learning", j.error); return; }
    setErr("p-learning", "");
    if (j.next < state.epNext) { state.episodes = []; }  // the run was started again
    const have = new Set(state.episodes.map(r => r.episode));
    for (const r of j.rows) { if (have.has(r.episode)) state.episodes = state.episodes.filter(q => q.episode !== r.episode); state.episodes.push(r); }
    state.episodes.sort((a, b) => a.episode - b.episode);
    state.epNext = j.next; state.integrator = j.integrator; state.warmup = j.warmup_episodes;
    mon.episodes = state.episodes.length;
    const n = Math.max(state.episodes.length, (j.integrator.cum_obs_sq || []).length);
    const x = [], po = [], integ = [];
    const byEp = new Map(state.episodes.map(r => [r.episode, r]));
    for (let i = 0; i < n; i++) {
      x.push(i + 1);
      const r = byEp.get(i);
      po.push(r && r.cum_obs_sq > 0 ? r.cum_obs_sq : null);
      const v = (j.integrator.cum_obs_sq || [])[i];
      integ.push(v > 0 ? v : null);
    }
    if (!n) return;
    plot("plot-learning", {
      scales: { x: { time: false }, y: logY },
      axes: [axis("episode", { incrs: INT_INCRS }), axis("Σ‖o‖² per episode", { values: logVals, size: 60 })],
      series: [{ label: "episode" },
               { label: "integrator (best gain" + (j.integrator.gain ? " " + j.integrator.gain : "") + ")", stroke: BLUE, width: 2 },
               { label: "PO4AO", stroke: RED, width: 2 }],
      hooks: { draw: [vline(() => state.warmup ? state.warmup + 0.5 : null, GREY)] },
      height: 250,
    }, [x, integ, po]);
    showTraining();
    showGuard();
  }

  function showFrames(j) {
    if (j.error) { setErr("p-frames", j.error); return; }
    setErr("p-frames", "");
    if (!j.available) { setErr("p-frames", "no telemetry in this run (po4ao run --telemetry); per-episode means are in the learning curve"); return; }
    if (j.reset) { state.fx = []; state.fy = []; state.fguard = []; }
    state.fx.push(...j.x); state.fy.push(...j.obs_sq.map(v => v > 0 ? v : null));
    state.fguard.push(...j.guard);
    const keep = 6000;
    if (state.fx.length > keep) { const d = state.fx.length - keep; state.fx.splice(0, d); state.fy.splice(0, d); state.fguard.splice(0, d); }
    state.fNext = j.next; state.fBounds = j.episodes;
    mon.frames = state.fNext;
    if (!state.fx.length) return;
    plot("plot-frames", {
      scales: { x: { time: false }, y: logY },
      axes: [axis("frame"), axis("‖o‖²", { values: logVals, size: 60 })],
      series: [{ label: "frame" }, { label: "‖o_t‖² (mean over systems)", stroke: "#444", width: 1 }],
      hooks: { draw: [u => {  // episode boundaries and guard-controlled frames
        const ctx = u.ctx, top = u.bbox.top, h = u.bbox.height;
        ctx.save();
        const last = state.fx[state.fx.length - 1];
        ctx.fillStyle = "rgba(31,119,180,0.12)";  // the integrator holding a bench's loop between episodes
        state.fBounds.forEach((b, i) => {
          if (b.phase !== "bridge") return;
          const end = i + 1 < state.fBounds.length ? state.fBounds[i + 1].first : last;
          if (end < state.fx[0]) return;
          const x0 = u.valToPos(Math.max(b.first, state.fx[0]), "x", true), x1 = u.valToPos(end, "x", true);
          ctx.fillRect(x0, top, Math.max(1, x1 - x0), h);
        });
        for (const b of state.fBounds) {
          if (b.first < state.fx[0]) continue;
          const x = u.valToPos(b.first, "x", true);
          ctx.strokeStyle = b.phase === "warmup" ? "#bbb" : "#f3b0b0"; ctx.lineWidth = 1;
          ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + h); ctx.stroke();
        }
        ctx.fillStyle = "rgba(255,127,14,0.25)";
        for (let i = 0; i < state.fx.length; i++) if (state.fguard[i]) {
          const x0 = u.valToPos(state.fx[i], "x", true);
          ctx.fillRect(x0, top, Math.max(1, u.bbox.width / state.fx.length), h);
        }
        ctx.restore();
      }] },
      height: 200,
    }, [state.fx, state.fy]);
  }

  function showMaps(j) {
    if (j.error) { setErr("p-maps", j.error); return; }
    setErr("p-maps", "");
    if (!j.available) { setErr("p-maps", "no telemetry frames yet"); return; }
    const a = absMax(j.residual);
    drawMap(document.getElementById("map-residual"), j.residual, diverging, -a, a);
    document.getElementById("cap-residual").textContent = "residual o (±" + fmt(a, 2) + ")";
    mon.drawn["map-residual"] = true;
    if (j.command) {
      const c = absMax(j.command);
      drawMap(document.getElementById("map-command"), j.command, diverging, -c, c);
      document.getElementById("cap-command").textContent = "DM " + j.command_field + " (±" + fmt(c, 2) + ")";
      mon.drawn["map-command"] = true;
    }
    document.getElementById("maps-where").textContent = "(episode " + j.episode + " " + j.phase + ", frame " + j.frame + ")";
  }

  function showModes(j) {
    if (j.error) { setErr("p-modes", j.error); return; }
    if (!j.available) { setErr("p-modes", j.why || "no telemetry"); return; }
    setErr("p-modes", "");
    document.getElementById("modes-basis").textContent = "(" + j.basis + ")";
    const x = [], it = j.series.integrator || [], po = j.series.po4ao || [];
    for (let i = 0; i < j.modes; i++) x.push(i + 1);
    const pos = a => x.map((_, i) => (a[i] > 0 ? a[i] : null));
    plot("plot-modes", {
      scales: { x: { time: false }, y: logY },
      axes: [axis("mode"), axis("variance", { values: logVals, size: 60 })],
      series: [{ label: "mode" },
               { label: j.reference + " (" + (j.integrator_frames || 0) + " frames)", stroke: BLUE, width: 1.5 },
               { label: "PO4AO (" + (j.po4ao_frames || 0) + " frames)", stroke: RED, width: 1.5 }],
    }, [x, pos(it), pos(po)]);
  }

  function showPsd(j) {
    if (j.error) { setErr("p-psd", j.error); return; }
    if (!j.available) { setErr("p-psd", j.why || "no telemetry"); return; }
    setErr("p-psd", "");
    document.getElementById("psd-modes").textContent = "(" + j.modes + ")";
    const keep = j.f.map(v => v > 0);
    const f = j.f.filter((_, i) => keep[i]);
    const s = (c, m) => (j.series[c] ? j.series[c][m].filter((_, i) => keep[i]).map(v => v > 0 ? v : null) : f.map(() => null));
    plot("plot-psd", {
      scales: { x: { time: false, distr: 3 }, y: logY },
      axes: [axis(j.unit_hz ? "frequency (Hz)" : "frequency (1/frame)", { values: logVals }),
             axis("PSD (units²/Hz)", { values: logVals, size: 60 })],
      series: [{ label: "f" },
               { label: "integrator tip", stroke: BLUE, width: 1.5 },
               { label: "integrator tilt", stroke: BLUE, width: 1, dash: [5, 3] },
               { label: "PO4AO tip", stroke: RED, width: 1.5 },
               { label: "PO4AO tilt", stroke: RED, width: 1, dash: [5, 3] }],
    }, [f, s("integrator", "tip"), s("integrator", "tilt"), s("po4ao", "tip"), s("po4ao", "tilt")]);
  }

  function showLatency(j) {
    if (j.error) { setErr("p-latency", j.error); return; }
    setErr("p-latency", j.available ? "" : "no per-frame latency (run with --latency and --telemetry)");
    if (j.available) {
      const mids = j.counts.map((_, i) => (j.edges_us[i] + j.edges_us[i + 1]) / 2);
      document.getElementById("latency-where").textContent = "(episode " + j.episode + ", " + j.frames + " frames: p50 " +
        fmt(j.p50_us) + " µs, p99 " + fmt(j.p99_us) + " µs, p99.9 " + fmt(j.p999_us) + " µs" +
        (j.frame_us ? ", frame " + fmt(j.frame_us) + " µs, " + j.over_frame + " over a frame" : "") + ")";
      plot("plot-latency", {
        scales: { x: { time: false } },
        axes: [axis("measurement → command (µs)"), axis("frames")],
        series: [{ label: "µs" }, { label: "frames", stroke: "#555", fill: "rgba(90,90,90,0.35)",
                                   paths: uPlot.paths.bars({ size: [0.95, 100] }), points: { show: false } }],
        hooks: { draw: [vline(() => j.frame_us, RED)] },
        height: 170,
      }, [mids, j.counts]);
    }
    if (j.late && j.late.length) {
      plot("plot-late", {
        scales: { x: { time: false } },
        axes: [axis("episode", { incrs: INT_INCRS }), axis("frames")],
        series: [{ label: "episode" },
                 { label: "late frames", stroke: ORANGE, fill: "rgba(255,127,14,0.3)", paths: uPlot.paths.bars({ size: [0.6, 40] }), points: { show: false } },
                 { label: "dropped frames", stroke: RED, width: 2 }],
        height: 130,
      }, [j.late.map(r => r.episode + 1), j.late.map(r => r.late), j.late.map(r => r.dropped)]);
    }
  }

  function showTraining() {
    const rows = state.episodes;
    if (!rows.length) return;
    const x = rows.map(r => r.episode + 1);
    const tr = rows.map(r => (r.train_s === undefined ? null : r.train_s));
    const bud = rows.map(r => (r.episode_period_s === undefined ? null : r.episode_period_s));
    const pv = rows.map(r => (r.policy_version === undefined || r.policy_version === null ? null : r.policy_version));
    plot("plot-training", {
      scales: { x: { time: false }, v: { auto: true } },
      axes: [axis("episode", { incrs: INT_INCRS }), axis("seconds"), { scale: "v", side: 1, label: "policy version", labelSize: 18, size: 44, grid: { show: false }, incrs: INT_INCRS }],
      series: [{ label: "episode" },
               { label: "training round (s)", stroke: GREEN, width: 2 },
               { label: "episode budget (s)", stroke: GREY, width: 1.5, dash: [6, 4] },
               { label: "policy version", scale: "v", stroke: "#9467bd", width: 1, paths: uPlot.paths.stepped({ align: 1 }) }],
      height: 200,
    }, [x, tr, bud, pv]);
  }

  function showGuard() {
    const trips = state.episodes.filter(r => r.guard_tripped || r.guard_trip_frames);
    const el = document.getElementById("guard-list");
    if (!trips.length) { el.textContent = "no guard trip in " + state.episodes.length + " episodes"; return; }
    el.innerHTML = "<table><tr><th>episode</th><th>phase</th><th>trip frames</th><th>late trip</th><th>policy</th></tr>" +
      trips.map(r => "<tr><td>" + (r.episode + 1) + "</td><td>" + r.phase + "</td><td>" + (r.guard_trip_frames ?? "–") +
        "</td><td>" + (r.guard_late_trip ? "yes" : "") + "</td><td>v" + (r.policy_version ?? "–") + "</td></tr>").join("") + "</table>";
  }

  function showCamera(j) {
    const sec = document.getElementById("p-camera");
    if (j.error) { sec.hidden = false; setErr("p-camera", j.error); return; }
    if (!j.available) { sec.hidden = true; return; }
    sec.hidden = false; setErr("p-camera", "");
    const box = document.getElementById("camera-psfs");
    box.innerHTML = "";
    const colors = [BLUE, RED, GREEN, ORANGE];
    j.images.forEach((im, k) => {
      const fig = document.createElement("figure"), c = document.createElement("canvas");
      c.width = 200; c.height = 200; fig.appendChild(c);
      const cap = document.createElement("figcaption"); cap.textContent = im.name + " (" + im.file + ")"; fig.appendChild(cap);
      box.appendChild(fig);
      let lo = Infinity, hi = -Infinity;
      for (const r of im.log10_psf) for (const v of r) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
      drawMap(c, im.log10_psf, inferno, Math.max(lo, hi - 6), hi);
    });
    const r0 = j.images[0].radius;
    plot("plot-contrast", {
      scales: { x: { time: false }, y: logY },
      axes: [axis("separation (λ/D)"), axis("contrast", { values: logVals, size: 60 })],
      series: [{ label: "λ/D" }].concat(j.images.map((im, k) => ({ label: im.name, stroke: colors[k % 4], width: 1.5 }))),
      height: 220,
    }, [r0].concat(j.images.map(im => im.contrast.map(v => v > 0 ? v : null))));
    mon.drawn["camera"] = true;
  }

  // ------------------------------------------------------------------ the loop
  async function safely(fn) {
    try { await fn(); } catch (e) { mon.errors.push(String(e) + (e && e.stack ? " @ " + e.stack.split("\n")[1] : "")); }
  }
  // two independent loops: a slow panel (eigenvectors, Welch) never holds up the learning curve
  async function tick() {
    await Promise.all([
      safely(async () => showEpisodes(await get("episodes", { since: state.epNext }))),
      safely(async () => showFrames(await get("frames", { since: state.fNext }))),
      safely(async () => showMaps(await get("maps"))),
    ]);
    try {
      showStatus(await get("status"));
    } catch (e) {  // the monitor process is gone (the run ended) or unreachable: say so, keep trying
      document.getElementById("status").innerHTML = "<span class='stale'>monitor unreachable</span> (" +
        String(e).slice(0, 80) + "); retrying";
    }
    mon.ticks += 1;
    setTimeout(tick, finished() ? PERIOD_MS * 5 : PERIOD_MS);  // a finished run (replay) changes no more
  }
  async function slowTick() {
    await Promise.all([
      safely(async () => showModes(await get("modes"))),
      safely(async () => showPsd(await get("psd"))),
      safely(async () => showLatency(await get("latency"))),
      safely(async () => showCamera(await get("camera"))),
    ]);
    mon.slowTicks = (mon.slowTicks || 0) + 1;
    setTimeout(slowTick, finished() ? PERIOD_MS * 5 : PERIOD_MS * SLOW_EVERY);
  }
  const finished = () => state.status && state.status.finished;
  tick();
  slowTick();
})();
