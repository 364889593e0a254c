// EyeSurg operator UI: live views with overlays, goal clicks, workflow controls, e-stop, status.
// Plain JavaScript, no libraries.  Protocol: /ws/microscope and /ws/bscan carry one JPEG per
// binary message; /ws/state pushes {"type":"state",...} and accepts {"type":"estop"}.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const COLORS = { tool: "#2fd3c3", scan: "#f5b342", goal: "#3ddc84", ilm: "#7cc7ff", rpe: "#ff7a59", bad: "#ff4d4d" };
  const gw = (window.gw = {
    state: null, frames: { microscope: 0, bscan: 0 }, drawn: { microscope: 0, bscan: 0 },
    token: null, click: null, lastGoal: null, lastCommand: null, estopAcks: 0, estopSent: 0, stateMsgs: 0,
    overlays: { tool: true, scan: true, layers: true, goals: true, dist: true }, info: { microscope: [], bscan: [] },
  });

  // ---------------------------------------------------------------- token (operator vs viewer)
  function loadToken() {
    const m = /(?:^|[#&])token=([^&]+)/.exec(location.hash);
    if (m) {
      sessionStorage.setItem("eyesurg-token", decodeURIComponent(m[1]));
      history.replaceState(null, "", location.pathname + location.search);
    }
    gw.token = sessionStorage.getItem("eyesurg-token");
  }
  function authHeaders() {
    const h = { "Content-Type": "application/json" };
    if (gw.token) h["X-Operator-Token"] = gw.token;
    return h;
  }
  const wsUrl = (path) => (location.protocol === "https:" ? "wss://" : "ws://") + location.host + path;

  // ---------------------------------------------------------------- live views
  class View {
    constructor(name) {
      this.name = name;
      this.canvas = $("cv-" + name);
      this.ctx = this.canvas.getContext("2d");
      this.bitmap = null;
      this.pending = null;
      this.decoding = false;
      this.times = [];
      this.lastFrame = 0;
      this.rect = { x: 0, y: 0, w: 1, h: 1 };
      this.dirty = true;
      this.canvas.addEventListener("click", (e) => onViewClick(this, e));
      this.connect();
    }
    connect() {
      const ws = new WebSocket(wsUrl("/ws/" + this.name));
      ws.binaryType = "blob";
      ws.onmessage = (ev) => this.onFrame(ev.data);
      ws.onclose = () => setTimeout(() => this.connect(), 1000);
      this.ws = ws;
    }
    onFrame(blob) {
      gw.frames[this.name]++;
      const now = performance.now();
      this.times.push(now);
      this.lastFrame = now;
      if (this.decoding) { this.pending = blob; return; }   // keep only the newest while decoding
      this.decode(blob);
    }
    async decode(blob) {
      this.decoding = true;
      try {
        const bmp = await createImageBitmap(blob);
        if (this.bitmap && this.bitmap.close) this.bitmap.close();
        this.bitmap = bmp;
        this.dirty = true;
      } catch (err) { /* a corrupt frame: skip it */ }
      this.decoding = false;
      if (this.pending) { const b = this.pending; this.pending = null; this.decode(b); }
    }
    fps() {
      const now = performance.now();
      while (this.times.length && this.times[0] < now - 2000) this.times.shift();
      return this.times.length / 2;
    }
    // Coordinate frame of overlays and goals (camera px, or B-scan [column, row]).
    frame() {
      const v = gw.state && gw.state.views && gw.state.views[this.name];
      if (v && v.width > 0 && v.height > 0) return { w: v.width, h: v.height };
      if (this.bitmap) return { w: this.bitmap.width, h: this.bitmap.height };
      return this.name === "bscan" ? { w: 512, h: 1024 } : { w: 640, h: 480 };
    }
    aspect() {
      const f = this.frame();
      if (this.name === "bscan") {  // show the B-scan in true physical proportion
        const p = (gw.state && (gw.state.perception || gw.state.scan)) || null;
        if (p && p.aline_spacing_m > 0 && p.depth_spacing_m > 0) {
          const a = (f.w * p.aline_spacing_m) / (f.h * p.depth_spacing_m);
          return Math.min(4, Math.max(0.25, a));
        }
      }
      return f.w / f.h;
    }
    layout() {
      const dpr = window.devicePixelRatio || 1;
      const cw = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
      const ch = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
      if (this.canvas.width !== cw || this.canvas.height !== ch) { this.canvas.width = cw; this.canvas.height = ch; }
      const a = this.aspect();
      let w = cw, h = cw / a;
      if (h > ch) { h = ch; w = ch * a; }
      this.rect = { x: (cw - w) / 2, y: (ch - h) / 2, w, h };
      this.dpr = dpr;
    }
    toCanvas(p) {
      const f = this.frame();
      return [this.rect.x + (p[0] / f.w) * this.rect.w, this.rect.y + (p[1] / f.h) * this.rect.h];
    }
    toClient(p) {  // source px -> page coordinates (used by the browser test to click a goal)
      const c = this.toCanvas(p), b = this.canvas.getBoundingClientRect(), dpr = this.dpr || 1;
      return [b.left + c[0] / dpr, b.top + c[1] / dpr];
    }
    toSource(ev) {
      const b = this.canvas.getBoundingClientRect();
      const dpr = this.dpr || 1;
      const x = (ev.clientX - b.left) * dpr, y = (ev.clientY - b.top) * dpr;
      const f = this.frame();
      return [((x - this.rect.x) / this.rect.w) * f.w, ((y - this.rect.y) / this.rect.h) * f.h];
    }
    draw() {
      this.layout();
      const c = this.ctx, r = this.rect;
      c.setTransform(1, 0, 0, 1, 0, 0);
      c.fillStyle = "#000";
      c.fillRect(0, 0, this.canvas.width, this.canvas.height);
      const live = this.bitmap && performance.now() - this.lastFrame < 2000;
      $("nosig-" + this.name).textContent = this.bitmap ? "signal lost" : "no signal";
      $("nosig-" + this.name).classList.toggle("hidden", !!live);
      if (this.bitmap) {
        c.imageSmoothingEnabled = true;
        c.drawImage(this.bitmap, r.x, r.y, r.w, r.h);
      }
      c.save();
      c.beginPath(); c.rect(r.x, r.y, r.w, r.h); c.clip();
      clipRect = r;
      if (this.name === "microscope") drawMicroscope(this, c); else drawBscan(this, c);
      drawClick(this, c);
      c.restore();
      gw.drawn[this.name]++;
      this.dirty = false;
    }
  }

  // ---------------------------------------------------------------- overlay drawing
  const S = (v) => v * (window.devicePixelRatio || 1);
  let clipRect = null;  // the image rectangle of the view being drawn
  function line(c, a, b, color, width, dash) {
    c.save(); c.strokeStyle = color; c.lineWidth = S(width); c.setLineDash((dash || []).map(S));
    c.beginPath(); c.moveTo(a[0], a[1]); c.lineTo(b[0], b[1]); c.stroke(); c.restore();
  }
  function ring(c, p, radius, color, width) {
    c.save(); c.strokeStyle = color; c.lineWidth = S(width || 2);
    c.beginPath(); c.arc(p[0], p[1], S(radius), 0, 2 * Math.PI); c.stroke(); c.restore();
  }
  function dot(c, p, radius, color) {
    c.save(); c.fillStyle = color; c.beginPath(); c.arc(p[0], p[1], S(radius), 0, 2 * Math.PI); c.fill(); c.restore();
  }
  function cross(c, p, size, color) {
    const s = S(size);
    line(c, [p[0] - s, p[1]], [p[0] - s / 3, p[1]], color, 2);
    line(c, [p[0] + s / 3, p[1]], [p[0] + s, p[1]], color, 2);
    line(c, [p[0], p[1] - s], [p[0], p[1] - s / 3], color, 2);
    line(c, [p[0], p[1] + s / 3], [p[0], p[1] + s], color, 2);
    ring(c, p, size * 0.55, color, 1.5);
  }
  function label(c, p, text, color, align) {
    c.save();
    c.font = `600 ${S(12)}px system-ui, sans-serif`;
    const w = c.measureText(text).width + S(8), h = S(17);
    let x = p[0] + S(9), y = p[1] - S(9) - h;
    if (align === "left") x = p[0] - S(9) - w;
    if (clipRect) {  // keep labels inside the image
      x = Math.max(clipRect.x + S(2), Math.min(x, clipRect.x + clipRect.w - w - S(2)));
      y = Math.max(clipRect.y + S(2), Math.min(y, clipRect.y + clipRect.h - h - S(2)));
    }
    c.fillStyle = "rgba(5,8,12,.72)"; c.fillRect(x, y, w, h);
    c.fillStyle = color; c.textBaseline = "middle"; c.fillText(text, x + S(4), y + h / 2);
    c.restore();
  }
  function infoBox(v, c, rows) {
    gw.info[v.name] = rows.map((r) => r[0]);  // what the box says, for a person's tools and the browser tests
    if (!rows.length) return;
    c.save();
    c.font = `600 ${S(13)}px ui-monospace, monospace`;
    const pad = S(8), lh = S(19);
    const w = Math.max(...rows.map((r) => c.measureText(r[0]).width)) + pad * 2;
    const x = v.rect.x + S(10), y = v.rect.y + S(10);
    c.fillStyle = "rgba(5,8,12,.75)"; c.fillRect(x, y, w, rows.length * lh + pad);
    rows.forEach((r, i) => { c.fillStyle = r[1]; c.textBaseline = "top"; c.fillText(r[0], x + pad, y + pad / 2 + i * lh + S(2)); });
    c.restore();
  }
  const um = (x) => (x === null || x === undefined ? "—" : `${x.toFixed(0)} µm`);
  const px = (x) => (x === null || x === undefined ? "—" : `${x.toFixed(0)} px`);

  function drawAxis(v, c, base, tip, color) {
    const b = v.toCanvas(base), t = v.toCanvas(tip);
    const dx = t[0] - b[0], dy = t[1] - b[1];
    line(c, b, t, color, 2.5);
    line(c, t, [t[0] + dx * 0.6, t[1] + dy * 0.6], color, 1.5, [6, 5]);
    dot(c, b, 4, color);
    ring(c, t, 7, color, 2.5);
    dot(c, t, 2.2, color);
  }

  function drawMicroscope(v, c) {
    const s = gw.state, o = gw.overlays;
    if (!s) return;
    if (o.scan && s.scan && s.scan.x0 && s.scan.dx && (s.scan.dx[0] || s.scan.dx[1])) {
      const x0 = s.scan.x0, dx = s.scan.dx;
      const a = v.toCanvas([x0[0] - dx[0], x0[1] - dx[1]]), b = v.toCanvas([x0[0] + dx[0], x0[1] + dx[1]]);
      const col = s.scan.stale ? "#9a8a6a" : COLORS.scan;
      // A translucent band under the tool overlay: the scan follows the needle, so they overlap.
      c.save(); c.globalAlpha = 0.35; line(c, a, b, col, 12); c.restore();
      line(c, a, b, col, 1.5, s.scan.stale ? [8, 6] : null);
      for (const e of [a, b]) {  // end ticks across the line
        const L = Math.hypot(b[0] - a[0], b[1] - a[1]) || 1, nx = (-(b[1] - a[1]) / L) * S(9), ny = ((b[0] - a[0]) / L) * S(9);
        line(c, [e[0] - nx, e[1] - ny], [e[0] + nx, e[1] + ny], col, 2.5);
      }
      const tip = s.tool && s.tool.tip ? v.toCanvas(s.tool.tip) : a;
      const far = Math.hypot(a[0] - tip[0], a[1] - tip[1]) > Math.hypot(b[0] - tip[0], b[1] - tip[1]) ? a : b;
      label(c, far, "OCT scan" + (s.scan.tracking ? " · tracking" : "") + (s.scan.stale ? " · stale" : ""), col);
    }
    if (o.tool && s.tool && s.tool.visible && s.tool.tip && s.tool.base) {
      drawAxis(v, c, s.tool.base, s.tool.tip, COLORS.tool);
      const what = s.tool.estimated ? "tip placed from the base" : "tip";
      label(c, v.toCanvas(s.tool.tip), `${what} ${(100 * (s.tool.confidence || 0)).toFixed(0)}%`, COLORS.tool, "left");
    }
    if (o.goals && s.task && s.task.microscope_goal) {
      const g = v.toCanvas(s.task.microscope_goal);
      cross(c, g, 14, COLORS.goal);
      label(c, g, "goal", COLORS.goal);
    }
    if (o.dist && s.task) infoBox(v, c, [[`tip → goal  ${px(s.task.tip_to_microscope_goal_px)}`, COLORS.goal]]);
  }

  function polyline(v, c, rows, color) {
    if (!rows) return;
    c.save(); c.strokeStyle = color; c.lineWidth = S(2); c.globalAlpha = 0.9;
    c.beginPath();
    let open = false;
    for (let i = 0; i < rows.length; i++) {
      if (rows[i] === null) { open = false; continue; }
      const p = v.toCanvas([i + 0.5, rows[i]]);
      if (open) c.lineTo(p[0], p[1]); else { c.moveTo(p[0], p[1]); open = true; }
    }
    c.stroke(); c.restore();
  }
  function firstValid(rows) {
    if (!rows) return -1;
    for (let i = rows.length - 1; i >= 0; i--) if (rows[i] !== null) return i;
    return -1;
  }

  function drawBscan(v, c) {
    const s = gw.state, o = gw.overlays;
    if (!s) return;
    const p = s.perception;
    if (o.layers && p) {
      polyline(v, c, p.ilm, COLORS.ilm);
      polyline(v, c, p.rpe, COLORS.rpe);
      const i = firstValid(p.ilm), j = firstValid(p.rpe);
      if (i >= 0) label(c, v.toCanvas([i, p.ilm[i]]), "ILM", COLORS.ilm, "left");
      if (j >= 0) label(c, v.toCanvas([j, p.rpe[j]]), "RPE", COLORS.rpe, "left");
    }
    if (o.tool && p && p.tool_visible && p.tip && p.base) drawAxis(v, c, p.base, p.tip, COLORS.tool);
    if (o.goals && s.task && s.task.bscan_goal) {
      const g = v.toCanvas(s.task.bscan_goal);
      cross(c, g, 14, COLORS.goal);
      label(c, g, "subretinal goal", COLORS.goal);
    }
    if (o.dist && s.task) {
      infoBox(v, c, [[`tip → ILM   ${um(s.task.tip_to_ilm_um)}`, COLORS.ilm], [`tip → goal  ${um(s.task.tip_to_goal_um)}`, COLORS.goal]]);
    }
  }

  function drawClick(v, c) {
    const k = gw.click;
    if (!k || k.view !== v.name) return;
    const age = performance.now() - k.t;
    if (k.status !== "pending" && age > 4000) return;
    const p = v.toCanvas(k.px);
    if (k.status === "bad") {
      const s = S(9);
      line(c, [p[0] - s, p[1] - s], [p[0] + s, p[1] + s], COLORS.bad, 3);
      line(c, [p[0] - s, p[1] + s], [p[0] + s, p[1] - s], COLORS.bad, 3);
      label(c, p, k.message.length > 70 ? k.message.slice(0, 68) + "…" : k.message, COLORS.bad);
    } else {
      ring(c, p, 10, k.status === "ok" ? COLORS.goal : "#ffffff", 2);
    }
  }

  // ---------------------------------------------------------------- goals and commands
  function showMessage(text, ok) {
    const el = $("goal-msg");
    el.textContent = text;
    el.className = "goal-msg " + (ok ? "ok" : "bad");
  }

  async function onViewClick(view, ev) {
    const px = view.toSource(ev);
    const body = { view: view.name, px };
    if (view.name === "bscan" && gw.state && gw.state.perception) body.bscan_seq = gw.state.perception.bscan_seq;
    gw.click = { view: view.name, px, status: "pending", t: performance.now(), message: "" };
    view.dirty = true;
    let reply;
    try {
      const r = await fetch("/api/goal", { method: "POST", headers: authHeaders(), body: JSON.stringify(body) });
      reply = await r.json().catch(() => ({}));
      reply.status = r.status;
      if (r.status === 401) { reply.message = "operator token required: this browser can watch but not command"; showTokenRow(); }
      if (r.status === 403 && !reply.message) reply.message = reply.detail || "not allowed from here";
    } catch (err) {
      reply = { accepted: false, message: "gateway not reachable", status: 0 };
    }
    gw.lastGoal = reply;
    const ok = !!reply.accepted;
    const text = reply.message || reply.detail || (ok ? "goal set" : "goal refused");
    gw.click = { view: view.name, px, status: ok ? "ok" : "bad", t: performance.now(), message: text };
    showMessage(`${view.name === "bscan" ? "B-scan" : "Microscope"} goal: ${text}`, ok);
    view.dirty = true;
  }

  async function command(action, btn) {
    if (btn) btn.blur();
    try {
      const r = await fetch(`/api/command/${action}`, { method: "POST", headers: authHeaders(), body: "{}" });
      const j = await r.json().catch(() => ({}));
      gw.lastCommand = { action, status: r.status, ok: r.ok && j.accepted !== false, message: j.message || j.detail || "" };
      if (r.status === 401) { showMessage("operator token required to command", false); showTokenRow(); return; }
      // Green only for what the robot took; a refusal shows the robot's reason.
      showMessage(gw.lastCommand.message || `${action}: HTTP ${r.status}`, gw.lastCommand.ok);
    } catch (err) {
      showMessage("gateway not reachable", false);
    }
  }

  function estop(reason) {
    gw.estopSent++;
    const b = $("estop");
    b.classList.add("pressed");
    setTimeout(() => b.classList.remove("pressed"), 200);
    // Two independent paths: the state WebSocket (already open) and an HTTP request.
    if (stateWs && stateWs.readyState === WebSocket.OPEN) stateWs.send(JSON.stringify({ type: "estop", reason }));
    fetch("/api/estop", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ reason }), keepalive: true })
      .then((r) => { if (r.ok) { gw.estopAcks++; showMessage("E-STOP engaged", false); } })
      .catch(() => showMessage("E-STOP: gateway not reachable over HTTP", false));
  }

  function showTokenRow() { $("token-row").classList.remove("hidden"); }

  // ---------------------------------------------------------------- state channel and DOM
  let stateWs = null;
  function connectState() {
    const ws = new WebSocket(wsUrl("/ws/state"));
    ws.onopen = () => { setConn(true); };
    ws.onmessage = (ev) => {
      let s;
      try { s = JSON.parse(ev.data); } catch (err) { return; }
      if (s.type === "state") { gw.state = s; gw.stateMsgs++; updateDom(s); views.forEach((v) => (v.dirty = true)); }
      else if (s.type === "ack" && s.action === "estop") gw.estopAcks++;
    };
    ws.onclose = () => { setConn(false); setTimeout(connectState, 1000); };
    stateWs = ws;
  }
  function setConn(up) {
    const el = $("conn");
    el.textContent = up ? "live" : "offline";
    el.className = "conn " + (up ? "conn-up" : "conn-down");
    if (!up) { $("banner-state").textContent = "OFFLINE"; $("banner").className = "banner state-stopped"; }
  }

  function stateClass(s) {
    const st = ((s.task && s.task.state) || "").toLowerCase();
    if ((s.robot && s.robot.estop) || /estop|e-stop|stop|fault|error|abort/.test(st)) return "state-stopped";
    if (/pause/.test(st)) return "state-paused";
    if (s.task && s.task.waiting_for) return "state-wait";
    if (!st || /idle|done|complete|ready|finished/.test(st)) return "state-idle";
    return "state-active";
  }
  const fmt = (x, d) => (x === null || x === undefined ? "—" : x.toFixed(d));
  const hhmmss = (t) => new Date(t * 1000).toTimeString().slice(0, 8);

  function updateDom(s) {
    const t = s.task, r = s.robot;
    // banner
    const cls = stateClass(s);
    const estopOn = r && r.estop;
    $("banner").className = `banner ${cls}${estopOn ? " flash" : ""}`;
    $("banner-state").textContent = estopOn ? "E-STOP" : t ? t.state.replace(/_/g, " ") : "NO WORKFLOW";
    document.body.dataset.taskState = t ? t.state : "";
    const wait = t && t.waiting_for ? `waiting for: ${t.waiting_for.replace(/_/g, " ")}` : "";
    $("banner-waiting").textContent = [wait, t && t.message].filter(Boolean).join(" — ") || (t ? "" : "robot service has not reported yet");
    // The banner shows a stop only while it is the current one; the workflow card keeps the last one.
    const current = s.stop && s.stop.current ? `[${s.stop.code}] ${s.stop.message}` : "";
    $("banner-stop").textContent = current ? `supervisor stop: ${current}` : "";
    const stopText = s.stop ? `[${s.stop.code}] ${s.stop.message}` : t && t.last_stop ? t.last_stop : "";
    // workflow card
    $("task-waiting").textContent = t && t.waiting_for ? t.waiting_for.replace(/_/g, " ") : "—";
    $("task-ilm").textContent = t ? um(t.tip_to_ilm_um) : "—";
    // Inserting: the distance left to the subretinal goal; before that, to the microscope goal in the image.
    const toMicroscopeGoal = t && t.tip_to_microscope_goal_px !== null ? `${px(t.tip_to_microscope_goal_px)} (microscope)` : "—";
    $("task-goal").textContent = !t ? "—" : t.tip_to_goal_um !== null ? um(t.tip_to_goal_um) : toMicroscopeGoal;
    $("task-stop").textContent = stopText || "—";
    const w = ((t && t.waiting_for) || "").toLowerCase();
    for (const name of ["microscope", "bscan"]) {  // lit only where the gateway says a click is taken now
      const h = (s.clicks && s.clicks[name]) || { accepts: false, text: "" }, el = $("hint-" + name);
      el.textContent = h.text;
      el.classList.toggle("now", !!h.accepts);
      el.classList.toggle("off", !h.accepts);
    }
    document.querySelectorAll("[data-action]").forEach((b) => {
      const a = b.dataset.action;
      const sugg = (a === "confirm_entry" && /entry|sclera|confirm/.test(w)) || (a === "start" && /start (navigation|insertion)|^start|: start/.test(w)) ||
        (a === "resume" && /resume/.test(w)) || (a === "reset" && (/reset/.test(w) || estopOn)) ||
        (a === "new_trial" && /new trial/.test(w)) || (a === "retract" && /then retract/.test(w));
      b.classList.toggle("suggested", !!sugg);
    });
    const ab = $("auth-badge");
    if (!s.auth_required) { ab.textContent = "operator (loopback)"; ab.className = "badge ok"; }
    else if (gw.token) { ab.textContent = "operator"; ab.className = "badge ok"; }
    else { ab.textContent = "viewer — locked"; ab.className = "badge warn"; showTokenRow(); }
    // robot
    const rb = $("robot-badge");
    if (r && r.q) {
      const q = r.q;
      $("robot-xyz").textContent = `${fmt(q[0] * 1e3, 3)}  ${fmt(q[1] * 1e3, 3)}  ${fmt(q[2] * 1e3, 3)} mm`;
      $("robot-rt").textContent = `${fmt((q[3] * 180) / Math.PI, 2)}°  ${fmt((q[4] * 180) / Math.PI, 2)}°`;
      $("robot-tip").textContent = r.tip_m ? `${r.tip_m.map((x) => fmt(x * 1e3, 3)).join("  ")} mm` : "—";
      $("robot-speed").textContent = `${fmt(r.speed_m_s * 1e3, 3)} mm/s`;
      $("robot-rcm").textContent = r.rcm_error_um === null ? "—" : `${fmt(r.rcm_error_um, 1)} µm`;
      rb.textContent = estopOn ? "E-STOP" : `${r.operating_state} · ${r.mode}`;
      rb.className = "badge " + (estopOn ? "err" : r.operating_state === "ENABLED" ? "ok" : "warn");
    } else { rb.textContent = "no state"; rb.className = "badge"; }
    // system
    const ul = $("services");
    ul.replaceChildren(...Object.entries(s.services || {}).map(([name, v]) => {
      const li = document.createElement("li");
      li.innerHTML = `<span class="dot ${v.alive ? "up" : "down"}"></span><span></span><span class="muted"></span>`;
      li.children[1].textContent = name;
      li.children[2].textContent = v.alive ? (v.pid ? `pid ${v.pid}` : "") : "down";
      return li;
    }));
    const cal = s.calibration;
    $("calib").textContent = cal ? `${cal.status}${cal.rms_residual_px !== null ? ` · rms ${fmt(cal.rms_residual_px, 2)} px` : ""}${cal.n_points ? ` · ${cal.n_points} pts` : ""}` : "not received";
    const models = Object.entries(s.models || {});
    $("models").textContent = models.length ? models.map(([k, v]) => `${k}: ${v}`).join(", ") : "—";
    for (const name of ["microscope", "bscan"]) {
      const vw = views.find((x) => x.name === name);
      $("fps-" + name).textContent = `${vw.fps().toFixed(1)} fps`;
    }
    // trials
    $("trial-current").textContent = t && t.trial_id ? `current: ${t.trial_id}` : "";
    const d = $("trial-durations");
    d.replaceChildren(...Object.entries((t && t.durations_s) || {}).map(([k, x]) => {
      const sp = document.createElement("span");
      sp.textContent = `${k.replace(/_/g, " ")} ${fmt(x, 1)} s`;
      return sp;
    }));
    const tb = $("trials-table").querySelector("tbody");
    const rows = (s.trials || []).slice(-12).reverse();
    tb.replaceChildren(...rows.map((tr) => {
      const row = document.createElement("tr");
      const cells = [tr.trial_id, tr.eye, tr.success ? "success" : `failed ${tr.failure}`, metricText(tr.metrics)];
      cells.forEach((x, i) => {
        const td = document.createElement("td");
        td.textContent = x;
        if (i === 2) td.className = tr.success ? "ok" : "bad";
        row.appendChild(td);
      });
      return row;
    }));
    if (!rows.length) tb.innerHTML = `<tr><td colspan="4" class="muted">no finished trials yet</td></tr>`;
    // events
    const ev = $("events");
    ev.replaceChildren(...(s.events || []).slice(-14).reverse().map((e) => {
      const li = document.createElement("li");
      li.innerHTML = `<span class="t"></span><span></span>`;
      li.children[0].textContent = hhmmss(e.t);
      li.children[1].textContent = e.text;
      li.children[1].className = e.level;
      return li;
    }));
  }

  function metricText(m) {
    return Object.entries(m || {}).slice(0, 5).map(([k, v]) => {
      if (v === null) return `${k}=—`;
      if (k.endsWith("_m")) return `${k.slice(0, -2)}=${(v * 1e6).toFixed(0)}µm`;
      if (k.endsWith("_s")) return `${k.slice(0, -2)}=${v.toFixed(1)}s`;
      return `${k}=${Math.abs(v) < 1e-2 || Math.abs(v) > 1e4 ? v.toExponential(2) : v.toFixed(3)}`;
    }).join("  ");
  }

  // ---------------------------------------------------------------- wiring
  loadToken();
  // A token link pasted into a tab that is already open takes effect at once, not after a reload.
  window.addEventListener("hashchange", loadToken);
  const views = [new View("microscope"), new View("bscan")];
  gw.views = { microscope: views[0], bscan: views[1] };
  connectState();

  document.querySelectorAll("[data-action]").forEach((b) => b.addEventListener("click", () => command(b.dataset.action, b)));
  $("estop").addEventListener("click", () => estop("e-stop button"));
  $("token-save").addEventListener("click", () => {
    gw.token = $("token-input").value.trim() || null;
    if (gw.token) sessionStorage.setItem("eyesurg-token", gw.token); else sessionStorage.removeItem("eyesurg-token");
    $("token-input").value = "";
    if (gw.state) updateDom(gw.state);
  });
  document.querySelectorAll("[data-ov]").forEach((cb) => cb.addEventListener("change", () => {
    gw.overlays[cb.dataset.ov] = cb.checked;
    views.forEach((v) => (v.dirty = true));
  }));
  // The keyboard e-stop: Space or Escape, anywhere (Space still types in the token field).
  const inText = (e) => e.target && e.target.tagName === "INPUT" && e.target.type !== "checkbox";
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" || (e.code === "Space" && !inText(e))) {
      e.preventDefault();
      if (!e.repeat) estop("keyboard");
    }
  }, true);
  document.addEventListener("keyup", (e) => { if (e.code === "Space" && !inText(e)) e.preventDefault(); }, true);
  window.addEventListener("resize", () => views.forEach((v) => (v.dirty = true)));

  function frameLoop() {
    for (const v of views) {
      const now = performance.now();
      if (v.dirty || now - (v.lastDraw || 0) > 500) { v.lastDraw = now; v.draw(); }
    }
    requestAnimationFrame(frameLoop);
  }
  requestAnimationFrame(frameLoop);
})();
