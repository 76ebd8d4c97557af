// avrcl view: the store's SH voxels evaluated and ray cast in WebGL2 (docs/viewer.md).
//
// Two passes per frame, as the server's renderer (kernels/evaluate.cl, kernels/raycast.cl):
// 1. evaluation: one fragment per region voxel, layer by layer into a padded RGBA16F 3D
//    texture: the SH series of every line type and channel at the view vector (per block
//    centre or per voxel), recombined with the styles, opacity transfer and step correction;
// 2. ray casting: one fragment per pixel, front-to-back over trilinear samples of that
//    volume at t = t_near + (k + 1/2) step (voxel edges), then the background and sRGB.
// Without WebGL2 (or float render targets) it shows frames the server renders (frame.png).
"use strict";

const Q = new URLSearchParams(location.search);
const TEST = Q.get("test") === "1";  // the tests read frames from the DOM (captureViews)

// The token, when the server asks for one everywhere (non-loopback bind), comes from the
// page's fragment (#token=...): fragments never reach the server or its logs.
(function keepToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { sessionStorage.setItem("avrcl-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname + location.search); }
})();
function headers() {
  const t = sessionStorage.getItem("avrcl-token");
  return t ? { Authorization: "Bearer " + t } : {};
}
async function request(url) {
  const r = await fetch(url, { headers: headers() });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail; } catch (e) { /* not JSON */ }
    throw new Error(`${url.split("?")[0]}: HTTP ${r.status}: ${detail}` + (r.status === 401 ? " (open this page with #token=YOUR_TOKEN)" : ""));
  }
  return r;
}
const $ = (id) => document.getElementById(id);
function status(text) { $("status").textContent = text || ""; }

// ---------------------------------------------------------------------------- vectors
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => mul(a, 1 / norm(a));
function rotate(v, axis, angle) {  // Rodrigues, axis a unit vector
  const c = Math.cos(angle), s = Math.sin(angle);
  return add(add(mul(v, c), mul(cross(axis, v), s)), mul(axis, dot(axis, v) * (1 - c)));
}

// Camera frame exactly as avrcl.core.camera.Camera.frame and pixel_pitch.
function cameraFrame(cam) {
  const f = unit(sub(cam.target, cam.eye));
  const r = unit(cross(f, cam.up));
  return { right: r, up: cross(r, f), forward: f };
}
function pixelPitch(cam) {
  return cam.projection === "orthographic" ? cam.ortho_height / cam.height
    : 2 * Math.tan(cam.fov_deg * Math.PI / 360) / cam.height;
}

// ---------------------------------------------------------------------------- state
let manifest = null;
let view = null;         // what parse_view (avrcl/view/state.py) reads
let region = null;       // the loaded region's meta (GET region)
let dirty = true;

function viewJSON() { return JSON.stringify(view); }

function styleOf(name) {  // TypeStyle's defaults under what the view gives
  const s = view.styles[name];
  if (!s || s.scale === undefined || s.tint === undefined || s.visible === undefined)
    view.styles[name] = { scale: 1, tint: [1, 1, 1], visible: true, ...(s || {}) };
  return view.styles[name];
}

// ---------------------------------------------------------------------------- WebGL2
// (the shaders' sources, VERT, EVAL, RAY and SHTEST, are in shaders.js)
let gl = null, gpu = null;

function compile(src, defines) {
  for (const [k, v] of Object.entries(defines || {})) src = src.split(`@${k}@`).join(String(v));
  const prog = gl.createProgram();
  for (const [type, text] of [[gl.VERTEX_SHADER, VERT], [gl.FRAGMENT_SHADER, src]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, text);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
    gl.attachShader(prog, s);
  }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(prog));
  const loc = {};
  const n = gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; ++i) {
    const name = gl.getActiveUniform(prog, i).name.replace(/\[0\]$/, "");
    loc[name] = gl.getUniformLocation(prog, name);
  }
  return { prog, loc };
}

function initGL() {
  const canvas = $("gl");
  const ctx = canvas.getContext("webgl2", { preserveDrawingBuffer: true, premultipliedAlpha: false, antialias: false, depth: false });
  if (!ctx) return "no WebGL2";
  if (!ctx.getExtension("EXT_color_buffer_float")) return "no float render targets (EXT_color_buffer_float)";
  gl = ctx;
  return null;
}

