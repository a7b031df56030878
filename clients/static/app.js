// prosip viewer: draws the daemon's pose stream (via prosip-view's WebSocket bridge) with three.js.
// Frame M of the pose stream is three.js's world frame: right-handed, y up; the body faces +z and
// +x is the body's left, so the "front" camera sits on +z looking back at the body.
import * as THREE from "three";
import { OrbitControls } from "./OrbitControls.js";

const state = {
  frames: 0, drawn: 0, lastSeq: -1, connected: false, webgl: true, hello: null, pose: null, error: "", mesh: null,
};
window.prosip = state; // read by the headless-browser test and handy in the console
state.errors = [];
window.addEventListener("error", (event) => state.errors.push(String(event.message)));

const el = (id) => document.getElementById(id);
const LEFT_COLOR = 0x58a6ff, RIGHT_COLOR = 0xf0883e, CENTER_COLOR = 0xc9d1d9;
const SENSOR_OK = 0x3fb950, SENSOR_STALE = 0xf85149;

// --- scene ---------------------------------------------------------------------------------------
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ antialias: true });
} catch (err) {
  state.webgl = false;
  state.error = "WebGL is not available: " + err.message;
  el("error").textContent = state.error;
  throw err;
}
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(window.innerWidth, window.innerHeight);
el("view").appendChild(renderer.domElement);

const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1d2026);
scene.add(new THREE.HemisphereLight(0xffffff, 0x30343c, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(1.5, 3.0, 2.5);
scene.add(sun);
// A 20 m floor: with the daemon's translation stage the body walks over it (y = 0 is the floor).
const grid = new THREE.GridHelper(20, 80, 0x586069, 0x3a3f47);
scene.add(grid);
// Foot contact: a disc under each foot, green while the translation stage says it is planted.
const CONTACT_ON = 0x3fb950, CONTACT_OFF = 0x6e7681;
const contactDiscs = [0, 1].map(() => {
  const disc = new THREE.Mesh(new THREE.CircleGeometry(0.07, 24),
    new THREE.MeshBasicMaterial({ color: CONTACT_OFF, transparent: true, opacity: 0.8 }));
  disc.rotation.x = -Math.PI / 2;
  disc.visible = false;
  scene.add(disc);
  return disc;
});
const FOOT_JOINTS = [10, 11]; // left_foot, right_foot (toes)
let followed = null; // last body position the camera followed
const axes = new THREE.AxesHelper(0.3); // x red (body left), y green (up), z blue (body front)
axes.position.set(-2.6, 0.001, -2.6);
scene.add(axes);

const camera = new THREE.PerspectiveCamera(40, window.innerWidth / window.innerHeight, 0.05, 100);
const controls = new OrbitControls(camera, renderer.domElement);
const TARGET = new THREE.Vector3(0, 0.9, 0);
const VIEWS = { front: [0, 1.15, 3.5], side: [3.5, 1.15, 0], back: [0, 1.15, -3.5] };
function setView(name) {
  // around the body where it stands now (it walks over the floor with a translation stage)
  const at = new THREE.Vector3(followed ? followed[0] : 0, 0, followed ? followed[1] : 0);
  camera.position.set(...VIEWS[name]).add(at);
  controls.target.copy(TARGET).add(at);
  controls.update();
}
setView("front");
for (const name of Object.keys(VIEWS)) el(name).addEventListener("click", () => setView(name));
window.addEventListener("resize", () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// --- body: one capsule per bone, a head, six sensor markers ---------------------------------------
const body = new THREE.Group();
scene.add(body);
let bones = [];        // {joint, parent, mesh, length}
let sensorMarkers = []; // {joint, child, along, offset, mesh}
let headMesh = null;
const UP = new THREE.Vector3(0, 1, 0);

function sideColor(name) {
  if (name.startsWith("left_")) return LEFT_COLOR;
  if (name.startsWith("right_")) return RIGHT_COLOR;
  return CENTER_COLOR;
}

function boneRadius(name) {
  if (/hip|knee/.test(name)) return 0.062;
  if (/ankle|foot/.test(name)) return 0.045;
  if (/spine|pelvis/.test(name)) return 0.1;
  if (/collar/.test(name)) return 0.05;
  if (/neck|head/.test(name)) return 0.05;
  if (/shoulder|elbow/.test(name)) return 0.045;
  return 0.035; // wrists, hands
}

function jointVec(joints, j) {
  return new THREE.Vector3(joints[3 * j], joints[3 * j + 1], joints[3 * j + 2]);
}

// Extra capsules that give the torso some volume: across the hips and across the collar bones.
const TORSO_BARS = [["left_hip", "right_hip", 0.085], ["left_collar", "right_collar", 0.07]];

// Limb capsules span joint to joint; torso pieces are longer than their bone so they overlap into
// one trunk, are flattened front-to-back, and turn with the parent joint (so the flat side stays front).
function addCapsule(from, to, radius, color, joints, { clamp = true, torso = false } = {}) {
  const length = jointVec(joints, to).distanceTo(jointVec(joints, from));
  const r = clamp ? Math.min(radius, length * 0.45) : radius;
  const cylinder = torso ? length : Math.max(length - 2 * r, 0.001);
  const geometry = new THREE.CapsuleGeometry(r, cylinder, 6, 16);
  const mesh = new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ color, roughness: 0.6 }));
  if (torso) mesh.scale.set(1.45, 1, 0.8);
  body.add(mesh);
  bones.push({ joint: to, parent: from, mesh, length, torso });
}

