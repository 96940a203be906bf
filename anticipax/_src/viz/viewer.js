// anticipax viewer: responses drawn on 2-D canvases with a perspective camera (no WebGL, no
// libraries, works offline). The page embeds its data as JSON in <script id="anticipax-data">.
// World: Y up, metres. Drag a panel to orbit, wheel to zoom, space to play or pause, arrows to step.
"use strict";

(function () {
  const DATA = JSON.parse(document.getElementById("anticipax-data").textContent);
  const PHASE_COLOURS = {
    appearance: "#6c757d", startle: "#e0a100", sustained: "#2f7ed8", contact: "#d62728",
    hold: "#9467bd", recovery: "#2ca02c",
  };
  const SIDE_COLOURS = [[70, 110, 200], [225, 120, 40], [120, 124, 132]];  // left, right, middle
  const BACKGROUND = "#f4f5f7";

  const state = {
    t: 0, playing: false, speed: 1, loop: true, page: 0,
    yaw: 0.9, pitch: 0.4, distance: 1.0, last: null,
  };
  const scenes = DATA.scenes;
  const perPage = Math.max(1, DATA.per_page || scenes.length);
  const pages = Math.max(1, Math.ceil(scenes.length / perPage));
  let shown = [];

  const el = (id) => document.getElementById(id);
  const panels = el("panels"), timeline = el("timeline"), scrub = el("scrub");

  function duration() {
    return Math.max(...shown.map((s) => (s.T - 1) * s.dt), 1e-3);
  }

  // ---- camera ------------------------------------------------------------------------------
  function camera(scene, w, h) {
    const d = scene.stature * 2.0 * state.distance;
    const cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
    const tgt = scene.target;
    const eye = [tgt[0] + d * cp * Math.sin(state.yaw), tgt[1] + d * sp, tgt[2] + d * cp * Math.cos(state.yaw)];
    const f = norm(sub(tgt, eye));
    const r = norm(cross(f, [0, 1, 0]));
    const u = cross(r, f);
    const focal = 0.5 * h / Math.tan(0.5 * 0.75);
    return { eye, f, r, u, focal, w, h };
  }
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };
  const NEAR = 0.05;

  function project(cam, p) {
    const v = sub(p, cam.eye);
    const z = dot(v, cam.f);
    return { x: cam.w / 2 + cam.focal * dot(v, cam.r) / z, y: cam.h / 2 - cam.focal * dot(v, cam.u) / z, z };
  }

  function line(ctx, cam, a, b) {
    const pa = project(cam, a), pb = project(cam, b);
    if (pa.z < NEAR || pb.z < NEAR) return;
    ctx.moveTo(pa.x, pa.y);
    ctx.lineTo(pb.x, pb.y);
  }

  // ---- per-frame data ----------------------------------------------------------------------
  function frameOf(scene, t) {
    return Math.max(0, Math.min(scene.T - 1, Math.round(t / scene.dt)));
  }
  const vec = (flat, i) => [flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]];

  function phaseAt(scene, t) {
    if (!scene.hit) return "clip (the object misses)";
    let name = "clip";
    for (const ph of scene.phases) {
      if (ph.end > ph.start && t >= ph.start) name = t < ph.end ? ph.name : "clip";
    }
    return name;
  }

  // ---- drawing -----------------------------------------------------------------------------
  function drawGround(ctx, cam, scene) {
    const c = scene.target, y = scene.floor, half = 3.0, step = 0.5;
    const x0 = Math.round(c[0] / step) * step, z0 = Math.round(c[2] / step) * step;
    ctx.strokeStyle = "#d5d8dd";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let k = -half; k <= half + 1e-9; k += step) {
      for (let s = -half; s < half - 1e-9; s += step / 2) {  // short pieces: clipped at the near plane
        line(ctx, cam, [x0 + k, y, z0 + s], [x0 + k, y, z0 + s + step / 2]);
        line(ctx, cam, [x0 + s, y, z0 + k], [x0 + s + step / 2, y, z0 + k]);
      }
    }
    ctx.stroke();
  }

  function drawSupport(ctx, cam, scene, f) {
    const hull = scene.hulls[f];
    const y = scene.floor;
    if (hull.length >= 4) {
      ctx.beginPath();
      for (let i = 0; i < hull.length; i += 2) {
        const p = project(cam, [hull[i], y, hull[i + 1]]);
        if (i === 0) ctx.moveTo(p.x, p.y); else ctx.lineTo(p.x, p.y);
      }
      ctx.closePath();
      ctx.fillStyle = "rgba(44, 160, 44, 0.22)";
      ctx.strokeStyle = "rgba(30, 120, 30, 0.9)";
      ctx.lineWidth = 1.5;
      ctx.fill();
      ctx.stroke();
    }
    const m = scene.margin[f];
    const p = project(cam, [scene.com[2 * f], y, scene.com[2 * f + 1]]);
    if (p.z > NEAR) {
      ctx.beginPath();
      ctx.arc(p.x, p.y, 5, 0, 2 * Math.PI);
      ctx.fillStyle = m === null ? "#888" : (m >= 0 ? "#111" : "#d62728");
      ctx.fill();
    }
  }

  function drawTrajectory(ctx, cam, scene) {
    ctx.save();
    ctx.setLineDash([6, 5]);
    ctx.strokeStyle = "rgba(90, 90, 90, 0.7)";
    ctx.lineWidth = 1.2;
    ctx.beginPath();
    let prev = null;
    for (let i = 0; i < scene.T; i++) {
      const b = scene.ball[i];
      if (b === null) { prev = null; continue; }
      if (prev) line(ctx, cam, prev, b);
      prev = b;
    }
    ctx.stroke();
    ctx.restore();
  }

  function bodyItems(cam, scene, f) {
    const items = [];
    const C = scene.radii.length;
    for (let c = 0; c < C; c++) {
      const base = (f * C + c) * 6;
      const a = scene.capsules.slice(base, base + 3), b = scene.capsules.slice(base + 3, base + 6);
      items.push({ kind: "capsule", a: project(cam, a), b: project(cam, b), r: scene.radii[c], side: scene.sides[c] });
    }
    const J = scene.parents.length;
    for (let j = 0; j < J; j++) {
      if (!scene.bone_drawn[j]) continue;
      items.push({ kind: "bone", a: project(cam, vec(scene.joints, f * J + scene.parents[j])), b: project(cam, vec(scene.joints, f * J + j)) });
    }
    const E = scene.end_parents.length;
    for (let e = 0; e < E; e++) {
      if (!scene.end_drawn[e]) continue;
      items.push({ kind: "bone", a: project(cam, vec(scene.joints, f * J + scene.end_parents[e])), b: project(cam, vec(scene.end_sites, f * E + e)) });
    }
    return items.filter((it) => it.a.z > NEAR && it.b.z > NEAR);
  }

  function drawBall(ctx, cam, scene, f) {
    const b = scene.ball[f];
    if (b === null) return null;
    const p = project(cam, b);
    if (p.z < NEAR) return null;
    return {
      z: p.z, draw() {
        const r = Math.max(2, cam.focal * scene.ball_radius / p.z);
        const g = ctx.createRadialGradient(p.x - r / 3, p.y - r / 3, r / 5, p.x, p.y, r);
        g.addColorStop(0, "#ffb27a");
        g.addColorStop(1, "#c0392b");
        ctx.globalAlpha = f >= scene.after_contact_frame ? 0.35 : 1.0;
        ctx.beginPath();
        ctx.arc(p.x, p.y, r, 0, 2 * Math.PI);
        ctx.fillStyle = g;
        ctx.fill();
        ctx.globalAlpha = 1.0;
      },
    };
  }

  function drawBody(ctx, cam, scene, f) {
    const items = bodyItems(cam, scene, f).map((it) => ({ ...it, z: 0.5 * (it.a.z + it.b.z) }));
    const ball = drawBall(ctx, cam, scene, f);
    const all = ball ? items.concat([ball]) : items;
    all.sort((p, q) => q.z - p.z);  // painter: far first
    const zmin = Math.min(...all.map((it) => it.z)), zmax = Math.max(...all.map((it) => it.z));
    ctx.lineCap = "round";
    for (const it of all) {
      if (it.draw) { it.draw(); continue; }
      ctx.beginPath();
      ctx.moveTo(it.a.x, it.a.y);
      ctx.lineTo(it.b.x, it.b.y);
      if (it.kind === "bone") {
        ctx.strokeStyle = "rgba(40, 40, 48, 0.8)";
        ctx.lineWidth = 1.5;
        ctx.stroke();
        continue;
      }
      const shade = zmax > zmin ? 0.75 + 0.25 * (zmax - it.z) / (zmax - zmin) : 1.0;
      const rgb = SIDE_COLOURS[it.side < 0 ? 2 : it.side].map((v) => Math.round(v * shade));
      const width = Math.max(2, 2 * cam.focal * it.r / it.z);
      ctx.strokeStyle = "rgba(25, 25, 30, 0.9)";
      ctx.lineWidth = width + 2;
      ctx.stroke();
      ctx.strokeStyle = `rgb(${rgb[0]}, ${rgb[1]}, ${rgb[2]})`;
      ctx.lineWidth = width;
      ctx.stroke();
    }
  }

  function drawPanel(panel) {
    const { canvas, scene, info } = panel;
    const ctx = canvas.getContext("2d");
    const w = canvas.width, h = canvas.height;
    ctx.fillStyle = BACKGROUND;
    ctx.fillRect(0, 0, w, h);
    const f = frameOf(scene, state.t);
    const cam = camera(scene, w, h);
    drawGround(ctx, cam, scene);
    drawSupport(ctx, cam, scene, f);
    drawTrajectory(ctx, cam, scene);
    drawBody(ctx, cam, scene, f);
    const m = scene.margin[f];
    info.textContent = `${phaseAt(scene, state.t)} · frame ${f} · margin ${m === null ? "–" : (100 * m).toFixed(1) + " cm"}`;
  }

  function drawTimeline() {
    const ctx = timeline.getContext("2d");
    const w = timeline.width, h = timeline.height, dur = duration();
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, w, h);
    const rows = shown.length, rowH = (h - 18) / Math.max(rows, 1);
    const x = (t) => 8 + (w - 16) * t / dur;
    shown.forEach((s, i) => {
      const y = 4 + i * rowH;
      ctx.fillStyle = "#e9ecef";
      ctx.fillRect(x(0), y, x((s.T - 1) * s.dt) - x(0), rowH - 4);
      for (const ph of s.phases) {
        ctx.fillStyle = PHASE_COLOURS[ph.name] || "#999";
        if (ph.end > ph.start) ctx.fillRect(x(ph.start), y, Math.max(1, x(ph.end) - x(ph.start)), rowH - 4);
        else ctx.fillRect(x(ph.start) - 1, y - 2, 3, rowH);
      }
    });
    ctx.font = "11px sans-serif";
    ctx.fillStyle = "#333";
    for (let t = 0; t <= dur + 1e-9; t += dur > 4 ? 1 : 0.5) ctx.fillText(`${t.toFixed(1)} s`, x(t) - 8, h - 3);
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x(state.t), 0);
    ctx.lineTo(x(state.t), h - 14);
    ctx.stroke();
  }

  function draw() {
    shown.forEach((s, i) => drawPanel(panelList[i]));
    drawTimeline();
    scrub.max = duration();
    scrub.value = state.t;
    el("clock").textContent = `${state.t.toFixed(3)} s / ${duration().toFixed(2)} s`;
    el("play").textContent = state.playing ? "Pause" : "Play";
  }

  // ---- panels and pages ----------------------------------------------------------------------
  let panelList = [];
  function buildPage() {
    shown = scenes.slice(state.page * perPage, (state.page + 1) * perPage);
    panels.innerHTML = "";
    panelList = shown.map((scene) => {
      const box = document.createElement("div");
      box.className = "panel";
      const title = document.createElement("div");
      title.className = "title";
      title.textContent = scene.label;
      const canvas = document.createElement("canvas");
      const info = document.createElement("div");
      info.className = "info";
      const metrics = document.createElement("div");
      metrics.className = "metrics";
      metrics.textContent = scene.summary;
      box.append(title, canvas, info, metrics);
      panels.append(box);
      attachOrbit(canvas);
      return { canvas, scene, info };
    });
    el("page").textContent = pages > 1 ? `samples ${state.page * perPage + 1}–${state.page * perPage + shown.length} of ${scenes.length}` : "";
    el("prev").disabled = state.page === 0;
    el("next").disabled = state.page >= pages - 1;
    el("pager").style.display = pages > 1 ? "" : "none";
    resize();
  }

  function resize() {
    const n = Math.max(1, shown.length);
    const cols = Math.min(n, window.innerWidth > 900 ? 3 : 1);
    const w = Math.floor((panels.clientWidth || window.innerWidth) / cols) - 12;
    for (const p of panelList) {
      p.canvas.width = Math.max(200, w);
      p.canvas.height = Math.max(200, Math.round(0.75 * w));
    }
    timeline.width = Math.max(300, timeline.clientWidth || window.innerWidth - 20);
    timeline.height = 18 + 16 * Math.max(1, shown.length);
    draw();
  }

  // ---- interaction -------------------------------------------------------------------------
  function attachOrbit(canvas) {
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      state.yaw -= 0.01 * (e.clientX - drag[0]);
      state.pitch = Math.max(-0.2, Math.min(1.4, state.pitch + 0.01 * (e.clientY - drag[1])));
      drag = [e.clientX, e.clientY];
      draw();
    });
    canvas.addEventListener("pointerup", () => { drag = null; });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      state.distance = Math.max(0.3, Math.min(4, state.distance * Math.exp(0.001 * e.deltaY)));
      draw();
    }, { passive: false });
  }

  function seek(t) {
    state.t = Math.max(0, Math.min(duration(), t));
    draw();
  }

  function timelineTime(e) {
    const r = timeline.getBoundingClientRect();
    return duration() * (e.clientX - r.left - 8) / (r.width - 16);
  }
  let scrubbing = false;
  timeline.addEventListener("pointerdown", (e) => { scrubbing = true; state.playing = false; seek(timelineTime(e)); });
  timeline.addEventListener("pointermove", (e) => { if (scrubbing) seek(timelineTime(e)); });
  window.addEventListener("pointerup", () => { scrubbing = false; });
  scrub.addEventListener("input", () => { state.playing = false; seek(parseFloat(scrub.value)); });
  el("play").addEventListener("click", () => toggle());
  el("speed").addEventListener("change", (e) => { state.speed = parseFloat(e.target.value); });
  el("loop").addEventListener("change", (e) => { state.loop = e.target.checked; });
  el("prev").addEventListener("click", () => { state.page = Math.max(0, state.page - 1); buildPage(); });
  el("next").addEventListener("click", () => { state.page = Math.min(pages - 1, state.page + 1); buildPage(); });
  window.addEventListener("resize", resize);
  window.addEventListener("keydown", (e) => {
    const dt = shown.length ? shown[0].dt : 1 / 30;
    if (e.key === " ") { e.preventDefault(); toggle(); }
    else if (e.key === "ArrowRight") seek(state.t + dt);
    else if (e.key === "ArrowLeft") seek(state.t - dt);
  });

  function toggle() {
    if (!state.playing && state.t >= duration() - 1e-9) state.t = 0;
    state.playing = !state.playing;
    state.last = null;
    draw();
    if (state.playing) requestAnimationFrame(tick);
  }

  function tick(now) {
    if (!state.playing) return;
    if (state.last !== null) {
      let t = state.t + state.speed * (now - state.last) / 1000;
      if (t > duration()) {
        if (state.loop) t = 0; else { t = duration(); state.playing = false; }
      }
      state.t = t;
      draw();
    }
    state.last = now;
    if (state.playing) requestAnimationFrame(tick);
  }

  for (const s of scenes) {
    if (s.after_contact_frame === null) s.after_contact_frame = Infinity;
  }
  buildPage();
  seek(DATA.start_s || 0);
  window.anticipaxViewer = { seek, time: () => state.t, duration, toggle, scenes: scenes.length, ready: true };
})();