function texture2D(internal, format, type, w, h, data) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage2D(gl.TEXTURE_2D, 0, internal, w, h, 0, format, type, data);
  for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
  return t;
}

function uploadRegion(meta, buffer) {
  if (gpu) for (const t of [gpu.coef, gpu.tables, gpu.vol]) gl.deleteTexture(t);
  const [nx, ny, nz] = meta.dims;
  const coef = texture2D(gl.RGBA32F, gl.RGBA, gl.FLOAT, meta.texture_width, meta.rows, new Float32Array(buffer));
  const nc = (meta.order + 1) ** 2;
  const tab = new Float32Array(nc * 4);
  for (let r = 0; r < 3; ++r) tab.set(meta.sh_tables[r], r * nc);
  tab.set(meta.lms, 3 * nc);
  const tables = texture2D(gl.R32F, gl.RED, gl.FLOAT, nc, 4, tab);
  const vol = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, vol);
  gl.texImage3D(gl.TEXTURE_3D, 0, gl.RGBA16F, nx + 2, ny + 2, nz + 2, 0, gl.RGBA, gl.HALF_FLOAT, null);
  for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_3D, p, gl.NEAREST);
  const fb = gpu ? gpu.fb : gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
  for (let z = 0; z < nz + 2; ++z) {  // zero once: the padding layers are never drawn
    gl.framebufferTextureLayer(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, vol, 0, z);
    gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
  }
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  const defines = { NT: meta.types.length, NCH: meta.nch, ORDER: meta.order, NG: meta.ngroups, NLM: meta.lms.length };
  gpu = { coef, tables, vol, fb, meta, evalProg: compile(EVAL, defines), rayProg: gpu ? gpu.rayProg : compile(RAY) };
}

const OPACITY_PATHS = { chord: 2 / 3, edge: 1 };  // avrcl/render/settings.py OPACITY_PATHS
const STEP = 0.5, ALPHA_STOP = 0.995, BACKGROUND = [0, 0, 0, 1];  // RenderSettings defaults

function drawGL() {
  const m = gpu.meta, cam = view.camera;
  const [nx, ny, nz] = m.dims;
  const fr = cameraFrame(cam), pitch = pixelPitch(cam), ortho = cam.projection === "orthographic" ? 1 : 0;
  gl.bindVertexArray(null);
  // pass 1
  const e = gpu.evalProg, L = e.loc;
  gl.useProgram(e.prog);
  gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, gpu.coef); gl.uniform1i(L.coef, 0);
  gl.activeTexture(gl.TEXTURE1); gl.bindTexture(gl.TEXTURE_2D, gpu.tables); gl.uniform1i(L.tables, 1);
  gl.uniform1i(L.tw, m.texture_width); gl.uniform1i(L.nvox, nx * ny * nz);
  gl.uniform1i(L.block_size, m.block_size); gl.uniform1i(L.ortho, ortho);
  gl.uniform1i(L.per_voxel, view.evaluation === "voxel" ? 1 : 0);
  gl.uniform3i(L.dims, nx, ny, nz); gl.uniform3i(L.lo, m.lo[0], m.lo[1], m.lo[2]);
  gl.uniform3fv(L.grid_lo, m.grid_lo); gl.uniform3fv(L.origin, m.origin);
  gl.uniform3fv(L.eye, cam.eye); gl.uniform3fv(L.fwd, fr.forward);
  gl.uniform1f(L.h, m.h); gl.uniform1f(L.tau_scale, view.opacity_scale);
  gl.uniform1f(L.area_floor, 1e-12 * 1.5 * m.h * m.h);
  gl.uniform1f(L.step_ratio, STEP / OPACITY_PATHS.chord);
  const scales = [], tints = [];
  for (const t of m.types) {
    const s = styleOf(t);
    scales.push(s.visible ? s.scale : 0);
    tints.push(...s.tint);
  }
  gl.uniform1fv(L.type_scale, scales); gl.uniform3fv(L.type_tint, tints);
  const curve = new Float32Array(2 * CURVE_MAX);
  view.opacity_curve.forEach((n, i) => { curve[2 * i] = n[0]; curve[2 * i + 1] = n[1]; });
  gl.uniform2fv(L.curve, curve); gl.uniform1i(L.n_curve, view.opacity_curve.length);
  gl.bindFramebuffer(gl.FRAMEBUFFER, gpu.fb);
  gl.viewport(0, 0, nx + 2, ny + 2);
  for (let k = 0; k < nz; ++k) {
    gl.framebufferTextureLayer(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gpu.vol, 0, k + 1);
    gl.uniform1i(L.layer, k);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  // pass 2
  const r = gpu.rayProg, R = r.loc;
  gl.useProgram(r.prog);
  gl.activeTexture(gl.TEXTURE2); gl.bindTexture(gl.TEXTURE_3D, gpu.vol); gl.uniform1i(R.vol, 2);
  gl.uniform3i(R.dims, nx, ny, nz); gl.uniform3fv(R.origin, m.origin); gl.uniform1f(R.h, m.h);
  gl.uniform3fv(R.eye, cam.eye); gl.uniform3fv(R.pix_right, mul(fr.right, pitch));
  gl.uniform3fv(R.pix_up, mul(fr.up, pitch)); gl.uniform3fv(R.fwd, fr.forward);
  gl.uniform1i(R.ortho, ortho); gl.uniform2f(R.size, cam.width, cam.height);
  gl.uniform1f(R.stp, STEP); gl.uniform1f(R.alpha_stop, ALPHA_STOP);
  const bg = BACKGROUND;
  gl.uniform4f(R.bg, bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3]);
  gl.viewport(0, 0, cam.width, cam.height);
  gl.drawArrays(gl.TRIANGLES, 0, 3);
}

