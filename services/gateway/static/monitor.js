// Latency monitor page: polls /api/metrics once a second and plots it on plain canvases.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const HISTORY = 180;
  const CHAIN_COLORS = { acquired: "#7cc7ff", delivered: "#f5b342", processed: "#2fd3c3", used: "#3ddc84" };
  const hist = { t: [], chain: {}, bscan: { p50: [], p95: [], p99: [] }, camera: { p50: [], p95: [], p99: [] } };
  const mon = (window.gwMonitor = { polls: 0, last: null });

  function canvas2d(id) {
    const cv = $(id), dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(cv.clientWidth * dpr)), h = Math.max(1, Math.round(cv.clientHeight * dpr));
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    const c = cv.getContext("2d");
    c.setTransform(dpr, 0, 0, dpr, 0, 0);
    c.clearRect(0, 0, w, h);
    return { c, w: w / dpr, h: h / dpr };
  }

  function drawChainBars(chain, bottleneck) {
    const { c, w, h } = canvas2d("chain-bars");
    const max = Math.max(12, ...chain.map((e) => e.hz || 0)) * 1.1;
    const left = 200, right = 70, rowH = (h - 24) / chain.length;
    c.font = "13px system-ui, sans-serif";
    chain.forEach((e, i) => {
      const y = 8 + i * rowH, bh = Math.min(26, rowH * 0.62);
      c.fillStyle = "#9fb3c8"; c.textBaseline = "middle";
      c.fillText(e.label, 6, y + bh / 2);
      c.fillStyle = "#17212d"; c.fillRect(left, y, w - left - right, bh);
      const bw = ((e.hz || 0) / max) * (w - left - right);
      c.fillStyle = e.stage === bottleneck ? "#ff4d4d" : CHAIN_COLORS[e.stage] || "#2fd3c3";
      c.fillRect(left, y, bw, bh);
      c.fillStyle = "#dbe4ee"; c.font = "600 13px ui-monospace, monospace";
      c.fillText(e.hz === null ? "n/a" : `${e.hz.toFixed(1)} Hz`, w - right + 6, y + bh / 2);
      c.font = "13px system-ui, sans-serif";
    });
    const x11 = left + (11 / max) * (w - left - right);   // the paper's figure
    c.strokeStyle = "#ff7a59"; c.setLineDash([5, 4]); c.lineWidth = 1.5;
    c.beginPath(); c.moveTo(x11, 2); c.lineTo(x11, h - 16); c.stroke(); c.setLineDash([]);
    c.fillStyle = "#ff7a59"; c.font = "11px system-ui, sans-serif"; c.textBaseline = "alphabetic";
    c.fillText("paper: 11 Hz", x11 + 4, h - 4);
  }

  function drawSeries(id, series, colors, unit) {
    const { c, w, h } = canvas2d(id);
    const padL = 46, padB = 18, padT = 8, padR = 8;
    let max = 0;
    for (const s of Object.values(series)) for (const v of s) if (v !== null && v > max) max = v;
    max = max > 0 ? max * 1.15 : 1;
    c.strokeStyle = "#1b2633"; c.lineWidth = 1; c.fillStyle = "#7d8ea3"; c.font = "11px ui-monospace, monospace";
    for (let k = 0; k <= 4; k++) {
      const y = padT + ((h - padT - padB) * k) / 4, val = max * (1 - k / 4);
      c.beginPath(); c.moveTo(padL, y); c.lineTo(w - padR, y); c.stroke();
      c.fillText(val >= 100 ? val.toFixed(0) : val.toFixed(1), 4, y + 4);
    }
    c.fillText(`-${HISTORY}s`, padL, h - 4);
    c.fillText(unit, w - padR - 24, h - 4);
    for (const [name, s] of Object.entries(series)) {
      c.strokeStyle = colors[name]; c.lineWidth = 2; c.beginPath();
      let open = false;
      s.forEach((v, i) => {
        if (v === null) { open = false; return; }
        const x = padL + ((w - padL - padR) * (i + HISTORY - s.length)) / (HISTORY - 1);
        const y = padT + (h - padT - padB) * (1 - v / max);
        if (open) c.lineTo(x, y); else { c.moveTo(x, y); open = true; }
      });
      c.stroke();
    }
  }

  const ms = (s) => (s === null || s === undefined ? "—" : (s * 1e3).toFixed(1));
  function push(arr, v) { arr.push(v); if (arr.length > HISTORY) arr.shift(); }

  function statRow(id, s) {
    $(id).innerHTML = ["p50_s", "p95_s", "p99_s"].map((k) =>
      `<div><div class="lbl">${k.slice(0, 3)}</div><div class="big">${ms(s[k])}<span class="muted" style="font-size:13px"> ms</span></div></div>`).join("") +
      `<div><div class="lbl">samples</div><div class="big">${s.n}</div></div>`;
  }

  function td(text, cls) { const e = document.createElement("td"); e.textContent = text; if (cls) e.className = cls; return e; }
  const rates = (o) => Object.entries(o).map(([k, v]) => `${k} ${v.toFixed(1)}`).join(", ") || "—";

  function render(m) {
    $("win").textContent = m.window_s;
    const chain = m.chain;
    drawChainBars(chain, m.bottleneck);
    const b = chain.find((e) => e.stage === m.bottleneck);
    $("bottleneck").innerHTML = b ? `Bottleneck: <span class="bottleneck">${b.label}</span> (${b.hz.toFixed(1)} Hz)` : "No bottleneck along the B-scan chain (every link keeps ≥ 80% of its input).";
    $("chain-note").textContent = "sources: " + chain.map((e) => `${e.stage} ← ${e.source}`).join(" · ");
    push(hist.t, m.t);
    for (const e of chain) { hist.chain[e.stage] = hist.chain[e.stage] || []; push(hist.chain[e.stage], e.hz); }
    drawSeries("chain-plot", hist.chain, CHAIN_COLORS, "Hz");
    $("chain-legend").innerHTML = chain.map((e) => `<span><i style="background:${CHAIN_COLORS[e.stage]}"></i>${e.label}</span>`).join("");
    const cols = { p50: "#2fd3c3", p95: "#f5b342", p99: "#ff4d4d" };
    for (const [key, path, plot, row] of [["bscan", "bscan_to_command", "e2e-bscan-plot", "e2e-bscan"], ["camera", "camera_to_scan", "e2e-camera-plot", "e2e-camera"]]) {
      const s = m.e2e[path];
      statRow(row, s);
      for (const q of ["p50", "p95", "p99"]) push(hist[key][q], s[q + "_s"] === null ? null : s[q + "_s"] * 1e3);
      drawSeries(plot, hist[key], cols, "ms");
    }
    const tb = $("topics").querySelector("tbody");
    tb.replaceChildren(...Object.entries(m.topics).map(([tid, t]) => {
      const tr = document.createElement("tr");
      tr.append(td(tid), td(rates(t.publishers)), td(rates(t.subscribers)),
        td(t.gateway_hz === null ? "—" : t.gateway_hz.toFixed(1), "num"), td(String(t.drops), t.drops ? "num bad" : "num"),
        td(Object.entries(t.slot_drops).map(([k, v]) => `${k} ${v}`).join(", ") || "—"));
      return tr;
    }));
    const sb = $("stages").querySelector("tbody");
    const rows = [];
    let maxP99 = 0;
    let zero = 0;
    for (const [tid, t] of Object.entries(m.topics)) for (const s of t.stages) {
      if (!s.n) continue;
      if (Math.abs(s.max_s) < 1e-6) { zero++; continue; }  // a stamp equal to the capture time: nothing to show
      rows.push([tid, s]); maxP99 = Math.max(maxP99, s.p99_s);
    }
    $("stage-note").textContent = `between consecutive header stamps, ms${zero ? ` (${zero} zero-length stages hidden)` : ""}`;
    sb.replaceChildren(...rows.map(([tid, s]) => {
      const tr = document.createElement("tr");
      const bar = document.createElement("td");
      const w50 = maxP99 > 0 ? Math.max(0, (s.p50_s / maxP99) * 100) : 0, w99 = maxP99 > 0 ? Math.max(0, (s.p99_s / maxP99) * 100) : 0;
      bar.innerHTML = `<div class="bar" style="width:${w50}%"></div><div class="bar p99" style="width:${w99}%;margin-top:2px"></div>`;
      tr.append(td(tid), td(s.stage), td(String(s.n), "num"), td(ms(s.p50_s), "num"), td(ms(s.p95_s), "num"), td(ms(s.p99_s), "num"), bar);
      return tr;
    }));
    if (!rows.length) sb.innerHTML = `<tr><td colspan="7" class="muted">no stamped messages yet</td></tr>`;
  }

  async function poll() {
    try {
      const r = await fetch("/api/metrics", { cache: "no-store" });
      const m = await r.json();
      mon.polls++; mon.last = m;
      $("conn").textContent = "live"; $("conn").className = "conn conn-up";
      render(m);
    } catch (err) {
      $("conn").textContent = "offline"; $("conn").className = "conn conn-down";
    }
    setTimeout(poll, 1000);
  }
  poll();
})();
