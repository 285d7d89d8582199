// scanner viewer page: one WebSocket to the viewer server (packets: scanner/viewer/packets.py).
// No external code: 2-D canvases for images and for the cloud (a small point renderer).
"use strict";

const $ = (id) => document.getElementById(id);
// state the page keeps (also read by the browser tests)
const viewer = window.viewer = {
  clouds: 0, previews: 0, maps: 0, statuses: 0, events: [], replies: [], lastCloud: null,
  lastPreview: null, lastMaps: null, lastError: "", connected: false, streamReady: false,
  // the last few clouds' and previews' timings (bench/bench_viewer.py reads them)
  cloudLog: [], previewLog: [], mapsLog: [],
};
const LOG_MAX = 2000;
function keep(log, item) { log.push(item); if (log.length > LOG_MAX) log.splice(0, log.length - LOG_MAX); }

// ---------------------------------------------------------------------------------------------
// colour maps
function turbo(x) {  // Google's Turbo, polynomial fit; x in [0, 1] -> [r, g, b] 0..255
  x = Math.min(1, Math.max(0, x));
  const r = 0.13572138 + x * (4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
  const g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
  const b = 0.10667330 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
  return [255 * Math.min(1, Math.max(0, r)), 255 * Math.min(1, Math.max(0, g)), 255 * Math.min(1, Math.max(0, b))];
}
const TURBO = []; for (let i = 0; i < 256; i++) TURBO.push(turbo(i / 255));
// RGBA pixels as one little-endian uint32 (ImageData viewed as Uint32Array: one store per pixel)
const rgba32 = (r, g, b) => ((255 << 24) | (Math.round(b) << 16) | (Math.round(g) << 8) | Math.round(r)) >>> 0;
const GREY32 = new Uint32Array(256); for (let i = 0; i < 256; i++) GREY32[i] = rgba32(i, i, i);
// decode-map codes (scanner/viewer/packets.py): 0..254 over the map's range, 255 undefined
const MAP32 = new Uint32Array(256);
for (let c = 0; c < 255; c++) { const t = TURBO[Math.round(c * 255 / 254)]; MAP32[c] = rgba32(t[0], t[1], t[2]); }
MAP32[255] = rgba32(40, 40, 40);
const SAT32 = rgba32(255, 0, 0), LOW32 = rgba32(0, 60, 255);

function drawScale() {
  const c = $("colour-scale"), g = c.getContext("2d"), im = g.createImageData(256, 12);
  for (let y = 0; y < 12; y++) for (let x = 0; x < 256; x++) {
    const k = 4 * (y * 256 + x), t = TURBO[x];
    im.data[k] = t[0]; im.data[k + 1] = t[1]; im.data[k + 2] = t[2]; im.data[k + 3] = 255;
  }
  g.putImageData(im, 0, 0);
}

// ---------------------------------------------------------------------------------------------
// packets
function parsePacket(buf) {
  const dv = new DataView(buf), n = dv.getUint32(0, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const base = 4 + n + ((4 - ((4 + n) % 4)) % 4);
  const arrays = {};
  for (const a of head.arrays) {
    const off = base + a.offset;
    if (a.dtype === "<f4") arrays[a.name] = new Float32Array(buf, off, a.nbytes / 4);
    else if (a.dtype === "<u2") arrays[a.name] = new Uint16Array(buf, off, a.nbytes / 2);
    else if (a.dtype === "<i2") arrays[a.name] = new Int16Array(buf, off, a.nbytes / 2);
    else arrays[a.name] = new Uint8Array(buf, off, a.nbytes);
    arrays[a.name].shape = a.shape;
  }
  return [head, arrays];
}

// ---------------------------------------------------------------------------------------------
// cameras and maps
function fitCanvas(c, w, h) { if (c.width !== w || c.height !== h) { c.width = w; c.height = h; } }
// one ImageData per canvas, reused while its size stays (no 256 KB allocation per frame)
function pixels(canvas, w, h) {
  let im = canvas._im;
  if (!im || im.width !== w || im.height !== h) {
    im = canvas._im = canvas.getContext("2d").createImageData(w, h); im.px = new Uint32Array(im.data.buffer);
  }
  return im;
}

function drawCamera(canvas, img, full, overlay) {
  const [h, w] = img.shape; fitCanvas(canvas, w, h);
  const g = canvas.getContext("2d"), im = g.createImageData(w, h), d = new Uint32Array(im.data.buffer);
  const under = 0.02 * full, scale = 255 / full;
  let sat = 0, low = 0;
  for (let i = 0; i < w * h; i++) {
    const v = img[i];
    if (v >= full) { sat++; d[i] = overlay ? SAT32 : 0xffffffff; }
    else if (v <= under) { low++; d[i] = overlay ? LOW32 : GREY32[(v * scale) | 0]; }
    else d[i] = GREY32[(v * scale) | 0];
  }
  g.putImageData(im, 0, 0);
  return [sat / (w * h), low / (w * h)];
}

// live camera images: uint8 display codes (scanner/viewer/packets.py camera_codes):
// 0 under-exposed, 255 saturated, 1..254 the grey level
const CODE32 = new Uint32Array(256), CODE32_OVERLAY = new Uint32Array(256);
for (let i = 0; i < 256; i++) { CODE32[i] = CODE32_OVERLAY[i] = GREY32[i]; }
CODE32_OVERLAY[0] = LOW32; CODE32_OVERLAY[255] = SAT32;

function drawCodes(canvas, codes, overlay) {
  const [h, w] = codes.shape; fitCanvas(canvas, w, h);
  const g = canvas.getContext("2d"), im = pixels(canvas, w, h), d = im.px;
  const lut = overlay ? CODE32_OVERLAY : CODE32;
  for (let i = 0; i < w * h; i++) d[i] = lut[codes[i]];
  g.putImageData(im, 0, 0);
}

function drawHistogram(left, right, full) {  // left, right: 128 bin counts over 0..full
  const c = $("histogram"), g = c.getContext("2d"), bins = 128;
  g.fillStyle = "#000"; g.fillRect(0, 0, c.width, c.height);
  const draw = (hist, colour, x0, wid) => {
    if (!hist) return;
    let mx = 1; for (const v of hist) mx = Math.max(mx, v);
    g.fillStyle = colour;
    for (let b = 0; b < bins; b++) {
      const hgt = Math.log1p(hist[b]) / Math.log1p(mx) * (c.height - 12);
      g.fillRect(x0 + b * wid / bins, c.height - hgt, Math.max(1, wid / bins - 0.5), hgt);
    }
    g.fillStyle = "#999"; g.font = "10px sans-serif";
    g.fillText("0", x0, 10); g.fillText(String(full), x0 + wid - 28, 10);
  };
  draw(left, "#8fb3ff", 0, c.width / 2 - 4); draw(right, "#ffb38f", c.width / 2 + 4, c.width / 2 - 4);
}

function sample(a) {  // the finite values of a, at most ~20 000 of them, sorted (a Float32Array)
  const step = Math.max(1, Math.floor(a.length / 20000)), s = new Float32Array(Math.ceil(a.length / step));
  let m = 0;
  for (let i = 0; i < a.length; i += step) { const v = a[i]; if (v === v && v !== Infinity && v !== -Infinity) s[m++] = v; }
  return s.subarray(0, m).sort();  // typed-array sort: numeric, native
}

function median(a) {  // of the finite values (on a sample)
  const s = sample(a); return s.length ? s[Math.floor(s.length / 2)] : NaN;
}

function range(a) {  // 1st..99th percentile of the finite values (on a sample)
  const s = sample(a);
  if (!s.length) return [0, 1];
  const lo = s[Math.floor(0.01 * (s.length - 1))], hi = s[Math.floor(0.99 * (s.length - 1))];
  return [lo, hi > lo ? hi : lo + 1];
}

function drawMap(name, codes, lo, hi, unit) {  // codes: uint8, 0..254 over [lo, hi], 255 none
  const c = $("map-" + name), [h, w] = codes.shape; fitCanvas(c, w, h);
  const g = c.getContext("2d"), im = pixels(c, w, h), d = im.px;
  for (let i = 0; i < w * h; i++) d[i] = MAP32[codes[i]];
  g.putImageData(im, 0, 0);
  $("cap-" + name).textContent = `${$("cap-" + name).dataset.label || name}: ${lo.toFixed(2)} .. ${hi.toFixed(2)} ${unit}`;
}

function drawFlags(img) {
  const c = $("map-flags"), [h, w] = img.shape; fitCanvas(c, w, h);
  const g = c.getContext("2d"), im = pixels(c, w, h), d = im.px;
  // 0 valid (white), 1 shadow (dark grey), 2 low modulation (blue), 4 saturated (red)
  const VALID = rgba32(235, 235, 235), SAT = rgba32(220, 40, 40), LOWMOD = rgba32(40, 80, 200), SHADOW = rgba32(50, 50, 50);
  let valid = 0;
  for (let i = 0; i < w * h; i++) {
    const f = img[i];
    if (f === 0) { valid++; d[i] = VALID; } else d[i] = (f & 4) ? SAT : (f & 2) ? LOWMOD : SHADOW;
  }
  g.putImageData(im, 0, 0);
  $("cap-flags").textContent = `valid ${(100 * valid / (w * h)).toFixed(1)} % (white); shadow grey, low modulation blue, saturated red`;
}

// the histogram and the caption: numbers nobody reads at 15/s; redrawn at most every 250 ms,
// the newest always shown (a trailing redraw)
const CAPTION_PERIOD_MS = 250;
let captionAt = 0, captionTimer = null, captionOf = null;
function drawCaption() {
  captionTimer = null; captionAt = performance.now();
  const head = captionOf, full = (1 << head.bit_depth) - 1, st = head.camera_stats || {};
  const sL = st.left || {}, sR = st.right || {};
  drawHistogram(sL.histogram, sR.histogram, full);
  const [sl, ll, sr, lr] = [sL.saturated, sL.under_exposed, sR.saturated, sR.under_exposed].map((x) => x || 0);
  $("cam-info").textContent = `scan ${head.scan_id}, frame ${head.frame_index} of ${head.frames}, ` +
    `${head.image_width}x${head.image_height} shown 1:${head.stride}, ${head.bit_depth} bit; ` +
    `saturated L ${(100 * sl).toFixed(2)} % R ${(100 * sr).toFixed(2)} %, ` +
    `under-exposed L ${(100 * ll).toFixed(2)} % R ${(100 * lr).toFixed(2)} %`;
}

function onPreview(head, a, recvMs) {  // camera images (a scan's chosen frame or a frame preview)
  const t0 = performance.now();
  viewer.previews++; viewer.lastPreview = head;
  const overlay = $("overlay").checked;
  if (a.left) drawCodes($("cam-left"), a.left, overlay);
  if (a.right) drawCodes($("cam-right"), a.right, overlay);
  captionOf = head;
  const wait = captionAt + CAPTION_PERIOD_MS - t0;
  if (wait <= 0) drawCaption(); else if (captionTimer === null) captionTimer = setTimeout(drawCaption, wait);
  head.draw_ms = performance.now() - t0;  // for bench/bench_viewer.py
  keep(viewer.previewLog, { scan_id: head.scan_id, frame_preview: !!head.frame_preview,
    published_us: head.published_us, recv_ms: recvMs, drawn_ms: Date.now(), draw_ms: head.draw_ms });
}

function onMaps(head, a) {  // the decode maps of a scan, quantised by the viewer (packets.py)
  const t0 = performance.now();
  viewer.maps++; viewer.lastMaps = head;
  const r = head.ranges || {}, units = { modulation: "DN", wrapped: "rad", phase: "rad", depth: "mm" };
  for (const name of ["modulation", "wrapped", "phase", "depth"]) {
    if (a[name] && r[name]) drawMap(name, a[name], r[name][0], r[name][1], units[name]);
  }
  if (a.flags) drawFlags(a.flags);
  head.draw_ms = performance.now() - t0;
  keep(viewer.mapsLog, { scan_id: head.scan_id, published_us: head.published_us, drawn_ms: Date.now(),
    draw_ms: head.draw_ms });
}

// ---------------------------------------------------------------------------------------------
// the cloud: points splatted (2 x 2 px, nearest wins) into a 2-D canvas, orbit camera.
// Not WebGL: where the browser has no GPU (headless, remote desktops, bring-up PCs) WebGL is
// SwiftShader, which spends ~1.5 us of CPU per point (measured: 60-80 ms per 50 000-point
// frame); this loop draws the same 60 000 points in ~3 ms.
const TURBO32 = new Uint32Array(256); for (let i = 0; i < 256; i++) TURBO32[i] = rgba32(...TURBO[i]);
const CLOUD_BG32 = rgba32(13, 13, 18);
const CLOUD = (() => {
  const canvas = $("cloud"), g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, im = g.createImageData(W, H);
  return { canvas, g, W, H, im, px: new Uint32Array(im.data.buffer), zb: new Float32Array(W * H), n: 0, colours: null };
})();

const view = { yaw: 0, pitch: 0, dist: 500, centre: [0, 0, 400], radius: 100, points: null, conf: null, k: 1 };

function resetView() {
  view.yaw = 0; view.pitch = 0; view.dist = view.radius * 2.6;
}

function mat4mul(a, b) { const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0; for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k]; o[c * 4 + r] = s; }
  return o; }