// ---------------------------------------------------------------------------- frames
const times = [];
function showFps(ms) {
  times.push(ms);
  if (times.length > 20) times.shift();
  const avg = times.reduce((a, b) => a + b, 0) / times.length;
  $("fps").textContent = avg > 0 ? `${(1000 / avg).toFixed(1)} fps (${avg.toFixed(1)} ms a frame)` : "- fps";
}

let fallback = false, inFlight = false;
async function fallbackFrame() {
  if (inFlight) return null;
  inFlight = true;
  dirty = false;
  const t0 = performance.now();
  const c = $("fallback");
  try {
    const r = await request("frame.png?view=" + encodeURIComponent(viewJSON()));
    const bitmap = await createImageBitmap(await r.blob());
    c.width = bitmap.width; c.height = bitmap.height;
    c.getContext("2d").drawImage(bitmap, 0, 0);
    showFps(performance.now() - t0);
    frameDone();
  } catch (e) { status(String(e.message || e)); }
  inFlight = false;
  return c;
}

function drawNow() {
  dirty = false;
  const t0 = performance.now();
  try { drawGL(); gl.finish(); } catch (e) { status(String(e.message || e)); }
  showFps(performance.now() - t0);
  frameDone();
  return $("gl");
}

function frame() {
  if (dirty && region) {
    if (fallback) fallbackFrame();
    else drawNow();
  }
  requestAnimationFrame(frame);
}

let commandTimer = null;
async function updateCommand() {
  try {
    const r = await request("command?view=" + encodeURIComponent(viewJSON()));
    $("command").value = (await r.json()).command;
  } catch (e) { status(String(e.message || e)); }
}
function frameDone() {  // the command line follows the view once it settles
  clearTimeout(commandTimer);
  commandTimer = setTimeout(updateCommand, 300);
}

function withDefaults(base, v) {
  return { ...base, ...v, camera: { ...base.camera, ...(v.camera || {}) }, styles: { ...(v.styles || {}) } };
}

