// cosim pilot station: the team on a planar map, the advice, and the pilot's commands.
// Plain JavaScript, no libraries, nothing from the network: the page talks only to the
// simulation that served it, over one websocket (messages: cosim/station/protocol.py).
"use strict";

(function () {
  const COLORS = {0: "#2ca02c", 1: "#d62728", 2: "#1f77b4"};  // follower, leader, pilot-flown
  const ROLE_NAMES = {0: "follower", 1: "leader", 2: "pilot"};
  const TRAIL_S = 20;          // trail length, s of simulation time
  const TRAIL_DT_S = 0.5;      // s between a trail's points
  const COST_S = 120;          // L(t) plot span, s
  const LINK_LOST_S = 1.5;     // no message for this long: the link is shown lost
  const STICK_PERIOD_MS = 100; // stick samples while this page holds control
  const PICK_PX = 18;          // a click this near a UAV selects it
  const DEADZONE = 0.08;       // gamepad axes below this are centred

  const token = new URLSearchParams(location.search).get("token") || "";
  const $ = (id) => document.getElementById(id);
  const map = $("map"), mctx = map.getContext("2d");
  const stickCv = $("stick"), sctx = stickCv.getContext("2d");
  const costCv = $("cost"), cctx = costCv.getContext("2d");

  let ws = null, init = null, frame = null, ended = null;
  let lastMsgAt = 0, connected = false;
  const trails = new Map();    // id -> [[t, e, n], ...]
  const costs = [];            // [[t, cost], ...]
  let view = {cx: 0, cy: 0, scale: 0, follow: true};   // centre (m), px per m
  let drawn = [];              // UAVs as last drawn: {id, x, y, role, color}
  let dirty = true;
  const stats = {received: 0, drawn: 0, drawMs: 0, drawMaxMs: 0, fps: 0, _n: 0, _t0: performance.now()};

  // ---- the link -----------------------------------------------------------------------
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(token)}`);
    ws.onopen = () => { connected = true; lastMsgAt = performance.now(); };
    ws.onmessage = (ev) => { lastMsgAt = performance.now(); receive(JSON.parse(ev.data)); };
    ws.onclose = () => {
      connected = false;
      if (!ended) setTimeout(connect, 1000);
    };
  }

  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(obj)); return true; }
    return false;
  }

  function receive(m) {
    if (m.type === "init") {
      init = m; dirty = true;
      if (!view.scale) fitView();
    } else if (m.type === "frame") {
      stats.received++;
      onFrame(m);
    } else if (m.type === "error") {
      message(m.message, "error");
    } else if (m.type === "notice") {
      message(m.message, "notice");
    } else if (m.type === "end") {
      ended = m; message(`run ended: ${m.status}: ${m.message}`, "notice");
    }
  }

  function onFrame(f) {
    if (frame && f.t < frame.t) { trails.clear(); costs.length = 0; }  // a new run
    frame = f; dirty = true;
    dispatchEvent(new CustomEvent("stationframe", {detail: f}));   // for tools and tests
    for (const [id, e, n] of f.v) {
      let tr = trails.get(id);
      if (!tr) trails.set(id, tr = []);
      // a point per TRAIL_DT_S (the newest point follows the UAV): 20 trails stay cheap
      if (tr.length < 2 || f.t - tr[tr.length - 2][0] >= TRAIL_DT_S) tr.push([f.t, e, n]);
      else tr[tr.length - 1] = [f.t, e, n];
      while (tr.length && tr[0][0] < f.t - TRAIL_S) tr.shift();
    }
    if (f.cost !== null) costs.push([f.t, f.cost]);
    while (costs.length && costs[0][0] < f.t - COST_S) costs.shift();
    panel();
  }

  // ---- messages and the side panel ------------------------------------------------------
  function message(text, cls) {
    const li = document.createElement("li");
    li.className = cls;
    li.textContent = `${frame ? "t=" + frame.t.toFixed(1) + " " : ""}${text}`;
    const ul = $("messages");
    ul.prepend(li);
    while (ul.children.length > 50) ul.lastChild.remove();
  }

  function holdsControl() { return !!(frame && init && frame.holder === init.page); }

  function panel() {
    const a = frame.advice;
    $("clock").textContent = `t = ${frame.t.toFixed(1)} s`;
    const sug = $("suggestion"), acc = $("accept");
    if (a && a.best !== null) {
      const when = a.switch_now ? "switch now" : `switch in ${a.switch_in.toFixed(1)} s`;
      sug.textContent = `UAV ${a.best} should lead: ${when}`;
      sug.className = a.switch_now ? "now" : "";
      acc.disabled = !(init && init.control) || a.best === frame.leader;
      acc.className = a.switch_now ? "now" : "";
      acc.textContent = `Accept: UAV ${a.best} leads (Enter)`;
    } else {
      sug.textContent = a ? `UAV ${frame.leader} should lead on (no better leader)` : "no advice yet";
      sug.className = "";
      acc.disabled = true; acc.className = ""; acc.textContent = "Accept (Enter)";
    }
    const rows = frame.v.map(([id, , , , role]) => {
      const merit = a && a.merits[id] !== undefined && a.merits[id] !== null ? a.merits[id].toFixed(0) : "-";
      const best = a && a.best === id ? ' class="best"' : "";
      return `<tr${best}><td>${id}</td><td style="color:${COLORS[role]}">${ROLE_NAMES[role]}</td><td>${merit}</td></tr>`;
    });
    $("merits").tBodies[0].innerHTML = rows.join("");
    const mine = holdsControl();
    const other = frame.holder !== null && !mine;
    const btn = $("manual");
    btn.textContent = mine ? "Release control (M)" : "Take control (M)";
    btn.disabled = !(init && init.control) || other;
    stickCv.className = mine ? "" : "off";
    $("stickinfo").textContent = mine ? `you fly UAV ${frame.leader}: drag the pad, a gamepad or the arrow keys`
      : other ? "another page flies the leader" : "take control to fly the leader";
    const prompt = $("prompt");   // the "switch now" prompt over the map
    prompt.hidden = !(a && a.switch_now && a.best !== null && a.best !== frame.leader);
    if (!prompt.hidden) {
      prompt.textContent = `Switch now: UAV ${a.best} should lead` +
        (init && init.control ? " (Enter accepts)" : "");
    }
    const behind = $("behind");
    behind.hidden = !(frame.behind > 0.5);
    behind.textContent = `${frame.behind.toFixed(1)} s behind real time`;
  }

  function statusLine() {
    const link = $("link");
    const age = (performance.now() - lastMsgAt) / 1000;
    if (ended) { link.textContent = "run ended"; link.className = "status watch"; }
    else if (!connected) { link.textContent = "link lost: reconnecting"; link.className = "status lost"; }
    else if (age > LINK_LOST_S) { link.textContent = `link lost (${age.toFixed(0)} s)`; link.className = "status lost"; }
    else { link.textContent = "live"; link.className = "status"; }
    const r = $("rights");
    r.textContent = init ? (init.control ? "pilot" : "watching (no token)") : "";
    r.className = init && init.control ? "status" : "status watch";
  }

  // ---- the map ------------------------------------------------------------------------
  function fitView() {
    const w = map.clientWidth || 800, h = map.clientHeight || 600;
    view.scale = Math.min(w, h) / 800;   // 800 m across the shorter side
  }

  function resize() {
    const r = devicePixelRatio || 1;
    const w = Math.round(map.clientWidth * r), h = Math.round(map.clientHeight * r);
    if (map.width !== w || map.height !== h) { map.width = w; map.height = h; dirty = true; }
  }

  function toScreen(e, n) {
    return [map.clientWidth / 2 + (e - view.cx) * view.scale,
            map.clientHeight / 2 - (n - view.cy) * view.scale];
  }

  function drawMap() {
    const t0 = performance.now();
    resize();
    const r = devicePixelRatio || 1;
    mctx.setTransform(r, 0, 0, r, 0, 0);
    mctx.clearRect(0, 0, map.clientWidth, map.clientHeight);
    if (!init || !frame) return;
    if (view.follow) {
      let se = 0, sn = 0;
      for (const [, e, n] of frame.v) { se += e; sn += n; }
      view.cx = se / frame.v.length; view.cy = sn / frame.v.length;
    }
    grid();
    for (const poly of init.areas) {          // areas of interest
      mctx.beginPath();
      poly.forEach(([e, n], i) => { const [x, y] = toScreen(e, n); i ? mctx.lineTo(x, y) : mctx.moveTo(x, y); });
      mctx.closePath();
      mctx.fillStyle = "rgba(148,103,189,.15)"; mctx.fill();
      mctx.strokeStyle = "#9467bd"; mctx.lineWidth = 1.5; mctx.stroke();
    }
    mctx.beginPath();                          // the mission path
    init.path.forEach(([e, n], i) => { const [x, y] = toScreen(e, n); i ? mctx.lineTo(x, y) : mctx.moveTo(x, y); });
    mctx.strokeStyle = "#999"; mctx.lineWidth = 1; mctx.setLineDash([6, 4]); mctx.stroke();
    mctx.setLineDash([]);
    let [px, py] = toScreen(frame.p[0], frame.p[1]);   // p(t)
    const w = map.clientWidth, h = map.clientHeight, M = 14;
    const off = px < M || py < M || px > w - M || py > h - M;
    if (off) {   // off the map: on its edge, in its direction, with its distance
      const cx = w / 2, cy = h / 2, dx = px - cx, dy = py - cy;
      const k = Math.min((w / 2 - M) / Math.abs(dx || 1e-9), (h / 2 - M) / Math.abs(dy || 1e-9));
      const dist = Math.hypot(frame.p[0] - view.cx, frame.p[1] - view.cy);
      px = cx + dx * k; py = cy + dy * k;
      mctx.fillStyle = "#222"; mctx.font = "12px system-ui, sans-serif";
      mctx.fillText(`p(t) ${dist.toFixed(0)} m`, Math.min(px + 10, w - 90), Math.max(py - 8, 12));
    }
    mctx.beginPath(); mctx.arc(px, py, 6, 0, 2 * Math.PI);
    if (off) { mctx.strokeStyle = "#ff7f0e"; mctx.lineWidth = 3; mctx.stroke(); }
    else { mctx.fillStyle = "#ff7f0e"; mctx.fill(); }
    const role = new Map(frame.v.map(([id, , , , rl]) => [id, rl]));
    for (const [id, tr] of trails) {           // trails
      if (tr.length < 2) continue;
      mctx.beginPath();
      tr.forEach(([, e, n], i) => { const [x, y] = toScreen(e, n); i ? mctx.lineTo(x, y) : mctx.moveTo(x, y); });
      mctx.strokeStyle = COLORS[role.get(id) || 0]; mctx.globalAlpha = 0.45; mctx.lineWidth = 2;
      mctx.stroke(); mctx.globalAlpha = 1;
    }
    const best = frame.advice ? frame.advice.best : null;
    drawn = [];
    for (const [id, e, n, hdg, rl] of frame.v) {   // the UAVs
      const [x, y] = toScreen(e, n);
      if (id === best) {
        mctx.beginPath(); mctx.arc(x, y, 15, 0, 2 * Math.PI);
        mctx.strokeStyle = "#000"; mctx.lineWidth = 3; mctx.stroke();
        const a = frame.advice;
        mctx.fillStyle = "#000"; mctx.font = "bold 12px system-ui, sans-serif";
        mctx.fillText(a.switch_now ? "switch now" : `switch in ${a.switch_in.toFixed(1)} s`,
                      x - 30, y + 30);
      }
      mctx.save(); mctx.translate(x, y); mctx.rotate(hdg || 0);
      mctx.beginPath(); mctx.moveTo(0, -12); mctx.lineTo(8, 9); mctx.lineTo(0, 5); mctx.lineTo(-8, 9);
      mctx.closePath(); mctx.fillStyle = COLORS[rl]; mctx.fill();
      mctx.beginPath(); mctx.arc(0, 0, 4, 0, 2 * Math.PI); mctx.fill();   // a solid centre
      mctx.restore();
      mctx.fillStyle = "#222"; mctx.font = "12px system-ui, sans-serif";
      mctx.fillText(String(id), x + 14, y - 10);
      drawn.push({id, x, y, role: ROLE_NAMES[rl], color: COLORS[rl]});
    }
    scaleBar();
    const ms = performance.now() - t0;
    stats.drawMs = 0.9 * stats.drawMs + 0.1 * ms;
    stats.drawMaxMs = Math.max(stats.drawMaxMs, ms);
  }

  function grid() {
    const step = niceStep(100 / view.scale);
    const w = map.clientWidth, h = map.clientHeight;
    const e0 = view.cx - w / 2 / view.scale, e1 = view.cx + w / 2 / view.scale;
    const n0 = view.cy - h / 2 / view.scale, n1 = view.cy + h / 2 / view.scale;
    mctx.strokeStyle = "#e6e6e0"; mctx.lineWidth = 1; mctx.beginPath();
    for (let e = Math.ceil(e0 / step) * step; e < e1; e += step) { const [x] = toScreen(e, 0); mctx.moveTo(x, 0); mctx.lineTo(x, h); }
    for (let n = Math.ceil(n0 / step) * step; n < n1; n += step) { const [, y] = toScreen(0, n); mctx.moveTo(0, y); mctx.lineTo(w, y); }
    mctx.stroke();
  }

  function niceStep(x) {
    const p = Math.pow(10, Math.floor(Math.log10(x)));
    return [1, 2, 5, 10].map((k) => k * p).find((s) => s >= x);
  }

  function scaleBar() {
    const m = niceStep(120 / view.scale), px = m * view.scale;
    const x = map.clientWidth - px - 16, y = map.clientHeight - 16;
    mctx.strokeStyle = "#222"; mctx.lineWidth = 2;
    mctx.beginPath(); mctx.moveTo(x, y); mctx.lineTo(x + px, y); mctx.stroke();
    mctx.fillStyle = "#222"; mctx.fillText(`${m} m  (north up)`, x, y - 5);
  }

  function drawCost() {
    const w = costCv.width, h = costCv.height;
    cctx.clearRect(0, 0, w, h);
    if (costs.length < 2) return;
    const t1 = costs[costs.length - 1][0], t0 = t1 - COST_S;
    let hi = 1;
    for (const [, c] of costs) hi = Math.max(hi, c);
    cctx.strokeStyle = "#ccc"; cctx.strokeRect(0.5, 0.5, w - 1, h - 1);
    cctx.beginPath();
    costs.forEach(([t, c], i) => {
      const x = (t - t0) / COST_S * w, y = h - 4 - c / hi * (h - 18);
      i ? cctx.lineTo(x, y) : cctx.moveTo(x, y);
    });
    cctx.strokeStyle = "#333"; cctx.lineWidth = 1.5; cctx.stroke();
    cctx.fillStyle = "#333"; cctx.font = "11px system-ui, sans-serif";
    cctx.fillText(`max ${hi.toExponential(2)}   now ${costs[costs.length - 1][1].toExponential(2)}   last ${COST_S} s`, 4, 11);
  }

  // ---- the stick: pad (mouse, touch), gamepad, arrow keys --------------------------------
  const stick = {pad: null, keys: new Set(), x: 0, y: 0, sentAt: 0, sent: null};

  function padValue(ev) {
    const b = stickCv.getBoundingClientRect();
    const rad = b.width / 2;
    let x = (ev.clientX - b.left - rad) / rad, y = -(ev.clientY - b.top - rad) / rad;
    const norm = Math.hypot(x, y);
    if (norm > 1) { x /= norm; y /= norm; }
    return [x, y];
  }
  stickCv.addEventListener("pointerdown", (ev) => {
    if (!holdsControl()) return;
    stickCv.setPointerCapture(ev.pointerId);
    stick.pad = padValue(ev);
    ev.preventDefault();
  });
  stickCv.addEventListener("pointermove", (ev) => { if (stick.pad) stick.pad = padValue(ev); });
  const padUp = () => { stick.pad = null; };   // released: back to centre
  stickCv.addEventListener("pointerup", padUp);
  stickCv.addEventListener("pointercancel", padUp);
  stickCv.addEventListener("lostpointercapture", padUp);

  function gamepadValue() {
    if (!navigator.getGamepads) return null;
    for (const gp of navigator.getGamepads()) {
      if (!gp || gp.axes.length < 2) continue;
      const x = gp.axes[0], y = -gp.axes[1];
      if (Math.hypot(x, y) > DEADZONE) return [x, y];
      if (gp.buttons[0] && gp.buttons[0].pressed) return null;
    }
    return null;
  }

  function stickValue() {
    if (stick.pad) return stick.pad;
    const gp = gamepadValue();
    if (gp) return gp;
    const k = stick.keys;
    const x = (k.has("ArrowRight") ? 1 : 0) - (k.has("ArrowLeft") ? 1 : 0);
    const y = (k.has("ArrowUp") ? 1 : 0) - (k.has("ArrowDown") ? 1 : 0);
    const norm = Math.hypot(x, y) || 1;
    return [x / norm, y / norm];
  }

  function stickTick(now) {
    [stick.x, stick.y] = holdsControl() ? stickValue() : [0, 0];
    if (!holdsControl()) { stick.sent = null; return; }
    const v = [Math.round(stick.x * 1000) / 1000, Math.round(stick.y * 1000) / 1000];
    const changed = !stick.sent || v[0] !== stick.sent[0] || v[1] !== stick.sent[1];
    if (now - stick.sentAt >= STICK_PERIOD_MS || (changed && now - stick.sentAt >= STICK_PERIOD_MS / 2)) {
      if (send({type: "stick", x: v[0], y: v[1]})) { stick.sentAt = now; stick.sent = v; }
    }
  }

  function drawStick() {
    const w = stickCv.width, rad = w / 2;
    sctx.clearRect(0, 0, w, w);
    sctx.strokeStyle = "#99a"; sctx.lineWidth = 1;
    sctx.beginPath(); sctx.arc(rad, rad, rad - 2, 0, 2 * Math.PI); sctx.stroke();
    sctx.beginPath(); sctx.moveTo(rad, 8); sctx.lineTo(rad, w - 8); sctx.moveTo(8, rad); sctx.lineTo(w - 8, rad); sctx.stroke();
    sctx.fillStyle = "#556"; sctx.font = "11px system-ui, sans-serif"; sctx.fillText("N", rad + 3, 14);
    const x = rad + stick.x * (rad - 16), y = rad - stick.y * (rad - 16);
    sctx.beginPath(); sctx.arc(x, y, 14, 0, 2 * Math.PI);
    sctx.fillStyle = holdsControl() ? "#1f77b4" : "#aab"; sctx.fill();
  }

  // ---- commands from the page ---------------------------------------------------------------
  map.addEventListener("pointerdown", (ev) => {
    const b = map.getBoundingClientRect();
    const x = ev.clientX - b.left, y = ev.clientY - b.top;
    let hit = null, best = PICK_PX;
    for (const d of drawn) {
      const dist = Math.hypot(d.x - x, d.y - y);
      if (dist <= best) { best = dist; hit = d; }
    }
    if (hit) send({type: "select", vehicle: hit.id});
  });
  map.addEventListener("wheel", (ev) => {
    view.scale *= Math.exp(-ev.deltaY * 0.001);
    view.scale = Math.min(20, Math.max(0.02, view.scale));
    dirty = true; ev.preventDefault();
  }, {passive: false});

  function accept() {
    const a = frame && frame.advice;
    if (a && a.best !== null) send({type: "select", vehicle: a.best});
  }
  function toggleManual() { send({type: holdsControl() ? "release" : "take"}); }
  $("accept").addEventListener("click", accept);
  $("manual").addEventListener("click", toggleManual);
  addEventListener("keydown", (ev) => {
    if (ev.key.startsWith("Arrow")) { stick.keys.add(ev.key); ev.preventDefault(); }
    else if (ev.key === "Enter") { accept(); ev.preventDefault(); }
    else if (ev.key === "m" || ev.key === "M") toggleManual();
  });
  addEventListener("keyup", (ev) => stick.keys.delete(ev.key));
  addEventListener("blur", () => { stick.keys.clear(); stick.pad = null; });   // centre

  // ---- the loop ---------------------------------------------------------------------------
  function loop(now) {
    stickTick(now);
    if (dirty) {
      dirty = false;
      drawMap(); drawCost();
      stats.drawn++; stats._n++;
    }
    drawStick();
    if (now - stats._t0 >= 1000) {
      stats.fps = stats._n * 1000 / (now - stats._t0); stats._n = 0; stats._t0 = now;
      statusLine();
    }
    requestAnimationFrame(loop);
  }
  addEventListener("resize", () => { dirty = true; });
  setInterval(statusLine, 500);

  function pixel(x, y) {   // the map's colour at CSS pixel (x, y), [r, g, b]
    const r = devicePixelRatio || 1;
    const px = mctx.getImageData(Math.round(x * r), Math.round(y * r), 1, 1).data;
    return [px[0], px[1], px[2]];
  }

  // What tests and tools/bench_station.py read (and a curious pilot at the console).
  window.station = {
    send,
    state: () => ({init, frame, ended, connected, holds: holdsControl(),
                   messages: [...$("messages").children].map((li) => ({cls: li.className, text: li.textContent}))}),
    // the UAVs as drawn last, with their place on the page and the map's colour there
    uavs: () => drawn.map((d) => {
      const b = map.getBoundingClientRect();
      return {...d, pageX: b.left + d.x, pageY: b.top + d.y, pixel: pixel(d.x, d.y), t: frame.t};
    }),
    pixel,
    stick: () => [stick.x, stick.y],
    stats,
  };
  connect();
  requestAnimationFrame(loop);
})();