function matrix() {
  const aspect = CLOUD.W / CLOUD.H, f = 1 / Math.tan(Math.PI / 8);
  const near = Math.max(1, view.dist - 4 * view.radius), far = view.dist + 4 * view.radius;
  const P = new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
    0, 0, 2 * far * near / (near - far), 0]);
  // eye on a sphere round the centre; yaw/pitch 0 = looking along +z like the left camera
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  const fwd = [sy * cp, sp, cy * cp];  // from eye to centre, optical frame (x right, y down, z forward)
  const eye = [view.centre[0] - fwd[0] * view.dist, view.centre[1] - fwd[1] * view.dist, view.centre[2] - fwd[2] * view.dist];
  const up = [0, -1, 0];
  const z = [-fwd[0], -fwd[1], -fwd[2]];
  let x = [up[1] * z[2] - up[2] * z[1], up[2] * z[0] - up[0] * z[2], up[0] * z[1] - up[1] * z[0]];
  const xl = Math.hypot(...x) || 1; x = x.map((v) => v / xl);
  const y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const V = new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
    -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
  return mat4mul(P, V);
}

function colourValues() {  // one uint8 per point, 0..255 over the colour scale
  const pts = view.points, n = pts.length / 3;
  if ($("colour-by").value === "confidence" && view.conf) return view.conf;  // uint8 0..1 as 0..255
  const v = new Uint8Array(n);
  if ($("colour-by").value === "error" && view.err) {  // 0 .. 99th percentile of |error| (mm)
    const [, hi] = range(view.err), s = 255 / Math.max(hi, 1e-3);
    for (let i = 0; i < n; i++) { const e = view.err[i]; v[i] = Number.isFinite(e) ? Math.min(255, e * s + 0.5) : 0; }
    view.errRange = Math.max(hi, 1e-3); return v;
  }
  const z = new Float32Array(n); for (let i = 0; i < n; i++) z[i] = pts[3 * i + 2] * view.k;
  const [lo, hi] = range(z), s = 255 / (hi - lo);
  for (let i = 0; i < n; i++) v[i] = Math.max(0, Math.min(255, (z[i] - lo) * s + 0.5));
  view.depthRange = [lo, hi];
  return v;
}

