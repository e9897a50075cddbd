// unshuffle view: draws one episode's perception and plans with plain WebGL2. The data is the
// JSON of the script element #episode (`unshuffle::view::View`); every string from it reaches
// the page through textContent only. When drawn, <body> carries the page contract: data-ready,
// data-points, data-ellipsoids, data-arrows, data-objects, data-errors, data-draw-ms.
"use strict";
const body = document.body;
const errors = [];
function fail(message) {
  errors.push(String(message));
  body.dataset.errors = String(errors.length);
  const m = document.getElementById("message");
  m.style.display = "block";
  m.textContent = "error: " + errors.join("; ");
}
window.onerror = (message) => fail(message);
window.addEventListener("unhandledrejection", (e) => fail(e.reason));

const D = JSON.parse(document.getElementById("episode").textContent);
const C = D.centre;

// ---- colours ------------------------------------------------------------------------------
const COLOUR = {
  goalStage: [0.45, 0.65, 1.0], shuffledStage: [1.0, 0.72, 0.3],
  goalSide: [0.25, 0.9, 0.45], shuffledSide: [1.0, 0.4, 0.25],
  pair: [0.7, 0.7, 0.75], openness: [0.2, 0.9, 1.0], truth: [1.0, 0.95, 0.2],
  fixed: [0.2, 0.85, 0.3], misplaced: [1.0, 0.25, 0.25], "wrongly moved": [1.0, 0.3, 1.0],
  "in place": [0.42, 0.45, 0.5],
};
// Confidence 0 red, 0.5 yellow, 1 green.
function confidenceColour(c) {
  const t = Math.min(Math.max(c, 0), 1);
  return t < 0.5 ? [1, 2 * t, 0.1] : [2 - 2 * t, 1, 0.1];
}
const css = (c) => `rgb(${c.map((v) => Math.round(255 * v)).join(",")})`;

// ---- WebGL --------------------------------------------------------------------------------
const canvas = document.getElementById("view");
const gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true });
if (!gl) throw new Error("WebGL2 is not available in this browser");
function shader(type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}
const program = gl.createProgram();
gl.attachShader(program, shader(gl.VERTEX_SHADER, `#version 300 es
in vec3 position; in vec3 colour; uniform mat4 mvp; uniform float size; uniform vec4 tint;
uniform float cut; uniform float perMetre; out vec3 v;
void main() { gl_Position = position.y > cut ? vec4(2.0, 2.0, 2.0, 1.0) : mvp * vec4(position, 1.0);
  // A point covers about 1 cm (never under the minimum, never over 8 pixels).
  gl_PointSize = clamp(0.01 * perMetre / max(gl_Position.w, 1e-3), size, 8.0);
  v = mix(colour, tint.rgb, tint.a); }`));
gl.attachShader(program, shader(gl.FRAGMENT_SHADER, `#version 300 es
precision mediump float; in vec3 v; out vec4 o; void main() { o = vec4(v, 1.0); }`));
gl.linkProgram(program);
if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
const U = ["mvp", "size", "tint", "cut", "perMetre"].reduce((u, n) => ((u[n] = gl.getUniformLocation(program, n)), u), {});
const A = { position: gl.getAttribLocation(program, "position"), colour: gl.getAttribLocation(program, "colour") };

// A drawable: positions (metres, relative to the centre) and colours, as points or lines.
function drawable(mode, positions, colours, colourType) {
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  for (const [loc, data, type, norm] of [[A.position, positions, gl.FLOAT, false],
    [A.colour, colours, colourType || gl.FLOAT, colourType === gl.UNSIGNED_BYTE]]) {
    gl.bindBuffer(gl.ARRAY_BUFFER, gl.createBuffer());
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, type, norm, 0, 0);
  }
  gl.bindVertexArray(null);
  return { mode, vao, count: positions.length / 3 };
}