// The tests' handle (?test=1&views=[...]): each view in turn, from the page's first view,
// drawn and kept in the body's data attributes: data-frameI (the canvas as a PNG data URL,
// what "save PNG" saves) and data-commandI (the command line box).
async function captureViews(list) {
  const base = JSON.parse(JSON.stringify(view));
  for (let i = 0; i < list.length; ++i) {
    const { orbit: o, pan: p, zoom: z, ...given } = list[i];
    view = withDefaults(base, given);
    if (o) orbit(o[0], o[1]);  // what a drag by (dx, dy) pixels does
    if (p) pan(p[0], p[1]);
    if (z) zoom(z);
    setCanvasSize();
    if (view.level !== region.level || JSON.stringify(view.roi) !== JSON.stringify(region.roi)) await loadRegion();
    const canvas = fallback ? await fallbackFrame() : drawNow();
    await updateCommand();
    document.body.dataset["frame" + i] = canvas.toDataURL("image/png");
    document.body.dataset["command" + i] = $("command").value;
  }
  if (Q.get("shdirs") && !fallback) document.body.dataset.sh = JSON.stringify(shBasis(JSON.parse(Q.get("shdirs"))));
  document.body.dataset.mode = fallback ? "fallback" : "webgl2";
  document.body.dataset.loaded = "1";
}

// The tests' check of the shaders' SH basis (SHTEST) against avrcl.core.sh.real_sh
// (?shdirs=[[x,y,z],...]): one fragment per (coefficient, direction), read back as float32.
function shBasis(dirList) {
  const order = gpu.meta.order, nc = (order + 1) ** 2, n = dirList.length;
  const p = compile(SHTEST, { ORDER: order });
  const flat = new Float32Array(4 * n);
  dirList.forEach((d, k) => flat.set([d[0], d[1], d[2], 0], 4 * k));
  const dirs = texture2D(gl.RGBA32F, gl.RGBA, gl.FLOAT, n, 1, flat);
  const target = texture2D(gl.RGBA32F, gl.RGBA, gl.FLOAT, nc, n, null);
  const fb = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, target, 0);
  gl.useProgram(p.prog);
  gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, gpu.tables); gl.uniform1i(p.loc.tables, 0);
  gl.activeTexture(gl.TEXTURE1); gl.bindTexture(gl.TEXTURE_2D, dirs); gl.uniform1i(p.loc.dirs, 1);
  gl.viewport(0, 0, nc, n);
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  const px = new Float32Array(4 * nc * n);
  gl.readPixels(0, 0, nc, n, gl.RGBA, gl.FLOAT, px);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  for (const t of [dirs, target]) gl.deleteTexture(t);
  gl.deleteFramebuffer(fb);
  return Array.from({ length: n }, (_, k) => Array.from({ length: nc }, (_, i) => px[4 * (k * nc + i)]));
}

// ---------------------------------------------------------------------------- loading
async function loadRegion() {
  const roi = view.roi ? "&roi=" + view.roi.join(",") : "";
  const q = `level=${view.level}${roi}`;
  status("loading level " + view.level + " ...");
  const meta = await (await request("region?" + q)).json();
  if (!fallback) {
    const maxRows = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    if (meta.rows > maxRows) throw new Error(`level ${view.level}: ${meta.rows} texture rows exceed this browser's ${maxRows}; choose a coarser level or a region`);
    const buf = await (await request("region.bin?" + q)).arrayBuffer();
    uploadRegion(meta, buf);
  }
  region = { ...meta, roi: view.roi };
  status("");
  dirty = true;
}

function setCanvasSize() {
  for (const id of ["gl", "fallback"]) {
    $(id).width = view.camera.width; $(id).height = view.camera.height;
  }
}