function uploadColours() {
  if (!view.points) return;
  CLOUD.colours = colourValues();
}

function render() {
  const { W, H, px, zb, g, im } = CLOUD, n = CLOUD.n, P = view.points, C = CLOUD.colours;
  px.fill(CLOUD_BG32);
  // the box of the pixels drawn: only it and the last one's are put (the rest stays background),
  // so the canvas update and the compositor's damage are the cloud's size, not the canvas's
  let x0 = W, y0 = H, x1 = -1, y1 = -1;
  if (n && P && C) {
    zb.fill(Infinity);
    // clip = M * (p * k, 1); pixel = ((x/w + 1) W / 2, (1 - y/w) H / 2); nearest w wins
    const m = matrix(), k = view.k;
    const m0 = m[0] * k, m1 = m[1] * k, m3 = m[3] * k, m4 = m[4] * k, m5 = m[5] * k, m7 = m[7] * k;
    const m8 = m[8] * k, m9 = m[9] * k, m11 = m[11] * k, m12 = m[12], m13 = m[13], m15 = m[15];
    const hw = W / 2, hh = H / 2;
    for (let i = 0; i < n; i++) {
      const x = P[3 * i], y = P[3 * i + 1], z = P[3 * i + 2];
      const w = m3 * x + m7 * y + m11 * z + m15;
      if (!(w > 1)) continue;  // behind the near plane (1 mm)
      const ix = ((m0 * x + m4 * y + m8 * z + m12) / w + 1) * hw | 0;
      const iy = (1 - (m1 * x + m5 * y + m9 * z + m13) / w) * hh | 0;
      if (ix < 0 || iy < 0 || ix >= W - 1 || iy >= H - 1) continue;
      if (ix < x0) x0 = ix; if (ix > x1) x1 = ix; if (iy < y0) y0 = iy; if (iy > y1) y1 = iy;
      const o = iy * W + ix, col = TURBO32[C[i]];
      if (w < zb[o]) { zb[o] = w; px[o] = col; }
      if (w < zb[o + 1]) { zb[o + 1] = w; px[o + 1] = col; }
      if (w < zb[o + W]) { zb[o + W] = w; px[o + W] = col; }
      if (w < zb[o + W + 1]) { zb[o + W + 1] = w; px[o + W + 1] = col; }
    }
  }
  const box = x1 < 0 ? null : [x0, y0, x1 + 2, y1 + 2], last = CLOUD.box;
  CLOUD.box = box;
  if (last === undefined) { g.putImageData(im, 0, 0); return; }  // the first frame: all of it
  const u = [box, last].filter((b) => b);
  if (!u.length) return;  // nothing drawn now nor before: the canvas is background already
  const ux0 = Math.min(...u.map((b) => b[0])), uy0 = Math.min(...u.map((b) => b[1]));
  const ux1 = Math.max(...u.map((b) => b[2])), uy1 = Math.max(...u.map((b) => b[3]));
  g.putImageData(im, 0, 0, ux0, uy0, ux1 - ux0, uy1 - uy0);
}