// Line segments collected as flat arrays.
class Lines {
  constructor() { this.p = []; this.c = []; }
  seg(a, b, col) { this.p.push(a[0] - C[0], a[1] - C[1], a[2] - C[2], b[0] - C[0], b[1] - C[1], b[2] - C[2]); this.c.push(...col, ...col); }
  arrow(a, b, col) {
    this.seg(a, b, col);
    const d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    const len = Math.hypot(...d);
    if (len < 1e-6) return;
    const u = d.map((x) => x / len);
    // The head in the plane of the arrow and the vertical (or x, for a vertical arrow).
    let side = [u[2], 0, -u[0]];
    if (Math.hypot(...side) < 1e-3) side = [1, 0, 0];
    const s = Math.hypot(...side);
    side = side.map((x) => x / s);
    const h = Math.min(0.12, 0.3 * len);
    for (const sign of [1, -1]) {
      this.seg(b, [0, 1, 2].map((k) => b[k] - h * u[k] + sign * 0.5 * h * side[k]), col);
    }
  }
  box(corners, col) {
    // Corner i has the signs of bit 0 (x), bit 1 (y), bit 2 (z): edges join corners one bit apart.
    for (let i = 0; i < 8; i++) for (const bit of [1, 2, 4]) if (!(i & bit)) this.seg(corners[i], corners[i | bit], col);
  }
  ellipse(mean, L, k, axes, col, n) {
    let prev = null;
    for (let s = 0; s <= n; s++) {
      const a = (2 * Math.PI * s) / n;
      const v = [0, 0, 0];
      v[axes[0]] = Math.cos(a); v[axes[1]] = Math.sin(a);
      const p = [0, 1, 2].map((r) => mean[r] + k * (L[r][0] * v[0] + L[r][1] * v[1] + L[r][2] * v[2]));
      if (prev) this.seg(prev, p, col);
      prev = p;
    }
  }
  drawable() { return drawable(gl.LINES, new Float32Array(this.p), new Float32Array(this.c)); }
}

// Cholesky factor of a 3x3 covariance (null unless positive definite).
function cholesky(S) {
  const L = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < 3; i++) for (let j = 0; j <= i; j++) {
    let s = S[i][j];
    for (let k = 0; k < j; k++) s -= L[i][k] * L[j][k];
    if (i === j) { if (!(s > 0)) return null; L[i][i] = Math.sqrt(s); } else L[i][j] = s / L[j][j];
  }
  return L;
}

function decode(b64, Type) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

// ---- scene layers -------------------------------------------------------------------------
// A layer: what it draws, whether it is shown, and what a click on it can find.
const layers = [];
const picks = []; // {at, layer, lines}
function layer(key, title, colour, draw, shown = true) {
  const l = { key, title, colour, draws: draw ? [draw] : [], shown };
  layers.push(l);
  return l;
}
const fmt = (x, d = 2) => (x === null || x === undefined ? "-" : Number(x).toFixed(d));
const dist = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
const xyz = (p) => p.map((v) => v.toFixed(2)).join(", ");

let points = 0;
let lowest = Infinity, highest = -Infinity;
D.clouds.forEach((cloud, side) => {
  const q = decode(cloud.xyz, Int16Array);
  const positions = new Float32Array(q.length);
  for (let i = 0; i < q.length; i++) positions[i] = cloud.origin[i % 3] - C[i % 3] + cloud.scale * q[i];
  for (let i = 1; i < positions.length; i += 3) { lowest = Math.min(lowest, positions[i]); highest = Math.max(highest, positions[i]); }
  const rgb = decode(cloud.rgb, Uint8Array);
  points += positions.length / 3;
  const l = layer(`cloud${side}`, `${cloud.name} (${positions.length / 3} points)`, side ? COLOUR.shuffledStage : COLOUR.goalStage,
    drawable(gl.POINTS, positions, rgb, gl.UNSIGNED_BYTE));
  l.points = true;
  l.stage = side;
});

