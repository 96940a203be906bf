// anticipax viewer: responses drawn in 3-D with three.js (inlined before this script as
// globalThis.THREE; nothing is fetched, so the page works offline). The page embeds its data as
// JSON in <script id="anticipax-data">. World: Y up, metres.
// Drag a panel to orbit, wheel to zoom, space to play or pause, arrows to step.
"use strict";

(function () {
  const THREE = globalThis.THREE;
  const DATA = JSON.parse(document.getElementById("anticipax-data").textContent);
  const PHASE_COLOURS = {
    appearance: "#6c757d", startle: "#e0a100", sustained: "#2f7ed8", contact: "#d62728",
    hold: "#9467bd", recovery: "#2ca02c",
  };
  const SIDE_COLOURS = [0x466ec8, 0xe17828, 0x787c84];  // left, right, middle
  const BACKGROUND = 0xf4f5f7, GROUND = 0xe6e8eb, GHOST = 0x8a93a0, BALL = 0xd0452f;
  const UP = new THREE.Vector3(0, 1, 0);

  const state = {
    t: 0, playing: false, speed: 1, loop: true, page: 0, yaw: 0.9, pitch: 0.35, distance: 1.0, last: null,
    ghost: true, follow: true, shading: "lit",
  };
  const scenes = DATA.scenes;
  const perPage = Math.max(1, DATA.per_page || scenes.length);
  const pages = Math.max(1, Math.ceil(scenes.length / perPage));
  let shown = [], panelList = [];
  let webgl = true;

  const el = (id) => document.getElementById(id);
  const panels = el("panels"), timeline = el("timeline"), scrub = el("scrub");
  const vec = (flat, i) => new THREE.Vector3(flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]);

  function duration() {
    return Math.max(...shown.map((s) => (s.T - 1) * s.dt), 1e-3);
  }
  function frameOf(scene, t) {
    return Math.max(0, Math.min(scene.T - 1, Math.round(t / scene.dt)));
  }
  function phaseAt(scene, t) {
    if (!scene.hit) return "clip (the object misses)";
    let name = "clip";
    for (const ph of scene.phases) {
      if (ph.end > ph.start && t >= ph.start) name = t < ph.end ? ph.name : "clip";
    }
    return name;
  }

  // ---- materials: each lit one has a flat twin of the same colour (setShading) -------------------
  function material(colour, extra = {}) {
    const lit = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.62, metalness: 0.04, ...extra });
    const flat = new THREE.MeshBasicMaterial({ color: colour, ...extra });
    return { lit, flat };
  }
  function mesh(geometry, mat, shadow) {
    const m = new THREE.Mesh(geometry, mat.lit);
    m.userData.materials = mat;
    m.castShadow = shadow;
    return m;
  }

  // ---- one panel: its own renderer, scene and camera ---------------------------------------------
  const CYLINDER = new THREE.CylinderGeometry(1, 1, 1, 20, 1, true);
  const SPHERE = new THREE.SphereGeometry(1, 20, 14);

  function capsuleSet(root, count, mat, shadow) {
    const parts = [];
    for (let c = 0; c < count; c++) {
      const p = [mesh(CYLINDER, mat[c], shadow), mesh(SPHERE, mat[c], shadow), mesh(SPHERE, mat[c], shadow)];
      p.forEach((m) => root.add(m));
      parts.push(p);
    }
    return parts;
  }

  function placeCapsules(parts, flat, radii, f) {
    const C = radii.length, a = new THREE.Vector3(), b = new THREE.Vector3(), d = new THREE.Vector3();
    for (let c = 0; c < C; c++) {
      const base = (f * C + c) * 6;
      a.set(flat[base], flat[base + 1], flat[base + 2]);
      b.set(flat[base + 3], flat[base + 4], flat[base + 5]);
      const [cyl, s0, s1] = parts[c], r = radii[c];
      d.subVectors(b, a);
      const len = d.length();
      cyl.position.addVectors(a, b).multiplyScalar(0.5);
      if (len > 1e-9) cyl.quaternion.setFromUnitVectors(UP, d.divideScalar(len));
      cyl.scale.set(r, Math.max(len, 1e-6), r);
      s0.position.copy(a);
      s1.position.copy(b);
      s0.scale.setScalar(r);
      s1.scale.setScalar(r);
    }
  }

  function boneList(scene) {
    const list = [];
    const J = scene.parents.length, E = scene.end_parents.length;
    for (let j = 0; j < J; j++) if (scene.bone_drawn[j]) list.push([scene.parents[j], j, false]);
    for (let e = 0; e < E; e++) if (scene.end_drawn[e]) list.push([scene.end_parents[e], e, true]);
    return list;
  }

  function buildPanel(scene, canvas) {
    let renderer;
    try {
      renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
    } catch (err) {
      webgl = false;
      return null;
    }
    renderer.shadowMap.enabled = true;
    renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    const world = new THREE.Scene();
    world.background = new THREE.Color(BACKGROUND);
    const camera = new THREE.PerspectiveCamera(43, 4 / 3, 0.02, 200);

    const sky = new THREE.HemisphereLight(0xffffff, 0x6f737a, 1.5);
    const sun = new THREE.DirectionalLight(0xffffff, 2.4);
    sun.castShadow = true;
    sun.shadow.mapSize.set(1024, 1024);
    const reach = Math.max(1.5, 1.4 * scene.stature);
    Object.assign(sun.shadow.camera, { left: -reach, right: reach, top: reach, bottom: -reach, near: 0.1, far: 12 * reach });
    sun.shadow.camera.updateProjectionMatrix();
    world.add(sky, sun, sun.target);

    const floor = scene.floor;
    const ground = mesh(new THREE.PlaneGeometry(80, 80), material(GROUND), false);
    ground.rotation.x = -Math.PI / 2;
    ground.position.set(scene.target[0], floor, scene.target[2]);
    ground.receiveShadow = true;
    const grid = new THREE.GridHelper(30, 60, 0xc4c8ce, 0xd3d6db);
    grid.position.set(Math.round(scene.target[0] * 2) / 2, floor + 0.001, Math.round(scene.target[2] * 2) / 2);
    world.add(ground, grid);

    const sideMats = [0, 1, 2].map((s) => material(SIDE_COLOURS[s]));
    const bodyMats = scene.sides.map((s) => sideMats[s < 0 ? 2 : s]);
    const body = new THREE.Group();
    const capsules = capsuleSet(body, scene.radii.length, bodyMats, true);
    world.add(body);

    let ghost = null;
    if (scene.ghost) {
      const gm = material(GHOST, { transparent: true, opacity: 0.3, depthWrite: false });
      const group = new THREE.Group();
      ghost = { group, parts: capsuleSet(group, scene.radii.length, scene.radii.map(() => gm), false) };
      group.renderOrder = 2;
      world.add(group);
    }

    const bones = boneList(scene);
    const bonePos = new Float32Array(bones.length * 6);
    const boneGeo = new THREE.BufferGeometry();
    boneGeo.setAttribute("position", new THREE.BufferAttribute(bonePos, 3).setUsage(THREE.DynamicDrawUsage));
    const sticks = new THREE.LineSegments(boneGeo, new THREE.LineBasicMaterial({ color: 0x26262e }));
    world.add(sticks);

    // the object, its path, the support polygon and the projected COM
    const ballMat = material(BALL, { transparent: true, opacity: 1.0 });
    const ball = mesh(new THREE.SphereGeometry(Math.max(scene.ball_radius, 0.005), 28, 18), ballMat, true);
    world.add(ball);
    const path = scene.ball.filter((b) => b !== null).map((b) => new THREE.Vector3(b[0], b[1], b[2]));
    if (path.length > 1) {
      const line = new THREE.Line(new THREE.BufferGeometry().setFromPoints(path),
        new THREE.LineDashedMaterial({ color: 0x5a5a5a, dashSize: 0.08, gapSize: 0.06 }));
      line.computeLineDistances();
      world.add(line);
    }
    const hullMax = Math.max(3, ...scene.hulls.map((h) => h.length / 2));
    const fill = new Float32Array((hullMax - 2) * 9), edge = new Float32Array((hullMax + 1) * 3);
    const fillGeo = new THREE.BufferGeometry(), edgeGeo = new THREE.BufferGeometry();
    fillGeo.setAttribute("position", new THREE.BufferAttribute(fill, 3).setUsage(THREE.DynamicDrawUsage));
    edgeGeo.setAttribute("position", new THREE.BufferAttribute(edge, 3).setUsage(THREE.DynamicDrawUsage));
    const support = new THREE.Mesh(fillGeo, new THREE.MeshBasicMaterial({
      color: 0x2ca02c, transparent: true, opacity: 0.3, side: THREE.DoubleSide, depthWrite: false }));
    const outline = new THREE.Line(edgeGeo, new THREE.LineBasicMaterial({ color: 0x1e781e }));
    const com = new THREE.Mesh(new THREE.CircleGeometry(0.03, 24), new THREE.MeshBasicMaterial({ color: 0x111111 }));
    com.rotation.x = -Math.PI / 2;
    support.renderOrder = outline.renderOrder = com.renderOrder = 1;
    world.add(support, outline, com);

    const pelvisAt = (f) => vec(scene.joints, f * scene.parents.length + scene.pelvis);

    function target(f) {
      if (!state.follow) return new THREE.Vector3(...scene.target);
      const p = pelvisAt(f);
      return new THREE.Vector3(p.x, floor + 0.5 * scene.stature, p.z);
    }

    function update(f) {
      placeCapsules(capsules, scene.capsules, scene.radii, f);
      if (ghost) {
        ghost.group.visible = state.ghost && f >= scene.ghost_from && f < scene.ghost_to;
        if (ghost.group.visible) placeCapsules(ghost.parts, scene.ghost, scene.radii, f - scene.ghost_from);
      }
      const J = scene.parents.length, E = scene.end_parents.length;
      bones.forEach(([a, b, end], i) => {
        const pa = vec(scene.joints, f * J + a), pb = end ? vec(scene.end_sites, f * E + b) : vec(scene.joints, f * J + b);
        bonePos.set([pa.x, pa.y, pa.z, pb.x, pb.y, pb.z], 6 * i);
      });
      boneGeo.attributes.position.needsUpdate = true;

      const b = scene.ball[f];
      ball.visible = b !== null;
      if (b !== null) {
        ball.position.set(b[0], b[1], b[2]);
        ballMat.lit.opacity = ballMat.flat.opacity = f >= scene.after_contact_frame ? 0.35 : 1.0;
      }
      const hull = scene.hulls[f], n = hull.length / 2, y = floor + 0.002;
      for (let k = 1; k + 1 < n; k++) {
        fill.set([hull[0], y, hull[1], hull[2 * k], y, hull[2 * k + 1], hull[2 * k + 2], y, hull[2 * k + 3]], 9 * (k - 1));
      }
      for (let k = 0; k <= n && n >= 3; k++) edge.set([hull[2 * (k % n)], y, hull[2 * (k % n) + 1]], 3 * k);
      fillGeo.setDrawRange(0, n >= 3 ? 3 * (n - 2) : 0);
      edgeGeo.setDrawRange(0, n >= 3 ? n + 1 : 0);
      fillGeo.attributes.position.needsUpdate = edgeGeo.attributes.position.needsUpdate = true;
      const m = scene.margin[f];
      com.position.set(scene.com[2 * f], floor + 0.004, scene.com[2 * f + 1]);
      com.material.color.set(m === null ? 0x888888 : (m >= 0 ? 0x111111 : 0xd62728));

      const tgt = target(f), d = scene.stature * 2.4 * state.distance;
      const cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
      camera.position.set(tgt.x + d * cp * Math.sin(state.yaw), tgt.y + d * sp, tgt.z + d * cp * Math.cos(state.yaw));
      camera.lookAt(tgt);
      sun.position.set(tgt.x + 1.5 * reach, tgt.y + 3.0 * reach, tgt.z + 1.0 * reach);
      sun.target.position.copy(tgt);
      renderer.render(world, camera);
      return tgt;
    }

    function shade() {  // the lit or flat twin of every material, as state.shading says
      world.traverse((o) => { if (o.userData.materials) o.material = o.userData.materials[state.shading]; });
    }
    shade();

    function resize(w, h) {
      renderer.setSize(w, h, false);
      camera.aspect = w / h;
      camera.updateProjectionMatrix();
    }

    function dispose() {
      renderer.dispose();
      renderer.forceContextLoss();
    }
    return { update, resize, dispose, target, shade };
  }

  // ---- the timeline --------------------------------------------------------------------------------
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
    for (const p of panelList) {
      const f = frameOf(p.scene, state.t);
      if (p.view) p.view.update(f);
      const m = p.scene.margin[f];
      p.info.textContent = `${phaseAt(p.scene, state.t)} · frame ${f} · margin ${m === null ? "–" : (100 * m).toFixed(1) + " cm"}`;
    }
    drawTimeline();
    scrub.max = duration();
    scrub.value = state.t;
    el("clock").textContent = `${state.t.toFixed(3)} s / ${duration().toFixed(2)} s`;
    el("play").textContent = state.playing ? "Pause" : "Play";
  }

  // ---- panels and pages ----------------------------------------------------------------------------
  function buildPage() {
    for (const p of panelList) if (p.view) p.view.dispose();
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
      const view = buildPanel(scene, canvas);
      if (view) attachOrbit(canvas);
      else {
        const note = document.createElement("div");
        note.className = "nowebgl";
        note.textContent = "This browser gave the page no WebGL: turn on hardware acceleration (or start "
          + "Chromium with --enable-unsafe-swiftshader) to see the response.";
        box.insertBefore(note, canvas);
        canvas.remove();
      }
      return { canvas, scene, info, view };
    });
    el("page").textContent = pages > 1 ? `samples ${state.page * perPage + 1}–${state.page * perPage + shown.length} of ${scenes.length}` : "";
    el("prev").disabled = state.page === 0;
    el("next").disabled = state.page >= pages - 1;
    el("pager").style.display = pages > 1 ? "" : "none";
    el("ghost").disabled = !shown.some((s) => s.ghost);
    resize();
  }

  function resize() {
    const n = Math.max(1, shown.length);
    const cols = Math.min(n, window.innerWidth > 900 ? 3 : 1);
    const w = Math.max(200, Math.floor((panels.clientWidth || window.innerWidth) / cols) - 12);
    for (const p of panelList) if (p.view) p.view.resize(w, Math.round(0.75 * w));
    timeline.width = Math.max(300, timeline.clientWidth || window.innerWidth - 20);
    timeline.height = 18 + 16 * Math.max(1, shown.length);
    draw();
  }

  // ---- interaction ---------------------------------------------------------------------------------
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
  el("ghost").addEventListener("change", (e) => setGhost(e.target.checked));
  el("follow").addEventListener("change", (e) => setFollow(e.target.checked));
  el("prev").addEventListener("click", () => { state.page = Math.max(0, state.page - 1); buildPage(); });
  el("next").addEventListener("click", () => { state.page = Math.min(pages - 1, state.page + 1); buildPage(); });
  window.addEventListener("resize", resize);
  window.addEventListener("keydown", (e) => {
    const dt = shown.length ? shown[0].dt : 1 / 30;
    if (e.key === " ") { e.preventDefault(); toggle(); }
    else if (e.key === "ArrowRight") seek(state.t + dt);
    else if (e.key === "ArrowLeft") seek(state.t - dt);
  });

  function setGhost(on) { state.ghost = !!on; el("ghost").checked = state.ghost; draw(); }
  function setFollow(on) { state.follow = !!on; el("follow").checked = state.follow; draw(); }
  function setShading(mode) {
    if (mode !== "lit" && mode !== "flat") throw new Error(`shading is "lit" or "flat", not ${mode}`);
    state.shading = mode;
    for (const p of panelList) if (p.view) p.view.shade();
    draw();
  }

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
  if (location.hash === "#still") document.body.classList.add("still");
  buildPage();
  seek(DATA.start_s || 0);
  window.anticipaxViewer = {
    seek, time: () => state.t, duration, toggle, setGhost, setFollow, setShading, scenes: scenes.length,
    webgl, three: THREE.REVISION,
    cameraTarget: (i) => { const p = panelList[i]; const v = p.view.target(frameOf(p.scene, state.t)); return [v.x, v.y, v.z]; },
    ready: true,
  };
})();