function buildBody(hello, joints) {
  body.clear();
  if (skinned) body.add(skinned.mesh);
  bones = [];
  sensorMarkers = [];
  const { joint_names: names, parents } = hello;
  for (let j = 1; j < parents.length; j++) {
    const length = jointVec(joints, j).distanceTo(jointVec(joints, parents[j]));
    if (length < 0.01) continue;
    // A bone takes its child joint's side colour; spine bones are fat and may overlap their ends.
    const byChild = names[parents[j]] === "pelvis" || /collar/.test(names[j]);
    const name = byChild ? names[j] : names[parents[j]];
    const torso = /spine/.test(name);
    addCapsule(parents[j], j, torso ? 0.085 : boneRadius(name), sideColor(names[j]), joints, { clamp: !torso, torso });
  }
  for (const [a, b, radius] of TORSO_BARS) {
    addCapsule(names.indexOf(a), names.indexOf(b), radius, CENTER_COLOR, joints, { clamp: false });
  }
  headMesh = new THREE.Mesh(new THREE.SphereGeometry(0.1, 24, 16),
    new THREE.MeshStandardMaterial({ color: CENTER_COLOR, roughness: 0.6 }));
  body.add(headMesh);
  hello.sensor_joints.forEach((joint, slot) => {
    const child = parents.indexOf(joint);
    const site = hello.sensor_sites[slot];
    const along = site.includes("forearm") ? 0.75 : site.includes("leg") ? 0.35 : 0.0;
    const offset = site.includes("forearm") ? [0, 0.045, 0] : site.includes("leg") ? [0, 0, 0.07]
      : site === "head" ? [0, 0.2, 0] : [0, 0.02, -0.11];
    const mesh = new THREE.Mesh(new THREE.BoxGeometry(0.07, 0.035, 0.05),
      new THREE.MeshStandardMaterial({ color: SENSOR_OK, emissive: 0x000000 }));
    body.add(mesh);
    sensorMarkers.push({ joint, child, along, offset: new THREE.Vector3(...offset), mesh });
  });
  applyMeshVisibility();
}

function needsRebuild(joints) {
  if (bones.length === 0) return true;
  return bones.some((b) => Math.abs(jointVec(joints, b.joint).distanceTo(jointVec(joints, b.parent)) - b.length) > 0.01);
}