let ellipsoids = 0;
D.components.forEach((side, s) => {
  const lines = new Lines();
  const col = s ? COLOUR.shuffledSide : COLOUR.goalSide;
  const dim = col.map((v) => 0.45 * v);
  const l = layer(`components${s}`, s ? "shuffled-side components (1, 2 sigma)" : "goal-side components (1, 2 sigma)", col);
  side.forEach((g, i) => {
    const L = cholesky(g.covariance);
    if (!L) return;
    ellipsoids++;
    for (const axes of [[0, 1], [1, 2], [0, 2]]) {
      lines.ellipse(g.mean, L, 1, axes, col, 32);
      lines.ellipse(g.mean, L, 2, axes, dim, 32);
    }
    picks.push({ at: g.mean, layer: l, lines: () => [
      `${s ? "shuffled" : "goal"}-side component ${i}`,
      g.object ? `mostly object ${g.object}` : null,
      `mean      ${xyz(g.mean)} m`,
      `sigma     ${[0, 1, 2].map((k) => Math.sqrt(g.covariance[k][k]).toFixed(3)).join(", ")} m`,
      `weight    ${fmt(g.weight, 3)}`, `points    ${g.points}`,
      `colour    ${g.rgb.map((v) => v.toFixed(2)).join(", ")}`] });
  });
  l.draws.push(lines.drawable());
});

// True moves: where the shuffle took each moved object from (its goal).
let arrows = 0;
if (D.objects.length) {
  const lines = new Lines();
  const l = layer("truth", "true moves (shuffled -> goal)", COLOUR.truth);
  D.objects.forEach((o) => {
    if (!o.moved) return;
    arrows++;
    // An openable's change is its openness: an arrow down onto its goal-state part.
    const c = o.goal.center;
    if (o.goal_openness !== null) lines.arrow([c[0], c[1] + 0.4, c[2]], c, COLOUR.truth);
    else lines.arrow(o.start.center, c, COLOUR.truth);
    lines.box(o.goal.corners, COLOUR.truth.map((v) => 0.5 * v));
  });
  l.draws.push(lines.drawable());
}

D.plans.forEach((plan, p) => {
  const moves = new Lines(), pairs = new Lines(), open = new Lines();
  // The pairs first, so the moves are drawn over them.
  const pl = layer(`pairs${p}`, `${plan.name}: every prediction (matched pairs)`, COLOUR.pair);
  const ml = layer(`moves${p}`, `${plan.name}: moves (colour: confidence)`, confidenceColour(1));
  const ol = layer(`open${p}`, `${plan.name}: openness actions`, COLOUR.openness);
  ml.plan = pl.plan = ol.plan = p;
  plan.moves.forEach((m, i) => {
    arrows++;
    moves.arrow(m.from, m.to, confidenceColour(m.confidence));
    const mid = [0, 1, 2].map((k) => 0.5 * (m.from[k] + m.to[k]));
    const info = () => [`${plan.name}`, `move ${i + 1} of ${plan.moves.length}`,
      m.object ? `picks ${m.object}` : "picks nothing (none within reach)",
      `from      ${xyz(m.from)} m`, `to        ${xyz(m.to)} m`, `distance  ${fmt(dist(m.from, m.to))} m`,
      `confidence ${fmt(m.confidence, 3)}`, `agreement  ${fmt(m.agreement, 3)}`];
    picks.push({ at: mid, layer: ml, lines: info });
    picks.push({ at: m.to, layer: ml, lines: info });
  });
  plan.pairs.forEach((q) => pairs.seg(q.from, q.to, COLOUR.pair));
  plan.openness.forEach((a, i) => {
    arrows++;
    open.arrow([a.at[0], a.at[1] + 0.4, a.at[2]], a.at, COLOUR.openness);
    picks.push({ at: a.at, layer: ol, lines: () => [`${plan.name}`, `openness action ${i + 1}`,
      a.object ? `sets ${a.object}` : "finds no openable there", `at        ${xyz(a.at)} m`,
      `openness  ${fmt(a.openness)}`] });
  });
  ml.draws.push(moves.drawable());
  pl.draws.push(pairs.drawable());
  ol.draws.push(open.drawable());
});

