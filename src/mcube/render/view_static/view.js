// mcube view: the page. Talks only to its own server (same origin, token cookie).
//
// Scene coordinates are LPS millimetres relative to info.centre, unchanged:
// x = patient's left, y = posterior, z = superior. LPS is right-handed like
// three.js, so no axis is flipped and nothing is ever mirrored; only the
// camera moves. The anterior view looks along +y with +z up, so the
// patient's left (+x) is on the viewer's right.
import {
  AmbientLight, BufferAttribute, BufferGeometry, CanvasTexture, Color, ColorManagement, DirectionalLight,
  DoubleSide, Group, LinearSRGBColorSpace, Mesh, MeshPhongMaterial, PerspectiveCamera, Scene, Sprite,
  SpriteMaterial, TrackballControls, Vector3, WebGLRenderer, LineSegments, LineBasicMaterial, Float32BufferAttribute,
} from './three-bundle.min.js';

// Light the way mcube's previews do (render/preview.py): colours lit in sRGB
// values directly, a headlight from the upper left, 0.22 ambient + 0.78
// diffuse, a small specular highlight of exponent 40.
ColorManagement.enabled = false;
const BG = new Color(28 / 255, 30 / 255, 34 / 255);
const BONE = [227, 218, 201];
const VIEWS = {  // where the viewer stands: direction from the target, and up
  anterior: [[0, -1, 0], [0, 0, 1]], posterior: [[0, 1, 0], [0, 0, 1]],
  left: [[1, 0, 0], [0, 0, 1]], right: [[-1, 0, 0], [0, 0, 1]],
  superior: [[0, 0, 1], [0, -1, 0]], inferior: [[0, 0, -1], [0, -1, 0]],
};

const $ = (id) => document.getElementById(id);
const state = {
  info: null, iso: null, preset: null, shown: null, inflight: false, pending: null, latencies: [],
  surface: null, labelMeshes: new Map(), labelFigures: null, radius: 100, slicePlane: 'axial', slice: null,
  frames: 0, lastError: null, waiters: [], figureWaiters: [],
};
// Promises for the tests: the next surface on screen, the next figures shown.
state.nextSurface = () => new Promise((resolve) => state.waiters.push(resolve));
state.nextFigures = () => new Promise((resolve) => state.figureWaiters.push(resolve));
window.mcubeView = state;  // read by the browser tests (latencies, what is shown)

function status(text, error = false) {
  const el = $('status');
  el.textContent = text;
  el.className = error ? 'error' : '';
  if (error) state.lastError = text;
}

async function get(path, opts = {}) {
  const r = await fetch(path, { credentials: 'same-origin', ...opts });
  if (!r.ok) throw new Error((await r.text()).trim() || `${r.status}`);
  return r;
}

