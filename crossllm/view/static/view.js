// crossllm live view: follows /events (Server-Sent Events) and draws the run.
// Plain JavaScript, no build step, no dependency. Remote text only ever goes in via textContent.
"use strict";

(() => {
  const PALETTE = ["#4cc9f0", "#f72585", "#ffd166", "#06d6a0", "#ff8c42", "#b388ff", "#ef476f", "#90be6d",
                   "#4361ee", "#f9c74f", "#43aa8b", "#e56b6f"];
  const ARM_SHORT = {KEEP_CURRENT: "keep", ADOPT_BEST_SHARED: "adopt", SMALL_MUTATION: "mutate",
                     EXPLORE_NEW: "explore", HYBRID_WITH_BEST: "hybrid"};
  const ADVICE_FOLD = 140;  // characters of an advice text shown folded
  const PHASE_TEXT = {idle: "waiting for the run", joining: "joining", boundary: "boundary", running: "running",
                      committing: "committing", finishing: "finishing", done: "done", failed: "failed",
                      stopped: "stopped"};

  const S = {run: null, robots: [], rounds: [], llm: null, trails: {}, offset: 0, events: 0, version: -1};
  const view = {state: S, frame: {robots: [], goal: null}, renders: 0, connected: false, paused: false};
  // Space (or a click on the link indicator) freezes the picture; the stream goes on underneath
  view.pause = (on) => {
    view.paused = on === undefined ? !view.paused : Boolean(on);
    if (!view.paused) schedule();
    showLink();
    return view.paused;
  };
  window.crossllmView = view;

  // -- helpers -----------------------------------------------------------------------------------
  const $ = (id) => document.getElementById(id);
  function el(tag, props, ...children) {
    const node = document.createElement(tag);
    if (props) {
      for (const [k, v] of Object.entries(props)) {
        if (v === null || v === undefined) continue;
        if (k === "class") node.className = v;
        else if (k === "title") node.title = v;
        else if (k === "color") node.style.background = v;
        else if (k === "width") node.style.width = v;
        else node.setAttribute(k, v);
      }
    }
    for (const child of children) {
      if (child === null || child === undefined || child === false) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }
  function fill(node, ...children) {
    node.replaceChildren(...children.filter((c) => c !== null && c !== undefined && c !== false));
  }
  const colorOf = (robot) => PALETTE[(robot.slot >= 0 ? robot.slot : 0) % PALETTE.length];
  const fmt = (v, digits = 1) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));
  function ms(v) {
    if (v === null || v === undefined) return "–";
    return v >= 1000 ? `${(v / 1000).toFixed(v >= 10000 ? 0 : 1)} s` : `${Math.round(v)} ms`;
  }
  function median(values) {
    if (!values.length) return null;
    const s = [...values].sort((a, b) => a - b);
    const mid = s.length >> 1;
    return s.length % 2 ? s[mid] : (s[mid - 1] + s[mid]) / 2;
  }
  function fit(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return {ctx, w: w / dpr, h: h / dpr};
  }

  // -- the stream --------------------------------------------------------------------------------
  let source = null;
  function connect() {
    if (source) source.close();
    source = new EventSource("/events");
    source.onopen = () => { view.connected = true; showLink(); };
    source.onerror = () => { view.connected = false; showLink(); };
    source.onmessage = (event) => {
      let d;
      try { d = JSON.parse(event.data); } catch (e) { return; }
      if (!apply(d)) { connect(); return; }  // a trail out of step: start over with a full state
      S.events += 1;
      schedule();
    };
  }
  function showLink() {
    const node = $("link");
    const kind = view.connected ? "live" : "connecting";
    node.className = `link link-${kind}${view.paused ? " paused" : ""}`;
    node.textContent = (view.connected ? "live" : "reconnecting…") + (view.paused ? " · paused (space)" : "");
  }
  function apply(d) {
    if (d.reset) S.trails = {};
    for (const name of ["run", "robots", "rounds", "llm"]) if (name in d) S[name] = d[name];
    if (d.trails) {
      for (const [rid, t] of Object.entries(d.trails)) {
        const have = S.trails[rid];
        if (t.from === 0) S.trails[rid] = {gen: t.gen, points: t.points};
        else if (have && have.gen === t.gen && have.points.length === t.from) have.points.push(...t.points);
        else return false;
      }
    }
    if (d.server_ms) S.offset = d.server_ms - Date.now();
    if (typeof d.version === "number") S.version = d.version;
    return true;
  }

  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; if (!view.paused) render(); });
  }

  // -- rendering ---------------------------------------------------------------------------------
  function render() {
    view.renders += 1;
    renderHeader();
    renderWorld();
    renderRobots();
    renderAdvice();
    renderLlm();
    renderChart();
    renderRounds();
    renderFooter();
  }

  function renderHeader() {
    const run = S.run;
    if (!run) return;
    $("run-id").textContent = run.run_id;
    $("run-id").title = run.run_id;
    const phase = $("phase");
    phase.className = `phase phase-${run.phase}`;
    phase.textContent = PHASE_TEXT[run.phase] || run.phase;
    phase.title = run.message || run.world_phase || "";
    $("roundtick").textContent = `round ${run.round} · tick ${run.tick}`;
    const c = run.config;
    const parts = [];
    if (c) {
      parts.push(`${c.config} · seed ${c.seed} · K ${c.rounds} · T_max ${c.max_ticks}`);
      parts.push(`${c.controller}${c.board ? " · board" : ""}${c.ucb ? " · UCB" : ""} · LLM ${c.llm}`);
    }
    if (run.message && !["running"].includes(run.phase)) parts.push(run.message);
    if (run.runs > 1) parts.push(`run ${run.runs} under this id`);
    $("meta").textContent = parts.join("   |   ");
  }

  function worldBounds() {
    const c = S.run && S.run.config;
    if (c) return {lo: c.world.min - 0.5, hi: c.world.max + 0.5, goal: c.goal, min: c.world.min, max: c.world.max};
    return {lo: -50.5, hi: 50.5, goal: null, min: -50, max: 50};
  }

  function drawArrow(ctx, x, y, headingDeg, size, color, hollow) {
    const a = ((headingDeg || 0) * Math.PI) / 180;  // 0 = north, clockwise
    const dx = Math.sin(a), dy = -Math.cos(a);
    const px = -dy, py = dx;
    ctx.beginPath();
    ctx.moveTo(x + dx * size * 1.25, y + dy * size * 1.25);
    ctx.lineTo(x - dx * size * 0.8 + px * size * 0.85, y - dy * size * 0.8 + py * size * 0.85);
    ctx.lineTo(x - dx * size * 0.35, y - dy * size * 0.35);
    ctx.lineTo(x - dx * size * 0.8 - px * size * 0.85, y - dy * size * 0.8 - py * size * 0.85);
    ctx.closePath();
    if (hollow) { ctx.strokeStyle = color; ctx.lineWidth = 2; ctx.stroke(); }
    else { ctx.fillStyle = color; ctx.fill(); ctx.strokeStyle = "#0b0f18"; ctx.lineWidth = 1.5; ctx.stroke(); }
  }

  function renderWorld() {
    const canvas = $("world");
    const {ctx, w, h} = fit(canvas);
    const b = worldBounds();
    const pad = 26;
    const side = Math.min(w, h) - pad - 8;
    const ox = pad, oy = 8;
    const size = b.hi - b.lo;
    const X = (x) => ox + ((x - b.lo) / size) * side;
    const Y = (y) => oy + ((b.hi - y) / size) * side;
    ctx.clearRect(0, 0, w, h);
    ctx.fillStyle = "#0c111b";
    ctx.fillRect(ox, oy, side, side);
    // grid: a line every 10 patches, stronger every 50; axis labels
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#6f7a90";
    for (let v = Math.ceil(b.min / 10) * 10; v <= b.max; v += 10) {
      ctx.strokeStyle = v === 0 ? "#35405a" : v % 50 === 0 ? "#27314a" : "#1a2233";
      ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(X(v), oy); ctx.lineTo(X(v), oy + side); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(ox, Y(v)); ctx.lineTo(ox + side, Y(v)); ctx.stroke();
      if (v % 25 === 0 || (b.max - b.min) <= 40) {
        ctx.textAlign = "center"; ctx.textBaseline = "top"; ctx.fillText(String(v), X(v), oy + side + 4);
        ctx.textAlign = "right"; ctx.textBaseline = "middle"; ctx.fillText(String(v), ox - 5, Y(v));
      }
    }
    ctx.strokeStyle = "#3a4660"; ctx.lineWidth = 1.5; ctx.strokeRect(ox, oy, side, side);
    const cell = side / size;
    const frame = {robots: [], goal: null, side, origin: [ox, oy], cell, obstacles: 0};
    // obstacles (issue #11): inclusive patch rectangles [x0, y0, x1, y1]
    const obstacles = (S.run && S.run.config && S.run.config.world.obstacles) || [];
    for (const [x0, y0, x1, y1] of obstacles) {
      ctx.fillStyle = "#5b6478"; ctx.strokeStyle = "#8a93a8"; ctx.lineWidth = 1;
      ctx.fillRect(X(x0 - 0.5), Y(y1 + 0.5), (x1 - x0 + 1) * cell, (y1 - y0 + 1) * cell);
      ctx.strokeRect(X(x0 - 0.5), Y(y1 + 0.5), (x1 - x0 + 1) * cell, (y1 - y0 + 1) * cell);
      frame.obstacles += 1;
    }
    // goal patch with a halo
    if (b.goal) {
      const [gx, gy] = b.goal;
      ctx.fillStyle = "rgba(255, 209, 102, 0.16)";
      ctx.beginPath(); ctx.arc(X(gx), Y(gy), Math.max(10, cell * 3), 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = "#ffd166";
      ctx.fillRect(X(gx - 0.5), Y(gy + 0.5), Math.max(cell, 4), Math.max(cell, 4));
      ctx.strokeStyle = "#ffd166"; ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.arc(X(gx), Y(gy), Math.max(7, cell * 1.8), 0, 2 * Math.PI); ctx.stroke();
      ctx.fillStyle = "#ffd166"; ctx.font = "600 12px system-ui, sans-serif"; ctx.textAlign = "left";
      ctx.textBaseline = "top"; ctx.fillText("goal", X(gx) + Math.max(9, cell * 2), Y(gy) + 6);
      frame.goal = [X(gx), Y(gy)];
    }
    ctx.save();
    ctx.beginPath(); ctx.rect(ox, oy, side, side); ctx.clip();
    // starts, trails
    for (const r of S.robots) {
      const color = colorOf(r);
      ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.globalAlpha = 0.7;
      ctx.beginPath(); ctx.arc(X(r.start[0]), Y(r.start[1]), 5, 0, 2 * Math.PI); ctx.stroke();
      const trail = S.trails[r.id];
      if (trail && trail.points.length > 1) {
        ctx.globalAlpha = 0.85; ctx.lineWidth = 2.2; ctx.lineJoin = "round"; ctx.lineCap = "round";
        ctx.beginPath();
        const torus = S.run && S.run.config && S.run.config.world.topology === "torus";
        trail.points.forEach(([x, y], i) => {
          const prev = trail.points[i - 1];
          const jump = prev && torus && (Math.abs(x - prev[0]) > size / 2 || Math.abs(y - prev[1]) > size / 2);
          if (i === 0 || jump) ctx.moveTo(X(x), Y(y)); else ctx.lineTo(X(x), Y(y));
        });
        ctx.stroke();
      }
      ctx.globalAlpha = 1;
    }
    // labels, then the robots on top of everything
    ctx.font = "700 12px system-ui, sans-serif"; ctx.textAlign = "left"; ctx.textBaseline = "middle";
    for (const r of S.robots) {
      const px = X(r.x), py = Y(r.y);
      ctx.lineWidth = 3; ctx.strokeStyle = "#0c111b"; ctx.strokeText(r.id, px + 12, py - 11);
      ctx.fillStyle = colorOf(r); ctx.fillText(r.id, px + 12, py - 11);
    }
    for (const r of S.robots) {
      const color = colorOf(r);
      const px = X(r.x), py = Y(r.y);
      drawArrow(ctx, px, py, r.heading, 9, color, false);
      frame.robots.push({id: r.id, px, py, heading: r.heading, color, done: r.done});
    }
    ctx.restore();
    view.frame = frame;
    // legend
    const legend = $("legend");
    fill(legend, 
      ...S.robots.map((r) => el("span", null, el("span", {class: "sw", color: colorOf(r)}), `${r.id} `,
        el("span", {class: "sub-inline"}, r.model))),
      el("span", null, el("span", {class: "sw", color: "#ffd166"}), "goal"),
      el("span", null, "○ start · line: this round's trail"),
    );
    const exact = S.robots.some((r) => r.trail_exact);
    $("world-note").textContent = S.robots.length
      ? `heading ${S.robots.some((r) => r.heading_from === "motion") ? "from motion" : "exact"}; trail ${exact ? "from the round's ticks" : "at 10 Hz"}`
      : "";
  }

  function policyCell(r) {
    if (!r.policy_round) return el("td", null, "–");
    const kind = r.source === "llm" ? "llm" : r.source && r.source.startsWith("fallback") ? "fallback" : "default";
    const p = r.policy;  // the values of the last board's round (the robot keeps its policy)
    return el("td", null,
      el("span", {class: `tag ${kind}`}, `p${r.policy_round} · ${r.source}`),
      p ? el("span", {class: "sub"}, `p${r.policy_values_round}: step ${fmt(p.step_size, 2)}/${fmt(p.near_step_size, 2)} · turn ${fmt(p.max_turn_deg, 0)}° · align ${fmt(p.align_threshold_deg, 0)}° · near ${fmt(p.near_distance, 0)}`) : null,
    );
  }

  function armCell(r) {
    if (!r.arm && !r.next_arm) return el("td", {class: "arms"}, el("span", {class: "sub"}, "–"));
    return el("td", {class: "arms"},
      el("span", {class: "tag"}, ARM_SHORT[r.arm] || r.arm || "–"),
      el("span", {class: "arrow"}, "→"),
      el("span", {class: "tag"}, ARM_SHORT[r.next_arm] || r.next_arm || "–"),
      el("span", {class: "sub"}, r.credit === null || r.credit === undefined ? `round ${r.arm_round}` : `round ${r.arm_round} · credit ${fmt(r.credit, 3)}`),
    );
  }

  function renderRobots() {
    const rows = S.robots.map((r) => {
      const call = r.last_call;
      const llm = r.pending
        ? el("td", {class: "num"}, el("span", {class: "tag llm"}, "calling…"))
        : el("td", {class: "num"}, call ? ms(call.latency_ms) : "–",
             call ? el("span", {class: "sub"}, `p${call.round} ${call.stage}${call.fallback && call.fallback !== "none" ? ` · ${call.fallback}` : ""}`) : null);
      const status = r.done ? (r.distance !== null && r.distance < 1 ? "at goal" : "done") : null;
      return el("tr", null,
        el("td", null, el("span", {class: "robot-id"}, el("span", {class: "sw", color: colorOf(r)}), r.id),
          el("span", {class: "sub"}, r.model || "")),
        el("td", {class: "num"}, fmt(r.distance, 1), el("span", {class: "sub"}, `(${fmt(r.x, 1)}, ${fmt(r.y, 1)}) ${r.heading === null ? "" : `${fmt(r.heading, 0)}°`}`)),
        el("td", {class: "action"}, status ? el("span", {class: "tag ok"}, status) : (r.action ? r.action.toLowerCase().replaceAll("_", " ") : "–")),
        policyCell(r),
        armCell(r),
        llm,
      );
    });
    fill($("robots").tBodies[0], ...rows);
  }

  // the advice texts a person unfolded stay unfolded while the table is redrawn (robot -> field)
  const unfolded = new Set();
  function foldable(rid, field, label, text) {
    if (!text) return null;
    const key = `${rid}/${field}`;
    const short = text.length > ADVICE_FOLD ? `${text.slice(0, ADVICE_FOLD - 1)}…` : text;
    if (short === text) return el("div", {class: "advice-text", "data-field": field}, el("b", null, label), text);
    const node = el("details", {class: "advice-text", "data-field": field},
      el("summary", {title: "unfold"}, el("b", null, label), short),
      el("div", null, el("b", null, label), text));
    node.open = unfolded.has(key);
    node.addEventListener("toggle", () => { if (node.open) unfolded.add(key); else unfolded.delete(key); });
    return node;
  }

  function diffCell(a) {
    if (!a.diff) return el("td", null, el("span", {class: "sub"}, a.round > 1 ? "previous policy not seen" : "first policy"));
    if (!a.diff.length) return el("td", null, el("span", {class: "sub"}, "no field changed"));
    return el("td", null, ...a.diff.map(([field, old, now]) => el("span", {class: "diff", title: `${field}: ${old} → ${now}`},
      `${field} `, el("span", {class: "old"}, String(old)), " → ", el("span", {class: "new"}, String(now)))));
  }

  function renderAdvice() {
    const rows = S.robots.map((r) => {
      const a = r.advice;
      const name = el("td", null, el("span", {class: "robot-id"}, el("span", {class: "sw", color: colorOf(r)}), r.id),
        el("span", {class: "sub"}, r.cost_usd ? `$${r.cost_usd.toFixed(4)}` : ""));
      if (!a) return el("tr", null, name, el("td", {colspan: "4"}, el("span", {class: "sub"}, "no policy installed yet")));
      const kind = a.source === "llm" ? "ok" : a.source === "default" ? "default" : "fallback";
      return el("tr", {"data-robot": r.id},
        name,
        el("td", null, `p${a.round}`, el("span", {class: "sub"}, a.mode || (a.round === 1 ? "init" : "–"))),
        el("td", null, el("span", {class: `tag ${kind}`}, a.result)),
        el("td", null, foldable(r.id, "summary", "summary", a.summary), foldable(r.id, "rationale", "why", a.rationale),
          !a.summary && !a.rationale ? el("span", {class: "sub"}, "no text") : null),
        diffCell(a),
      );
    });
    fill($("advice").tBodies[0], ...rows);
  }

  function renderLlm() {
    const llm = S.llm;
    const box = $("inflight");
    if (!llm) { fill(box, el("div", {class: "idle"}, "no LLM calls yet")); return; }
    const now = Date.now() + S.offset;
    const inflight = llm.inflight || [];
    const longest = Math.max(1500, ...inflight.map((c) => now - c.since_ms), llm.latency_max || 0);
    if (!inflight.length) {
      fill(box, el("div", {class: "idle"}, "no call in flight"));
    } else {
      fill(box, ...inflight.map((c) => {
        const age = Math.max(0, now - c.since_ms);
        return el("div", {class: "call"},
          el("span", null, el("b", null, c.robot), ` ${c.stage} → p${c.round}`),
          el("div", {class: "bar"}, el("i", {width: `${Math.min(100, (100 * age) / longest)}%`})),
          el("span", {class: "t"}, ms(age)));
      }));
    }
    const stats = [`${llm.calls} call${llm.calls === 1 ? "" : "s"}`];
    if (llm.latency_p50 !== null) stats.push(`p50 ${ms(llm.latency_p50)}`, `max ${ms(llm.latency_max)}`);
    if (llm.fallbacks) stats.push(`${llm.fallbacks} fallback${llm.fallbacks === 1 ? "" : "s"}`);
    if (llm.tick_calls) stats.push(`${llm.tick_calls} tick-level`);
    if (llm.cost_usd) stats.push(`$${llm.cost_usd.toFixed(4)}`);
    $("llm-stats").textContent = stats.join(" · ");
    fill($("recent").tBodies[0], ...(llm.recent || []).slice(0, 9).map((c) => el("tr", null,
      el("td", null, el("b", null, c.robot)),
      el("td", null, `p${c.round}`),
      el("td", null, c.stage),
      el("td", {class: "num"}, ms(c.latency_ms)),
      el("td", null, c.fallback && c.fallback !== "none"
        ? el("span", {class: "tag fallback", title: c.error || ""}, `fallback: ${c.fallback}`)
        : el("span", {class: "tag ok"}, c.retries ? `parsed · ${c.retries} retr${c.retries === 1 ? "y" : "ies"}` : "parsed")),
    )));
  }

  function roundsData() {
    const rounds = S.rounds || [];
    return rounds.map((row) => {
      const ticks = Object.values(row.cells).filter((c) => c.ok && c.tick !== null).map((c) => c.tick);
      return {round: row.round, cells: row.cells, median: median(ticks)};
    });
  }

  function renderChart() {
    const canvas = $("chart");
    const {ctx, w, h} = fit(canvas);
    ctx.clearRect(0, 0, w, h);
    const data = roundsData();
    const c = S.run && S.run.config;
    const K = Math.max(c ? c.rounds : 1, data.length ? data[data.length - 1].round : 1, 2);
    let top = 0;
    for (const row of data) for (const cell of Object.values(row.cells)) if (cell.ok && cell.tick !== null) top = Math.max(top, cell.tick);
    top = top > 0 ? top : (c ? Math.min(c.max_ticks, 100) : 100);
    const step = [5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 5000, 10000].find((s) => top / s <= 5) || 20000;
    top = Math.ceil((top * 1.05) / step) * step;
    const L = 48, R = 12, T = 34, B = 28;
    const X = (k) => L + ((k - 1) / (K - 1)) * (w - L - R);
    const Y = (t) => T + (1 - Math.min(t, top) / top) * (h - T - B);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#6f7a90"; ctx.textAlign = "right"; ctx.textBaseline = "middle";
    for (let t = 0; t <= top; t += step) {
      ctx.strokeStyle = t === 0 ? "#35405a" : "#1f2838"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(L, Y(t)); ctx.lineTo(w - R, Y(t)); ctx.stroke();
      ctx.fillText(String(t), L - 6, Y(t));
    }
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    const kstep = K <= 12 ? 1 : K <= 30 ? 5 : K <= 100 ? 10 : Math.ceil(K / 10 / 10) * 10;
    for (let k = 1; k <= K; k += 1) if (k === 1 || k % kstep === 0) ctx.fillText(String(k), X(k), h - B + 6);
    ctx.fillStyle = "#ff5d73"; ctx.textAlign = "right"; ctx.textBaseline = "middle"; ctx.fillText("TO", L - 6, T - 18);
    ctx.strokeStyle = "#3a2430"; ctx.setLineDash([2, 4]);
    ctx.beginPath(); ctx.moveTo(L, T - 18); ctx.lineTo(w - R, T - 18); ctx.stroke(); ctx.setLineDash([]);
    if (!data.length) {
      ctx.fillStyle = "#6f7a90"; ctx.textAlign = "center"; ctx.font = "13px system-ui, sans-serif";
      ctx.fillText("no round has ended yet", (L + w - R) / 2, (T + h - B) / 2);
      return;
    }
    for (const r of S.robots) {
      const color = colorOf(r);
      ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = 2;
      ctx.beginPath();
      let open = false;
      for (const row of data) {
        const cell = row.cells[r.id];
        if (!cell || cell.tick === null) { open = false; continue; }
        const y = cell.ok ? Y(cell.tick) : T - 18;
        if (!open) { ctx.moveTo(X(row.round), y); open = true; } else ctx.lineTo(X(row.round), y);
      }
      ctx.globalAlpha = 0.9; ctx.stroke(); ctx.globalAlpha = 1;
      for (const row of data) {
        const cell = row.cells[r.id];
        if (!cell || cell.tick === null) continue;
        if (cell.ok) { ctx.beginPath(); ctx.arc(X(row.round), Y(cell.tick), 3.2, 0, 2 * Math.PI); ctx.fill(); }
        else {
          const x = X(row.round), y = T - 18;
          ctx.beginPath(); ctx.moveTo(x - 4, y - 4); ctx.lineTo(x + 4, y + 4); ctx.moveTo(x + 4, y - 4); ctx.lineTo(x - 4, y + 4);
          ctx.stroke();
        }
      }
    }
    ctx.strokeStyle = "#e6ebf5"; ctx.lineWidth = 1.5; ctx.setLineDash([6, 4]); ctx.beginPath();
    let open = false;
    for (const row of data) {
      if (row.median === null) { open = false; continue; }
      if (!open) { ctx.moveTo(X(row.round), Y(row.median)); open = true; } else ctx.lineTo(X(row.round), Y(row.median));
    }
    ctx.stroke(); ctx.setLineDash([]);
  }

  function renderRounds() {
    const table = $("rounds");
    const robots = S.robots;
    const data = roundsData();
    fill(table.tHead, el("tr", null, el("th", null, "round"),
      ...robots.map((r) => el("th", null, el("span", {class: "robot-id"}, el("span", {class: "sw", color: colorOf(r)}), r.id))),
      el("th", null, "median")));
    const current = S.run ? S.run.round : 0;
    const final = S.run && ["done", "failed", "stopped"].includes(S.run.phase);
    const body = (final ? data : data.slice().reverse()).map((row) => el("tr", {class: row.round === current && S.run.phase !== "done" ? "current" : null},
      el("td", {class: "round"}, String(row.round)),
      ...robots.map((r) => {
        const cell = row.cells[r.id];
        if (!cell || cell.tick === null) return el("td", {"data-robot": r.id}, cell && cell.arm ? el("span", {class: "arm"}, ARM_SHORT[cell.arm] || cell.arm) : "·");
        return el("td", {class: cell.ok ? "ok" : "to", "data-robot": r.id, "data-tick": String(cell.tick), "data-ok": cell.ok ? "1" : "0", title: cell.ok ? `success at tick ${cell.tick}` : `timeout after ${cell.tick} ticks`},
          cell.ok ? String(cell.tick) : "TO", cell.arm ? el("span", {class: "arm"}, ARM_SHORT[cell.arm] || cell.arm) : null);
      }),
      el("td", null, row.median === null ? "–" : fmt(row.median, row.median % 1 ? 1 : 0))));
    fill(table.tBodies[0], ...body);
    const done = data.filter((row) => Object.keys(row.cells).length);
    if (done.length) {
      const foot = el("tr", null, el("td", null, "success · median"),
        ...robots.map((r) => {
          const cells = done.map((row) => row.cells[r.id]).filter((c) => c && c.tick !== null);
          const ok = cells.filter((c) => c.ok).map((c) => c.tick);
          return el("td", null, `${ok.length}/${cells.length} · ${ok.length ? fmt(median(ok), median(ok) % 1 ? 1 : 0) : "–"}`);
        }),
        el("td", null, (() => {
          const all = done.flatMap((row) => Object.values(row.cells).filter((c) => c.ok && c.tick !== null).map((c) => c.tick));
          return all.length ? fmt(median(all), median(all) % 1 ? 1 : 0) : "–";
        })()));
      fill(table.tFoot, foot);
    } else fill(table.tFoot, );
    const c = S.run && S.run.config;
    $("rounds-note").textContent = c ? `${data.length} of ${c.rounds} rounds${final ? "" : ", newest first"} · committed ${S.run.committed}` : "";
    const ex = S.run && S.run.exports;
    const box = $("exports");
    if (ex) {
      const s = ex.summary || {};
      fill(box, "exports written to ", el("b", null, ex.out_dir), `: ${ex.records} records, ${ex.ticks} ticks, ${ex.llm_calls} LLM calls`,
        s.successes !== undefined ? ` · ${s.successes}/${s.records} successes, median ${fmt(s.median, 1)}` : "");
    } else fill(box, );
  }

  function renderFooter() {
    const run = S.run;
    if (!run) return;
    fill($("presence"), ...(run.presence.length ? run.presence.map((who) => el("span", {class: "chip"}, who))
      : [el("span", null, "no service of this run is up")]));
    const rej = run.rejected || {total: 0, by_reason: {}};
    const reasons = Object.entries(rej.by_reason).map(([k, v]) => `${k} ${v}`).join(", ");
    const services = Object.entries(run.services || {}).filter(([, v]) => v > 0).map(([k, v]) => `${k} ${v}`).join(", ");
    fill($("counts"), 
      el("span", null, el("b", null, String(run.messages)), " messages · "),
      el("span", {class: rej.total ? "bad" : null, title: reasons}, el("b", null, String(rej.total)), " rejected by the view" + (reasons ? ` (${reasons})` : "")),
      rej.overflow ? el("span", {class: "bad"}, ` · ${rej.overflow} dropped (queue full)`) : null,
      services ? el("span", {title: services}, ` · rejected by the services: ${services}`) : null,
      ` · zenoh ${run.link}`,
    );
  }

  window.addEventListener("resize", schedule);
  window.addEventListener("keydown", (event) => {
    if (event.code === "Space" && !event.repeat) { event.preventDefault(); view.pause(); }
  });
  $("link").addEventListener("click", () => view.pause());
  setInterval(() => { if (!view.paused && S.llm && S.llm.inflight && S.llm.inflight.length) renderLlm(); }, 200);
  connect();
})();