function drawPose(pose) {
  const { joints, quats, stale } = pose;
  if (needsRebuild(joints)) buildBody(state.hello, joints);
  // Root position: the daemon's translation when it sends one, else the lowest joint on the floor.
  if (pose.trans) {
    body.position.set(pose.trans[0], pose.trans[1], pose.trans[2]);
    // the camera follows the body over the floor (orbiting still works around it); from the origin on the first
    // pose, so a viewer that joins a stream whose body has walked away finds it in view
    const [fx, fz] = followed || [0, 0];
    const dx = pose.trans[0] - fx, dz = pose.trans[2] - fz;
    camera.position.x += dx; camera.position.z += dz;
    controls.target.x += dx; controls.target.z += dz;
    followed = [pose.trans[0], pose.trans[2]];
    state.root = pose.trans;
  } else {
    let minY = Infinity;
    for (let j = 0; j < joints.length / 3; j++) minY = Math.min(minY, joints[3 * j + 1]);
    body.position.set(0, -minY + 0.03, 0);
    if (followed) {
      // the translation stopped (a v1 stream, a daemon restarted without it): the camera comes back with the body
      camera.position.x -= followed[0]; camera.position.z -= followed[1];
      controls.target.x -= followed[0]; controls.target.z -= followed[1];
      followed = null;
    }
    state.root = null;
  }
  for (const b of bones) {
    const a = jointVec(joints, b.parent), c = jointVec(joints, b.joint);
    const dir = c.clone().sub(a);
    b.mesh.position.copy(a).addScaledVector(dir, 0.5);
    if (b.torso) {
      // the rest spine points up (+y of the parent's frame); follow the parent's full rotation
      b.mesh.quaternion.fromArray(quats, 4 * b.parent);
    } else {
      b.mesh.quaternion.setFromUnitVectors(UP, dir.normalize());
    }
  }
  state.contact = pose.contact || null;
  FOOT_JOINTS.forEach((joint, foot) => {
    const disc = contactDiscs[foot];
    disc.visible = Boolean(pose.contact);
    if (!pose.contact) return;
    const p = jointVec(joints, joint).add(body.position);
    disc.position.set(p.x, 0.002, p.z);
    disc.material.color.setHex(pose.contact[foot] > 0.5 ? CONTACT_ON : CONTACT_OFF);
  });
  el("contact").textContent = pose.contact
    ? pose.contact.map((c, i) => (i ? "R " : "L ") + (c > 0.5 ? "●" : "○")).join("  ") : "–";
  el("root").textContent = pose.trans ? `${pose.trans[0].toFixed(2)}, ${pose.trans[2].toFixed(2)} m` : "–";
  if (skinned) poseMesh(pose);
  const head = state.hello.joint_names.indexOf("head");
  const headRot = new THREE.Quaternion().fromArray(quats, 4 * head);
  headMesh.position.copy(jointVec(joints, head)).add(new THREE.Vector3(0, 0.09, 0.02).applyQuaternion(headRot));
  sensorMarkers.forEach((m, slot) => {
    const rot = new THREE.Quaternion().fromArray(quats, 4 * m.joint);
    const p = jointVec(joints, m.joint);
    if (m.child >= 0 && m.along > 0) p.lerp(jointVec(joints, m.child), m.along);
    m.mesh.position.copy(p).add(m.offset.clone().applyQuaternion(rot));
    m.mesh.quaternion.copy(rot);
    const isStale = stale[slot];
    m.mesh.material.color.setHex(isStale ? SENSOR_STALE : SENSOR_OK);
    m.mesh.material.emissive.setHex(isStale ? 0x661111 : 0x000000);
  });
}

// --- optional SMPL mesh (prosip-view --smpl): a SkinnedMesh driven by the streamed rotations --------
let skinned = null; // {mesh, bones}
let showMesh = true;

async function loadMesh(hello) {
  const data = await (await fetch("./mesh.json")).json();
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(data.vertices, 3));
  geometry.setIndex(data.faces);
  geometry.setAttribute("skinIndex", new THREE.Uint16BufferAttribute(data.skin_index, 4));
  geometry.setAttribute("skinWeight", new THREE.Float32BufferAttribute(data.skin_weight, 4));
  geometry.computeVertexNormals();
  // Bones at SMPL's rest joints with identity rotations: SMPL's zero pose is the bind pose, and each
  // bone's local rotation is then exactly the SMPL local rotation the daemon streams.
  const rest = data.rest_joints;
  const bones = hello.parents.map(() => new THREE.Bone());
  hello.parents.forEach((p, j) => {
    const at = new THREE.Vector3(rest[3 * j], rest[3 * j + 1], rest[3 * j + 2]);
    if (p >= 0) {
      bones[j].position.copy(at.sub(new THREE.Vector3(rest[3 * p], rest[3 * p + 1], rest[3 * p + 2])));
      bones[p].add(bones[j]);
    } else {
      bones[j].position.copy(at);
    }
  });
  const material = new THREE.MeshStandardMaterial({ color: 0xb8c4d6, roughness: 0.55, metalness: 0.0 });
  const mesh = new THREE.SkinnedMesh(geometry, material);
  mesh.add(bones[0]);
  mesh.bind(new THREE.Skeleton(bones));
  mesh.frustumCulled = false;
  bones[0].position.set(0, 0, 0); // the stream is root-relative: pelvis at the body group's origin
  body.add(mesh);
  skinned = { mesh, bones, name: data.name, vertices: data.vertices.length / 3 };
  state.mesh = { name: data.name, vertices: skinned.vertices };
  // skinned vertex i in the body's frame (root-relative, like the stream's joints): for tests
  state.meshVertex = (i) => { mesh.updateMatrixWorld(true); return mesh.getVertexPosition(i, new THREE.Vector3()).toArray(); };
  const button = el("mesh");
  button.hidden = false;
  button.onclick = () => { showMesh = !showMesh; applyMeshVisibility(); };
  applyMeshVisibility();
}

