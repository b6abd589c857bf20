// The interactive page of `mmflow view` (mmflow_data/view.py embeds this file and the data).
// Every length in the data is in mm; a missing value is null.
"use strict";
(function () {
  const D = JSON.parse(document.getElementById("mmflow-view-data").textContent);
  const F = D.frames.length;
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d",
    "#31a354", "#756bb1", "#636363", "#fd8d3c", "#74c476", "#9e9ac8", "#6baed6"];
  const $ = (id) => document.getElementById(id);
  const slider = $("frame"), colour = $("colour"), scale = $("arrow-scale");
  let current = 0, timer = null;

  const norm = (v) => (v ? Math.hypot(v[0], v[1], v[2]) : null);
  const fmt = (x, d = 1) => (x === null || x === undefined ? "–" : x.toFixed(d));
  const partsSeen = [...new Set(D.frames.flatMap((f) => f.part))].sort((a, b) => a - b);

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
    const opt = colour.querySelector(`option[value=${mode}]`);
    if (!all.length) opt.disabled = true;
  }
  // fixed axes over every frame, equal in mm
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const f of D.frames) for (const p of f.points.concat(f.joints || [])) for (let c = 0; c < 3; c++) {
    if (p) { lo[c] = Math.min(lo[c], p[c]); hi[c] = Math.max(hi[c], p[c]); }
  }
  const span = Math.max(1, ...[0, 1, 2].map((c) => hi[c] - lo[c])) * 1.1;
  const axis = (c, name) => ({ title: name + " (mm)", range: [(lo[c] + hi[c] - span) / 2, (lo[c] + hi[c] + span) / 2] });

  function arrows(f, key, gain, colourName, name) {
    const x = [], y = [], z = [];
    const vec = f[key];
    if (vec) f.points.forEach((p, j) => {
      const v = vec[j];
      if (!v || (key === "flow" && f.flow_valid && !f.flow_valid[j])) return;
      x.push(p[0], p[0] + gain * v[0], null); y.push(p[1], p[1] + gain * v[1], null); z.push(p[2], p[2] + gain * v[2], null);
    });
    return { type: "scatter3d", mode: "lines", uid: key, name, x, y, z, hoverinfo: "skip", line: { color: colourName, width: 3 } };
  }
  function hover(f, j) {
    const p = f.part[j], t = f.parts ? f.parts[p] : null;
    const lines = [`<b>${D.part_names[p] || p}</b>`];
    if (f.flow) lines.push(`flow ${f.flow[j] ? f.flow[j].map((v) => fmt(v, 2)).join(", ") : "–"} mm (|${fmt(norm(f.flow[j]), 2)}|)`);
    if (f.predicted) lines.push(`predicted ${f.predicted[j] ? f.predicted[j].map((v) => fmt(v, 2)).join(", ") : "–"} mm`);
    lines.push(`bound ${fmt(f.bound ? f.bound[j] : null, 2)} mm, margin ${fmt(f.margin ? f.margin[j] : null, 1)} mm`);
    if (t) lines.push(t.valid ? `part: ${fmt(t.angle_deg, 2)}°, t ${t.translation_mm.map((v) => fmt(v, 1)).join(", ")} mm, residual ${fmt(t.residual_mm, 2)} mm` : "part transform invalid");
    return lines.join("<br>");
  }
  function traces(f) {
    const mode = colour.value, vals = values(f, mode), out = [];
    partsSeen.forEach((p, n) => {
      const idx = f.part.map((q, j) => (q === p ? j : -1)).filter((j) => j >= 0);
      const marker = { size: 3.5 };
      if (vals && ranges[mode]) {
        Object.assign(marker, { color: idx.map((j) => vals[j] ?? ranges[mode][0]), cmin: ranges[mode][0], cmax: ranges[mode][1],
          colorscale: "Viridis", showscale: n === 0, colorbar: { title: colour.selectedOptions[0].text, x: 1.0 } });
      } else marker.color = PALETTE[p % PALETTE.length];
      out.push({ type: "scatter3d", mode: "markers", uid: "part-" + p, name: D.part_names[p] || String(p), legendgroup: "p" + p,
        x: idx.map((j) => f.points[j][0]), y: idx.map((j) => f.points[j][1]), z: idx.map((j) => f.points[j][2]),
        text: idx.map((j) => hover(f, j)), hoverinfo: "text", marker });
    });
    const gain = Math.max(0.1, Number(scale.value) || D.arrow_scale);
    const layers = [["flow", "show-gt", "#000000", "ground truth"], ["prior", "show-prior", "#d62728", "Doppler prior"],
      ["predicted", "show-pred", "#1f77b4", "prediction"]];
    for (const [key, box, c, name] of layers) {
      const tr = arrows(f, key, gain, c, `${name} ×${gain}`);
      tr.visible = $(box).checked && !!f[key];
      out.push(tr);
    }
    const sx = [], sy = [], sz = [];
    if (f.joints) for (const [a, b] of D.bones) {
      const A = f.joints[a], B = f.joints[b];
      if (A && B) { sx.push(A[0], B[0], null); sy.push(A[1], B[1], null); sz.push(A[2], B[2], null); }
    }
    out.push({ type: "scatter3d", mode: "lines", uid: "skeleton", name: "skeleton", x: sx, y: sy, z: sz, hoverinfo: "skip",
      visible: $("show-skeleton").checked && !!f.joints, line: { color: "#999999", width: 4 } });
    return out;
  }
  function table(f) {
    const body = $("parts").querySelector("tbody");
    body.innerHTML = "";
    partsSeen.forEach((p) => {
      const t = f.parts ? f.parts[p] : null, tr = document.createElement("tr");
      const count = f.part.filter((q) => q === p).length;
      if (!t || !t.valid) tr.className = "invalid";
      const tnorm = t && t.valid ? norm(t.translation_mm) : null;
      for (const cell of [D.part_names[p] || p, count, fmt(t ? t.angle_deg : null, 2), fmt(tnorm, 1), fmt(t ? t.residual_mm : null, 2)]) {
        const td = document.createElement("td"); td.textContent = cell; tr.appendChild(td);
      }
      body.appendChild(tr);
    });
  }
  function availability(f) {
    for (const [key, id] of [["flow", "gt"], ["prior", "prior"], ["predicted", "pred"]]) {
      const off = !f[key];
      $("show-" + id).disabled = off;
      $("l-" + id).className = off ? "off" : "";
    }
    $("l-skeleton").className = f.joints ? "" : "off";
    $("status").textContent = f.has_flow ? "" : "frame " + f.k + ": no ground-truth flow for this pair (flow layers greyed out)";
  }
  const layout = {
    uirevision: "keep", margin: { l: 0, r: 0, t: 30, b: 0 }, legend: { itemsizing: "constant" },
    title: { text: `${D.sequence}${D.prediction ? " — prediction: " + D.prediction : ""}`, font: { size: 13 } },
    scene: { xaxis: axis(0, "x"), yaxis: axis(1, "y"), zaxis: axis(2, "z"), aspectmode: "cube" },
  };
  function draw() {
    const f = D.frames[current];
    availability(f);
    table(f);
    $("frame-label").textContent = `frame ${f.k} (${current + 1}/${F})`;
    $("frame-label").dataset.k = f.k;
    return Plotly.react("plot", traces(f), layout);
  }
  function setFrame(i) {
    current = ((i % F) + F) % F;
    slider.value = current;
    return draw();
  }
  slider.max = F - 1;
  scale.value = D.arrow_scale;
  slider.addEventListener("input", () => setFrame(Number(slider.value)));
  for (const el of [colour, scale, $("show-gt"), $("show-prior"), $("show-pred"), $("show-skeleton")]) el.addEventListener("change", draw);
  $("play").addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; $("play").textContent = "play"; return; }
    timer = setInterval(() => setFrame(current + 1), Math.max(50, 1000 / (D.fps || 10)));
    $("play").textContent = "pause";
  });
  if (D.prediction) $("show-pred").checked = true;
  window.mmflowView = { data: D, setFrame, frame: () => current };
  draw().then(() => { document.body.dataset.ready = "1"; });
})();