// ---------------------------------------------------------------------------------------------
// drawing paced to the display: packets wait (newest of each kind) for the next animation
// frame; camera images and maps at most one frame per FRAME_MIN_MS (15/s), a cloud (or an
// orbit) at the next frame, taking the waiting images with it, so that cloud and camera share
// frames. Every frame costs the browser style, paint, compositing and a copy to the display
// compositor whatever it draws. A hidden tab gets no animation frames: it draws nothing,
// acknowledges nothing, and the server sends it nothing further (MAX_UNACKED).
const FRAME_MIN_MS = 66;
const toDraw = new Map();  // kind -> [head, arrays, recvMs, parseMs]
let frameAsked = false, frameTimer = null, frameAt = -1e9, viewChanged = false;
// acknowledgements owed to the server, sent as one message per frame ({"op": "ack", "n": k})
let acksOwed = 0;
function ack(n = 1) {
  acksOwed += n;
  if (acksOwed > 0 && ws && ws.readyState === 1) ws.send(`{"op":"ack","n":${acksOwed}}`);
  acksOwed = 0;
}
function askFrame() {
  const urgent = toDraw.has("cloud") || toDraw.has("calibration") || viewChanged;
  if (frameTimer !== null && urgent) { clearTimeout(frameTimer); frameTimer = null; frameAsked = false; }
  if (frameAsked) return;
  frameAsked = true;
  const wait = urgent ? 0 : frameAt + FRAME_MIN_MS - performance.now();
  if (wait > 0) frameTimer = setTimeout(() => { frameTimer = null; requestAnimationFrame(drawFrame); }, wait);
  else requestAnimationFrame(drawFrame);
}
function requestRender() { viewChanged = true; askFrame(); }
function drawFrame() {
  frameAsked = false; frameAt = performance.now();
  const items = [...toDraw.entries()]; toDraw.clear();
  let drewCloud = false;
  try {
    for (const [kind, [head, arrays, recv, parseMs]] of items) {
      try {
        if (kind === "cloud") { onCloud(head, arrays, recv, parseMs); drewCloud = true; }
        else if (kind === "calibration") onCalPreview(head, arrays);
        else if (kind === "preview") onPreview(head, arrays, recv);
        else if (kind === "maps") onMaps(head, arrays);
      } finally {
        acksOwed++;  // flow control: the viewer sends the next packet once this one is drawn
      }
    }
    if (viewChanged && !drewCloud) render();
    viewChanged = false;
  } finally {
    ack(0);
  }
}