function applyMeshVisibility() {
  if (!skinned) return;
  skinned.mesh.visible = showMesh;
  for (const b of bones) b.mesh.visible = !showMesh;
  if (headMesh) headMesh.visible = !showMesh;
  el("mesh").textContent = showMesh ? "Skeleton" : "Mesh";
}

function poseMesh(pose) {
  const { quats } = pose;
  const parents = state.hello.parents;
  const inv = new THREE.Quaternion();
  parents.forEach((p, j) => {
    const q = new THREE.Quaternion().fromArray(quats, 4 * j);
    if (p >= 0) q.premultiply(inv.fromArray(quats, 4 * p).invert());
    skinned.bones[j].quaternion.copy(q);
  });
}

// --- panel ---------------------------------------------------------------------------------------
const arrivals = [];  // pose message arrival times (ms) over the last second
const latencies = [];
const renders = [];
function windowed(list, now) { while (list.length && now - list[0][0] > 1000) list.shift(); }

function buildSensorTable(hello) {
  const table = el("sensors");
  table.innerHTML = "";
  hello.sensor_sites.forEach((site, slot) => {
    const row = table.insertRow();
    row.className = "sensor unknown";
    row.id = "sensor-" + slot;
    row.insertCell().innerHTML = `<span class="dot"></span>${site.replace(/_/g, " ")}`;
    const info = row.insertCell();
    info.className = "v";
    info.textContent = "–";
  });
}

function updateSensors(stale) {
  stale.forEach((isStale, slot) => {
    const row = el("sensor-" + slot);
    if (!row) return;
    row.className = "sensor " + (isStale ? "stale" : "ok");
    if (!row.dataset.rate) row.cells[1].textContent = isStale ? "stale" : "ok";
  });
}

function pick(obj, keys) {
  for (const k of keys) if (obj && obj[k] !== undefined && obj[k] !== null) return obj[k];
  return undefined;
}

function showStatus(status) {
  // The status topic is free-form; show per-sensor rate/drops when present, then model/calibration.
  const sensors = pick(status, ["sensors", "per_sensor"]);
  if (sensors && state.hello) {
    state.hello.sensor_sites.forEach((site, slot) => {
      const info = Array.isArray(sensors) ? sensors[slot] : pick(sensors, [site, String(slot)]);
      const row = el("sensor-" + slot);
      if (!row || info === undefined) return;
      const rate = typeof info === "object" ? pick(info, ["rate_hz", "rate", "hz"]) : info;
      const drops = typeof info === "object" ? pick(info, ["drops", "dropped"]) : undefined;
      const parts = [];
      if (typeof rate === "number") parts.push(rate.toFixed(0) + " Hz");
      if (typeof drops === "number") parts.push(drops + " drop");
      if (parts.length) { row.dataset.rate = "1"; row.cells[1].textContent = parts.join(" · "); }
    });
  }
  const extra = [];
  const model = pick(status, ["model", "model_name"]);
  if (model !== undefined) {
    const name = typeof model === "object" ? (pick(model, ["name", "path"]) ?? "?") : model;
    const graph = typeof model === "object" ? pick(model, ["input_layout"]) : undefined;
    extra.push("model: " + fileName(name) + (graph ? ` (${graph})` : ""));
  }
  const calib = pick(status, ["calibration", "calibrated"]);
  if (calib !== undefined) {
    const text = typeof calib === "object"
      ? [pick(calib, ["state"]), pick(calib, ["source"])].filter((x) => x !== undefined).join(", ")
      : String(calib);
    extra.push("calibration: " + text);
  }
  const daemonState = pick(status, ["state"]);
  if (typeof daemonState === "string") extra.push("daemon: " + daemonState);
  el("status-extra").textContent = extra.join("\n");
  if (calib && typeof calib === "object") showCalibration(calib);
  const recording = pick(status, ["recording"]);
  if (recording && typeof recording === "object") showRecording(recording);
}

function fileName(path) { return String(path).split(/[\\/]/).pop(); }