function buildControls() {
  $("storename").textContent = manifest.name;
  const lv = $("level");
  lv.innerHTML = "";
  for (const l of manifest.levels) {
    const o = document.createElement("option");
    o.value = l.level; o.textContent = `${l.level}: ${l.shape.join("x")}`;
    lv.appendChild(o);
  }
  lv.value = view.level;
  lv.onchange = () => { view.level = +lv.value; loadRegion().catch((e) => status(e.message)); };
  $("evaluation").value = view.evaluation;
  $("evaluation").onchange = () => { view.evaluation = $("evaluation").value; dirty = true; };
  const g = manifest.levels[view.level];
  $("roi-lo").innerHTML = $("roi-hi").innerHTML = "";
  const cur = view.roi || [...g.lo, ...g.hi];
  cur.forEach((x, i) => {
    const inp = document.createElement("input");
    inp.type = "number"; inp.step = "any"; inp.value = +x.toPrecision(6); inp.id = "roi-" + i;
    inp.title = ["x0", "y0", "z0", "x1", "y1", "z1"][i];
    $(i < 3 ? "roi-lo" : "roi-hi").appendChild(inp);
  });
  $("roi-apply").onclick = () => { view.roi = [0, 1, 2, 3, 4, 5].map((i) => +$("roi-" + i).value); loadRegion().catch((e) => status(e.message)); };
  $("roi-clear").onclick = () => { view.roi = null; loadRegion().catch((e) => status(e.message)); };
  const types = $("types");
  types.innerHTML = "";
  for (const t of manifest.types) {
    const s = styleOf(t);
    const row = document.createElement("div");
    row.className = "row";
    row.innerHTML = `<input type="checkbox" title="visible"><label></label><input type="range" min="0" max="4" step="0.05" title="thickness (radius scale)"><span class="num"></span><input type="color" title="tint">`;
    const [vis, label, range, num, colour] = row.children;
    label.textContent = t;
    vis.checked = s.visible; range.value = s.scale; num.textContent = s.scale;
    colour.value = "#" + s.tint.map((x) => Math.round(255 * srgbEncode(Math.min(x, 1))).toString(16).padStart(2, "0")).join("");
    vis.onchange = () => { s.visible = vis.checked; dirty = true; };
    range.oninput = () => { s.scale = +range.value; num.textContent = range.value; dirty = true; };
    colour.oninput = () => {  // the picker's sRGB, as the linear tint the renderer takes
      s.tint = [1, 3, 5].map((i) => srgbDecode(parseInt(colour.value.substr(i, 2), 16) / 255));
      dirty = true;
    };
    types.appendChild(row);
  }
  const os = $("opacity-scale");
  os.value = Math.log10(view.opacity_scale);
  $("opacity-scale-v").textContent = view.opacity_scale.toPrecision(3);
  os.oninput = () => { view.opacity_scale = 10 ** +os.value; $("opacity-scale-v").textContent = view.opacity_scale.toPrecision(3); dirty = true; };
  const oc = $("opacity-curve");
  oc.value = view.opacity_curve.map((n) => n.join(":")).join(",");
  oc.onchange = () => {
    const nodes = oc.value.split(",").map((p) => p.split(":").map(Number));
    const ok = nodes.length >= 1 && nodes.length <= CURVE_MAX && nodes.every((n) => n.length === 2 && n.every((x) => x >= 0 && x <= 1))
      && nodes.every((n, i) => i === 0 || n[0] >= nodes[i - 1][0]);
    if (!ok) { status("opacity curve: IN:OUT,... with IN ascending, both in [0, 1], at most " + CURVE_MAX + " nodes"); return; }
    status(""); view.opacity_curve = nodes; dirty = true;
  };
  $("projection").value = view.camera.projection;
  $("projection").onchange = () => { view.camera.projection = $("projection").value; dirty = true; };
  $("reset").onclick = () => {
    const c = manifest.default_camera;
    Object.assign(view.camera, { eye: c.eye, target: c.target, up: c.up, fov_deg: c.fov_deg, ortho_height: orthoHeightFor(c) });
    dirty = true;
  };
  $("save").onclick = () => {
    const c = fallback ? $("fallback") : $("gl");
    const a = $("download");
    a.href = c.toDataURL("image/png");
    a.textContent = "avrcl-view.png";
    a.click();
    updateCommand();
  };
}
function srgbEncode(x) { return x <= 0.0031308 ? 12.92 * x : 1.055 * x ** (1 / 2.4) - 0.055; }
function srgbDecode(x) { return x <= 0.04045 ? x / 12.92 : ((x + 0.055) / 1.055) ** 2.4; }
function orthoHeightFor(c) {  // the orthographic height that shows what the perspective view does
  return 2 * norm(sub(c.target, c.eye)) * Math.tan(c.fov_deg * Math.PI / 360);
}