// Objects, coloured by what the chosen plan left them: fixed, misplaced, wrongly moved, in place.
const objectLayer = D.objects.length ? layer("objects", "objects (status under the plan chosen below)", COLOUR.fixed) : null;
let statusPlan = 0;
function buildObjects() {
  if (!objectLayer) return;
  const lines = new Lines();
  for (let i = picks.length - 1; i >= 0; i--) if (picks[i].layer === objectLayer) picks.splice(i, 1);
  D.objects.forEach((o, k) => {
    const end = D.plans.length ? D.plans[statusPlan].objects[k] : null;
    const status = end ? end.status : o.moved ? "misplaced" : "in place";
    lines.box(end ? end.corners : o.start.corners, COLOUR[status]);
    const at = end ? end.center : o.start.center;
    picks.push({ at, layer: objectLayer, lines: () => [`${o.name}`, `category  ${o.category}`,
      `status    ${status}${D.plans.length ? " (" + D.plans[statusPlan].name + ")" : ""}`,
      `IoU with goal ${fmt(end ? end.iou : null, 3)}`,
      `goal      ${xyz(o.goal.center)} m`, `now       ${xyz(at)} m`,
      `from goal ${fmt(dist(o.goal.center, at))} m`,
      o.goal_openness !== null ? `openness  goal ${fmt(o.goal_openness)}, now ${fmt(end ? end.openness : o.start_openness)}` : null] });
  });
  objectLayer.draws = [lines.drawable()];
}
buildObjects();

// ---- camera -------------------------------------------------------------------------------
const cam = { yaw: 0.6, pitch: 0.7, distance: 8, target: [0, 0, 0] };
(function frame() {
  let r = 1;
  for (const c of D.clouds) r = Math.max(r, c.radius);
  cam.distance = 2.2 * r;
  // `page.html#top` opens looking down; `#top&target=x,y,z&distance=d` (world metres) looks
  // at a place, for screenshots that can be made again.
  const hash = new URLSearchParams(location.hash.slice(1));
  if (hash.has("top")) { cam.yaw = 0; cam.pitch = 1.5707; cam.distance = 1.9 * r; }
  const at = (hash.get("target") || "").split(",").map(Number);
  if (at.length === 3 && at.every(Number.isFinite)) cam.target = at.map((v, i) => v - C[i]);
  const d = Number(hash.get("distance"));
  if (d > 0 && Number.isFinite(d)) cam.distance = d;
})();
function mat(yaw, pitch, distance, target, aspect) {
  const cp = Math.cos(pitch), eye = [target[0] + distance * cp * Math.sin(yaw), target[1] + distance * Math.sin(pitch), target[2] + distance * cp * Math.cos(yaw)];
  const f = [target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]].map((v) => v / distance);
  // Screen right is f x +y normalised, which is this for every pitch (the top view included).
  const s = [Math.cos(yaw), 0, -Math.sin(yaw)];
  const u = [s[1] * f[2] - s[2] * f[1], s[2] * f[0] - s[0] * f[2], s[0] * f[1] - s[1] * f[0]];
  const near = Math.max(0.01, distance / 1000), far = distance * 10 + 100;
  const t = 1 / Math.tan(Math.PI / 8); // 45 degrees vertical field of view
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  // Column-major projection * view.
  const view = [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0, -dot(s, eye), -dot(u, eye), dot(f, eye), 1];
  const proj = [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, (2 * far * near) / (near - far), 0];
  const m = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let v = 0;
    for (let k = 0; k < 4; k++) v += proj[k * 4 + r] * view[c * 4 + k];
    m[c * 4 + r] = v;
  }
  return { m, s, u };
}
let colourByStage = false;
// Points above this height (relative to the centre) are not drawn: the ceiling hides the room.
const span = highest > lowest ? highest - lowest : 1;
let cut = points ? highest - 0.08 * span : Infinity;
let current = null;
function draw() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  gl.viewport(0, 0, w, h);
  gl.clearColor(0.082, 0.09, 0.11, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  gl.enable(gl.DEPTH_TEST);
  gl.useProgram(program);
  current = mat(cam.yaw, cam.pitch, cam.distance, cam.target, w / h);
  gl.uniformMatrix4fv(U.mvp, false, current.m);
  gl.uniform1f(U.size, Math.max(1, 2 * dpr));
  // Pixels a metre covers at unit depth: half the viewport height over tan(22.5 degrees).
  gl.uniform1f(U.perMetre, (0.5 * h) / Math.tan(Math.PI / 8));
  // The clouds first, depth-tested; the annotations over them, never hidden by a surface.
  const order = [...layers.filter((l) => l.points), ...layers.filter((l) => !l.points)];
  for (const l of order) {
    if (!l.shown) continue;
    if (l.points) gl.enable(gl.DEPTH_TEST); else gl.disable(gl.DEPTH_TEST);
    const tint = l.points && colourByStage ? [...(l.stage ? COLOUR.shuffledStage : COLOUR.goalStage), 1] : [0, 0, 0, 0];
    gl.uniform4fv(U.tint, tint);
    gl.uniform1f(U.cut, l.points ? cut : 1e30);
    for (const d of l.draws) {
      gl.bindVertexArray(d.vao);
      gl.drawArrays(d.mode, 0, d.count);
    }
  }
  gl.bindVertexArray(null);
}
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; draw(); });
}