function onCloud(head, a, recvMs, parseMs) {
  viewer.clouds++;
  const t0 = performance.now();
  const first = !view.points;
  view.k = head.points_step_mm || 1;
  view.points = a.points; view.conf = a.confidence || null; view.err = a.error_mm || null;
  const n = a.points.length / 3;
  if (n > 0) {
    let c = [0, 0, 0]; const s = Math.max(1, Math.floor(n / 5000)); let m = 0;
    for (let i = 0; i < n; i += s) { c[0] += a.points[3 * i]; c[1] += a.points[3 * i + 1]; c[2] += a.points[3 * i + 2]; m++; }
    c = c.map((v) => v / m);
    let r2 = 0;
    for (let i = 0; i < n; i += s) {
      const dx = a.points[3 * i] - c[0], dy = a.points[3 * i + 1] - c[1], dz = a.points[3 * i + 2] - c[2];
      r2 = Math.max(r2, dx * dx + dy * dy + dz * dz);
    }
    let r = Math.sqrt(r2);
    c = c.map((v) => v * view.k); r *= view.k;
    view.centre = c; view.radius = Math.max(r, 1);
    uploadColours();
    if (first) resetView();
  }
  const t1 = performance.now();
  CLOUD.n = n;
  render();
  const drawnAt = Date.now();
  // the stages of the cloud's way, for bench/bench_viewer.py: daemon publish -> viewer received
  // (received_us) -> packed for the page (packed_us) -> page received (recv_ms) -> drawn
  viewer.lastCloud = { scan_id: head.scan_id, points_total: head.points_total, points_shown: n,
    published_us: head.published_us, received_us: head.received_us, packed_us: head.packed_us,
    recv_ms: recvMs, parse_ms: parseMs, upload_ms: t1 - t0, render_ms: performance.now() - t1,
    drawn_ms: drawnAt, draw_ms: performance.now() - t0 };
  keep(viewer.cloudLog, viewer.lastCloud);
  const tm = head.timings_ms || {};
  const dz = view.depthRange ? `, depth ${view.depthRange[0].toFixed(1)}..${view.depthRange[1].toFixed(1)} mm` : "";
  $("cloud-info").textContent = `scan ${head.scan_id}: ${head.points_total.toLocaleString()} points` +
    (head.decimation > 1 ? ` (every ${head.decimation}th drawn)` : "") +
    `; capture ${(head.capture_ms || 0).toFixed(0)} ms, processing ${(head.processing_ms || 0).toFixed(0)} ms` +
    (tm.decode !== undefined ? ` (decode ${tm.decode.toFixed(0)}, match ${(tm.match || 0).toFixed(0)})` : "") +
    `; drops ${viewer.dropped || 0}${dz}` +
    (view.err ? `; error vs ground truth: median ${median(view.err).toFixed(3)} mm` +
      ($("colour-by").value === "error" && view.errRange ? `, colour 0..${view.errRange.toFixed(2)} mm` : "") : "");
}

{
  let drag = null;
  CLOUD.canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01; view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch - (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; requestRender();
  });
  CLOUD.canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.dist *= Math.exp(e.deltaY * 0.001); requestRender(); }, { passive: false });
}

// ---------------------------------------------------------------------------------------------
// device panel
function row(k, v) { return `<tr><td>${k}</td><td>${v}</td></tr>`; }
function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
let health = null, lastStatus = null;

function showDevice() {
  const st = lastStatus; if (!st) return;
  const d = st.device || {}, c = st.counters || {}, lat = c.latency_ms || {};
  const h = health || {}, pj = h.projector || {}, bd = h.board || {};
  let fps = "-";
  if (viewer.cloudTimes && viewer.cloudTimes.length > 1) {
    const t = viewer.cloudTimes; fps = ((t.length - 1) / ((t[t.length - 1] - t[0]) / 1000)).toFixed(2) + " clouds/s";
  }
  setRows($("device-table"), [
    row("state", `<b id="dev-state">${esc(st.state)}</b> for ${st.state_for_s.toFixed(0)} s`),
    row("device", `${esc(d.url)} (${esc(d.backend || "")}) ${d.connected ? '<span class="good">connected</span>' : '<span class="bad">not connected</span>'}`),
    row("serial / firmware", `<span id="dev-serial">${esc(d.serial || "-")}</span> / ${esc(d.firmware || "-")}`),
    row("calibration id", esc(st.calibration_id || "none")),
    row("temperature", pj.temperature_c !== undefined ? `${pj.temperature_c} &deg;C` : "-"),
    row("laser", pj.laser_current_ma !== undefined ? `${pj.laser_current_ma} mA, ${pj.laser_on ? "on" : "off"}${pj.laser_enabled ? " (enabled)" : ""}` : "-"),
    row("interlock", pj.interlock_closed === undefined ? "-" : pj.interlock_closed ? '<span class="good">closed</span>' : '<span class="bad">open</span>'),
    row("cloud rate (viewer)", fps),
    row("scans", `requested ${c.scans_requested}, published ${c.scans_published}, failed ${c.scans_failed}, missed ticks ${c.ticks_missed}`),
    row("faults / recoveries", `<span id="dev-faults">${c.faults}</span> / <span id="dev-recoveries">${c.recoveries}</span>`),
    row("last fault", st.last_fault ? esc(`[${st.last_fault.code}] ${st.last_fault.message}`) : "none"),
    row("daemon latency", lat.n ? `p50 ${lat.p50} ms, p95 ${lat.p95} ms (n ${lat.n})` : "-"),
    row("board", bd.frames_sent !== undefined ? `frames sent ${bd.frames_sent}, dropped ${bd.frames_dropped}` : "-"),
    row("params", esc(JSON.stringify(st.params))),
  ]);
}

