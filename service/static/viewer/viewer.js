// drape viewer: the clothed point cloud of the service, in three.js, with an orbit camera.
//
// Pose sources: one of the bundle's example bodies (POST /v1/clothe, raw float32 in and out), or a
// motion clip played through WS /v1/stream at up to 30 fps (one frame in flight; the clip advances
// with real time, so a slow service shows fewer clouds per second, not a slower motion).
// Every URL is relative to the page, so the viewer also works behind a path prefix.
import * as THREE from "three";
import { OrbitControls } from "three/addons/OrbitControls.js";

const MAX_FPS = 30;
// label colours (0 unclothed, 1 deformed, 2 generated): the same as drape/render.py's LABEL_COLOURS
const LABEL_RGB = [[0.62, 0.62, 0.62], [0.25, 0.48, 0.85], [0.93, 0.45, 0.16]];
const AXES = { "+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1] };

// With DRAPE_API_KEY set, open the page as /viewer?token=<key>: the key is kept for this tab
// (sessionStorage), taken out of the address bar, and sent as "Authorization: Bearer" on every API
// call; the stream gets it as a WebSocket subprotocol (browsers cannot set headers there).
const TOKEN = (() => {
  const url = new URL(location.href);
  const t = url.searchParams.get("token");
  if (t !== null) {
    sessionStorage.setItem("drape-token", t);
    url.searchParams.delete("token");
    history.replaceState(null, "", url);
  }
  return sessionStorage.getItem("drape-token") || "";
})();
const auth = (headers) => (TOKEN ? { ...headers, Authorization: `Bearer ${TOKEN}` } : headers);
const b64url = (s) => btoa(String.fromCharCode(...new TextEncoder().encode(s)))
  .replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");

const $ = (id) => document.getElementById(id);
const ui = {
  garment: $("garment"), garmentB: $("garment-b"), mix: $("mix"), mixValue: $("mix-value"), pose: $("pose"),
  colour: $("colour"), legend: $("legend"), size: $("point-size"), sizeValue: $("point-size-value"),
  reset: $("reset-view"), status: $("status"),
  fps: $("stat-fps"), rtt: $("stat-rtt"), server: $("stat-server"), points: $("stat-points"), draw: $("stat-draw"),
};

// what tests (and curious people) can read: frames drawn, the garment of the last one
const probe = { frames: 0, garment: null, errors: [] };
window.drapeViewer = probe;

function setStatus(text, isError = false) {
  ui.status.textContent = text;
  ui.status.classList.toggle("error", isError);
  if (isError) probe.errors.push(text);
}

async function getJSON(path) {
  const r = await fetch(path, { headers: auth({ Accept: "application/json" }) });
  if (!r.ok) throw new Error(`${path}: ${r.status} ${await r.text()}`);
  return r.json();
}

async function getFloats(path) {
  const r = await fetch(path, { headers: auth({ Accept: "application/octet-stream" }) });
  if (!r.ok) return null;
  return { data: new Float32Array(await r.arrayBuffer()), headers: r.headers };
}

// ------------------------------------------------------------------------------------ scene
const view = $("view");
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.outputColorSpace = THREE.LinearSRGBColorSpace; // colours are written as given (n * 127.5 + 128)
renderer.setClearColor(0xffffff, 1);
view.appendChild(renderer.domElement);

const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 100);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;

const geometry = new THREE.BufferGeometry();
const material = new THREE.PointsMaterial({ size: Number(ui.size.value), sizeAttenuation: false, vertexColors: true });
const cloud = new THREE.Points(geometry, material);
cloud.frustumCulled = false;
scene.add(cloud);

let axes = { up: "+z", front: "-y" };
let last = null; // {points, normals, labels}
let needFit = true;