// --- daemon commands (prosip-view forwards them to the daemon's command socket) -------------------
// The buttons are on when the viewer reaches a daemon (hello.control); Reset position also needs a
// translation in the stream. One command at a time; its answer shows for a few seconds. Record toggles:
// it sends `record` (never a name: the daemon names the file) or, while the status says a recording is
// being written, `stop_recording`. A T-pose capture's progress (status.calibration) shows on the same line.
let socket = null;
let pending = null; // {command, timer} while a command waits for its answer
let resultTimer = null;
state.control = false;
state.hasTrans = false;
state.commandResult = null; // the last command_result (for tests and the console)
state.recording = null; // status.recording ({active, path, records, error}), or what a record answer implied
state.capturing = null; // a T-pose capture in progress: {frames, needed, recalibrations, start}

function updateCommandButtons() {
  const note = state.hello && state.hello.control_note;
  const off = !state.control || !state.connected || pending !== null;
  const reset = el("reset"), calibrate = el("calibrate");
  reset.disabled = off || !state.hasTrans;
  calibrate.disabled = off;
  reset.title = !state.control ? note || "no daemon" : !state.hasTrans
    ? "the stream carries no translation: nothing to reset" : "put the body back at the origin";
  calibrate.title = !state.control ? note || "no daemon" : "stand still in a T-pose: a new calibration";
  const record = el("record"), rec = el("rec");
  const active = Boolean(state.recording && state.recording.active);
  const path = active && state.recording.path ? state.recording.path : null;
  record.disabled = off;
  record.textContent = active ? "Stop recording" : "Record";
  record.title = !state.control ? note || "no daemon" : active
    ? `close the recording${path ? " " + path : ""} (on the daemon's machine)`
    : "record the raw sensor samples on the daemon's machine (named from the date and time)";
  rec.hidden = !active;
  const records = active && typeof state.recording.records === "number" ? ` (${state.recording.records} records)` : "";
  rec.title = active ? `recording to ${path ? fileName(path) : "?"}${records}` : "";
}

let recordingAnswered = -Infinity; // when a record/stop_recording answer last set state.recording (ms)
function showRecording(recording) {
  const was = state.recording;
  // a status sent before that answer may still say otherwise: the next one (within a second) is current
  if (was && Boolean(was.active) !== Boolean(recording.active) && performance.now() - recordingAnswered < 1500) return;
  state.recording = recording;
  if (was && was.active && !recording.active && recording.error) {
    showCommandResult(`recording stopped: ${recording.error}`, "err", 10); // not by our stop_recording
  }
  updateCommandButtons();
}

function showCalibration(calib) {
  // start-up: {state: "capturing", frames, needed}; calibrated: {..., capturing: null | {frames, needed}}
  const start = calib.state === "capturing";
  const capture = start ? calib : calib.capturing;
  if (capture && typeof capture.frames === "number" && typeof capture.needed === "number") {
    const recalibrations = state.capturing ? state.capturing.recalibrations : calib.recalibrations;
    state.capturing = { frames: capture.frames, needed: capture.needed, recalibrations, start };
    const retry = start && calib.last_error ? `\nlast try refused: ${calib.last_error}` : "";
    showCommandResult(`T-pose: ${capture.frames} / ${capture.needed} frames — stand still${retry}`, "", 3);
    return;
  }
  const was = state.capturing;
  if (!was) return;
  state.capturing = null; // the capture ended: a new calibration, or the reason there is none
  if (was.start && calib.state === "calibrated") {
    showCommandResult("calibrated (T-pose at start)", "ok", 8);
  } else if (!was.start && typeof calib.recalibrations === "number"
      && (typeof was.recalibrations !== "number" || calib.recalibrations > was.recalibrations)) {
    showCommandResult("calibrated (T-pose on command)", "ok", 8);
  } else {
    showCommandResult(`T-pose refused: ${calib.last_error || "no new calibration"}`, "err", 10);
  }
}

function showCommandResult(text, kind, seconds) {
  const out = el("command-result");
  out.textContent = text;
  out.className = kind;
  clearTimeout(resultTimer);
  resultTimer = setTimeout(() => { out.textContent = ""; out.className = ""; }, seconds * 1000);
}

function sendCommand(command) {
  if (!socket || socket.readyState !== WebSocket.OPEN || pending) return;
  socket.send(JSON.stringify({ type: "command", command }));
  // the viewer always answers (within the daemon's reply timeout); this only frees the buttons if it did not
  pending = { command, timer: setTimeout(() => { pending = null; updateCommandButtons(); }, 10000) };
  showCommandResult(`${command}: asking the daemon…`, "", 10);
  updateCommandButtons();
}