// DOM writes only where the text changed: a status twice a second otherwise re-lays out and
// repaints its panel even when nothing in it changed (measured: 3.4 % of a core for an idle page)
function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
function setRows(table, rows) {
  const have = table._rows || (table._rows = []);
  rows.forEach((html, i) => {
    if (have[i] === html) return;
    have[i] = html;
    if (i < table.rows.length) table.rows[i].outerHTML = html;  // that row only
    else table.insertAdjacentHTML("beforeend", html);
  });
}

function logEvent(ev) {
  viewer.events.push(ev);
  // one per cloud / per calibration candidate: shown in the cloud / calibration panel instead
  if (ev.type === "timing" || (ev.type === "calibration" && ev.stage === "view")) return;
  const li = document.createElement("li");
  li.className = ev.type;
  const t = new Date(ev.time_us / 1000).toISOString().slice(11, 23);
  const rest = Object.entries(ev).filter(([k]) => !["schema", "version", "type", "time_us", "session"].includes(k))
    .map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join(" ");
  li.textContent = `${t} ${ev.type} ${rest}`;
  const log = $("event-log"); log.insertBefore(li, log.firstChild);
  while (log.children.length > 200) log.removeChild(log.lastChild);
}

// ---------------------------------------------------------------------------------------------
// controls
let ws = null, nextRid = 1;
const pending = new Map();

function send(msg, onReply) {
  const rid = nextRid++; msg.rid = rid; if (onReply) pending.set(rid, onReply);
  if (ws && ws.readyState === 1) ws.send(JSON.stringify(msg));
  return rid;
}
function request(cmd, args, onOk) {
  $("error").textContent = "";
  send({ op: "request", cmd, args: args || {} }, (r) => {
    if (r.ok) { $("reply").textContent = `${cmd}: ${JSON.stringify(r.result).slice(0, 300)}`; if (onOk) onOk(r.result); }
    else showError(cmd, r.error);
  });
}
function showError(what, err) {
  viewer.lastError = `${what}: [${err.code}] ${err.message}`;
  $("error").textContent = viewer.lastError;
}
function parseValue(s) {
  if (s === "true") return true; if (s === "false") return false;
  const n = Number(s); return s.trim() !== "" && Number.isFinite(n) ? n : s;
}

$("scan-once").onclick = () => request("scan", { count: 1 });
$("scan-continuous").onclick = () => request("scan", { continuous: true, rate_hz: Number($("rate").value) });
$("stop").onclick = () => request("stop");
$("set-param").onclick = () => request("set_params", { [$("param-name").value]: parseValue($("param-value").value) });
$("set-rate").onclick = () => request("set_params", { rate_hz: Number($("rate").value) });
$("set-frame").onclick = () => request("set_params", { preview_frame: Number($("preview-frame").value) });
$("colour-by").onchange = () => { uploadColours(); requestRender(); };
$("reset-view").onclick = () => { resetView(); requestRender(); };
$("overlay").onchange = () => {};
$("record").onclick = () => {
  $("error").textContent = "";
  $("reply").textContent = "recording...";
  send({ op: "record", folder: $("record-folder").value, count: Number($("record-count").value), scan: true }, (r) => {
    if (r.ok) $("reply").textContent = `recorded ${r.result.saved} scan(s) to ${r.result.out}`; else showError("record", r.error);
  });
};
$("selftest").onclick = () => {
  $("selftest-result").textContent = "running (answered between scans)...";
  send({ op: "request", cmd: "selftest", args: {} }, (r) => {
    const out = $("selftest-result");
    if (!r.ok) { out.textContent = `[${r.error.code}] ${r.error.message}`; return; }
    const res = r.result, checks = res.checks || [];
    out.innerHTML = `<b class="${res.passed ? "good" : "bad"}">${res.passed ? "PASSED" : "FAILED"}</b> ` +
      esc(res.summary ? JSON.stringify(res.summary) : "") +
      (res.report_url ? ` <a id="selftest-report" href="${esc(res.report_url)}" target="_blank" rel="noopener">open the HTML report</a>` : " (no report)") + "<table>" +
      checks.map((c) => row(esc(c.name || c.id), `<span class="${c.passed ? "good" : "bad"}">${esc(c.status || (c.passed ? "pass" : "fail"))}</span> ` +
        esc(c.value !== undefined && c.value !== null ? `${typeof c.value === "object" ? JSON.stringify(c.value) : c.value} ${c.unit || ""}` : "") +
        (c.reason ? ` - ${esc(c.reason)}` : ""))).join("") + "</table>";
  });
};

