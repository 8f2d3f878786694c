// The CoDiMAD viewer (served at `/`, compiled into the server binary).
//
// Routes (the part after `#`): `/` lists sessions and recorded episodes,
// `/live/SESSION/ENV` follows one env of a session over server-sent events,
// `/replay/FILE` plays a replay file. A `?token=T` in the page address is
// sent as `Authorization: Bearer T` on fetches and as `?token=T` on the
// event stream (EventSource cannot send headers). The page only reads.
//
// For tests and scripts the page mirrors what it shows in attributes of
// <body>: data-mode, data-status, data-frames (frames drawn), data-t and
// data-first-t (step of the last and first frame drawn), data-robots
// (robots drawn in the last frame), data-grids (observation channels drawn),
// data-frame-index (replays).
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.search).get("token") || "";
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#17becf"];
  const TRAIL = 40; // steps of trail behind each robot
  const CELLS = 32 * 32;
  const CHANNEL_NAMES = {
    oracle_local: ["LiDAR", "ego velocity"],
    oracle_global: ["ego position", "teammates", "task"],
    student: ["LiDAR", "ego velocity", "teammates (sensed)", "task (sensed)"],
  };
  const body = document.body;

  function withToken(url) {
    if (!token) return url;
    return url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
  }

  async function api(path) {
    const r = await fetch(path, { headers: token ? { Authorization: "Bearer " + token } : {} });
    if (!r.ok) {
      let msg = "HTTP " + r.status;
      try {
        const e = await r.json();
        msg = e.code + ": " + e.message;
      } catch (_) { /* not JSON */ }
      throw new Error(msg);
    }
    return r;
  }

  function setStatus(text, isError) {
    $("status").textContent = text;
    body.dataset.status = isError ? "error" : "ok";
    if (isError) body.dataset.error = text;
    else delete body.dataset.error;
  }

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") e.className = v;
      else e.setAttribute(k, v);
    }
    for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
    return e;
  }

  const fmt = (x, d) => (typeof x === "number" && isFinite(x) ? x.toFixed(d) : "–");
  const metricText = (scene, v) => fmt(v, 1) + (scene.metric.endsWith("rate") ? " %" : "");

  // ---- home: sessions and replays ---------------------------------------

  function showHome() {
    $("home").hidden = false;
    $("view").hidden = true;
    body.dataset.mode = "home";
    $("where").textContent = "";
    let alive = true;
    const load = async () => {
      try {
        const [s, r] = await Promise.all([
          api("/v1/sessions").then((x) => x.json()),
          api("/v1/replays").then((x) => x.json()),
        ]);
        if (!alive) return;
        fillSessions(s.sessions);
        fillReplays(r);
        body.dataset.sessions = s.sessions.length;
        body.dataset.replays = r.replays.length;
        setStatus(s.sessions.length + " sessions, " + r.replays.length + " recorded episodes");
      } catch (e) {
        if (alive) setStatus("cannot list: " + e.message, true);
      }
    };
    load();
    const timer = setInterval(load, 3000);
    return () => {
      alive = false;
      clearInterval(timer);
      $("home").hidden = true;
    };
  }

  function fillSessions(list) {
    const tb = $("sessions").tBodies[0];
    tb.replaceChildren();
    for (const s of list) {
      const envs = el("td");
      const shown = Math.min(s.num_envs, 16);
      for (let i = 0; i < shown; i++) {
        envs.append(el("a", { href: "#/live/" + encodeURIComponent(s.session_id) + "/" + i }, String(i)), " ");
      }
      if (s.num_envs > shown) envs.append("… (" + s.num_envs + ")");
      tb.append(el("tr", {},
        el("td", { class: "mono" }, el("a", { href: "#/live/" + encodeURIComponent(s.session_id) + "/0" }, s.session_id)),
        el("td", {}, s.task), envs, el("td", { class: "num" }, s.n_robots), el("td", {}, s.autoreset),
        el("td", {}, s.views.map((v) => v.name).join(", "))));
    }
    $("no-sessions").hidden = list.length > 0;
  }

  function fillReplays(r) {
    const tb = $("replays").tBodies[0];
    tb.replaceChildren();
    for (const e of r.replays) {
      const s = e.summary;
      tb.append(el("tr", {},
        el("td", { class: "mono" }, el("a", { href: "#/replay/" + encodeURIComponent(e.name) }, e.name)),
        el("td", {}, e.task), el("td", { class: "mono" }, e.policy), el("td", { class: "num" }, e.seed),
        el("td", { class: "num" }, s.length), el("td", { class: "num" }, fmt(s.metric, 1)),
        el("td", {}, s.success ? "yes" : "no"), el("td", { class: "num" }, s.collisions)));
    }
    const none = $("no-replays");
    none.hidden = r.replays.length > 0;
    none.textContent = r.enabled
      ? "No replay files in the folder yet (codimad eval/record --save-episodes DIR)."
      : "This server lists no replays: start it with codimad serve --replays DIR.";
  }

  // ---- drawing ----------------------------------------------------------

  const canvas = $("arena");
  const g = canvas.getContext("2d");
  const opt = { trails: $("opt-trails"), arrows: $("opt-arrows"), ranges: $("opt-ranges") };
  let redraw = () => {};
  for (const o of Object.values(opt)) o.addEventListener("change", () => redraw());

  function arrow(x0, y0, x1, y1, color, width) {
    const dx = x1 - x0, dy = y1 - y0, len = Math.hypot(dx, dy);
    if (len < 2) return;
    g.strokeStyle = color;
    g.fillStyle = color;
    g.lineWidth = width;
    g.beginPath();
    g.moveTo(x0, y0);
    g.lineTo(x1, y1);
    g.stroke();
    const h = Math.min(8, len / 2), ux = dx / len, uy = dy / len;
    g.beginPath();
    g.moveTo(x1, y1);
    g.lineTo(x1 - h * ux + h * 0.5 * uy, y1 - h * uy - h * 0.5 * ux);
    g.lineTo(x1 - h * ux - h * 0.5 * uy, y1 - h * uy + h * 0.5 * ux);
    g.closePath();
    g.fill();
  }

  function circle(x, y, r, fill, stroke, dash) {
    g.beginPath();
    g.arc(x, y, r, 0, 2 * Math.PI);
    if (fill) {
      g.fillStyle = fill;
      g.fill();
    }
    if (stroke) {
      g.setLineDash(dash || []);
      g.strokeStyle = stroke;
      g.lineWidth = 1;
      g.stroke();
      g.setLineDash([]);
    }
  }

  // Draws one state; `trail[r]` is robot r's recent positions, oldest first.
  // Returns how many robots were drawn.
  function drawArena(scene, state, trail, selected) {
    const W = canvas.width, L = scene.arena_size, s = W / L;
    const X = (x) => x * s, Y = (y) => (L - y) * s;
    g.fillStyle = "#fafafa";
    g.fillRect(0, 0, W, W);
    if (scene.task === "coverage" && state.uncovered) {
      const side = scene.side, cs = scene.cell_size;
      g.fillStyle = "#cde6cd";
      for (let k = 0; k < side * side; k++) {
        const d = parseInt(state.uncovered[k >> 2], 16);
        if ((d >> (3 - (k & 3))) & 1) {
          const gx = k % side, gy = Math.floor(k / side);
          g.fillRect(X(gx * cs), Y((gy + 1) * cs), cs * s + 0.5, cs * s + 0.5);
        }
      }
    }
    if (scene.task === "box") {
      circle(X(scene.goal[0]), Y(scene.goal[1]), scene.goal_radius * s, "rgba(60,170,60,0.35)", "#3caa3c");
    }
    g.fillStyle = "#5a5a5a";
    for (const o of scene.obstacles) {
      g.fillRect(X(o.center[0] - o.half[0]), Y(o.center[1] + o.half[1]), 2 * o.half[0] * s, 2 * o.half[1] * s);
    }
    if (scene.task === "box" && state.box) {
      const b = state.box;
      g.fillStyle = "#a0642a";
      g.fillRect(X(b.center[0] - b.half[0]), Y(b.center[1] + b.half[1]), 2 * b.half[0] * s, 2 * b.half[1] * s);
      if (opt.arrows.checked) {
        const v = state.box_velocity;
        arrow(X(b.center[0]), Y(b.center[1]), X(b.center[0] + 0.5 * v[0]), Y(b.center[1] + 0.5 * v[1]), "#6b3d12", 2);
      }
    }
    if (scene.task === "pursuit" && state.evader) {
      const e = state.evader;
      circle(X(e[0]), Y(e[1]), scene.capture_radius * s, null, "#dc1e1e", [4, 3]);
      circle(X(e[0]), Y(e[1]), scene.evader_radius * s, state.captured ? "#7a1010" : "#dc1e1e");
      if (opt.arrows.checked) {
        const v = state.evader_velocity;
        arrow(X(e[0]), Y(e[1]), X(e[0] + 0.5 * v[0]), Y(e[1] + 0.5 * v[1]), "#8e1414", 2);
      }
    }
    const n = state.positions.length;
    if (opt.ranges.checked) {
      for (let r = 0; r < n; r++) {
        const p = state.positions[r];
        circle(X(p[0]), Y(p[1]), scene.sensing_radius * s, null, COLORS[r % COLORS.length] + "90", [2, 4]);
      }
      if (selected < n) {
        // What the selected robot's egocentric grids cover.
        const p = state.positions[selected], rl = scene.lidar_range;
        g.strokeStyle = "#00000055";
        g.setLineDash([6, 4]);
        g.strokeRect(X(p[0] - rl), Y(p[1] + rl), 2 * rl * s, 2 * rl * s);
        g.setLineDash([]);
      }
    }
    if (opt.trails.checked && trail) {
      for (let r = 0; r < n; r++) {
        const t = trail[r] || [];
        if (t.length < 2) continue;
        g.strokeStyle = COLORS[r % COLORS.length] + "80";
        g.lineWidth = 2;
        g.beginPath();
        g.moveTo(X(t[0][0]), Y(t[0][1]));
        for (const q of t) g.lineTo(X(q[0]), Y(q[1]));
        g.stroke();
      }
    }
    for (let r = 0; r < n; r++) {
      const p = state.positions[r], c = COLORS[r % COLORS.length];
      circle(X(p[0]), Y(p[1]), Math.max(scene.robot_radius * s, 3), c, r === selected ? "#000" : null);
      if (opt.arrows.checked) {
        const v = state.velocities[r];
        arrow(X(p[0]), Y(p[1]), X(p[0] + 0.5 * v[0]), Y(p[1] + 0.5 * v[1]), c, 2);
      }
    }
    g.strokeStyle = "#333";
    g.lineWidth = 2;
    g.strokeRect(1, 1, W - 2, W - 2);
    return n;
  }

  function legend(scene) {
    const what = {
      coverage: "green cells: free space not covered yet",
      pursuit: "red: the evader and its capture circle (dashed)",
      box: "brown: the box; green disc: the goal zone",
    }[scene.task];
    $("legend").textContent = "Robots in colour with their velocity (0.5 s ahead), trails and sensing radius (dotted); "
      + "dashed square: the selected robot's egocentric grid; grey: obstacles; " + what + ".";
  }

  function hud(scene, state, extraName, extra) {
    $("hud-step").textContent = state.t + " / " + scene.horizon + (state.done ? " (ended)" : "");
    $("hud-reward").textContent = fmt(state.reward, 3);
    $("hud-return").textContent = fmt(state.return, 2);
    $("hud-metric-name").textContent = scene.metric.replace(/_/g, " ");
    $("hud-metric").textContent = metricText(scene, state.metric);
    $("hud-collisions").textContent = state.collisions;
    $("hud-seed").textContent = scene.seed;
    $("hud-extra-name").textContent = extraName;
    $("hud-extra").textContent = extra;
  }

  function fillSelect(sel, count, value, label) {
    if (sel.options.length !== count) {
      sel.replaceChildren();
      for (let i = 0; i < count; i++) sel.append(el("option", { value: String(i) }, label(i)));
    }
    sel.value = String(value);
  }

  // ---- observation inspector ---------------------------------------------

  // Same colour maps as `codimad render-obs`: dark blue to yellow on [0, 1],
  // blue-white-red on [-1, 1] for the signed velocity field.
  const SEQ = [[13, 8, 135], [126, 3, 168], [204, 71, 120], [248, 149, 64], [240, 249, 33]];
  function seq(v) {
    const x = Math.min(Math.max(v, 0), 1) * 4, i = Math.min(Math.floor(x), 3), f = x - i;
    return SEQ[i].map((a, k) => a * (1 - f) + SEQ[i + 1][k] * f);
  }
  function div(v) {
    v = Math.min(Math.max(v, -1), 1);
    return v < 0 ? [255 * (1 + v), 255 * (1 + v), 255] : [255, 255 * (1 - v), 255 * (1 - v)];
  }

  const gridCanvases = {};
  function gridCanvas(view, c) {
    const key = view + "/" + c;
    if (!gridCanvases[key]) {
      const cv = el("canvas", { width: "32", height: "32" });
      const box = el("div", { class: "grid" }, cv, (CHANNEL_NAMES[view] || [])[c] || "ch " + c);
      const col = view === "student" ? $("grids-student") : $("grids-oracle");
      let row = col.querySelector('[data-view="' + view + '"]');
      if (!row) {
        col.append(el("div", { class: "viewname" }, view));
        row = el("div", { class: "row", "data-view": view });
        col.append(row);
      }
      row.append(box);
      gridCanvases[key] = cv;
    }
    return gridCanvases[key];
  }

  // Draws robot `robot`'s channels of `obs` ({robots, views}); returns how
  // many channels were drawn.
  function inspect(obs, robot) {
    const none = $("no-grids");
    const row = obs ? obs.robots.indexOf(robot) : -1;
    if (!obs || !obs.views.length || row < 0) {
      none.hidden = false;
      none.textContent = obs && !obs.views.length
        ? "This session renders no grid view (create it with views oracle_local, oracle_global, student)."
        : "No observations in this frame.";
      return 0;
    }
    none.hidden = true;
    let drawn = 0;
    for (const v of obs.views) {
      const bytes = atob(v.data);
      for (let c = 0; c < v.channels; c++) {
        const cv = gridCanvas(v.name, c), cg = cv.getContext("2d");
        const img = cg.createImageData(32, 32);
        const [lo, hi] = v.ranges[c], signed = lo < 0, off = (row * v.channels + c) * CELLS;
        for (let k = 0; k < CELLS; k++) {
          const x = lo + (bytes.charCodeAt(off + k) / 255) * (hi - lo);
          const col = signed ? div(x) : seq(x);
          img.data[4 * k] = col[0];
          img.data[4 * k + 1] = col[1];
          img.data[4 * k + 2] = col[2];
          img.data[4 * k + 3] = 255;
        }
        cg.putImageData(img, 0, 0);
        drawn++;
      }
    }
    return drawn;
  }

  // ---- one view (live or replay) -----------------------------------------

  let robot = 0;
  let onRobot = () => {};
  $("robot").addEventListener("change", () => {
    robot = parseInt($("robot").value, 10) || 0;
    onRobot();
  });

  function enterView(mode, where) {
    $("home").hidden = true;
    $("view").hidden = false;
    body.dataset.mode = mode;
    body.dataset.frames = "0";
    delete body.dataset.firstT;
    delete body.dataset.t;
    $("where").textContent = where;
  }

  // Draws a frame and updates the page's attributes.
  function render(scene, state, obs, trail, extraName, extra) {
    const robots = drawArena(scene, state, trail, robot);
    hud(scene, state, extraName, extra);
    legend(scene);
    fillSelect($("robot"), scene.n_robots, robot, (i) => String(i));
    const grids = inspect(obs, robot);
    body.dataset.robots = robots;
    body.dataset.grids = grids;
    body.dataset.frames = String(parseInt(body.dataset.frames || "0", 10) + 1);
    if (body.dataset.firstT === undefined) body.dataset.firstT = state.t;
    body.dataset.t = state.t;
    body.dataset.task = scene.task;
  }

  function lastEpisodeText(scene, info) {
    if (!info) return "–";
    return metricText(scene, info.metric) + ", " + (info.success ? "success" : "failure") + ", "
      + info.collisions + " collisions, " + info.length + " steps";
  }

  function showLive(sid, env) {
    enterView("live", "live · session " + sid + " · env " + env);
    let es = null, paused = false, last = null, lastEpisode = null;
    let trail = [], trailKey = null;
    const draw = () => {
      if (last) render(last.scene, last.state, last.obs, trail, "last episode", lastEpisodeText(last.scene, lastEpisode));
    };
    redraw = draw;
    const open = () => {
      if (es) es.close();
      setStatus("connecting…");
      es = new EventSource(withToken("/v1/sessions/" + encodeURIComponent(sid) + "/envs/" + env
        + "/stream?robot=" + robot + "&fps=20"));
      es.onopen = () => setStatus("live");
      es.addEventListener("frame", (ev) => {
        const f = JSON.parse(ev.data);
        if (f.last_episode) lastEpisode = f.last_episode;
        // A new episode (new seed, or the step counter went back) starts new trails.
        const key = f.scene.seed;
        if (key !== trailKey || (last && f.state.t < last.state.t)) {
          trail = [];
          trailKey = key;
        }
        f.state.positions.forEach((p, r) => {
          (trail[r] = trail[r] || []).push(p);
          if (trail[r].length > TRAIL) trail[r].shift();
        });
        fillSelect($("env"), f.num_envs, env, (i) => String(i));
        last = f;
        if (!paused) draw();
      });
      // The server ends a stream it cannot serve any more with `end`
      // ({code, message}): the session was closed or never existed.
      es.addEventListener("end", (ev) => {
        let msg = "stream ended";
        try {
          const e = JSON.parse(ev.data);
          msg = e.code + ": " + e.message;
        } catch (_) { /* keep the generic message */ }
        setStatus(msg, true);
        es.close();
      });
      es.onerror = () => {
        if (es.readyState === EventSource.CLOSED) setStatus("stream closed by the server (is the session still open?)", true);
        else setStatus("connection lost, reconnecting…", true);
      };
    };
    onRobot = () => open();
    const envSel = $("env");
    const onEnv = () => { location.hash = "#/live/" + encodeURIComponent(sid) + "/" + envSel.value; };
    envSel.addEventListener("change", onEnv);
    const pause = $("live-pause");
    pause.textContent = "pause";
    const onPause = () => {
      paused = !paused;
      pause.textContent = paused ? "resume" : "pause";
      if (!paused) draw();
    };
    pause.addEventListener("click", onPause);
    open();
    return () => {
      if (es) es.close();
      envSel.removeEventListener("change", onEnv);
      pause.removeEventListener("click", onPause);
      onRobot = () => {};
    };
  }

  function showReplay(name) {
    enterView("replay", "replay · " + name);
    let header = null, frames = [], k = 0, playing = false, timer = null, speed = 1;
    const play = $("play"), seek = $("seek"), speedSel = $("speed");
    const trailAt = (i) => {
      const t = [];
      for (let j = Math.max(0, i - TRAIL + 1); j <= i; j++) {
        frames[j].state.positions.forEach((p, r) => (t[r] = t[r] || []).push(p));
      }
      return t;
    };
    const show = () => {
      const f = frames[k];
      const s = header.summary;
      render(header.scene, f.state, f.obs || null, trailAt(k), "episode",
        lastEpisodeText(header.scene, s) + " · " + header.policy);
      seek.value = String(k);
      $("frame-label").textContent = "step " + f.state.t + " / " + (frames.length - 1);
      body.dataset.frameIndex = k;
    };
    redraw = () => { if (header) show(); };
    const stop = () => {
      playing = false;
      play.textContent = "play";
      if (timer) clearTimeout(timer);
      timer = null;
    };
    const tick = () => {
      if (!playing) return;
      if (k + 1 >= frames.length) {
        stop();
        body.dataset.ended = "1";
        return;
      }
      k++;
      show();
      timer = setTimeout(tick, (header.scene.dt * 1000) / speed);
    };
    const start = () => {
      if (k + 1 >= frames.length) k = 0;
      playing = true;
      play.textContent = "pause";
      delete body.dataset.ended;
      timer = setTimeout(tick, (header.scene.dt * 1000) / speed);
    };
    const onPlay = () => (playing ? stop() : start());
    const onSeek = () => { stop(); k = parseInt(seek.value, 10) || 0; show(); };
    const onSpeed = () => { speed = parseFloat(speedSel.value) || 1; };
    const onPrev = () => { stop(); k = Math.max(0, k - 1); show(); };
    const onNext = () => { stop(); k = Math.min(frames.length - 1, k + 1); show(); };
    play.addEventListener("click", onPlay);
    seek.addEventListener("input", onSeek);
    speedSel.addEventListener("change", onSpeed);
    $("prev").addEventListener("click", onPrev);
    $("next").addEventListener("click", onNext);
    onSpeed();
    onRobot = () => { if (header) show(); };
    let alive = true;
    setStatus("loading " + name + "…");
    api("/v1/replays/" + encodeURIComponent(name))
      .then((r) => r.text())
      .then((text) => {
        if (!alive) return;
        const lines = text.split("\n").filter((l) => l.trim());
        header = JSON.parse(lines[0]);
        if (header.format !== "codimad-replay") throw new Error("not a codimad replay file");
        frames = lines.slice(1).map((l) => JSON.parse(l));
        if (!frames.length) throw new Error("the replay holds no frame");
        seek.max = String(frames.length - 1);
        fillSelect($("env"), 1, 0, () => "0");
        k = 0;
        show();
        setStatus("replay: " + frames.length + " frames, " + header.source);
        start();
      })
      .catch((e) => { if (alive) setStatus("cannot play " + name + ": " + e.message, true); });
    return () => {
      alive = false;
      stop();
      play.removeEventListener("click", onPlay);
      seek.removeEventListener("input", onSeek);
      speedSel.removeEventListener("change", onSpeed);
      $("prev").removeEventListener("click", onPrev);
      $("next").removeEventListener("click", onNext);
      onRobot = () => {};
    };
  }

  // ---- routing ------------------------------------------------------------

  let teardown = null;
  function route() {
    if (teardown) teardown();
    redraw = () => {};
    const parts = location.hash.replace(/^#\/?/, "").split("/").filter((p) => p).map(decodeURIComponent);
    if (parts[0] === "live" && parts[1]) teardown = showLive(parts[1], parseInt(parts[2] || "0", 10) || 0);
    else if (parts[0] === "replay" && parts[1]) teardown = showReplay(parts[1]);
    else teardown = showHome();
  }
  window.addEventListener("hashchange", route);
  window.addEventListener("error", (e) => setStatus("page error: " + e.message, true));
  route();
})();