// ---------------------------------------------------------------------------- mouse, touch
function orbit(dx, dy) {
  const c = view.camera;
  const up = unit(c.up);
  let off = sub(c.eye, c.target);
  off = rotate(off, up, -dx * 0.01);
  const right = unit(cross(unit(mul(off, -1)), up));
  const next = rotate(off, right, -dy * 0.01);
  const cosUp = dot(unit(next), up);
  if (Math.abs(cosUp) < 0.999) off = next;  // never over the pole (up would be parallel)
  c.eye = add(c.target, off);
  dirty = true;
}
function pan(dx, dy) {
  const c = view.camera, fr = cameraFrame(c);
  const perPixel = c.projection === "orthographic" ? pixelPitch(c) : pixelPitch(c) * norm(sub(c.target, c.eye));
  const move = add(mul(fr.right, -dx * perPixel), mul(fr.up, dy * perPixel));
  c.eye = add(c.eye, move); c.target = add(c.target, move);
  dirty = true;
}
function zoom(factor) {
  const c = view.camera;
  if (c.projection === "orthographic") c.ortho_height *= factor;
  else c.eye = add(c.target, mul(sub(c.eye, c.target), factor));
  dirty = true;
}
function bindInput(el) {
  let last = null, mode = null;
  el.addEventListener("contextmenu", (e) => e.preventDefault());
  el.addEventListener("pointerdown", (e) => {
    if (e.pointerType === "touch") return;
    el.setPointerCapture(e.pointerId);
    last = [e.clientX, e.clientY];
    mode = e.button === 2 || e.shiftKey ? "pan" : "orbit";
  });
  el.addEventListener("pointermove", (e) => {
    if (!last || e.pointerType === "touch") return;
    const dx = e.clientX - last[0], dy = e.clientY - last[1];
    last = [e.clientX, e.clientY];
    (mode === "pan" ? pan : orbit)(dx, dy);
  });
  el.addEventListener("pointerup", () => { last = null; });
  el.addEventListener("wheel", (e) => { e.preventDefault(); zoom(Math.exp(e.deltaY * 0.001)); }, { passive: false });
  let touches = null;
  const pts = (e) => [...e.touches].map((t) => [t.clientX, t.clientY]);
  el.addEventListener("touchstart", (e) => { e.preventDefault(); touches = pts(e); }, { passive: false });
  el.addEventListener("touchmove", (e) => {
    e.preventDefault();
    const now = pts(e);
    if (touches && now.length === 1 && touches.length === 1) orbit(now[0][0] - touches[0][0], now[0][1] - touches[0][1]);
    else if (touches && now.length >= 2 && touches.length >= 2) {
      const mid = (p) => [(p[0][0] + p[1][0]) / 2, (p[0][1] + p[1][1]) / 2];
      const dist = (p) => Math.hypot(p[0][0] - p[1][0], p[0][1] - p[1][1]) || 1;
      const m0 = mid(touches), m1 = mid(now);
      pan(m1[0] - m0[0], m1[1] - m0[1]);
      zoom(dist(touches) / dist(now));
    }
    touches = now;
  }, { passive: false });
  el.addEventListener("touchend", (e) => { touches = pts(e); });
}

// ---------------------------------------------------------------------------- start
async function start() {
  const why = Q.get("webgl") === "0" ? "WebGL2 turned off (?webgl=0)" : initGL();
  fallback = why !== null;
  $("mode").textContent = fallback ? `server frames (${why})` : "WebGL2";
  if (fallback) { $("gl").style.display = "none"; $("fallback").style.display = "block"; }
  const maxRows = fallback ? 2048 : gl.getParameter(gl.MAX_TEXTURE_SIZE);
  manifest = await (await request(`manifest?max_rows=${maxRows}`)).json();
  if (manifest.missing_blocks) status(`the store is incomplete: ${manifest.missing_blocks} block files missing (empty space)`);
  const c = manifest.default_camera;
  view = { camera: { ...c, ortho_height: orthoHeightFor(c) }, level: manifest.default_level, roi: null, styles: {},
           opacity_scale: 1, opacity_curve: [[0, 0], [1, 1]], evaluation: "block" };
  if (Q.get("view")) view = withDefaults(view, JSON.parse(Q.get("view")));  // a bookmark: parse_view's keys
  setCanvasSize();
  buildControls();
  bindInput($("gl")); bindInput($("fallback"));
  await loadRegion();
  if (TEST) await captureViews(JSON.parse(Q.get("views") || "[{}]"));
  else frame();  // the first frame now; frame() then follows requestAnimationFrame
}
start().catch((e) => { status(String(e.message || e)); document.body.dataset.error = String(e.message || e); });