function parseMeshes(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(dv.getUint8(0), dv.getUint8(1), dv.getUint8(2), dv.getUint8(3));
  if (magic !== 'MCV1') throw new Error('not a mesh payload');
  const n = dv.getUint32(4, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
  head.parts = head.parts.map((p) => ({
    label: p.label, pos: new Float32Array(buf, p.pos, p.nv * 3), idx: new Uint32Array(buf, p.idx, p.nf * 3),
  }));
  return head;
}

// Area-weighted vertex normals in one pass over the typed arrays (three's
// computeVertexNormals took 50-140 ms for 150 k faces here; this 5-10 ms).
// Left unnormalised: three's Phong shaders normalise per vertex and pixel.
function vertexNormals(pos, idx) {
  const n = new Float32Array(pos.length);
  for (let f = 0; f < idx.length; f += 3) {
    const a = 3 * idx[f], b = 3 * idx[f + 1], c = 3 * idx[f + 2];
    const ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
    const vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    n[a] += nx; n[a + 1] += ny; n[a + 2] += nz;
    n[b] += nx; n[b + 1] += ny; n[b + 2] += nz;
    n[c] += nx; n[c + 1] += ny; n[c + 2] += nz;
  }
  return n;
}

function geometry(part) {
  const g = new BufferGeometry();
  g.setAttribute('position', new BufferAttribute(part.pos, 3));
  g.setAttribute('normal', new BufferAttribute(vertexNormals(part.pos, part.idx), 3));
  g.setIndex(new BufferAttribute(part.idx, 1));
  return g;
}

function material(rgb) {
  return new MeshPhongMaterial({
    color: new Color(rgb[0] / 255, rgb[1] / 255, rgb[2] / 255), specular: new Color(60 / 255, 60 / 255, 60 / 255),
    shininess: 40, side: DoubleSide,
  });
}

// ------------------------------------------------------------------ 3-D view
const box = $('view3d');
// Multisampling costs a software rasteriser (SwiftShader: no GPU, as in headless
// test browsers) about half of every frame; real GPUs keep it.
const software = (() => {
  const gl = document.createElement('canvas').getContext('webgl2');
  const ext = gl && gl.getExtension('WEBGL_debug_renderer_info');
  return !gl || /swiftshader|llvmpipe|software/i.test(ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : '');
})();
const renderer = new WebGLRenderer({ antialias: !software, preserveDrawingBuffer: true });
state.software = software;
renderer.outputColorSpace = LinearSRGBColorSpace;
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
renderer.autoClear = false;
box.appendChild(renderer.domElement);
const scene = new Scene();
scene.background = BG;
const camera = new PerspectiveCamera(30, 1, 1, 10000);
scene.add(camera);
// three.js >= r155 divides diffuse light by pi; these give the previews' 0.22 + 0.78 * cos.
scene.add(new AmbientLight(0xffffff, 0.22 * Math.PI));
const head = new DirectionalLight(0xffffff, 0.78 * Math.PI);
head.position.set(-0.35, 0.45, 0.82);
camera.add(head);
camera.add(head.target);  // target at the camera's origin: the light shines along its view
head.target.position.set(0, 0, 0);
head.position.set(-0.35, 0.45, 0.82);
const content = new Group();
scene.add(content);
const controls = new TrackballControls(camera, renderer.domElement);
controls.rotateSpeed = 3.0;
controls.staticMoving = true;
let dirty = true;
controls.addEventListener('change', () => { dirty = true; });

// Orientation marker: letters at the ends of the patient axes, drawn in the
// lower left with the main camera's rotation (sprites: always upright, never mirrored).
const markerScene = new Scene();
const markerCam = new PerspectiveCamera(30, 1, 0.1, 100);
const marker = new Group();
markerScene.add(marker);
const AXES = [['L', [1, 0, 0], '#e57373'], ['R', [-1, 0, 0], '#e57373'], ['P', [0, 1, 0], '#81c784'],
  ['A', [0, -1, 0], '#81c784'], ['S', [0, 0, 1], '#64b5f6'], ['I', [0, 0, -1], '#64b5f6']];
const markerLetters = {};
{
  const pts = [];
  for (const [, d] of AXES) pts.push(0, 0, 0, d[0], d[1], d[2]);
  const lg = new BufferGeometry();
  lg.setAttribute('position', new Float32BufferAttribute(pts, 3));
  marker.add(new LineSegments(lg, new LineBasicMaterial({ color: 0xbbbbbb })));
  for (const [letter, d, colour] of AXES) {
    const c = document.createElement('canvas');
    c.width = c.height = 64;
    const x = c.getContext('2d');
    x.fillStyle = colour;
    x.font = 'bold 48px sans-serif';
    x.textAlign = 'center';
    x.textBaseline = 'middle';
    x.fillText(letter, 32, 34);
    const s = new Sprite(new SpriteMaterial({ map: new CanvasTexture(c), depthTest: false }));
    s.position.set(d[0] * 1.35, d[1] * 1.35, d[2] * 1.35);
    s.scale.set(0.55, 0.55, 0.55);
    marker.add(s);
    markerLetters[letter] = s;
  }
}
const MARKER_PX = 110;

function resize() {
  const w = box.clientWidth || 800, h = box.clientHeight || 600;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  controls.handleResize();
  dirty = true;
}
window.addEventListener('resize', resize);

function draw() {
  const w = box.clientWidth || 800, h = box.clientHeight || 600;
  renderer.setViewport(0, 0, w, h);
  renderer.setScissorTest(false);
  renderer.clear();
  renderer.render(scene, camera);
  // The marker's camera looks from the same direction as the main one.
  const dir = new Vector3().subVectors(camera.position, controls.target).normalize();
  markerCam.position.copy(dir.multiplyScalar(6));
  markerCam.up.copy(camera.up);
  markerCam.quaternion.copy(camera.quaternion);
  renderer.setViewport(0, 0, MARKER_PX, MARKER_PX);
  renderer.setScissor(0, 0, MARKER_PX, MARKER_PX);
  renderer.setScissorTest(true);
  renderer.clearDepth();
  renderer.render(markerScene, markerCam);
  renderer.setScissorTest(false);
  state.frames += 1;
}

function loop() {
  controls.update();
  if (dirty) { dirty = false; draw(); }
  requestAnimationFrame(loop);
}

function setView(name) {
  const [d, up] = VIEWS[name];
  const dist = state.radius / Math.tan((camera.fov / 2) * Math.PI / 180) * 1.1;
  controls.target.set(0, 0, 0);
  camera.position.set(d[0] * dist, d[1] * dist, d[2] * dist);
  camera.up.set(up[0], up[1], up[2]);
  camera.lookAt(0, 0, 0);
  camera.near = dist / 50;
  camera.far = dist * 10;
  camera.updateProjectionMatrix();
  dirty = true;
}

// Where a patient-space point (LPS mm) lands on the canvas, in CSS pixels (tests).
state.project = (lps) => {
  const c = state.info.centre;
  const v = new Vector3(lps[0] - c[0], lps[1] - c[1], lps[2] - c[2]).project(camera);
  return [(v.x + 1) / 2 * box.clientWidth, (1 - v.y) / 2 * box.clientHeight];
};
state.markerScreen = (letter) => {
  const v = markerLetters[letter].position.clone().project(markerCam);
  return [(v.x + 1) / 2 * MARKER_PX, box.clientHeight - (v.y + 1) / 2 * MARKER_PX];
};
state.setView = setView;
state.drawNow = () => draw();

// ------------------------------------------------------------------- figures
const fmt = (v, unit, k = 1) => (v == null ? '-' : `${(v / k).toLocaleString('en-US', { maximumFractionDigits: 1 })} ${unit}`);

function showFigures(f, approx) {
  const pre = approx ? '≈ ' : '';
  $('f-faces').textContent = f.faces == null ? '-' : f.faces.toLocaleString('en-US');
  $('f-volume').textContent = pre + fmt(f.volume_mm3, 'mL', 1000);
  $('f-area').textContent = pre + fmt(f.area_mm2, 'cm²', 100);
  $('f-parts').textContent = f.parts == null ? (approx ? '(on release)' : 'checking...') : String(f.parts);
  const r = $('f-ready');
  if (f.print_ready == null) { r.textContent = approx ? '(on release)' : 'checking...'; r.className = ''; }
  else {
    r.textContent = f.print_ready ? 'yes' : `no: ${(f.problems || []).join('; ')}`;
    r.className = f.print_ready ? 'ok' : 'bad';
  }
}

// ------------------------------------------------------------- iso surfaces
// At most one surface request in flight; while it runs only the latest wish
// is kept. Each wish remembers when the slider moved, so the latency recorded
// is "slider moved -> that iso's surface on screen" (including any wait).
function want(iso, detail) {
  const wish = { iso, detail, t0: performance.now() };
  if (state.inflight) { state.pending = wish; return; }
  fetchSurface(wish);
}

async function fetchSurface(wish) {
  state.inflight = true;
  try {
    const r = await get(`/api/surface?iso=${encodeURIComponent(wish.iso)}&detail=${wish.detail}`);
    const buf = await r.arrayBuffer();
    const t1 = performance.now();
    const headr = parseMeshes(buf);
    showSurface(headr, wish, t1);  // even when a newer wish waits: the drag shows its way there
  } catch (e) {
    status(`surface: ${e.message}`, true);
  } finally {
    state.inflight = false;
    const next = state.pending;
    state.pending = null;
    if (next) fetchSurface(next);
  }
}

function showSurface(h, wish, tArrived) {
  const part = h.parts[0];
  const old = state.surface;
  if (part.idx.length) {
    const tg = performance.now();
    const g = geometry(part);
    state.geomMs = performance.now() - tg;
    const m = new Mesh(g, old ? old.material : material(BONE));
    m.frustumCulled = false;  // always in view; saves the bounding sphere pass
    content.add(m);
    state.surface = m;
  } else state.surface = null;
  if (old) { content.remove(old); old.geometry.dispose(); }
  state.shown = { iso: h.iso, detail: h.detail, faces: h.faces };
  $('detail').textContent = h.detail === 'coarse' ? 'coarse (dragging)' : 'full resolution';
  if (h.error) status(h.error, true); else status(`iso ${h.iso} · ${h.detail} · ${h.faces.toLocaleString('en-US')} faces`);
  showFigures({ faces: h.faces }, h.detail === 'coarse');
  draw();
  const tDrawn = performance.now();
  // The next frame callback comes once the swapped geometry's frame was produced.
  requestAnimationFrame(() => {
    const t = performance.now();
    const entry = { iso: h.iso, detail: h.detail, faces: h.faces, ms: t - wish.t0,
      fetch_ms: tArrived - wish.t0, upload_draw_ms: tDrawn - tArrived, server_ms: h.server_ms,
      geometry_ms: state.geomMs };
    state.latencies.push(entry);
    for (const w of state.waiters.splice(0)) w(entry);
    // The full check (parts, print-readiness) costs ~1 s of CPU on a CT: asked
    // for only once the slider has rested a moment, so a drag right after a
    // release does not compete with it for the two cores.
    clearTimeout(state.figTimer);
    const shown = state.shown;
    state.figTimer = setTimeout(() => { if (state.shown === shown) refreshFigures(h.iso, h.detail); },
      h.detail === 'full' ? 300 : 0);
    redrawSlice();  // after the frame: the contour must not hold the surface back
  });
}

async function refreshFigures(iso, detail) {
  try {
    const f = await (await get(`/api/figures?iso=${encodeURIComponent(iso)}&detail=${detail}`)).json();
    if (state.shown && state.shown.iso === f.iso && state.shown.detail === f.detail) {
      showFigures(f, f.detail === 'coarse');
      state.figures = f;
      for (const w of state.figureWaiters.splice(0)) w(f);
    }
  } catch (e) { status(`figures: ${e.message}`, true); }
}

function drawHistogram() {
  const c = $('hist'), x = c.getContext('2d');
  const h = state.info.histogram, [lo, hi] = h.edges, n = h.counts.length;
  const logs = h.counts.map((v) => Math.log1p(v)), top = Math.max(...logs) || 1;
  x.clearRect(0, 0, c.width, c.height);
  x.fillStyle = '#5d6470';
  for (let i = 0; i < n; i++) {
    const bh = (logs[i] / top) * (c.height - 4);
    x.fillRect((i / n) * c.width, c.height - bh, c.width / n + 0.5, bh);
  }
  const at = (v) => ((v - lo) / (hi - lo)) * c.width;
  x.fillStyle = '#8a7f6a';
  for (const p of state.info.presets) x.fillRect(at(p.iso) - 0.5, 0, 1, 8);
  x.fillStyle = '#f0d58a';
  x.fillRect(at(state.iso) - 1, 0, 2, c.height);
}

function setIso(v, detail) {
  state.iso = v;
  $('iso').value = v;
  $('iso-num').value = v;
  drawHistogram();
  want(v, detail);
}

function setupIso(info) {
  $('iso-box').hidden = false;
  const s = $('iso');
  s.min = info.range[0]; s.max = info.range[1]; s.step = info.step;
  $('iso-num').step = info.step;
  $('units').textContent = info.modality === 'CT' || info.presets.length ? '(HU)' : '';
  const coarse = info.coarse_step.some((v) => v > 1);
  state.info.coarse = coarse;
  s.addEventListener('input', () => setIso(Number(s.value), coarse ? 'coarse' : 'full'));
  s.addEventListener('change', () => setIso(Number(s.value), 'full'));
  $('iso-num').addEventListener('change', () => setIso(Number($('iso-num').value), 'full'));
  const box = $('presets');
  for (const p of info.presets) {
    const b = document.createElement('button');
    b.textContent = `${p.name.replace('_', ' ')} ${p.iso}`;
    b.dataset.preset = p.name;
    b.addEventListener('click', () => { state.preset = p.name; markPreset(); setIso(p.iso, 'full'); });
    box.appendChild(b);
  }
  state.preset = info.preset;
  markPreset();
  setIso(info.iso, 'full');
}

function markPreset() {
  for (const b of $('presets').children) b.classList.toggle('on', b.dataset.preset === state.preset);
}

// ------------------------------------------------------------------- labels
async function setupLabels(info) {
  $('labels-box').hidden = false;
  const ul = $('labels');
  for (const s of info.structures) {
    const li = document.createElement('li');
    const cb = document.createElement('input');
    cb.type = 'checkbox'; cb.checked = true; cb.dataset.label = s.label;
    cb.addEventListener('change', () => toggle(s.label, cb.checked));
    const sw = document.createElement('span');
    sw.className = 'swatch'; sw.style.background = `rgb(${s.color.join(',')})`;
    const name = document.createElement('label');
    name.textContent = `${s.label} ${s.name}`;
    li.append(cb, sw, name);
    ul.appendChild(li);
  }
  $('all-on').addEventListener('click', () => setAll(true));
  $('all-off').addEventListener('click', () => setAll(false));
  status('building the structures\' surfaces...');
  const t0 = performance.now();
  const h = parseMeshes(await (await get('/api/labels')).arrayBuffer());
  const byLabel = new Map(info.structures.map((s) => [s.label, s]));
  for (const part of h.parts) {
    if (!part.idx.length) continue;
    const m = new Mesh(geometry(part), material(byLabel.get(part.label).color));
    m.frustumCulled = false;
    content.add(m);
    state.labelMeshes.set(part.label, m);
  }
  state.quickFigures = h.figures;
  state.shown = { labels: [...state.labelMeshes.keys()] };
  draw();
  status(`${state.labelMeshes.size} structures in ${Math.round(performance.now() - t0)} ms`);
  labelFigures();
  state.labelFigures = await (await get('/api/label-figures')).json();
  labelFigures();
}

function visibleLabels() {
  return [...document.querySelectorAll('#labels input')].filter((c) => c.checked).map((c) => Number(c.dataset.label));
}

function toggle(label, on) {
  const m = state.labelMeshes.get(label);
  if (m) m.visible = on;
  state.shown = { labels: visibleLabels() };
  dirty = true;
  labelFigures();
}

function setAll(on) {
  for (const c of document.querySelectorAll('#labels input')) { c.checked = on; toggle(Number(c.dataset.label), on); }
}

function labelFigures() {
  const vis = visibleLabels(), src = state.labelFigures || state.quickFigures || {};
  const sum = { faces: 0, volume_mm3: 0, area_mm2: 0, parts: state.labelFigures ? 0 : null,
    print_ready: state.labelFigures ? true : null, problems: [] };
  for (const l of vis) {
    const f = src[String(l)];
    if (!f) continue;
    sum.faces += f.faces; sum.volume_mm3 += f.volume_mm3; sum.area_mm2 += f.area_mm2;
    if (state.labelFigures) {
      sum.parts += f.parts;
      if (!f.print_ready) { sum.print_ready = false; sum.problems.push(`${l}: ${f.problems.join(', ')}`); }
    }
  }
  showFigures(sum, false);
}

// -------------------------------------------------------------------- slice
function setupSlices() {
  $('slice-box').hidden = false;
  for (const p of ['axial', 'coronal', 'sagittal']) {
    const b = document.createElement('button');
    b.textContent = p;
    b.dataset.plane = p;
    b.addEventListener('click', () => { state.slicePlane = p; loadSlice(); });
    $('planes').appendChild(b);
  }
  $('slice-pos').addEventListener('input', () => loadSlice());
  loadSlice();
}

async function loadSlice() {
  for (const b of $('planes').children) b.classList.toggle('on', b.dataset.plane === state.slicePlane);
  const pos = Number($('slice-pos').value) / 1000;
  try {
    const buf = await (await get(`/api/slice?plane=${state.slicePlane}&position=${pos}`)).arrayBuffer();
    const dv = new DataView(buf), n = dv.getUint32(4, true);
    const h = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
    h.pixels = new Float32Array(buf, 8 + n, h.width * h.height);
    state.slice = h;
    for (const e of ['top', 'bottom', 'left', 'right']) $(`e-${e}`).textContent = h.edges[e];
    redrawSlice();
  } catch (e) { status(`slice: ${e.message}`, true); }
}

function redrawSlice() {
  const h = state.slice;
  if (!h) return;
  const c = $('slice'), W = h.width, H = h.height, px = h.pixels;
  c.width = W; c.height = H;
  c.style.aspectRatio = `${W * h.pixel_mm[0]} / ${H * h.pixel_mm[1]}`;
  const x = c.getContext('2d'), img = x.createImageData(W, H);
  if (state.info.structures) {  // a label map: each label in its colour
    const lut = new Map(state.info.structures.map((s) => [s.label, s.color]));
    for (let i = 0; i < W * H; i++) {
      const col = lut.get(px[i]) || [0, 0, 0];
      img.data[4 * i] = col[0]; img.data[4 * i + 1] = col[1]; img.data[4 * i + 2] = col[2];
      img.data[4 * i + 3] = 255;
    }
  } else {
    // CT in a wide window (-1000..1000 HU) that shows air, soft tissue and bone; else the value range.
    const ct = state.info.presets && state.info.presets.length;
    const lo = ct ? -1000 : state.info.range[0], hi = ct ? 1000 : state.info.range[1];
    for (let i = 0; i < W * H; i++) {
      const g = Math.max(0, Math.min(255, ((px[i] - lo) / (hi - lo)) * 255));
      img.data[4 * i] = img.data[4 * i + 1] = img.data[4 * i + 2] = g;
      img.data[4 * i + 3] = 255;
    }
  }
  x.putImageData(img, 0, 0);
  if (state.iso == null) return;
  // Marching squares at the iso: the contour of the surface shown, on this slice.
  const iso = state.iso, t = (a, b) => (iso - a) / (b - a);
  x.strokeStyle = '#ffcc33'; x.lineWidth = 1; x.beginPath();
  for (let r = 0; r < H - 1; r++) {
    for (let q = 0; q < W - 1; q++) {
      const a = px[r * W + q], b = px[r * W + q + 1], d = px[(r + 1) * W + q], e = px[(r + 1) * W + q + 1];
      const pts = [];
      if ((a >= iso) !== (b >= iso)) pts.push([q + t(a, b), r]);
      if ((b >= iso) !== (e >= iso)) pts.push([q + 1, r + t(b, e)]);
      if ((d >= iso) !== (e >= iso)) pts.push([q + t(d, e), r + 1]);
      if ((a >= iso) !== (d >= iso)) pts.push([q, r + t(a, d)]);
      for (let k = 0; k + 1 < pts.length; k += 2) {
        x.moveTo(pts[k][0] + 0.5, pts[k][1] + 0.5); x.lineTo(pts[k + 1][0] + 0.5, pts[k + 1][1] + 0.5);
      }
    }
  }
  x.stroke();
}

// ------------------------------------------------------------------- export
async function doExport() {
  const body = { format: $('format').value };
  if (state.info.structures) body.labels = visibleLabels();
  else { body.iso = state.iso; body.preset = state.preset; }
  const out = $('export-out');
  out.textContent = 'exporting (the full mcube extract pipeline)...';
  $('export').disabled = true;
  try {
    const r = await get('/api/export', { method: 'POST', headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify(body) });
    const res = await r.json();
    state.lastExport = res;
    out.textContent = '';
    const p = document.createElement('div');
    const rep = res.report;
    p.textContent = `wrote ${res.files.join(', ')} · ${rep.print_ready ? 'print-ready' : 'NOT print-ready'}`
      + (rep.volume_mm3 != null ? ` · ${fmt(rep.volume_mm3, 'mL', 1000)}` : '');
    const code = document.createElement('code');
    code.textContent = res.command;
    out.append(p, code);
  } catch (e) {
    out.textContent = `export failed: ${e.message}`;
  } finally { $('export').disabled = false; }
}

// --------------------------------------------------------------------- boot
async function boot() {
  resize();
  for (const name of Object.keys(VIEWS)) {
    const b = document.createElement('button');
    b.textContent = name[0].toUpperCase();
    b.title = `${name} view`;
    b.addEventListener('click', () => setView(name));
    $('views').appendChild(b);
  }
  let info;
  try { info = await (await get('/api/info')).json(); } catch (e) { status(`info: ${e.message}`, true); return; }
  state.info = info;
  const sp = info.spacing_mm;
  state.radius = info.shape ? 0.5 * Math.hypot(...info.shape.map((n, i) => n * sp[i])) : 200;
  setView('anterior');
  for (const f of info.formats) {
    const o = document.createElement('option');
    o.value = o.textContent = f;
    if (f === info.export_format) o.selected = true;
    $('format').appendChild(o);
  }
  $('export').addEventListener('click', doExport);
  requestAnimationFrame(loop);
  if (info.structures) await setupLabels(info);
  else setupIso(info);
  if (info.slices) setupSlices();
  state.ready = true;
}

boot();