// Orbit (left drag), pan (right or shift drag), zoom (wheel).
let drag = null;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey, moved: false };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const k = (cam.distance * 0.83) / canvas.clientHeight;
    for (let i = 0; i < 3; i++) cam.target[i] += k * (-dx * current.s[i] + dy * current.u[i]);
  } else {
    cam.yaw -= dx * 0.008;
    cam.pitch = Math.min(1.5707, Math.max(-1.5707, cam.pitch + dy * 0.008));
  }
  redraw();
});
canvas.addEventListener("pointerup", (e) => { if (drag && !drag.moved) pick(e.clientX, e.clientY); drag = null; });
canvas.addEventListener("wheel", (e) => { e.preventDefault(); cam.distance *= Math.exp(e.deltaY * 0.001); redraw(); }, { passive: false });

// A click shows the numbers of the nearest visible item within 12 pixels.
function pick(x, y) {
  const r = canvas.getBoundingClientRect(), m = current.m;
  let best = null, bestD = 12;
  for (const p of picks) {
    if (!p.layer.shown) continue;
    const v = [p.at[0] - C[0], p.at[1] - C[1], p.at[2] - C[2]];
    const cw = m[3] * v[0] + m[7] * v[1] + m[11] * v[2] + m[15];
    if (cw <= 0) continue;
    const sx = r.left + ((m[0] * v[0] + m[4] * v[1] + m[8] * v[2] + m[12]) / cw * 0.5 + 0.5) * r.width;
    const sy = r.top + (0.5 - (m[1] * v[0] + m[5] * v[1] + m[9] * v[2] + m[13]) / cw * 0.5) * r.height;
    const d = Math.hypot(sx - x, sy - y);
    if (d < bestD) { bestD = d; best = p; }
  }
  const info = document.getElementById("info");
  info.style.display = best ? "block" : "none";
  if (best) info.textContent = best.lines().filter((l) => l !== null).join("\n");
}

