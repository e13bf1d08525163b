// bioai2d dashboard: a plain websocket client of the daemon (docs/websocket.md), no build step,
// no dependency, nothing loaded from elsewhere. It subscribes to the topics of the panels that are
// open; closing a panel unsubscribes them, so the daemon stops the stages behind it (demand).
// State for tests and the curious: window.dash.
"use strict";
(() => {
  // ------------------------------------------------------------------ model
  const PANELS = {
    pad: ["touch", "track"],
    scope: ["scope", "spike"],
    motion: ["touch", "track"],
    classifier: ["gesture", "emotion"],
    agent: ["mood", "action"],
    health: ["status"],
    prompt: ["status"],   // bioai2d collect's prompts are status events of kind "prompt"
  };
  const KEEP_TOUCH_S = 3.0;     // touch points stay on the pad this long (stream time)
  const KEEP_TRACK_S = 8.0;     // a track's trail is kept this long after its last point
  const SCOPE_WINDOW_S = 2.0;   // the scope shows the last 2 s
  const MOTION_WINDOW_S = 10.0; // force and speed history
  const GESTURES = ["touch", "pat", "stroke", "slap", "push", "tickle", "press", "knock"];
  const EMOTIONS = ["positive", "neutral", "negative"];
  // One colour family per track, early -> late (Fig. 3k: red -> blue), interpolated in RGB.
  const FAMILIES = [
    [[235, 52, 52], [52, 92, 235]],
    [[255, 170, 30], [30, 200, 180]],
    [[240, 90, 200], [120, 220, 70]],
    [[250, 230, 90], [150, 110, 255]],
  ];

  const dash = {
    connected: false, protocol: null, auth: false,
    available: [], subscribed: [], wanted: [],
    open: new Set(Object.keys(PANELS)),
    config: null,
    tNow: 0,
    touches: [],          // every touch event received (capped), {t, x, y, sigma_x, sigma_y, cov_xy, force, ...}
    tracks: new Map(),    // id -> {id, family, points: [{t, x, y}], last, ended}
    scope: [],            // bins {t, lo: [4], hi: [4]}
    spikes: [],           // spike times (s)
    force: [], speed: [], // [t, value]
    gesture: null, emotion: null, mood: null, action: null, prompt: null,
    stats: null, idle: new Set(), activeNodes: new Set(), events: [],
    rx: { msgs: 0, bytes: 0, byTopic: {} },
    rates: { msgs: 0, bytes: 0 },
    loadedAt: performance.now(), firstEventAt: null, helloAt: null,
  };
  window.dash = dash;

  // -------------------------------------------------------------- websocket
  let ws = null, backoff = 500, reqId = 0, trackFamilies = 0, pendingToken = null;
  const $ = (id) => document.getElementById(id);

  function wsUrl() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    return `${scheme}://${location.host}/`;
  }

  function token() {
    const m = /(?:^|[#&])token=([^&]+)/.exec(location.hash);
    if (m) {
      // Keep it for reconnects in this tab only, and take it out of the address bar.
      sessionStorage.setItem("bioai2d.token", decodeURIComponent(m[1]));
      history.replaceState(null, "", location.pathname + location.search);
    }
    return pendingToken || sessionStorage.getItem("bioai2d.token");
  }

  function connect() {
    ws = new WebSocket(wsUrl());
    ws.onopen = () => { backoff = 500; };
    ws.onmessage = (e) => onFrame(e.data);
    ws.onclose = (e) => {
      dash.connected = false; dash.subscribed = [];
      setConn(false, e.code === 1008 ? `closed: ${e.reason || "policy"}` : "reconnecting…");
      if (e.code === 1008 && /auth/.test(e.reason)) {
        sessionStorage.removeItem("bioai2d.token"); pendingToken = null;
        showAuth("That token was refused.");
        return;
      }
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 8000);
    };
  }

  function send(obj) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj)); }

  function onFrame(text) {
    dash.rx.msgs++; dash.rx.bytes += text.length;
    let m;
    try { m = JSON.parse(text); } catch { return; }
    if (m.op) return onReply(m);
    const topic = m.topic;
    dash.rx.byTopic[topic] = (dash.rx.byTopic[topic] || 0) + 1;
    if (dash.firstEventAt === null) dash.firstEventAt = performance.now();
    if (typeof m.t === "number" && topic !== "status") {
      if (m.t < dash.tNow - 30) resetTimeline(); // the stream started again (a new daemon, a new recording)
      if (m.t > dash.tNow) dash.tNow = m.t;
    }
    const h = HANDLERS[topic];
    if (h) h(m);
  }

  function onReply(m) {
    if (m.op === "auth_required") {
      dash.auth = true;
      const tok = token();
      if (tok) send({ op: "auth", token: tok }); else showAuth("");
    } else if (m.op === "hello") {
      resetTimeline(); // a new connection: perhaps a restarted daemon whose stream time starts at 0
      dash.connected = true; dash.protocol = m.protocol; dash.available = m.topics;
      dash.helloAt = dash.helloAt || performance.now();
      $("auth").classList.add("hidden");
      setConn(true, "live");
      syncSubscriptions();
    } else if (m.op === "subscribed") {
      dash.subscribed = m.topics;
    } else if (m.op === "error") {
      console.warn("bioai2d:", m.error);
    }
  }

  // The topics the open panels need, limited to those this daemon publishes.
  function wantedTopics() {
    const want = new Set();
    for (const p of dash.open) for (const t of PANELS[p]) if (dash.available.includes(t)) want.add(t);
    return [...want].sort();
  }

  function syncSubscriptions() {
    if (!dash.connected) return;
    const want = wantedTopics();
    dash.wanted = want;
    const have = new Set(dash.subscribed);
    const add = want.filter((t) => !have.has(t));
    const drop = [...have].filter((t) => !want.includes(t));
    if (add.length) send({ op: "subscribe", topics: add, id: ++reqId });
    if (drop.length) send({ op: "unsubscribe", topics: drop, id: ++reqId });
    if (!add.length && !drop.length && !dash.subscribed.length) send({ op: "subscribe", topics: [], id: ++reqId });
  }

  function setConn(on, text) {
    const el = $("conn");
    el.textContent = text; el.className = "pill " + (on ? "on" : "off");
  }

  function showAuth(msg) {
    $("auth").classList.remove("hidden");
    $("auth-msg").textContent = msg;
    $("auth-token").focus();
  }
  $("auth").addEventListener("submit", (e) => {
    e.preventDefault();
    pendingToken = $("auth-token").value.trim();
    if (pendingToken) sessionStorage.setItem("bioai2d.token", pendingToken);
    $("auth").classList.add("hidden");
    if (ws && ws.readyState <= 1) ws.close();
    setTimeout(connect, 50);
  });

  // ----------------------------------------------------------------- panels
  function setPanel(name, open) {
    if (open) dash.open.add(name); else dash.open.delete(name);
    document.querySelector(`[data-panel="${name}"]`).classList.toggle("hidden", !open);
    const box = $("reopen");
    box.innerHTML = "";
    for (const p of Object.keys(PANELS)) {
      if (dash.open.has(p)) continue;
      const b = document.createElement("button");
      b.textContent = "+ " + p; b.title = "reopen (subscribes " + PANELS[p].join(", ") + ")";
      b.onclick = () => setPanel(p, true);
      box.appendChild(b);
    }
    syncSubscriptions();
    dirty = true;
  }
  dash.setPanel = setPanel;
  for (const sec of document.querySelectorAll("[data-panel]")) {
    sec.querySelector(".close").addEventListener("click", () => setPanel(sec.dataset.panel, false));
  }
  // ?panels=pad,scope opens only those.
  const only = new URLSearchParams(location.search).get("panels");
  if (only) {
    const keep = new Set(only.split(","));
    for (const p of Object.keys(PANELS)) if (!keep.has(p)) setPanel(p, false);
  }

  // --------------------------------------------------------------- handlers
  const HANDLERS = {
    touch(m) {
      if (m.x === null || m.y === null) return;
      dash.touches.push(m);
      if (dash.touches.length > 5000) dash.touches.splice(0, 1000);
      if (m.force !== null) pushSeries(dash.force, m.t, m.force);
      $("force-now").textContent = m.force === null ? "–" : m.force.toFixed(2);
      dirty = true;
    },
    track(m) {
      let tr = dash.tracks.get(m.id);
      if (!tr) {
        tr = { id: m.id, family: trackFamilies++ % FAMILIES.length, points: [], ended: false };
        dash.tracks.set(m.id, tr);
      }
      if (m.x !== null && m.y !== null) tr.points.push({ t: m.t, x: m.x, y: m.y });
      tr.last = m.t; tr.ended = m.ended; tr.speed = m.speed;
      if (m.speed !== null && !m.ended) {
        pushSeries(dash.speed, m.t, m.speed);
        $("speed-now").textContent = m.speed.toFixed(0);
      }
      dirty = true;
    },
    scope(m) {
      const n = m.n, u = m.unit;
      for (let k = 0; k < n; k++) {
        const lo = [], hi = [];
        for (let c = 0; c < m.lo.length; c++) { lo.push(m.lo[c][k] * u); hi.push(m.hi[c][k] * u); }
        dash.scope.push({ t: m.t + k * m.dt, dt: m.dt, lo, hi });
      }
      const cut = m.t + n * m.dt - SCOPE_WINDOW_S - 0.5;
      let i = 0; while (i < dash.scope.length && dash.scope[i].t < cut) i++;
      if (i) dash.scope.splice(0, i);
      const end = m.t + n * m.dt;
      if (end > dash.tNow) dash.tNow = end;
      dirty = true;
    },
    spike(m) {
      dash.spikes.push(m.t);
      if (dash.spikes.length > 2000) dash.spikes.splice(0, 500);
      dirty = true;
    },
    gesture(m) { dash.gesture = m; renderVerdict("gesture", m, GESTURES); },
    emotion(m) { dash.emotion = m; renderVerdict("emotion", m, EMOTIONS); },
    mood(m) { dash.mood = m; renderMood(m); },
    action(m) {
      dash.action = m;
      $("action-id").textContent = m.id || "–";
      $("utterance").textContent = m.utterance ? `“${m.utterance}”` : "…";
    },
    status(m) {
      if (m.kind === "prompt") { dash.prompt = m; renderPrompt(m); return; }  // once a second: not an "event"
      if (m.kind === "stats") { dash.stats = m; renderHealth(); return; }
      if (m.kind === "demand") {
        dash.idle = new Set(m.idle || []); dash.activeNodes = new Set(m.active || []);
        renderHealth();
      }
      if (m.kind !== "stats") {
        dash.events.unshift(m);
        dash.events.length = Math.min(dash.events.length, 20);
        renderEvents();
      }
    },
  };

  // An enrolment prompt (bioai2d collect, docs/classifier.md): the step, and the seconds of it left.
  function renderPrompt(m) {
    const sec = $("panel-prompt");
    sec.classList.remove("unprompted");
    sec.classList.toggle("go", m.phase === "gesture");
    $("prompt-text").textContent = m.phase === "end" ? "Session ended" : m.text;
    $("prompt-left").textContent = typeof m.remaining === "number" && m.phase !== "ready" ? `${m.remaining} s` : "";
    $("prompt-meta").textContent = [m.participant, m.trial ? `trial ${m.trial}/${m.trials}` : "",
      m.emotion || "", m.video || ""].filter(Boolean).join(" · ");
  }

  function resetTimeline() {
    dash.tNow = 0;
    for (const k of ["touches", "scope", "spikes", "force", "speed"]) dash[k].length = 0;
    dash.tracks.clear();
    dirty = true;
  }

  function pushSeries(arr, t, v) {
    arr.push([t, v]);
    while (arr.length && arr[0][0] < t - MOTION_WINDOW_S - 1) arr.shift();
  }

  // -------------------------------------------------------------- rendering
  function bars(el, probs, order, nTop) {
    let names = order ? order.filter((k) => k in probs) : Object.keys(probs);
    for (const k of Object.keys(probs)) if (!names.includes(k)) names.push(k);
    if (nTop) names = names.sort((a, b) => probs[b] - probs[a]).slice(0, nTop);
    const top = names.reduce((a, b) => (probs[b] > (probs[a] ?? -1) ? b : a), names[0]);
    el.innerHTML = "";
    for (const k of names) {
      const p = probs[k] || 0;
      const row = document.createElement("div");
      row.className = "bar" + (k === top ? " top" : "");
      row.dataset.label = k;
      row.innerHTML = `<span class="name"></span><span class="track"><span class="fill"></span></span><span class="p"></span>`;
      row.querySelector(".name").textContent = k;
      row.querySelector(".fill").style.width = (100 * p).toFixed(1) + "%";
      row.querySelector(".p").textContent = (100 * p).toFixed(0) + "%";
      el.appendChild(row);
    }
  }

  function renderVerdict(kind, m, order) {
    $(kind + "-label").textContent = m.label || "–";
    bars($(kind + "-bars"), m.probs || {}, order);
    const g = dash.gesture, e = dash.emotion;
    const j = (g || e).joint ? `${(g || e).joint} (${(100 * ((g || e).joint_prob || 0)).toFixed(0)}%)` : "";
    $("verdict-meta").textContent = `episode from t = ${m.t_start.toFixed(1)} s · verdict at ${m.t.toFixed(1)} s` +
      (j ? ` · joint ${j}` : "");
  }

  function renderMood(m) {
    $("mood-label").textContent = m.label || "–";
    const va = `valence ${fmt(m.valence, 2)} · arousal ${fmt(m.arousal, 2)}`;
    $("mood-meta").textContent = `${m.coarse || ""} · ${va}${m.gesture ? " · from " + m.gesture + "/" + m.emotion : ""}`;
    $("agent-backend").textContent = m.backend ? `backend ${m.backend}${m.fallback ? " (fallback: " + m.fallback + ")" : ""}` : "";
    bars($("mood-bars"), m.probs || {}, null, 6);
  }

  function fmt(v, d) { return typeof v === "number" ? v.toFixed(d) : "–"; }

  function renderHealth() {
    const tb = document.querySelector("#health tbody");
    const st = dash.stats && dash.stats.stages;
    if (!st) {
      $("health-hint").textContent = "waiting for the first stats event…";
      return;
    }
    $("health-hint").textContent = `stats every ${fmt(dash.stats.interval, 1)} s` +
      (dash.stats.loop_lag_ms ? ` · event-loop lag p99 ${fmt(dash.stats.loop_lag_ms.p99, 2)} ms` : "");
    tb.innerHTML = "";
    for (const [name, s] of Object.entries(st)) {
      // A demand event is newer than the last stats: it decides the state.
      const active = dash.idle.size || dash.activeNodes.size ? !dash.idle.has(name) : s.active;
      const tr = document.createElement("tr");
      tr.dataset.stage = name;
      // A source is not called: its rate is what it emits (blocks/s).
      const cells = [name, s.kind, null, fmt(s.kind === "source" ? s.emit_rate : s.rate, 1), s.latency_ms ? fmt(s.latency_ms.p99, 2) : "–",
        s.queued, s.drops, s.errors, s.restarts];
      cells.forEach((v, i) => {
        const td = document.createElement("td");
        if (i === 2) {
          td.innerHTML = `<span class="chip ${active ? "active" : "idle"}">${active ? "active" : "idle"}</span>`;
          td.title = active ? "some consumer needs this stage" : "pruned: nothing subscribes to its outputs";
        } else td.textContent = v === null || v === undefined ? "–" : v;
        if (i >= 3) td.className = "num";
        if ((i === 6 && s.drops) || (i === 7 && s.errors) || (i === 8 && s.restarts)) td.className += " bad";
        tr.appendChild(td);
      });
      tb.appendChild(tr);
    }
  }

  function renderEvents() {
    const ul = $("events");
    ul.innerHTML = "";
    for (const m of dash.events.slice(0, 4)) {
      const li = document.createElement("li");
      if (["error", "restart", "reload_failed", "client_kicked"].includes(m.kind)) li.className = "warn";
      let what = m.kind;
      if (m.kind === "demand") what = `demand: idle ${(m.idle || []).join(", ") || "none"}`;
      else if (m.error) what += ": " + m.error;
      const wall = m.wall ? new Date(m.wall * 1000).toLocaleTimeString() : "";
      li.textContent = `${wall} ${m.node || "runtime"} ${what}`;
      ul.appendChild(li);
    }
  }

  // Canvases are drawn at device resolution, on animation frames, only when something changed.
  let dirty = true;
  function fit(cv) {
    const r = cv.getBoundingClientRect(), d = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(r.width * d)), h = Math.max(1, Math.round(r.height * d));
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    const ctx = cv.getContext("2d");
    ctx.setTransform(d, 0, 0, d, 0, 0);
    return [ctx, r.width, r.height];
  }

  function lerpRGB(a, b, f) {
    return `rgb(${a.map((v, i) => Math.round(v + (b[i] - v) * f)).join(",")})`;
  }

  function drawPad() {
    const cv = $("pad");
    if (!dash.open.has("pad") || !cv.offsetParent) return;
    const [ctx, w, h] = fit(cv);
    const W = dash.config ? dash.config.pad.width : 100, H = dash.config ? dash.config.pad.height : 100;
    const m = 26, s = Math.min((w - 2 * m) / W, (h - 2 * m) / H);
    const ox = (w - s * W) / 2, oy = (h + s * H) / 2; // pad origin (E3) on screen; y grows upwards
    const X = (x) => ox + x * s, Y = (y) => oy - y * s;
    dash.padTransform = { ox, oy, s }; // for tests: screen = (ox + x s, oy - y s) in CSS px
    ctx.clearRect(0, 0, w, h);
    ctx.fillStyle = "#111827"; ctx.fillRect(X(0), Y(H), W * s, H * s);
    ctx.strokeStyle = "#1f2a40"; ctx.lineWidth = 1;
    for (let g = 10; g < Math.max(W, H); g += 10) {
      if (g < W) { ctx.beginPath(); ctx.moveTo(X(g), Y(0)); ctx.lineTo(X(g), Y(H)); ctx.stroke(); }
      if (g < H) { ctx.beginPath(); ctx.moveTo(X(0), Y(g)); ctx.lineTo(X(W), Y(g)); ctx.stroke(); }
    }
    ctx.strokeStyle = "#3a4767"; ctx.lineWidth = 1.5; ctx.strokeRect(X(0), Y(H), W * s, H * s);
    ctx.fillStyle = "#8d99b3"; ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "center"; ctx.fillText("x (mm) →", X(W * 0.75), Y(0) + 14);
    ctx.save(); ctx.translate(X(0) - 16, Y(H * 0.75)); ctx.rotate(-Math.PI / 2); ctx.fillText("y (mm) →", 0, 0); ctx.restore();
    ctx.textAlign = "left";
    // Ticks at quarters of the pad (the axis titles sit at three quarters).
    for (const f of [0, 0.25, 0.5]) ctx.fillText(String(Math.round(f * W)), X(f * W) + 2, Y(0) + 12);
    ctx.textAlign = "right";
    for (const f of [0.25, 0.5]) ctx.fillText(String(Math.round(f * H)), X(0) - 3, Y(f * H) + 4);
    ctx.textAlign = "left";
    const el = dash.config ? dash.config.electrodes : [[W, H], [W, 0], [0, 0], [0, H]];
    el.forEach(([ex, ey], k) => {
      ctx.fillStyle = "#c9a227"; ctx.fillRect(X(ex) - 5, Y(ey) - 5, 10, 10);
      ctx.fillStyle = "#e6ebf5"; ctx.font = "bold 11px system-ui, sans-serif";
      ctx.fillText("E" + (k + 1), X(ex) + (ex > W / 2 ? -24 : 8), Y(ey) + (ey > H / 2 ? 16 : -8));
    });
    const now = dash.tNow;
    // Tracks: a trail per finger, early (family start) -> late (family end).
    const legend = [];
    for (const [id, tr] of dash.tracks) {
      if (now - tr.last > KEEP_TRACK_S) { dash.tracks.delete(id); continue; }
      const pts = tr.points.filter((p) => now - p.t <= KEEP_TRACK_S);
      tr.points = pts;
      if (pts.length < 1) continue;
      const [a, b] = FAMILIES[tr.family];
      const t0 = pts[0].t, t1 = Math.max(pts[pts.length - 1].t, t0 + 1e-6);
      ctx.lineWidth = 3; ctx.lineCap = "round";
      for (let i = 1; i < pts.length; i++) {
        ctx.strokeStyle = lerpRGB(a, b, (pts[i].t - t0) / (t1 - t0));
        ctx.beginPath(); ctx.moveTo(X(pts[i - 1].x), Y(pts[i - 1].y)); ctx.lineTo(X(pts[i].x), Y(pts[i].y)); ctx.stroke();
      }
      const p = pts[pts.length - 1];
      ctx.fillStyle = lerpRGB(a, b, 1);
      ctx.beginPath(); ctx.arc(X(p.x), Y(p.y), tr.ended ? 3 : 5, 0, 2 * Math.PI); ctx.fill();
      legend.push([id, a, b, tr.ended]);
    }
    // Touches: the estimate and its 1σ / 2σ covariance ellipses, fading with age.
    while (dash.touches.length && now - dash.touches[0].t > 60) dash.touches.shift();
    for (const t of dash.touches) {
      const age = now - t.t;
      if (age > KEEP_TOUCH_S || age < -1) continue;
      const alpha = Math.max(0.08, 1 - age / KEEP_TOUCH_S);
      const sx = t.sigma_x || t.sigma || 0, sy = t.sigma_y || t.sigma || 0, c = t.cov_xy || 0;
      // Eigen-decomposition of [[sx², c], [c, sy²]].
      const A = sx * sx, B = sy * sy, tr2 = (A + B) / 2, d = Math.sqrt(((A - B) / 2) ** 2 + c * c);
      const l1 = Math.max(tr2 + d, 0), l2 = Math.max(tr2 - d, 0), ang = 0.5 * Math.atan2(2 * c, A - B);
      ctx.strokeStyle = `rgba(90,169,255,${alpha * 0.9})`; ctx.lineWidth = 1;
      for (const k of [1, 2]) {
        ctx.setLineDash(k === 2 ? [3, 3] : []);
        ctx.beginPath();
        ctx.ellipse(X(t.x), Y(t.y), Math.max(k * Math.sqrt(l1) * s, 1), Math.max(k * Math.sqrt(l2) * s, 1), -ang, 0, 2 * Math.PI);
        ctx.stroke();
      }
      ctx.setLineDash([]);
      ctx.fillStyle = `rgba(255,255,255,${alpha})`;
      ctx.beginPath(); ctx.arc(X(t.x), Y(t.y), 2.5, 0, 2 * Math.PI); ctx.fill();
    }
    const lg = $("pad-legend"), key = legend.map((l) => l[0] + (l[3] ? "e" : "")).join(",");
    if (lg.dataset.key !== key) {
      lg.dataset.key = key;
      lg.innerHTML = legend.length ? "" : "no finger on the pad";
      for (const [id, a, b, ended] of legend) {
        // Built with the CSSOM: the page's CSP refuses inline style attributes.
        const span = document.createElement("span"), ramp = document.createElement("span");
        ramp.className = "ramp";
        ramp.style.background = `linear-gradient(90deg,${lerpRGB(a, b, 0)},${lerpRGB(a, b, 1)})`;
        span.append(`track ${id}: early`, ramp, `late${ended ? " (ended)" : ""}`);
        lg.appendChild(span);
      }
    }
  }

  const CH_COLORS = ["#ff6b6b", "#ffd166", "#4ecdc4", "#a78bfa"];
  const scale = [50e-6, 50e-6, 50e-6, 50e-6]; // per-channel half range (V), eased

  function drawScope() {
    const cv = $("scope");
    if (!dash.open.has("scope") || !cv.offsetParent) return;
    const [ctx, w, h] = fit(cv);
    ctx.clearRect(0, 0, w, h);
    const left = 64, right = 8, top = 4, rows = 4, rh = (h - top - 18) / rows;
    const t1 = dash.scope.length ? dash.scope[dash.scope.length - 1].t + dash.scope[dash.scope.length - 1].dt : dash.tNow;
    const t0 = t1 - SCOPE_WINDOW_S;
    const X = (t) => left + ((t - t0) / SCOPE_WINDOW_S) * (w - left - right);
    const vis = dash.scope.filter((b) => b.t >= t0);
    for (let c = 0; c < rows; c++) {
      let peak = 20e-6;
      for (const b of vis) peak = Math.max(peak, Math.abs(b.lo[c]), Math.abs(b.hi[c]));
      scale[c] = peak > scale[c] ? peak : scale[c] * 0.97 + peak * 0.03;
      const mid = top + c * rh + rh / 2, k = (rh / 2 - 3) / scale[c];
      ctx.fillStyle = c % 2 ? "#141b2a" : "#121826"; ctx.fillRect(left, top + c * rh, w - left - right, rh);
      ctx.strokeStyle = "#263049"; ctx.beginPath(); ctx.moveTo(left, mid); ctx.lineTo(w - right, mid); ctx.stroke();
      ctx.strokeStyle = CH_COLORS[c]; ctx.lineWidth = 1.2;
      ctx.beginPath();
      for (const b of vis) {
        const x = X(b.t + b.dt / 2);
        ctx.moveTo(x, mid - b.hi[c] * k); ctx.lineTo(x, mid - b.lo[c] * k + 0.5);
      }
      ctx.stroke();
      ctx.fillStyle = CH_COLORS[c]; ctx.font = "bold 12px system-ui, sans-serif"; ctx.textAlign = "left";
      ctx.fillText("E" + (c + 1), 6, mid - 2);
      ctx.fillStyle = "#8d99b3"; ctx.font = "11px system-ui, sans-serif";
      ctx.fillText("±" + volts(scale[c]), 6, mid + 12);
    }
    // Spikes: a tick across the four channels and a marker on top.
    ctx.strokeStyle = "rgba(255,255,255,0.35)"; ctx.fillStyle = "#ffffff"; ctx.lineWidth = 1;
    for (const ts of dash.spikes) {
      if (ts < t0 || ts > t1) continue;
      const x = X(ts);
      ctx.beginPath(); ctx.moveTo(x, top + 8); ctx.lineTo(x, top + rows * rh); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(x - 4, top); ctx.lineTo(x + 4, top); ctx.lineTo(x, top + 7); ctx.fill();
    }
    ctx.fillStyle = "#8d99b3"; ctx.font = "11px system-ui, sans-serif"; ctx.textAlign = "center";
    for (let s = Math.ceil(t0 * 2) / 2; s <= t1; s += 0.5) ctx.fillText(s.toFixed(1) + " s", X(s), h - 4);
    // Spike rate over the last second of stream time.
    const n = dash.spikes.filter((ts) => ts > t1 - 1 && ts <= t1).length;
    $("spike-rate").textContent = `${n} spikes/s`;
  }

  function volts(v) {
    return v >= 1e-3 ? (v * 1e3).toFixed(v >= 1e-2 ? 0 : 1) + " mV" : (v * 1e6).toFixed(0) + " µV";
  }

  function drawMotion() {
    const cv = $("motion");
    if (!dash.open.has("motion") || !cv.offsetParent) return;
    const [ctx, w, h] = fit(cv);
    ctx.clearRect(0, 0, w, h);
    const now = dash.tNow, t0 = now - MOTION_WINDOW_S;
    const X = (t) => 4 + ((t - t0) / MOTION_WINDOW_S) * (w - 8);
    const series = [[dash.force, "#ffb547", "force N", 1], [dash.speed, "#5aa9ff", "speed mm/s", 0]];
    series.forEach(([arr, col, name, row]) => {
      const y0 = row ? h - 4 : h / 2 - 6, hh = h / 2 - 10;
      const pts = arr.filter((p) => p[0] >= t0);
      const mx = Math.max(row ? 0.5 : 50, ...pts.map((p) => p[1]));
      ctx.fillStyle = "#8d99b3"; ctx.font = "11px system-ui, sans-serif"; ctx.textAlign = "left";
      ctx.fillText(`${name} (max ${mx.toFixed(row ? 1 : 0)})`, 6, y0 - hh + 10);
      ctx.strokeStyle = col; ctx.fillStyle = col; ctx.lineWidth = 1.5;
      if (row) { // force: one dot per touch
        for (const [t, v] of pts) { ctx.beginPath(); ctx.arc(X(t), y0 - (v / mx) * hh, 2, 0, 7); ctx.fill(); }
      } else {
        ctx.beginPath();
        pts.forEach(([t, v], i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(t), y0 - (v / mx) * hh));
        ctx.stroke();
      }
    });
  }

  function frame() {
    if (dirty) {
      dirty = false;
      try { drawPad(); drawScope(); drawMotion(); } catch (e) { console.error(e); }
    }
    requestAnimationFrame(frame);
  }

  // Once a second: clock, traffic, and a redraw so that old points fade without new events.
  let lastRx = { msgs: 0, bytes: 0, at: performance.now() };
  setInterval(() => {
    const t = performance.now(), dt = (t - lastRx.at) / 1000;
    dash.rates = { msgs: (dash.rx.msgs - lastRx.msgs) / dt, bytes: (dash.rx.bytes - lastRx.bytes) / dt };
    lastRx = { msgs: dash.rx.msgs, bytes: dash.rx.bytes, at: t };
    $("traffic").textContent = `${dash.rates.msgs.toFixed(0)} msg/s · ${(dash.rates.bytes / 1024).toFixed(1)} kB/s` +
      ` · ${dash.subscribed.filter((x) => x !== "status").join(", ") || "no topics"}`;
    $("clock").textContent = `t = ${dash.tNow.toFixed(1)} s`;
    dirty = true;
  }, 1000);
  window.addEventListener("resize", () => { dirty = true; });

  fetch("config.json").then((r) => r.json()).then((c) => { dash.config = c; dirty = true; })
    .catch(() => {}).finally(() => { renderHealth(); connect(); requestAnimationFrame(frame); });
})();