function commandResult(msg) {
  state.commandResult = msg;
  if (pending) { clearTimeout(pending.timer); pending = null; }
  if (!msg.ok) {
    showCommandResult(`${msg.command || "command"}: ${msg.error || "refused"}`, "err", 8);
  } else if (msg.command === "calibrate") {
    const seconds = typeof msg.seconds === "number" ? msg.seconds : 0;
    showCommandResult(`calibrating: stand still in a T-pose for ${seconds.toFixed(seconds % 1 ? 1 : 0)} s`, "ok",
      seconds + 3);
  } else if (msg.command === "record") {
    // the label turns at once; the next status (within a second) confirms
    state.recording = { ...(state.recording || {}), active: true, path: msg.path ?? null, records: 0, error: null };
    recordingAnswered = performance.now();
    showCommandResult(`recording to ${msg.path}`, "ok", 6);
  } else if (msg.command === "stop_recording") {
    state.recording = { ...(state.recording || {}), active: false, path: msg.path ?? null, records: msg.records ?? null };
    recordingAnswered = performance.now();
    showCommandResult(`recording ${msg.path ? fileName(msg.path) + " " : ""}closed: ${msg.records} records`, "ok", 6);
  } else {
    showCommandResult("reset: the body is back at the origin", "ok", 4);
  }
  updateCommandButtons();
}

el("reset").addEventListener("click", () => sendCommand("reset"));
el("calibrate").addEventListener("click", () => sendCommand("calibrate"));
el("record").addEventListener("click", () =>
  sendCommand(state.recording && state.recording.active ? "stop_recording" : "record"));

// --- stream --------------------------------------------------------------------------------------
function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  socket = ws;
  ws.onopen = () => {
    state.connected = true; el("conn").textContent = "connected"; el("conn").className = "up";
    updateCommandButtons();
  };
  ws.onclose = () => {
    state.connected = false;
    if (pending) { clearTimeout(pending.timer); pending = null; }
    updateCommandButtons();
    el("conn").textContent = "reconnecting…";
    el("conn").className = "down";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    if (msg.type === "hello") {
      state.hello = msg;
      bones = [];
      if (msg.mesh && !skinned) {
        loadMesh(msg).catch((err) => { state.errors.push("mesh: " + err.message); el("error").textContent = "mesh: " + err.message; });
      }
      buildSensorTable(msg);
      document.title = `prosip viewer · ${msg.source}`;
      state.control = Boolean(msg.control);
      updateCommandButtons();
    } else if (msg.type === "pose" && state.hello) {
      const now = performance.now();
      state.frames += 1;
      state.lastSeq = msg.seq;
      state.pose = msg;
      arrivals.push([now]);
      if (typeof msg.latency_ms === "number") latencies.push([now, msg.latency_ms]);
      windowed(arrivals, now);
      windowed(latencies, now);
      el("frames").textContent = state.frames;
      el("frames").dataset.count = state.frames;
      el("delivery").textContent = Math.max(0, Date.now() - msg.sent_ms).toFixed(0) + " ms";
      updateSensors(msg.stale);
      document.title = `prosip viewer · ${state.frames} frames`;
      if (Boolean(msg.trans) !== state.hasTrans) { state.hasTrans = Boolean(msg.trans); updateCommandButtons(); }
    } else if (msg.type === "status") {
      showStatus(msg.status);
    } else if (msg.type === "command_result") {
      commandResult(msg);
    }
  };
}
connect();

let drawnSeq = -1;
function animate() {
  requestAnimationFrame(animate);
  const now = performance.now();
  if (state.pose && state.pose.seq !== drawnSeq) {
    drawPose(state.pose);
    drawnSeq = state.pose.seq;
    state.drawn += 1;
  }
  renders.push([now]);
  windowed(renders, now);
  windowed(arrivals, now);
  // the last second's figures; with nothing arriving (the daemon gone, a replay without latency) they say so
  el("fps").textContent = arrivals.length + " fps";
  el("render-fps").textContent = renders.length + " fps";
  windowed(latencies, now);
  el("latency").textContent = latencies.length
    ? (latencies.reduce((s, x) => s + x[1], 0) / latencies.length).toFixed(1) + " ms" : "–";
  controls.update();
  state.target = [controls.target.x, controls.target.z]; // where the camera looks (read by the tests)
  renderer.render(scene, camera);
}
animate();
