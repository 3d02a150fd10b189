// The live view's page: the arm in 3D from the URDF (three.js + urdf-loader), the target,
// the obstacles and the current plan's flange path, the processes' heartbeats and three
// scrolling plots, all from the view process's WebSocket samples (tools/view/src/sample.rs).
import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import URDFLoader from '/vendor/urdf-loader/URDFLoader.js';

const $ = (id) => document.getElementById(id);
// What the page shows, for people and for the browser test (tests/tests/view.rs).
window.vocamView = { connected: false, robotLoaded: false, samples: 0, framesDrawn: 0, last: null, shownAngles: [] };

// --- the scene (z up, as the URDF and the plant)
const container = $('scene');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xeef0f3);
const camera = new THREE.PerspectiveCamera(45, 1, 0.01, 50);
camera.up.set(0, 0, 1);
camera.position.set(1.8, -1.4, 1.2);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0.3, 0, 0.4);
controls.update();
scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 1.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(2, -1, 3);
scene.add(sun);
const grid = new THREE.GridHelper(2, 20, 0x999999, 0xcccccc);
grid.rotation.x = Math.PI / 2;
scene.add(grid);
scene.add(new THREE.AxesHelper(0.3));

const target = new THREE.Mesh(new THREE.BoxGeometry(0.05, 0.05, 0.05),
  new THREE.MeshStandardMaterial({ color: 0xd02020 }));
target.visible = false;
scene.add(target);
const obstacles = new THREE.Group();
scene.add(obstacles);
const planLine = new THREE.Line(new THREE.BufferGeometry(),
  new THREE.LineBasicMaterial({ color: 0x1a90ff }));
scene.add(planLine);

function resize() {
  const w = container.clientWidth, h = container.clientHeight;
  renderer.setSize(w, h);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

// --- the robot: its collision shapes (the URDF has no meshes), coloured
let robot = null;
const loader = new URDFLoader();
loader.parseCollision = true;
loader.load('/robot.urdf', (r) => {
  robot = r;
  const material = new THREE.MeshStandardMaterial({ color: 0xf08a24, roughness: 0.6 });
  robot.traverse((c) => {
    if (c.isURDFCollider) c.visible = true;
    if (c.isMesh) c.material = material;
  });
  scene.add(robot);
  window.vocamView.robotLoaded = true;
  $('robot-loaded').textContent = 'yes';
}, undefined, (e) => { $('robot-loaded').textContent = 'failed: ' + e; });

// --- scrolling plots (the last 10 s of samples)
const HISTORY_S = 10;
const series = { distance: [], latency: [], compute: [] };
function push(name, t, v) {
  const s = series[name];
  if (v !== null && v !== undefined) s.push([t, v]);
  while (s.length && s[0][0] < t - HISTORY_S) s.shift();
}
function plot(id, s, color, unit) {
  const canvas = $(id);
  const w = canvas.width = canvas.clientWidth, h = canvas.height = canvas.clientHeight;
  const g = canvas.getContext('2d');
  g.clearRect(0, 0, w, h);
  if (!s.length) return;
  const t1 = s[s.length - 1][0], t0 = t1 - HISTORY_S;
  const vmax = Math.max(...s.map((p) => p[1])) * 1.1 || 1;
  g.strokeStyle = color;
  g.beginPath();
  s.forEach(([t, v], i) => {
    const x = (t - t0) / HISTORY_S * w, y = h - v / vmax * (h - 12);
    if (i) g.lineTo(x, y); else g.moveTo(x, y);
  });
  g.stroke();
  g.fillStyle = '#333';
  g.fillText(`max ${vmax.toPrecision(3)} ${unit}`, 4, 10);
}

// --- the samples
function show(m) {
  const view = window.vocamView;
  view.samples += 1;
  view.last = m;
  $('seq').textContent = String(m.state_seq);
  $('sim-time').textContent = m.sim_time_s.toFixed(3);
  const rows = m.joint_names.map((name, i) =>
    `<tr><td>${name}</td><td class="q" data-joint="${i}" data-value="${m.q[i]}">${m.q[i].toFixed(4)}</td></tr>`);
  $('joints').innerHTML = rows.join('');
  if (robot) {
    m.joint_names.forEach((name, i) => robot.setJointValue(name, m.q[i]));
    view.shownAngles = m.joint_names.map((name) => robot.joints[name].angle);
  }
  if (m.target) {
    target.position.set(...m.target);
    target.visible = true;
  }
  obstacles.clear();
  for (const [c, r] of m.obstacles) {
    const s = new THREE.Mesh(new THREE.SphereGeometry(1, 24, 16),
      new THREE.MeshStandardMaterial({ color: 0xff8000, transparent: true, opacity: 0.5 }));
    s.position.set(...c);
    s.scale.set(...r);
    obstacles.add(s);
  }
  planLine.geometry.setFromPoints(m.plan_path.map((p) => new THREE.Vector3(...p)));
  $('processes').tBodies[0].innerHTML = m.processes.map((p) =>
    `<tr><td>${p.name}</td><td class="${p.degraded ? 'bad' : ''}">${p.mode}</td>` +
    `<td class="${p.heartbeat_age_ms > 1500 ? 'bad' : ''}">${p.heartbeat_age_ms.toFixed(0)}</td>` +
    `<td>${p.restarts}</td></tr>`).join('');
  const t = performance.now() / 1000;
  push('distance', t, m.distance_m === null ? null : m.distance_m * 100);
  push('latency', t, m.controller_latency_us);
  push('compute', t, m.planner_compute_us);
  $('distance').textContent = m.distance_m === null ? '-' : (m.distance_m * 100).toFixed(1);
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { window.vocamView.connected = true; $('status').textContent = 'connected'; };
  ws.onmessage = (e) => show(JSON.parse(e.data));
  ws.onclose = () => {
    window.vocamView.connected = false;
    $('status').textContent = 'disconnected (retrying)';
    setTimeout(connect, 1000);
  };
}
connect();

function draw() {
  requestAnimationFrame(draw);
  renderer.render(scene, camera);
  plot('plot-distance', series.distance, '#2a7', 'cm');
  plot('plot-latency', series.latency, '#c33', 'us');
  plot('plot-compute', series.compute, '#36c', 'us');
  if (robot && window.vocamView.samples > 0) window.vocamView.framesDrawn += 1;
}
draw();