// ---------------------------------------------------------------------------------------------
// calibration: the daemon's guided capture (events "calibration", previews with calibration: true)
const cal = viewer.cal = { views: 0, attempts: 0, lastView: null, images: null, result: null, written: null, running: false };

function drawCalImage(side) {
  const im = cal.images, ev = cal.lastView, c = $("cal-" + side);
  if (!im) return;
  const img = im.arrays[side], full = (1 << im.head.bit_depth) - 1, s = im.head.stride;
  drawCamera(c, img, full, false);
  if (!ev) return;
  const g = c.getContext("2d"), cov = ev.coverage, camCounts = cov.corner_counts[side];
  const [zw, zh] = cov.corner_zone_px.map((v) => v / s), W = c.width, H = c.height;
  const zones = { "top-left": [0, 0], "top-right": [W - zw, 0], "bottom-left": [0, H - zh], "bottom-right": [W - zw, H - zh] };
  g.lineWidth = 2; g.font = "11px sans-serif";
  for (const [name, [x, y]] of Object.entries(zones)) {
    const n = camCounts[name], ok = n >= cov.corner_need;
    g.strokeStyle = ok ? "#50d050" : "#ff5050"; g.strokeRect(x + 1, y + 1, zw - 2, zh - 2);
    g.fillStyle = g.strokeStyle; g.fillText(`${n}/${cov.corner_need}`, x + 3, y + (y > 0 ? zh - 4 : 12));
  }
  g.fillStyle = ev.accepted ? "#40ff40" : "#ffa020";
  for (const [x, y] of ev.detections[side]) g.fillRect(x / s - 1.5, y / s - 1.5, 3, 3);
}

function onCalPreview(head, arrays) {
  cal.images = { head, arrays }; drawCalImage("left"); drawCalImage("right");
}

function onCalEvent(ev) {
  if (ev.stage === "view") {
    cal.attempts = ev.attempt; cal.views = ev.views; cal.lastView = ev; cal.running = true;
    $("cal-status").textContent = `attempt ${ev.attempt}: ${ev.accepted ? "accepted" : "rejected: " + ev.reason}; ` +
      `${ev.views}/${ev.n_views} views, grid coverage ${(100 * ev.coverage.cells_fraction).toFixed(0)} %, ` +
      `image corners ${ev.coverage.corners_complete ? "complete" : "short"}; ` +
      `corners found L ${ev.detections.left.length} R ${ev.detections.right.length}`;
    $("cal-hints").innerHTML = ev.hints.length ? ev.hints.map((h) => `<li>still missing: ${esc(h)}</li>`).join("")
      : "<li>coverage complete</li>";
    drawCalImage("left"); drawCalImage("right");
  } else if (ev.stage === "solving") {
    $("cal-status").textContent = "solving...";
  } else if (ev.stage === "failed") {
    cal.running = false; $("cal-status").textContent = `failed: [${ev.code}] ${ev.message}`;
  } else if (ev.stage === "written") {
    cal.written = ev.calibration_id;
  }
}

function drawErrorMap(side, dist) {
  const c = $("cal-err-" + side), d = dist[side], [rows, cols] = dist.grid, g = c.getContext("2d");
  g.fillStyle = "#000"; g.fillRect(0, 0, c.width, c.height);
  const cw = c.width / cols, ch = c.height / rows;
  let hi = 0; for (const r of d.rms_px) for (const v of r) if (v !== null) hi = Math.max(hi, v);
  hi = Math.max(hi, 1e-6); g.font = "10px sans-serif";
  for (let i = 0; i < rows; i++) for (let j = 0; j < cols; j++) {
    const v = d.rms_px[i][j];
    if (v === null) { g.fillStyle = "#282828"; g.fillRect(j * cw + 1, i * ch + 1, cw - 2, ch - 2); continue; }
    const t = TURBO[Math.round(255 * v / hi)];
    g.fillStyle = `rgb(${t[0]},${t[1]},${t[2]})`; g.fillRect(j * cw + 1, i * ch + 1, cw - 2, ch - 2);
    g.fillStyle = "#000"; g.fillText(v.toFixed(3), j * cw + 3, i * ch + ch / 2 + 3);
  }
  $("cap-err-" + side).textContent = `${side}: RMS reprojection error per cell (px, 0 .. ${hi.toFixed(3)}); ` +
    `all ${d.rms_all_px} px, p95 ${d.p95_px} px, max ${d.max_px} px; grey: no corner`;
}

function drawPerView(perView) {
  const c = $("cal-perview"), g = c.getContext("2d"), n = perView.length;
  g.fillStyle = "#000"; g.fillRect(0, 0, c.width, c.height);
  let hi = 1e-6; for (const v of perView) for (const k of ["rms_left_px", "rms_right_px"]) if (Number.isFinite(v[k])) hi = Math.max(hi, v[k]);
  const bw = (c.width - 40) / Math.max(1, n), H = c.height - 16;
  g.fillStyle = "#999"; g.font = "10px sans-serif"; g.fillText(`${hi.toFixed(3)} px`, 0, 10); g.fillText("0", 0, H);
  perView.forEach((v, i) => {
    [["rms_left_px", "#8fb3ff", 0], ["rms_right_px", "#ffb38f", 0.5]].forEach(([k, col, off]) => {
      const val = v[k]; if (!Number.isFinite(val)) return;
      const h = val / hi * (H - 12);
      g.fillStyle = v.used ? col : "#ff4040"; g.fillRect(40 + i * bw + off * bw * 0.9, H - h, bw * 0.42, h);
    });
  });
  g.fillStyle = "#999"; g.fillText("per-view RMS (px): left blue, right orange, red: not used", 40, c.height - 3);
}