// ---- panel --------------------------------------------------------------------------------
function el(tag, text, parent) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}
const panel = document.getElementById("panel");
el("h1", D.title, panel);
for (const n of D.notes) el("div", n, panel).className = "muted";
const views = el("div", undefined, panel);
const button = (text, f) => { const b = el("button", text, views); b.addEventListener("click", () => { f(); redraw(); }); return b; };
button("top view", () => { cam.yaw = 0; cam.pitch = 1.5707; cam.target = [0, 0, 0]; });
button("orbit view", () => { cam.yaw = 0.6; cam.pitch = 0.7; cam.target = [0, 0, 0]; });
const stageButton = button("colour: rgb", () => { colourByStage = !colourByStage; stageButton.textContent = colourByStage ? "colour: stage" : "colour: rgb"; });
if (points) {
  const row = el("label", "cut above", panel);
  const slider = el("input", undefined, row);
  Object.assign(slider, { type: "range", min: "0", max: "1", step: "0.01", value: String((cut - lowest) / span) });
  const shown = el("span", undefined, row);
  const show = () => { shown.textContent = `${(cut + C[1]).toFixed(2)} m`; };
  show();
  slider.addEventListener("input", () => { cut = lowest + Number(slider.value) * span + 1e-3; show(); redraw(); });
}
function toggle(l, parent, text) {
  const row = el("label", undefined, parent);
  const box = el("input", undefined, row);
  box.type = "checkbox";
  box.checked = l.shown;
  box.addEventListener("change", () => { l.shown = box.checked; redraw(); });
  el("span", undefined, row).className = "swatch";
  row.lastChild.style.background = css(l.colour);
  el("span", text, row);
}
el("h2", "layers", panel);
for (const l of layers) if (l.plan === undefined) toggle(l, panel, l.title);
D.plans.forEach((plan, p) => {
  el("h2", plan.name, panel);
  for (const l of layers) if (l.plan === p) toggle(l, panel, l.title.slice(plan.name.length + 2));
});
if (objectLayer && D.plans.length > 1) {
  el("h2", "object status under", panel);
  const select = el("select", undefined, panel);
  D.plans.forEach((p, i) => { el("option", p.name, select).value = String(i); });
  select.addEventListener("change", () => { statusPlan = Number(select.value); buildObjects(); showMetrics(); redraw(); });
}
el("h2", "legend", panel);
const legend = [["fixed", COLOUR.fixed], ["misplaced", COLOUR.misplaced], ["wrongly moved", COLOUR["wrongly moved"]],
  ["in place", COLOUR["in place"]], ["true move and goal box", COLOUR.truth], ["move, confidence 0", confidenceColour(0)],
  ["move, confidence 0.5", confidenceColour(0.5)], ["move, confidence 1", confidenceColour(1)], ["openness action", COLOUR.openness]];
for (const [name, c] of legend) {
  const row = el("label", undefined, panel);
  el("span", undefined, row).className = "swatch";
  row.lastChild.style.background = css(c);
  el("span", name, row);
}
el("div", "drag: orbit · shift or right drag: pan · wheel: zoom · click: numbers", panel).className = "muted";

function showMetrics() {
  const box = document.getElementById("metrics");
  box.textContent = "";
  if (!D.plans.length) { box.style.display = "none"; return; }
  for (const [i, p] of D.plans.entries()) {
    el("h2", p.name + (objectLayer && i === statusPlan ? " (objects)" : ""), box);
    const t = el("table", undefined, box);
    const rows = [["moves", p.moves.length], ["openness actions", p.openness.length]];
    if (p.metrics) {
      rows.push(["Success", fmt(p.metrics.success, 0)], ["Fixed Strict", fmt(p.metrics.fixed_strict, 3)],
        ["Misplaced", fmt(p.metrics.misplaced, 3)], ["Energy", fmt(p.metrics.energy, 3)]);
    }
    for (const [k, v] of rows) { const tr = el("tr", undefined, t); el("td", k, tr); el("td", String(v), tr).className = "v"; }
  }
}
showMetrics();

// ---- first frame and the page contract ----------------------------------------------------
draw();
gl.finish();
window.addEventListener("resize", redraw);
Object.assign(body.dataset, {
  points: String(points), ellipsoids: String(ellipsoids), arrows: String(arrows),
  objects: String(D.objects.length), drawMs: performance.now().toFixed(1), errors: String(errors.length),
  ready: errors.length ? "0" : "1",
});
