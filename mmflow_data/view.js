// The interactive page of `mmflow view` (mmflow_data/view.py embeds this file and the data).
// Every length in the data is in mm; a missing value is null. The cloud is drawn on a 2D
// canvas in an orthographic view: a frame of ~450 returns draws in a few ms, and the page
// needs no WebGL and no plotting library (plotly.js alone took 4.3-5.3 s to open here).
"use strict";
(function () {
  const D = JSON.parse(document.getElementById("mmflow-view-data").textContent);
  const F = D.frames.length;
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d",
    "#31a354", "#756bb1", "#636363", "#fd8d3c", "#74c476", "#9e9ac8", "#6baed6"];
  // viridis at five stops, interpolated linearly
  const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const LAYERS = [["flow", "gt", "#000000", "ground truth"], ["prior", "prior", "#d62728", "Doppler prior"],
    ["predicted", "pred", "#1f77b4", "prediction"]];
  const $ = (id) => document.getElementById(id);
  const slider = $("frame"), colour = $("colour"), scale = $("arrow-scale"), tip = $("tip");
  const canvas = $("canvas"), ctx = canvas.getContext("2d");
  const hidden = new Set();
  const view = { az: -0.6, el: 0.35, zoom: 1 };
  let current = 0, timer = null, projected = [], drawn = { points: 0, arrows: 0 };

  const norm = (v) => (v ? Math.hypot(v[0], v[1], v[2]) : null);
  const fmt = (x, d = 1) => (x === null || x === undefined ? "–" : x.toFixed(d));
  const partsSeen = [...new Set(D.frames.flatMap((f) => f.part))].sort((a, b) => a - b);
  const partColour = (p) => PALETTE[p % PALETTE.length];
  const partName = (p) => D.part_names[p] || String(p);

  function viridis(t) {
    const x = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1), i = Math.min(VIRIDIS.length - 2, Math.floor(x));
    const a = VIRIDIS[i], b = VIRIDIS[i + 1], u = x - i;
    return `rgb(${a.map((c, k) => Math.round(c + u * (b[k] - c))).join(",")})`;
  }
  // scalar colour of every return of frame f for the chosen mode (null where unknown)
  function values(f, mode) {
    const n = f.points.length;
    if (mode === "flow") return f.flow ? f.flow.map(norm) : new Array(n).fill(null);
    if (mode === "bound") return f.bound || new Array(n).fill(null);
    if (mode === "margin") return f.margin || new Array(n).fill(null);
    if (mode === "error") {
      if (!f.flow || !f.predicted) return new Array(n).fill(null);
      return f.flow.map((g, j) => (g && f.predicted[j] ? norm([0, 1, 2].map((c) => f.predicted[j][c] - g[c])) : null));
    }
    return null;
  }
  // one colour range per mode over the whole sequence (0 to the 95th percentile), so frames compare
  const ranges = {};
  for (const mode of ["flow", "bound", "margin", "error"]) {
    const all = D.frames.flatMap((f) => values(f, mode)).filter((v) => v !== null).sort((a, b) => a - b);
    ranges[mode] = all.length ? [Math.min(0, all[0]), all[Math.floor(0.95 * (all.length - 1))] || 1] : null;
    if (!all.length) colour.querySelector(`option[value=${mode}]`).disabled = true;
  }
  // the view turns about the middle of every frame's returns and joints
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const f of D.frames) for (const p of f.points.concat(f.joints || [])) for (let c = 0; c < 3; c++) {
    if (p) { lo[c] = Math.min(lo[c], p[c]); hi[c] = Math.max(hi[c], p[c]); }
  }
  const centre = [0, 1, 2].map((c) => (lo[c] + hi[c]) / 2);
  const span = Math.max(1, ...[0, 1, 2].map((c) => hi[c] - lo[c]));

  // (x, y, z) mm -> [screen x, screen y, depth]: turned by the azimuth about z (up), tilted by the elevation
  function project(p) {
    const x = p[0] - centre[0], y = p[1] - centre[1], z = p[2] - centre[2];
    const ca = Math.cos(view.az), sa = Math.sin(view.az), ce = Math.cos(view.el), se = Math.sin(view.el);
    const u = ca * x - sa * y, d = sa * x + ca * y;
    const s = (Math.min(canvas.width, canvas.height) / span) * 0.8 * view.zoom;
    return [canvas.width / 2 + s * u, canvas.height / 2 - s * (ce * z - se * d), ce * d + se * z];
  }
  function line(a, b, style, width) {
    ctx.strokeStyle = style; ctx.lineWidth = width;
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  function drawAxes() {
    const o = [60, canvas.height - 60], L = 40 * (window.devicePixelRatio || 1);
    ctx.font = `${12 * (window.devicePixelRatio || 1)}px sans-serif`;
    [[1, 0, 0, "x"], [0, 1, 0, "y"], [0, 0, 1, "z"]].forEach(([a, b, c, name]) => {
      const p0 = project(centre), p1 = project([centre[0] + a * span, centre[1] + b * span, centre[2] + c * span]);
      const dx = p1[0] - p0[0], dy = p1[1] - p0[1], n = Math.hypot(dx, dy) || 1;
      const end = [o[0] + (L * dx) / n, o[1] + (L * dy) / n];
      line(o, end, "#888", 1.5);
      ctx.fillStyle = "#555"; ctx.fillText(name, end[0] + 3, end[1] + 3);
    });
  }
  function draw() {
    const f = D.frames[current], mode = colour.value, vals = values(f, mode), range = ranges[mode];
    const dpr = window.devicePixelRatio || 1, rect = canvas.getBoundingClientRect();
    canvas.width = Math.max(1, Math.round(rect.width * dpr));
    canvas.height = Math.max(1, Math.round(rect.height * dpr));
    ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    drawAxes();
    if (f.joints && $("show-skeleton").checked) for (const [a, b] of D.bones) {
      if (f.joints[a] && f.joints[b]) line(project(f.joints[a]), project(f.joints[b]), "#aaaaaa", 3 * dpr);
    }
    const gain = Math.max(0.1, Number(scale.value) || D.arrow_scale);
    drawn = { points: 0, arrows: 0 };
    for (const [key, box, style] of LAYERS) {
      const vec = f[key];
      if (!vec || !$("show-" + box).checked) continue;
      f.points.forEach((p, j) => {
        const v = vec[j];
        if (!v || hidden.has(f.part[j]) || (key === "flow" && f.flow_valid && !f.flow_valid[j])) return;
        line(project(p), project([p[0] + gain * v[0], p[1] + gain * v[1], p[2] + gain * v[2]]), style, 1.2 * dpr);
        drawn.arrows++;
      });
    }
    projected = f.points.map((p, j) => [...project(p), j]).filter((q) => !hidden.has(f.part[q[3]]));
    projected.sort((a, b) => b[2] - a[2]); // far first
    for (const [x, y, , j] of projected) {
      ctx.fillStyle = vals && range ? (vals[j] === null ? "#cccccc" : viridis((vals[j] - range[0]) / (range[1] - range[0] || 1)))
        : partColour(f.part[j]);
      ctx.beginPath(); ctx.arc(x, y, 3 * dpr, 0, 2 * Math.PI); ctx.fill();
      drawn.points++;
    }
    colourBar(mode, range);
    panel(f, gain);
  }
  function colourBar(mode, range) {
    const bar = $("colour-bar");
    if (mode === "part" || !range) { bar.style.display = "none"; return; }
    bar.style.display = "block";
    $("bar-gradient").style.background = `linear-gradient(to right, ${[0, 0.25, 0.5, 0.75, 1].map(viridis).join(",")})`;
    $("bar-lo").textContent = fmt(range[0], 1);
    $("bar-hi").textContent = fmt(range[1], 1) + " mm (95th percentile)";
  }
  function panel(f, gain) {
    for (const [key, id] of LAYERS.map((l) => [l[0], l[1]])) {
      $("show-" + id).disabled = !f[key];
      $("l-" + id).className = f[key] ? "" : "off";
    }
    $("l-skeleton").className = f.joints ? "" : "off";
    $("status").textContent = f.has_flow ? "" : `frame ${f.k}: no ground-truth flow for this pair (flow layers greyed out)`;
    $("frame-label").textContent = `frame ${f.k} (${current + 1}/${F})`;
    $("frame-label").dataset.k = f.k;
    $("arrow-note").textContent = `arrows drawn ${gain}× their length`;
    const body = $("parts").querySelector("tbody");
    body.innerHTML = "";
    for (const p of partsSeen) {
      const t = f.parts ? f.parts[p] : null, tr = document.createElement("tr");
      if (!t || !t.valid) tr.className = "invalid";
      const show = document.createElement("td"), box = document.createElement("input");
      box.type = "checkbox"; box.checked = !hidden.has(p); box.dataset.part = p;
      box.addEventListener("change", () => { if (box.checked) hidden.delete(p); else hidden.add(p); draw(); });
      const swatch = document.createElement("span");
      swatch.className = "swatch"; swatch.style.background = partColour(p);
      show.append(box, swatch, document.createTextNode(partName(p)));
      tr.appendChild(show);
      const ok = t && t.valid, moved = ok && t.centroid_moved_mm ? norm(t.centroid_moved_mm) : null;
      const axis = ok && t.angle_deg > 0 ? t.axis.map((c) => fmt(c, 2)).join(", ") : "–";
      for (const cell of [f.part.filter((q) => q === p).length, fmt(ok ? t.angle_deg : null, 2), axis, fmt(moved, 1),
        fmt(ok ? t.centroid_speed_m_s : null, 2), fmt(t ? t.residual_mm : null, 2)]) {
        const td = document.createElement("td"); td.textContent = cell; tr.appendChild(td);
      }
      body.appendChild(tr);
    }
  }
  function hover(f, j) {
    const p = f.part[j], t = f.parts ? f.parts[p] : null, vec = (v) => (v ? v.map((c) => fmt(c, 2)).join(", ") : "–");
    const lines = [`<b>${partName(p)}</b>`];
    if (f.flow) lines.push(`flow ${vec(f.flow[j])} mm (|${fmt(norm(f.flow[j]), 2)}|)`);
    if (f.predicted) lines.push(`predicted ${vec(f.predicted[j])} mm`);
    if (f.prior) lines.push(`Doppler prior ${vec(f.prior[j])} mm`);
    lines.push(`bound ${fmt(f.bound ? f.bound[j] : null, 2)} mm, margin ${fmt(f.margin ? f.margin[j] : null, 1)} mm`);
    if (t && t.valid) {
      lines.push(`part: turns ${fmt(t.angle_deg, 2)}° about (${vec(t.axis)}); its returns' centroid moves `
        + `${vec(t.centroid_moved_mm)} mm (${fmt(t.centroid_speed_m_s, 2)} m/s); residual ${fmt(t.residual_mm, 2)} mm`);
      lines.push(`SE(3) translation about the radar's origin (not a distance moved): ${vec(t.origin_translation_mm)} mm`);
    } else if (t) lines.push("part transform invalid");
    return lines.join("<br>");
  }
  function setFrame(i) {
    current = ((i % F) + F) % F;
    slider.value = current;
    draw();
  }
  // pointer: drag turns the view, the wheel zooms, hovering names the nearest return
  let dragging = null;
  canvas.addEventListener("mousedown", (e) => { dragging = [e.clientX, e.clientY]; });
  addEventListener("mouseup", () => { dragging = null; });
  canvas.addEventListener("mousemove", (e) => {
    if (dragging) {
      view.az += (e.clientX - dragging[0]) * 0.01;
      view.el = Math.max(-1.5, Math.min(1.5, view.el + (e.clientY - dragging[1]) * 0.01));
      dragging = [e.clientX, e.clientY];
      tip.style.display = "none";
      return draw();
    }
    const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
    const mx = (e.clientX - r.left) * dpr, my = (e.clientY - r.top) * dpr;
    let best = null, bestD = 8 * dpr;
    for (const [x, y, , j] of projected) {
      const d = Math.hypot(x - mx, y - my);
      if (d < bestD) { best = j; bestD = d; }
    }
    if (best === null) { tip.style.display = "none"; return; }
    tip.innerHTML = hover(D.frames[current], best);
    tip.style.display = "block";
    tip.style.left = e.clientX + 12 + "px"; tip.style.top = e.clientY + 12 + "px";
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.zoom *= Math.exp(-e.deltaY * 0.001); draw(); },
    { passive: false });
  slider.max = F - 1;
  scale.value = D.arrow_scale;
  slider.addEventListener("input", () => setFrame(Number(slider.value)));
  for (const el of [colour, scale, $("show-gt"), $("show-prior"), $("show-pred"), $("show-skeleton")]) el.addEventListener("change", draw);
  addEventListener("resize", draw);
  $("play").addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; $("play").textContent = "play"; return; }
    timer = setInterval(() => setFrame(current + 1), Math.max(50, 1000 / (D.fps || 10)));
    $("play").textContent = "pause";
  });
  $("title").textContent = `${D.sequence}${D.prediction ? " — prediction: " + D.prediction : ""}`;
  if (D.prediction) $("show-pred").checked = true;
  window.mmflowView = { data: D, setFrame, frame: () => current, drawn: () => drawn, view };
  draw();
  document.body.dataset.ready = "1";
})();