function onCalResult(res) {
  cal.result = res; cal.running = false;
  $("cal-status").textContent = `calibration ${res.calibration_id}: RMS ${res.rms_px.toFixed(4)} px, ` +
    `epipolar RMS ${res.epipolar_rms_px.toFixed(4)} px, ${res.views_used} views used of ${res.attempts} attempts`;
  $("cal-hints").innerHTML = "";
  drawPerView(res.per_view || []);
  if (res.error_distribution) { drawErrorMap("left", res.error_distribution); drawErrorMap("right", res.error_distribution); }
  $("cal-result").innerHTML = "<table>" + [
    row("calibration id", `<span id="cal-id">${esc(res.calibration_id)}</span>`),
    row("RMS / epipolar RMS", `${res.rms_px.toFixed(4)} px / ${res.epipolar_rms_px.toFixed(4)} px`),
    row("focal (L, R)", `${res.fx1.toFixed(1)}, ${res.fy1.toFixed(1)} / ${res.fx2.toFixed(1)}, ${res.fy2.toFixed(1)} px`),
    row("baseline", `${res.baseline_mm.toFixed(3)} mm`),
    row("coverage", `grid ${(100 * res.coverage.cells_fraction).toFixed(0)} %, image corners ${res.coverage.corners_complete ? "complete" : "incomplete"}`),
    row("rejected candidates", String((res.rejected_candidates || []).length)),
  ].join("") + "</table>";
  $("cal-write").disabled = false;
}

$("cal-start").onclick = () => {
  $("cal-write").disabled = true; $("cal-result").textContent = ""; $("cal-status").textContent = "starting (between scans)...";
  cal.result = null; cal.running = true;
  const args = { views: Number($("cal-views").value), min_views: Number($("cal-min-views").value),
    allow_incomplete_coverage: $("cal-incomplete").checked };
  request("calibrate", args, onCalResult);
};
$("cal-stop").onclick = () => request("stop");
$("cal-write").onclick = () => {
  if (!cal.result) return;
  $("cal-write").disabled = true;
  request("write_calibration", { calibration_id: cal.result.calibration_id }, (r) => {
    cal.written = r.calibration_id;
    $("cal-status").textContent = `written to the unit: calibration ${r.calibration_id} (the daemon now uses ${r.active_calibration_id})`;
  });
};

// ---------------------------------------------------------------------------------------------
// the socket
function onText(m) {
  if (m.type === "status") {
    viewer.statuses++; lastStatus = m.status; viewer.dropped = m.viewer.dropped;
    setText($("state-badge"), m.status.state); showDevice();
    const rate = m.status.params && String(m.status.params.rate_hz);
    if (document.activeElement !== $("rate") && rate !== undefined && $("rate").value !== rate) $("rate").value = rate;
  } else if (m.type === "health") { if (m.ok) { health = m.health; showDevice(); } }
  else if (m.type === "event") {
    logEvent(m.event);
    if (m.event.type === "calibration") onCalEvent(m.event);
    if (m.event.type === "timing") { (viewer.cloudTimes = viewer.cloudTimes || []).push(Date.now()); if (viewer.cloudTimes.length > 20) viewer.cloudTimes.shift(); }
  } else if (m.type === "reply") {
    viewer.replies.push(m); const f = pending.get(m.rid); pending.delete(m.rid); if (f) f(m);
  } else if (m.type === "link") {
    if (m.where === "stream") viewer.streamReady = m.ok;
    $("link").textContent = m.ok ? "daemon connected" : `daemon ${m.where}: [${m.error.code}] ${m.error.message}`;
    $("link").className = m.ok ? "good" : "bad";
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}/ws${location.search}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { viewer.connected = true; $("link").textContent = "viewer connected"; $("link").className = "good"; };
  ws.onclose = () => { viewer.connected = false; $("link").textContent = "viewer disconnected: reconnecting";
    $("link").className = "bad"; setTimeout(connect, 1000); };
  ws.onmessage = (e) => {
    if (typeof e.data === "string") { onText(JSON.parse(e.data)); return; }
    const recv = Date.now(), t0 = performance.now();
    let kind = null, item = null;
    try {
      const [head, arrays] = parsePacket(e.data);
      kind = head.type === "preview" && head.calibration ? "calibration" : head.type;
      item = [head, arrays, recv, performance.now() - t0];
    } finally {
      if (!["cloud", "calibration", "preview", "maps"].includes(kind)) ack();  // nothing to draw
      else {
        if (toDraw.has(kind)) acksOwed++;  // the older one of its kind is never drawn: done with
        toDraw.set(kind, item); askFrame();
      }
    }
  };
}

drawScale();
render();
connect();