function resize() {
  const w = Math.max(1, view.clientWidth), h = Math.max(1, view.clientHeight);
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
new ResizeObserver(resize).observe(view);
resize();

function fitCamera() {
  geometry.computeBoundingSphere();
  const s = geometry.boundingSphere;
  if (!s || !isFinite(s.radius) || s.radius === 0) return;
  const up = new THREE.Vector3(...AXES[axes.up]);
  const front = new THREE.Vector3(...AXES[axes.front]);
  const dist = s.radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 1.05;
  camera.up.copy(up);
  camera.position.copy(s.center).addScaledVector(front, dist); // in front of the body, looking at it
  camera.near = dist / 100;
  camera.far = dist * 10;
  camera.updateProjectionMatrix();
  controls.target.copy(s.center);
  controls.update();
}

function colours(c, mode) {
  const n = c.labels.length, out = new Float32Array(3 * n);
  if (mode === "label") {
    for (let i = 0; i < n; i++) {
      const rgb = LABEL_RGB[Math.min(c.labels[i], 2)];
      out[3 * i] = rgb[0]; out[3 * i + 1] = rgb[1]; out[3 * i + 2] = rgb[2];
    }
  } else {
    for (let i = 0; i < 3 * n; i++) out[i] = Math.min(1, Math.max(0, (c.normals[i] * 127.5 + 128) / 255));
  }
  return out;
}

function recolour() {
  if (!last) return;
  geometry.setAttribute("color", new THREE.BufferAttribute(colours(last, ui.colour.value), 3));
  renderer.render(scene, camera);
}

function show(c, garment) {
  last = c;
  geometry.setAttribute("position", new THREE.BufferAttribute(c.points, 3));
  geometry.setAttribute("color", new THREE.BufferAttribute(colours(c, ui.colour.value), 3));
  geometry.computeBoundingSphere();
  if (needFit) { fitCamera(); needFit = false; }
  renderer.render(scene, camera);
  probe.frames += 1;
  probe.garment = garment;
  document.body.dataset.frames = String(probe.frames);
  document.body.dataset.garment = garment || "";
  ui.points.textContent = c.labels.length.toLocaleString("en");
  cloudTimes.push(performance.now());
}

// the 25 N byte layout: points f32 (N, 3) | normals f32 (N, 3) | labels u8 (N,), after `offset` bytes
function parseCloud(buf, n, offset = 0) {
  return {
    points: new Float32Array(buf, offset, 3 * n),
    normals: new Float32Array(buf, offset + 12 * n, 3 * n),
    labels: new Uint8Array(buf, offset + 24 * n, n),
  };
}

// ------------------------------------------------------------------------------------ readout
const cloudTimes = [];
let drawCount = 0, drawSince = performance.now();
function perSecond(times, now) { // over the last 10 s (the default model on 2 CPU cores makes ~1 cloud a second)
  while (times.length && now - times[0] > 10000) times.shift();
  return times.length >= 2 ? (times.length - 1) / ((times[times.length - 1] - times[0]) / 1000) : null;
}
function showLatency(rttMs, serverMs) {
  ui.rtt.textContent = `${rttMs.toFixed(0)} ms`;
  ui.server.textContent = serverMs == null ? "–" : `${serverMs.toFixed(0)} ms`;
}
function serverMs(timing) {
  if (!timing) return null;
  let total = null, sum = 0;
  for (const part of timing.split(",")) {
    const [name, ...params] = part.trim().split(";");
    const dur = params.map((p) => p.trim()).find((p) => p.startsWith("dur="));
    if (!dur) continue;
    const v = Number(dur.slice(4));
    if (name === "total") total = v; else sum += v;
  }
  return total ?? sum;
}

function tick(now) {
  controls.update();
  renderer.render(scene, camera);
  drawCount += 1;
  if (now - drawSince > 1000) {
    ui.draw.textContent = (drawCount * 1000 / (now - drawSince)).toFixed(0);
    drawCount = 0; drawSince = now;
    const f = perSecond(cloudTimes, now);
    ui.fps.textContent = f == null ? "–" : f.toFixed(1);
  }
  requestAnimationFrame(tick);
}

// ------------------------------------------------------------------------------------ garment
function garmentSpec() {
  const a = ui.garment.value, b = ui.garmentB.value, t = Number(ui.mix.value) / 100;
  if (t <= 0 || a === b) return a;
  if (t >= 1) return b;
  return { mix: { [a]: 1 - t, [b]: t } };
}
function garmentParam(spec) {
  return typeof spec === "string" ? spec : JSON.stringify(spec);
}

// ------------------------------------------------------------------------------------ example bodies
const bodies = new Map();
async function exampleBody(name) {
  if (!bodies.has(name)) {
    const r = await getFloats(`v1/examples/${encodeURIComponent(name)}`);
    if (!r) throw new Error(`example ${name} could not be loaded`);
    bodies.set(name, r.data);
  }
  return bodies.get(name);
}

let busy = false, again = false;
async function clotheExample() {
  if (busy) { again = true; return; }
  busy = true;
  try {
    do {
      again = false;
      const name = ui.pose.value.slice("example:".length);
      const v = await exampleBody(name);
      const spec = garmentSpec();
      const t0 = performance.now();
      const r = await fetch(`v1/clothe?garment=${encodeURIComponent(garmentParam(spec))}`, {
        method: "POST", body: v,
        headers: auth({ "Content-Type": "application/octet-stream", Accept: "application/octet-stream" }),
      });
      if (!r.ok) { setStatus(`clothe: ${r.status} ${await r.text()}`, true); break; }
      const buf = await r.arrayBuffer();
      const rtt = performance.now() - t0;
      if (!ui.pose.value.startsWith("example:")) break; // switched to the stream meanwhile
      if (again) continue; // a newer request is wanted; skip drawing a stale one
      show(parseCloud(buf, Number(r.headers.get("X-Drape-Points"))), r.headers.get("X-Drape-Garment"));
      showLatency(rtt, serverMs(r.headers.get("Server-Timing")));
      setStatus(`${name}: ${r.headers.get("X-Drape-Garment")}`);
    } while (again);
  } catch (e) {
    setStatus(String(e), true);
  } finally {
    busy = false;
  }
}

// ------------------------------------------------------------------------------------ motion through the stream
let clip = null; // {frames: [Float32Array], fps, what}
async function motionClip() {
  if (clip) return clip;
  const V = template.num_verts;
  const r = await getFloats("viewer/motion"); // 204 (empty) when the bundle has no rig
  if (r && r.data.length) {
    const F = Number(r.headers.get("X-Drape-Frames"));
    const frames = [];
    for (let k = 0; k < F; k++) frames.push(r.data.subarray(3 * V * k, 3 * V * (k + 1)));
    clip = { frames, fps: Number(r.headers.get("X-Drape-Fps")) || MAX_FPS, what: r.headers.get("X-Drape-Motion") };
    return clip;
  }
  // no rig to pose: ease from one example body to the next, a second each, looping
  const names = examples.length > 1 ? examples : [examples[0], examples[0]];
  const keys = await Promise.all(names.map(exampleBody));
  const frames = [];
  for (let i = 0; i < keys.length; i++) {
    const a = keys[i], b = keys[(i + 1) % keys.length];
    for (let k = 0; k < MAX_FPS; k++) {
      const s = 0.5 - 0.5 * Math.cos(Math.PI * k / MAX_FPS), f = new Float32Array(a.length);
      for (let j = 0; j < a.length; j++) f[j] = (1 - s) * a[j] + s * b[j];
      frames.push(f);
    }
  }
  clip = { frames, fps: MAX_FPS, what: "interpolation between the example bodies" };
  return clip;
}

let stream = null;
function stopStream() {
  if (stream) { stream.stopped = true; stream.ws.close(); stream = null; }
}

async function startStream() {
  stopStream();
  const c = await motionClip();
  const url = new URL(`v1/stream?garment=${encodeURIComponent(garmentParam(garmentSpec()))}`, location.href);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  const ws = TOKEN ? new WebSocket(url, ["drape.v1", `drape.bearer.${b64url(TOKEN)}`]) : new WebSocket(url);
  ws.binaryType = "arraybuffer";
  const st = { ws, stopped: false, inFlight: false, nextId: 0, sentAt: 0, t0: performance.now(), garment: null };
  stream = st;
  const header = new ArrayBuffer(16), hv = new DataView(header);
  const magic = [0x44, 0x52, 0x51, 0x31]; // "DRQ1"
  magic.forEach((b, i) => hv.setUint8(i, b));

  function send() {
    if (st.stopped || st.inFlight || ws.readyState !== WebSocket.OPEN) return;
    const wait = st.sentAt + 1000 / MAX_FPS - performance.now();
    if (wait > 0) { setTimeout(send, wait); return; }
    const k = Math.floor((performance.now() - st.t0) / 1000 * c.fps) % c.frames.length;
    const v = c.frames[k];
    hv.setUint32(4, st.nextId++, true);
    hv.setUint32(8, v.length / 3, true);
    hv.setUint32(12, 0, true);
    const msg = new Uint8Array(16 + v.byteLength);
    msg.set(new Uint8Array(header), 0);
    msg.set(new Uint8Array(v.buffer, v.byteOffset, v.byteLength), 16);
    st.inFlight = true;
    st.sentAt = performance.now();
    ws.send(msg);
  }

  ws.onmessage = (ev) => {
    if (st.stopped) return;
    if (typeof ev.data === "string") {
      const m = JSON.parse(ev.data);
      if (m.type === "config") {
        st.garment = m.garment;
        setStatus(`stream: ${c.what}; ${m.garment}`);
        send();
      } else if (m.type === "error") {
        st.inFlight = false;
        setStatus(`stream: ${m.error}: ${m.detail}`, true);
      }
      return;
    }
    const dv = new DataView(ev.data);
    const n = dv.getUint32(8, true);
    st.inFlight = false;
    show(parseCloud(ev.data, n, 16), st.garment);
    showLatency(performance.now() - st.sentAt, null);
    send();
  };
  ws.onerror = () => { if (!st.stopped) setStatus("stream: connection error", true); };
  ws.onclose = (ev) => { if (!st.stopped) setStatus(`stream closed (${ev.code} ${ev.reason})`, !!ev.reason); };
}

function configureStream() {
  if (stream && stream.ws.readyState === WebSocket.OPEN) {
    stream.ws.send(JSON.stringify({ type: "config", garment: garmentSpec() }));
  }
}

// ------------------------------------------------------------------------------------ wiring
let template = null, examples = [];

function update() {
  if (ui.pose.value === "motion") {
    if (stream) configureStream(); else startStream().catch((e) => setStatus(String(e), true));
  } else {
    stopStream();
    clotheExample();
  }
}

function option(select, value, text) {
  const o = document.createElement("option");
  o.value = value; o.textContent = text;
  select.appendChild(o);
}

async function main() {
  const [tpl, g, ex] = await Promise.all([getJSON("v1/template"), getJSON("v1/garments"), getJSON("v1/examples")]);
  template = tpl;
  axes = { up: tpl.up_axis || "+z", front: tpl.front_axis || "-y" };
  examples = ex.examples;
  for (const x of g.garments) {
    option(ui.garment, x.name, x.name);
    option(ui.garmentB, x.name, x.name);
  }
  ui.garment.value = g.default;
  ui.garmentB.value = (g.garments.find((x) => x.name !== g.default) || g.garments[0]).name;
  for (const name of examples) option(ui.pose, `example:${name}`, `example: ${name}`);
  option(ui.pose, "motion", `motion (stream, up to ${MAX_FPS} fps)`);

  ui.garment.onchange = () => {
    if (ui.garmentB.value === ui.garment.value) { // keep a partner to mix with
      const o = [...ui.garmentB.options].find((x) => x.value !== ui.garment.value);
      if (o) ui.garmentB.value = o.value;
    }
    update();
  };
  ui.garmentB.onchange = () => { if (Number(ui.mix.value) > 0) update(); };
  ui.mix.oninput = () => { ui.mixValue.textContent = `${ui.mix.value}%`; };
  ui.mix.onchange = update;
  ui.pose.onchange = () => { needFit = true; cloudTimes.length = 0; update(); };
  ui.colour.onchange = () => { ui.legend.hidden = ui.colour.value !== "label"; recolour(); };
  ui.size.oninput = () => {
    material.size = Number(ui.size.value);
    ui.sizeValue.textContent = `${ui.size.value} px`;
  };
  ui.reset.onclick = () => fitCamera();
  requestAnimationFrame(tick);
  update();
}

main().catch((e) => setStatus(String(e), true));
