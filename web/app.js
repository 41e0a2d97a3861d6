// The control page: wires the API (api.js) and the PB map (pbmap.js) to the document.
// Everything it shows comes from the public API: REST calls and the WebSocket's state
// and events.

import { ApiError, call, checkToken, getToken, link, markReachable, openSocket, setToken, withToken } from "./api.js";
import { drawPbMap } from "./pbmap.js";

const $ = (id) => document.getElementById(id);

/** An element with attributes and children (text children are text, never HTML). */
function h(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const deg = (x) => (x === null || x === undefined ? "–" : Number(x).toFixed(1) + "°");
const num = (x, d = 3) => (x === null || x === undefined ? "–" : Number(x).toFixed(d));
const vec = (a, d = 3) => (Array.isArray(a) ? "[" + a.map((x) => Number(x).toFixed(d)).join(", ") + "]" : "–");

function showError(id, err) {
  const e = $(id);
  if (!err) { e.hidden = true; e.textContent = ""; return; }
  e.hidden = false;
  e.textContent = err instanceof ApiError ? err.message : String(err.message || err);
  if (err instanceof ApiError) e.dataset.code = err.code; else delete e.dataset.code;
}

function setBadge(id, text, cls) {
  const b = $(id);
  b.textContent = text;
  b.className = "badge" + (cls ? " " + cls : "");
}

// ---------------------------------------------------------------- state

const page = {
  state: null,          // the latest StateResponse
  limits: null,         // [[min, max]] × 4
  pb: { trained: [], trajectory: [], p: null, model: null },
  instructions: new Map(), // look id → instruction, from look_started events
  lastLook: null,       // {instruction, score, sigma, found}
  jogTarget: null,      // where the jog pad last sent the arm, until the arm gets there
  jogAt: 0,
  socket: null,
  jobs: { trial: null, train: null },
  trainStart: 0,
  privacy: null,        // GET /privacy's answer
  stateAt: 0,           // when the last state arrived (Date.now())
  statePeriod: 0,       // the time between states, smoothed
  reachable: true,
  asking: false,        // a look the page asked for is under way (no second one meanwhile)
  authorized: false,    // the page may call the API (the login dialog stays until then)
  watchTimer: null,
  patrolShown: null,    // the patrol whose snapshots are shown
};

// ---------------------------------------------------------------- status and reconnect

let healthTimer = null;

link.addEventListener("unreachable", () => {
  page.reachable = false;
  $("banner").hidden = false;
  setBadge("st-daemon", "daemon unreachable", "bad");
  checkStale();
  if (!healthTimer) healthTimer = setInterval(probe, 2000);
});
link.addEventListener("reachable", () => {
  page.reachable = true;
  $("banner").hidden = true;
  setBadge("st-daemon", "daemon online", "ok");
  clearInterval(healthTimer);
  healthTimer = null;
  // Back: the stream and the socket start again, and everything is read anew.
  startStream();
  if (page.socket && !page.socket.open) page.socket.restart();
  refreshAll();
});
link.addEventListener("unauthorized", (ev) => { page.authorized = false; askToken(ev.detail.message); });

async function probe() {
  try {
    const r = await fetch("/api/v1/healthz");
    markReachable(r.ok || r.status < 500);
  } catch {
    markReachable(false);
  }
}

async function loadHealth() {
  try {
    const v = await call("GET", "/healthz");
    $("version").textContent = "gaze " + v.version;
  } catch { /* shown by the banner */ }
}

function showState(s) {
  const restarted = page.state && s.uptime_s + 1 < page.state.uptime_s;
  page.state = s;
  const now = Date.now();
  // The socket's state rate (server.ws_state_hz) as seen: old news is several periods late.
  if (page.stateAt) page.statePeriod = page.statePeriod ? 0.8 * page.statePeriod + 0.2 * (now - page.stateAt) : now - page.stateAt;
  page.stateAt = now;
  const arm = s.arm, cam = s.camera, brain = s.brain, mo = s.motion;
  setBadge("st-arm", arm.status.online ? "arm online" + (arm.moving ? ", moving" : "") : "arm offline",
    arm.status.online ? "ok" : "bad");
  $("st-arm").title = arm.status.detail || arm.name;
  showCameraBadge();
  showRoom(brain.room);
  showGuide(s);
  setBadge("st-vlm", "VLM " + brain.vlm, "ok");
  setBadge("st-model", brain.model ? "model " + brain.model + (brain.training ? " (training)" : "") : "no model",
    brain.model ? (brain.training ? "warn" : "ok") : "warn");
  if (!page.limits) buildJoints(arm.limits.working);
  for (let j = 0; j < 4; j++) {
    $("j" + (j + 1)).textContent = arm.measured ? deg(arm.measured[j]) : "–";
    $("t" + (j + 1)).textContent = arm.commanded ? deg(arm.commanded[j]) : "–";
  }
  $("motion").textContent = `queue: ${mo.busy ? "moving" : "idle"}, ${mo.waiting} waiting of ${mo.capacity}` +
    (mo.exploring ? (mo.recording_trial ? `, recording trial ${mo.recording_trial}` : ", exploring") : "");
  $("motion").dataset.waiting = String(mo.waiting);
  $("pb-buffer").max = brain.buffer_capacity || 1;
  $("pb-buffer").value = brain.buffer_len;
  $("pb-buffer-text").textContent = `${brain.buffer_len} / ${brain.buffer_capacity}`;
  $("trial-stop").hidden = !mo.recording_trial;
  if (brain.model !== page.pb.model) { page.pb.model = brain.model; loadPb(); loadModels(); }
  // The online p arrives with every state; the map follows it.
  if (brain.pb && brain.pb.length && !sameVec(brain.pb, page.pb.p)) {
    page.pb.p = brain.pb;
    const last = page.pb.trajectory[page.pb.trajectory.length - 1];
    if (!last || !sameVec(last, brain.pb)) page.pb.trajectory.push(brain.pb);
    if (page.pb.trajectory.length > 200) page.pb.trajectory.shift();
    drawPb();
  }
  if (!arm.moving && mo.waiting === 0 && Date.now() - page.jogAt > 1500) page.jogTarget = null;
  updateOverlay();
  checkStale();
  // A restart of the daemon (its uptime went back): everything is read anew.
  if (restarted) refreshAll();
}

/** The camera's badge: online, offline, or covered by privacy mode. */
function showCameraBadge() {
  const s = page.state;
  if (!s) return;
  const cam = s.camera;
  if (page.privacy && page.privacy.on) setBadge("st-camera", "camera covered (privacy)", "warn");
  else setBadge("st-camera", cam.status.online ? "camera online" : "camera offline", cam.status.online ? "ok" : "bad");
  $("st-camera").title = cam.status.detail || cam.name;
}

/** When the state is old (no answer, the socket down) or the camera gives no new frame,
 * the badges say they do not know and the picture is marked stale. */
const STALE_MS = 4000;
function checkStale() {
  const s = page.state;
  const late = Math.max(STALE_MS, 3 * (page.statePeriod || 0));
  const old = !page.reachable || !page.stateAt || Date.now() - page.stateAt > late;
  const since = page.stateAt ? new Date(page.stateAt).toLocaleTimeString() : "never";
  let note = null, kind = null;
  if (old && s) {
    const why = page.reachable ? "no state from the daemon" : "the daemon does not answer";
    setBadge("st-arm", "arm unknown", "unknown");
    $("st-arm").title = `${why} since ${since}`;
    setBadge("st-camera", "camera unknown", "unknown");
    $("st-camera").title = `${why} since ${since}`;
    note = `Stale picture: ${why}; last news at ${since}.`;
    kind = "stale";
  } else if (page.privacy && page.privacy.on) {
    note = "Privacy mode is on: the camera is covered and the arm parked.";
    kind = "privacy";
  } else if (s && !s.camera.status.online) {
    note = `Stale picture: the camera is offline${s.camera.status.detail ? ` (${s.camera.status.detail})` : ""}.`;
    kind = "stale";
  } else if (s && s.camera.frame_age_ms !== null && s.camera.frame_age_ms > 5000) {
    note = `Stale picture: the newest frame is ${Math.round(s.camera.frame_age_ms / 1000)} s old.`;
    kind = "stale";
  }
  const n = $("live-note");
  n.hidden = !note;
  n.textContent = note || "";
  n.dataset.kind = kind || "";
  $("live-box").dataset.stale = kind === "stale" ? "true" : "false";
  $("live-box").dataset.privacy = kind === "privacy" ? "true" : "false";
}

const sameVec = (a, b) => Array.isArray(a) && Array.isArray(b) && a.length === b.length && a.every((x, i) => x === b[i]);

function onMessage(m) {
  if (m.type === "state") showState(m.state);
  else if (m.type === "event") onEvent(m.event);
  else if (m.type === "lagged") refreshAll();
}

function onEvent(e) {
  feed(e);
  switch (e.type) {
    case "look_started":
      page.instructions.set(e.id, e.instruction);
      $("ask-status").textContent = `looking: ${e.instruction}`;
      break;
    case "live_keeping":
      loadLive();
      break;
    case "retrain_started": case "model_promoted": case "candidate_rejected":
      loadModels();
      // A run that fails ends with no event of its own: read the state again soon.
      setTimeout(loadModels, 1500);
      break;
    case "look_done":
      setTimeout(loadLive, 1000);
      setOverlay({ instruction: e.instruction || page.instructions.get(e.id) || `look ${e.id}`, score: e.score, sigma: e.sigma, found: e.found, joints: e.joints });
      $("ask-status").textContent = "";
      loadLooks();
      break;
    case "look_failed":
      $("ask-status").textContent = `look ${e.id} failed: ${e.message} (${e.code})`;
      break;
    case "search_started": case "search_view":
      $("ask-status").textContent = e.type === "search_started"
        ? `not in the learned views: searching (${e.views} views)`
        : `searching: view ${e.n} of ${e.of}`;
      break;
    case "operation_refused":
      // The page's own requests show their refusal where they were made; this is one
      // from another interface (chat, MQTT, a script).
      if (e.via !== "http") $("ask-status").textContent = `${e.operation} from ${e.via} refused: ${e.message} (${e.code})`;
      break;
    case "pb_updated": case "pb_jumped": case "pb_reset": case "model_activated":
      loadPbSoon();
      if (e.type === "model_activated") loadModels();
      break;
    case "trial_progress":
      if (e.job === page.jobs.trial) {
        $("trial-progress").hidden = false;
        $("trial-progress").value = Math.min(1, e.elapsed_s / e.seconds);
        $("trial-status").textContent = `${e.trial}: ${e.elapsed_s.toFixed(0)} / ${e.seconds.toFixed(0)} s, ${e.samples} samples`;
      }
      break;
    case "trial_done":
      if (e.job === page.jobs.trial) {
        $("trial-progress").value = 1;
        $("trial-status").textContent = `recorded ${e.trial.name}: ${e.trial.samples} samples over ${e.trial.seconds.toFixed(0)} s`;
        page.jobs.trial = null;
      }
      break;
    case "training_progress":
      if (e.job === page.jobs.train) {
        const frac = e.epochs ? e.epoch / e.epochs : 0;
        const elapsed = (Date.now() - page.trainStart) / 1000;
        const left = frac > 0 ? elapsed / frac - elapsed : NaN;
        $("train-progress").hidden = false;
        $("train-progress").value = frac;
        $("train-status").textContent = `${e.model}: epoch ${e.epoch} / ${e.epochs}, loss ${num(e.loss, 4)}` +
          (Number.isFinite(left) ? `, about ${Math.ceil(left)} s left (at most)` : "");
      }
      break;
    case "training_done":
      if (e.job === page.jobs.train) {
        $("train-progress").value = 1;
        $("train-status").textContent = `trained ${e.model}, final loss ${num(e.final_loss, 4)}; activate it under Models`;
        trainEnded();
      }
      loadModels();
      break;
    case "training_failed":
      if (e.job === page.jobs.train) { $("train-status").textContent = `training ${e.model} ended: ${e.message}`; trainEnded(); }
      break;
    case "privacy_changed": case "privacy_store_failed":
      loadPrivacy();
      break;
    case "preset_saved": case "preset_renamed": case "preset_deleted":
      loadPresets();
      break;
    case "watch_fired": case "watch_created": case "watch_ended":
      loadWatches();
      break;
    case "patrol_created": case "patrol_deleted": case "patrol_started": case "patrol_paused": case "patrol_finished":
      loadPatrols();
      if (e.type === "patrol_finished" && e.name === page.patrolShown) loadPatrolShots(e.name);
      break;
    case "patrol_snapshot":
      if (e.name === page.patrolShown) loadPatrolShots(e.name);
      break;
    case "room_changed": case "room_novel":
      loadModels();
      break;
    case "arm_offline": case "arm_online": case "camera_offline": case "camera_online":
      break;
    default:
      break;
  }
}

function refreshAll() {
  loadHealth();
  loadPrivacy();
  loadPresets();
  loadWatches();
  loadPatrols();
  loadPb();
  loadModels();
  loadLive();
  loadLooks();
  loadVocabulary();
  loadMemoryStatus();
}

// ---------------------------------------------------------------- live view

function startStream() {
  const img = $("live");
  img.src = withToken("/api/v1/stream.mjpg?t=" + Date.now());
}

/** The last look's caption over the picture: `look` has its instruction, joints and score. */
function setOverlay(look) {
  page.lastLook = look;
  $("ov-instruction").textContent = look.instruction + (look.found === false ? " (not seen)" : "");
  $("ov-score").textContent = look.action ? look.action : `score ${num(look.score)} · σ ${num(look.sigma)}`;
  updateOverlay();
}

/** The caption says what the picture shows: only while the arm is still where that look
 * left it (not after a jog, Home, a restart that homed it, or a park), and never in privacy
 * mode. */
function updateOverlay() {
  const l = page.lastLook, s = page.state;
  const at = s && s.arm.commanded;
  const there = l && Array.isArray(l.joints) && Array.isArray(at) && l.joints.every((x, i) => Math.abs(x - at[i]) < 0.5);
  $("overlay").hidden = !(there && !(page.privacy && page.privacy.on));
}

async function takeSnapshot() {
  $("snapshot-msg").textContent = "";
  try {
    const r = await call("GET", "/snapshot.jpg", undefined, { raw: true });
    const blob = await r.blob();
    const a = $("snapshot-link");
    if (a.href) URL.revokeObjectURL(a.href);
    a.href = URL.createObjectURL(blob);
    const stamp = new Date().toISOString().replace(/[:.]/g, "-").slice(0, 19);
    a.download = `gaze-${stamp}.jpg`;
    a.click();
    $("snapshot-msg").textContent = `saved ${a.download} (${Math.round(blob.size / 1024)} KiB)`;
  } catch (e) {
    $("snapshot-msg").textContent = e.message;
  }
}

// ---------------------------------------------------------------- ask

const HISTORY_KEY = "gaze-history";
const history = () => { try { return JSON.parse(localStorage.getItem(HISTORY_KEY)) || []; } catch { return []; } };

function remember(instruction) {
  const list = [instruction, ...history().filter((x) => x !== instruction)].slice(0, 8);
  localStorage.setItem(HISTORY_KEY, JSON.stringify(list));
  showHistory();
}

function showHistory() {
  const list = history();
  $("history").replaceChildren(...(list.length
    ? list.map((t) => h("button", { type: "button", onclick: () => ask(t) }, t))
    : [h("span", { class: "muted small" }, "Nothing asked yet.")]));
}

async function loadVocabulary() {
  try {
    const s = await call("GET", "/sim/state");
    const phrases = s.objects.map((o) => `find the ${o}`);
    $("vocab").replaceChildren(...phrases.map((p) => h("option", { value: p })));
    $("suggestions").replaceChildren(...phrases.map((p) => h("button", { type: "button", onclick: () => ask(p) }, p)));
    $("suggest-box").hidden = false;
  } catch {
    // Not simulated (404), or not reachable: no suggestions.
    $("suggest-box").hidden = true;
  }
}

/** Sends an instruction as POST /look and shows its reply. One at a time: while one is
 * under way, the box, its button, the chips and the arrows do not send another. Resolves
 * with the reply, or null. */
/** Asks the daemon for a view: an instruction to `/look`, or with `turn` the angles of a
 * tap on the picture to `/turn` (`instruction` is then only what the page says it did). */
async function ask(instruction, { keepBox = false, turn = null } = {}) {
  if (page.asking) return null;
  instruction = instruction.trim();
  if (!keepBox) $("instruction").value = instruction;
  askError(null);
  if (!instruction) {
    askError(new Error("say what to look at, e.g. “find the mug”"));
    return null;
  }
  setAsking(true);
  $("ask-status").textContent = `looking: ${instruction}`;
  const started = performance.now();
  try {
    let v = await (turn ? call("POST", "/turn", turn) : call("POST", "/look", { instruction }));
    if (v.status_url) v = await followJob(v.job, (j) => { $("ask-status").textContent = j.detail; });
    if (!keepBox) remember(instruction);
    showResult(v, performance.now() - started);
    loadLooks();
    if (v.resolved_as === "save_preset") loadPresets();
    if (v.resolved_as === "watch") loadWatches();
    if (v.resolved_as === "memory" && v.frames) showMemory(v);
    return v;
  } catch (e) {
    askError(e);
    return null;
  } finally {
    $("ask-status").textContent = "";
    setAsking(false);
  }
}

function setAsking(on) {
  page.asking = on;
  $("look").disabled = on;
  $("ask").setAttribute("aria-busy", on ? "true" : "false");
  for (const id of ["turn-left", "turn-right", "turn-up", "turn-down"]) $(id).disabled = on;
}

/** A refusal by the box, with a way out where the page has one (privacy mode's switch). */
function askError(err) {
  showError("ask-error", err);
  $("ask-fix").hidden = !(err instanceof ApiError && err.code === "privacy_mode");
}

/** Polls a job until it ends: resolves with its result, rejects with its error. */
async function followJob(id, onProgress) {
  for (;;) {
    await new Promise((r) => setTimeout(r, 500));
    const j = await call("GET", `/jobs/${id}`);
    if (onProgress) onProgress(j);
    if (j.status === "done") return j.result;
    if (j.status === "failed" || j.status === "cancelled") {
      throw new ApiError(0, j.error ? j.error.code : j.status, j.error ? j.error.message : `the job was ${j.status}`);
    }
  }
}

function showResult(v, ms) {
  $("result").hidden = false;
  $("r-time").textContent = `${(ms / 1000).toFixed(1)} s`;
  const img = $("result-img");
  if (v.resolved_as === "save_preset") {
    // "Save this view as …": the preset, not a look.
    img.src = withToken(v.preset.thumbnail_url);
    $("r-instruction").textContent = `save this view as “${v.preset.name}”`;
    $("r-found").textContent = v.replaced ? "saved (it replaces the old one)" : "saved";
    $("r-joints").textContent = v.preset.commanded.map((x) => deg(x)).join("  ");
    $("r-score").textContent = "—";
    delete $("result").dataset.look;
    return;
  }
  if (v.resolved_as === "memory" && v.frames) {
    // "Where did you last see …?": the memory's answer; the arm did not move. (A "go
    // there" is a look at a remembered frame's joints: `resolved_as` memory, no frames.)
    const best = v.last_seen || v.frames[0];
    img.hidden = !best;
    if (best) img.src = withToken(best.thumbnail_url); else img.removeAttribute("src");
    $("r-instruction").textContent = v.query;
    $("r-found").textContent = v.last_seen ? `last seen ${ago(v.last_seen.age_s)} (frame ${v.last_seen.id})` : "not seen";
    $("r-joints").textContent = best ? best.joints.commanded.map((x) => deg(x)).join("  ") : "—";
    $("r-score").textContent = best ? `confidence ${num(best.confidence, 2)}` : "—";
    delete $("result").dataset.look;
    return;
  }
  if (v.resolved_as === "watch") {
    // "Tell me when …": a watch started; its firings come as events.
    img.removeAttribute("src");
    img.hidden = true;
    $("r-instruction").textContent = v.watch.instruction;
    $("r-found").textContent = `watching (watch ${v.watch.id}) every ${v.watch.every_s} s for “${v.watch.condition}”`;
    $("r-joints").textContent = "—";
    $("r-score").textContent = "—";
    delete $("result").dataset.look;
    return;
  }
  img.hidden = false;
  img.src = withToken(v.snapshot_url);
  $("r-instruction").textContent = v.instruction;
  $("r-joints").textContent = v.joints.commanded.map((x) => deg(x)).join("  ");
  $("result").dataset.look = String(v.id);
  if (v.resolved_as !== "vlm") {
    // A preset, a relative move or back: what was done (its clamp included); no VLM judged it.
    $("r-found").textContent = v.action || "done";
    $("r-score").textContent = "— (not judged: " + v.resolved_as + ")";
    setOverlay({ instruction: v.instruction, action: v.action, joints: v.joints.commanded });
    return;
  }
  const n = v.attempts.length;
  $("r-found").textContent = (v.found ? "yes" : "not sure") + ` (confidence ${num(v.confidence, 2)}, ${n} view${n > 1 ? "s" : ""})`;
  $("r-score").textContent = `${num(v.predicted.score)} ± ${num(v.predicted.sigma)}`;
  setOverlay({ instruction: v.instruction, score: v.predicted.score, sigma: v.predicted.sigma, found: v.found, joints: v.joints.commanded });
}

function setupVoice() {
  const SR = window.SpeechRecognition || window.webkitSpeechRecognition;
  if (!SR) return;
  const mic = $("mic");
  mic.hidden = false;
  let rec = null;
  mic.addEventListener("click", () => {
    if (rec) { rec.stop(); return; }
    rec = new SR();
    rec.lang = navigator.language || "en-US";
    rec.interimResults = false;
    rec.maxAlternatives = 1;
    rec.onresult = (ev) => { const t = ev.results[0][0].transcript; if (t) ask(t); };
    rec.onerror = (ev) => showError("ask-error", new Error(`voice input: ${ev.error}`));
    rec.onend = () => { rec = null; mic.setAttribute("aria-pressed", "false"); };
    mic.setAttribute("aria-pressed", "true");
    try { rec.start(); } catch (e) { showError("ask-error", e); rec = null; }
  });
}

// ---------------------------------------------------------------- arm

function buildJoints(working) {
  page.limits = working;
  const rows = working.slice(0, 4).map(([lo, hi], j) => h("tr", {},
    h("th", { scope: "row" }, `J${j + 1}`, h("span", { class: "limits" }, `${lo}…${hi}°`)),
    h("td", { class: "num", id: `j${j + 1}` }, "–"),
    h("td", { class: "num muted", id: `t${j + 1}` }, "–"),
    h("td", {}, h("div", { class: "jog" },
      h("button", { type: "button", id: `jog-${j + 1}-minus`, "aria-label": `J${j + 1} minus`, onclick: () => jog(j, -1) }, "−"),
      h("button", { type: "button", id: `jog-${j + 1}-plus`, "aria-label": `J${j + 1} plus`, onclick: () => jog(j, 1) }, "+"))),
  ));
  $("joints").replaceChildren(...rows);
}

const clamp = (x, [lo, hi]) => Math.min(hi, Math.max(lo, x));

async function pose(joints) {
  showError("arm-error", null);
  $("arm-msg").textContent = "";
  page.jogTarget = joints;
  page.jogAt = Date.now();
  try {
    await call("POST", "/pose", { joints, wait: false });
  } catch (e) {
    page.jogTarget = null;
    showError("arm-error", e);
  }
}

function jog(j, dir) {
  const s = page.state;
  if (!s || !page.limits) return;
  const base = page.jogTarget || s.arm.commanded || (s.arm.measured ? s.arm.measured.slice(0, 4) : null);
  if (!base) { showError("arm-error", new Error("no joint reading yet")); return; }
  const step = Number($("step").value);
  const target = base.map((x, i) => (i === j ? clamp(x + dir * step, page.limits[i]) : clamp(x, page.limits[i])));
  if (target[j] === base[j]) { showError("arm-error", new Error(`J${j + 1} is at its working limit`)); return; }
  pose(target.map((x) => Math.round(x * 10) / 10));
}

async function stop() {
  showError("arm-error", null);
  page.jogTarget = null;
  try {
    const r = await call("POST", "/stop");
    const at = new Date().toLocaleTimeString();
    const ended = [];
    if (r.ended_exploration) ended.push("an exploration or trial was ended");
    if (r.cancelled) ended.push(r.cancelled === 1 ? "1 look or pose cancelled" : `${r.cancelled} looks or poses cancelled`);
    $("arm-msg").textContent = (ended.length ? `stopped (${ended.join(", ")})` : "stopped") + ` at ${at}`;
  } catch (e) {
    showError("arm-error", e);
  }
}

// ---------------------------------------------------------------- model

function drawPb() {
  drawPbMap($("pbmap"), page.pb);
  $("pb-p").textContent = vec(page.pb.p);
}

async function loadPb() {
  try {
    const v = await call("GET", "/pb");
    page.pb = { trained: v.trained, trajectory: v.trajectory.slice(-200), p: v.p, model: v.model };
    $("pb-source").textContent = v.source + (v.updates ? `, ${v.updates} updates` : "");
    drawPb();
  } catch { /* banner or login */ }
}

let pbTimer = null;
function loadPbSoon() {
  if (!pbTimer) pbTimer = setTimeout(() => { pbTimer = null; loadPb(); }, 300);
}

async function loadLive() {
  try {
    const v = await call("GET", "/live");
    const mb = (v.bytes / 1048576).toFixed(1), of = (v.budget_bytes / 1048576).toFixed(0);
    $("live-kept").textContent = `${v.samples} samples in ${v.trials.length} trial${v.trials.length === 1 ? "" : "s"}, ` +
      `${mb} of ${of} MB` + (v.dropped ? `, ${v.dropped} dropped` : "") + (v.error ? ` (${v.error})` : "");
    $("live-keep").checked = v.keep;
  } catch { /* banner or login */ }
}

async function setLive(keep) {
  showError("live-error", null);
  try { await call("POST", "/live", { keep }); } catch (e) { showError("live-error", e); }
  loadLive();
}

async function loadModels() {
  try {
    const v = await call("GET", "/models");
    $("models").replaceChildren(...(v.models.length ? v.models.map((m) => h("li", {},
      h("span", { class: "name" }, m),
      m === v.active ? h("span", { class: "badge ok" }, "active")
        : h("button", { type: "button", class: "small", onclick: () => activate(m), "aria-label": `activate ${m}` }, "Activate"),
    )) : [h("li", { class: "muted" }, "No model yet.")]));
    const r = v.retrain || {};
    const last = r.last
      ? `last retraining (${r.last.reason}): ${r.last.promoted ? "promoted" : "rejected"}` +
        (r.last.decision && r.last.decision.length ? ` — ${r.last.decision.join("; ")}` : "")
      : "no retraining yet";
    const retrain = $("retrain");
    retrain.dataset.state = !r.enabled ? "off" : r.running ? "running" : "idle";
    retrain.textContent = !r.enabled ? "Retraining is off."
      : r.running ? "Retraining a candidate…"
      : `${last}; ${r.new_samples} of ${r.min_new_samples} new samples` +
        (r.novel_pending ? "; the room was noticed as new" : "") + (r.waiting_for ? ` (waiting: ${r.waiting_for})` : "");
    $("retrain-error").textContent = r.last_error ? `last error: ${r.last_error}` : "";
  } catch { /* banner or login */ }
}

async function activate(name) {
  showError("model-error", null);
  try {
    await call("POST", `/models/${encodeURIComponent(name)}/activate`);
    loadModels();
    loadPb();
  } catch (e) { showError("model-error", e); }
}

async function retrainNow() {
  showError("model-error", null);
  try { await call("POST", "/models/retrain", {}); } catch (e) { showError("model-error", e); }
  loadModels();
}

async function resetPb() {
  showError("model-error", null);
  try { await call("POST", "/pb/reset", {}); loadPb(); } catch (e) { showError("model-error", e); }
}

function showRoom(room) {
  if (!room) return;
  $("room-trial").textContent = room.trial || "–";
  const fit = room.familiarity === null || room.familiarity === undefined ? "–"
    : `${num(room.familiarity, 2)}` + (room.threshold !== null && room.threshold !== undefined ? ` (new above ${num(room.threshold, 2)})` : "");
  $("room-fit").textContent = fit + (room.familiarity === null || room.familiarity === undefined ? "" : room.familiar ? ", familiar" : ", new");
  $("room-best").textContent = room.best_trained ? `${room.best_trained} (${num(room.best_trained_nll, 2)})` : "–";
  if (room.familiarity === null || room.familiarity === undefined) setBadge("st-room", room.trial ? `room ${room.trial}` : "room ?", "");
  else if (room.familiar) setBadge("st-room", `room ${room.trial || "familiar"}`, "ok");
  else setBadge("st-room", "room new", "warn");
  $("st-room").dataset.familiar = String(room.familiar);
}

/** The first-run guide, while no model is active. */
function showGuide(s) {
  const g = $("guide");
  g.hidden = !!s.brain.model;
  if (g.hidden) return;
  const mo = s.motion;
  $("guide-job").textContent = mo.recording_trial ? `now recording trial ${mo.recording_trial}.`
    : s.brain.training ? "now training." : mo.exploring ? "now exploring." : "nothing runs now.";
}

// ---------------------------------------------------------------- privacy

async function loadPrivacy() {
  try { showPrivacy(await call("GET", "/privacy")); } catch { /* banner or login */ }
}

function showPrivacy(p) {
  page.privacy = p;
  const t = $("privacy-toggle");
  t.setAttribute("aria-checked", p.on ? "true" : "false");
  t.textContent = p.on ? "Privacy mode: on" : "Privacy mode: off";
  t.classList.toggle("on", p.on);
  const since = p.since ? new Date(p.since * 1000).toLocaleString() : "";
  $("privacy-state").textContent = (since ? `since ${since}` : "") +
    (p.by_schedule ? " (privacy hours)" : "") + (p.warning ? ` — ${p.warning}` : "");
  // Only GET /privacy carries the hours; a switch's reply keeps what was shown.
  if (Array.isArray(p.hours)) {
    $("privacy-hours").textContent = p.hours.length
      ? `Privacy hours: ${p.hours.join(", ")} (the daemon's local time)`
      : "No privacy hours (service.privacy_hours)";
  }
  setBadge("st-privacy", p.on ? "privacy on" : "privacy off", p.on ? "warn" : "");
  showCameraBadge();
  updateOverlay();
  checkStale();
  if (!p.on) $("ask-fix").hidden = true;
}

async function setPrivacy(on) {
  showError("privacy-error", null);
  $("privacy-toggle").disabled = true;
  try {
    const r = await call("POST", "/privacy", { on });
    const notes = [r.park_error && `the arm could not be parked: ${r.park_error}`, r.warning].filter(Boolean);
    if (notes.length) showError("privacy-error", new Error(notes.join("; ")));
    if (!on) askError(null);
  } catch (e) {
    showError("privacy-error", e);
  } finally {
    $("privacy-toggle").disabled = false;
    loadPrivacy();
  }
}

// ---------------------------------------------------------------- presets

const enc = encodeURIComponent;

/** An image URL with the token, and a version so that a new image of the same name is fetched. */
const fresh = (url, v) => withToken(url + (url.includes("?") ? "&" : "?") + "v=" + encodeURIComponent(String(v)));

/** A button that asks once more before it acts ("Delete" → "Delete door?"). */
function confirmButton(label, confirmLabel, aria, action) {
  let armed = false;
  const b = h("button", { type: "button", class: "small", "aria-label": aria, onclick: () => {
    if (!armed) { armed = true; b.textContent = confirmLabel; b.classList.add("danger"); return; }
    action();
  }, onblur: () => { armed = false; b.textContent = label; b.classList.remove("danger"); } }, label);
  return b;
}

async function loadPresets() {
  try {
    const v = await call("GET", "/presets");
    $("presets").replaceChildren(...v.presets.map(presetTile));
    $("presets-empty").hidden = v.presets.length > 0;
  } catch { /* banner or login */ }
}

function presetTile(p) {
  const li = h("li", { class: "tile", dataset: { preset: p.name } });
  const name = h("span", { class: "name" }, p.name);
  const rename = () => {
    const input = h("input", { type: "text", maxlength: "40", value: p.name, "aria-label": `new name for ${p.name}` });
    const form = h("form", { class: "row rename", onsubmit: async (ev) => {
      ev.preventDefault();
      showError("preset-error", null);
      try { await call("PATCH", `/presets/${enc(p.name)}`, { name: input.value.trim() }); loadPresets(); }
      catch (e) { showError("preset-error", e); }
    } }, input, h("button", { type: "submit", class: "small" }, "Rename"),
      h("button", { type: "button", class: "small", onclick: () => loadPresets() }, "Cancel"));
    name.replaceWith(form);
    input.focus();
    input.select();
  };
  li.append(
    h("img", { src: fresh(p.thumbnail_url, p.saved_at), alt: `the view “${p.name}”`, loading: "lazy" }),
    name,
    h("span", { class: "meta" }, p.commanded.map((x) => Math.round(x)).join(" ") + "°"),
    h("span", { class: "row actions" },
      h("button", { type: "button", class: "small primary", "aria-label": `go to ${p.name}`, onclick: () => goPreset(p.name) }, "Go"),
      h("button", { type: "button", class: "small", "aria-label": `rename ${p.name}`, onclick: rename }, "Rename"),
      confirmButton("Delete", "Delete?", `delete ${p.name}`, () => deletePreset(p.name))),
  );
  return li;
}

async function savePreset(ev) {
  ev.preventDefault();
  showError("preset-error", null);
  const name = $("preset-name").value.trim();
  try {
    await call("POST", "/presets", { name });
    $("preset-name").value = "";
    loadPresets();
  } catch (e) { showError("preset-error", e); }
}

async function goPreset(name) {
  showError("preset-error", null);
  if (page.asking) return;
  setAsking(true);
  $("ask-status").textContent = `going to ${name}`;
  const started = performance.now();
  try {
    let v = await call("POST", `/presets/${enc(name)}/go`, {});
    if (v.status_url) v = await followJob(v.job);
    showResult(v, performance.now() - started);
    loadLooks();
  } catch (e) { showError("preset-error", e); }
  finally { $("ask-status").textContent = ""; setAsking(false); }
}

async function deletePreset(name) {
  showError("preset-error", null);
  try { await call("DELETE", `/presets/${enc(name)}`); } catch (e) { showError("preset-error", e); }
  loadPresets();
}

// ---------------------------------------------------------------- the visual memory

const ago = (s) => s < 10 ? "just now" : s < 90 ? `${Math.round(s)} s ago` : s < 5400 ? `${Math.round(s / 60)} min ago` : s < 129600 ? `${(s / 3600).toFixed(1)} h ago` : `${(s / 86400).toFixed(1)} days ago`;

/** Shows a memory answer (`GET /memory?query=` or a memory question to `/look`). */
function showMemory(a) {
  const best = a.last_seen;
  $("memory-answer").textContent = best
    ? `Last seen ${ago(best.age_s)} (${new Date(best.t * 1000).toLocaleString()}), confidence ${num(best.confidence, 2)}.`
    : a.remembered === 0 ? "The memory is empty." : `Not seen in the ${a.remembered} frames remembered; the closest matches:`;
  $("memory-frames").replaceChildren(...a.frames.map(memoryTile));
  loadMemoryStatus();
}

function memoryTile(m) {
  const li = h("li", { class: "tile", dataset: { frame: String(m.id), seen: m.seen ? "yes" : "no" } });
  li.append(
    h("img", { src: withToken(m.thumbnail_url), alt: `remembered frame ${m.id}`, loading: "lazy" }),
    h("span", { class: "name" }, (m.seen ? "seen " : "maybe, ") + ago(m.age_s)),
    h("span", { class: "meta" }, `confidence ${num(m.confidence, 2)} · ` + m.joints.commanded.map((x) => Math.round(x)).join(" ") + "°"),
    h("span", { class: "row actions" },
      h("button", { type: "button", class: "small primary", "aria-label": `go to remembered frame ${m.id}`, onclick: () => goMemory(m.id) }, "Go there")),
  );
  return li;
}

async function searchMemory(ev) {
  if (ev) ev.preventDefault();
  showError("memory-error", null);
  const q = $("memory-query").value.trim();
  if (!q) return;
  try {
    showMemory(await call("GET", `/memory?query=${enc(q)}&limit=8`));
  } catch (e) { showError("memory-error", e); }
}

async function goMemory(id) {
  showError("memory-error", null);
  if (page.asking) return;
  setAsking(true);
  $("ask-status").textContent = `going to remembered frame ${id}`;
  const started = performance.now();
  try {
    let v = await call("POST", `/memory/${id}/go`, {});
    if (v.status_url) v = await followJob(v.job);
    showResult(v, performance.now() - started);
    loadLooks();
  } catch (e) { showError("memory-error", e); }
  finally { $("ask-status").textContent = ""; setAsking(false); }
}

/** The memory's counts beside the forget control (`GET /memory/status`). */
async function loadMemoryStatus() {
  try {
    const st = await call("GET", "/memory/status");
    $("memory-status").textContent = st.enabled
      ? `${st.frames} frame${st.frames === 1 ? "" : "s"} remembered (${(st.file_bytes / 1e6).toFixed(1)} MB)`
      : `The memory is off: ${st.off}`;
    $("memory-forget").disabled = !st.enabled;
  } catch (e) { showError("memory-error", e); }
}

/** Forgets everything, or what is older than the chosen age (`DELETE /memory[?before=]`);
 *  the first click asks to be sure, the second forgets. */
async function forgetMemory(ev) {
  if (ev) ev.preventDefault();
  showError("memory-error", null);
  const btn = $("memory-forget"), age = $("memory-forget-age").value;
  if (btn.dataset.sure !== "yes") {
    btn.dataset.sure = "yes";
    btn.textContent = age === "all" ? "Really forget everything?" : "Really forget them?";
    return;
  }
  delete btn.dataset.sure;
  btn.textContent = "Forget";
  const before = age === "all" ? "" : `?before=${enc(String(Date.now() / 1000 - Number(age)))}`;
  try {
    const r = await call("DELETE", `/memory${before}`);
    $("memory-answer").textContent = `Forgot ${r.forgotten} frame${r.forgotten === 1 ? "" : "s"}.`;
    $("memory-frames").replaceChildren();
  } catch (e) { showError("memory-error", e); }
  loadMemoryStatus();
}

// ---------------------------------------------------------------- watches

async function loadWatches() {
  try {
    const v = await call("GET", "/watches");
    $("watches").replaceChildren(...v.watches.map(watchItem));
    $("watches-empty").hidden = v.watches.length > 0;
    // Scores change without events: read them again while one is active.
    clearTimeout(page.watchTimer);
    if (v.watches.some((w) => w.status === "active")) page.watchTimer = setTimeout(loadWatches, 5000);
  } catch { /* banner or login */ }
}

function watchItem(w) {
  const cal = w.threshold === null || w.threshold === undefined;
  const state = w.status !== "active" ? w.status
    : cal ? `calibrating (${w.calibration.length} checks)` : w.armed ? "watching" : "fired, waiting for it to pass";
  const score = w.last_score === null || w.last_score === undefined ? "" : ` · score ${num(w.last_score)}` + (cal ? "" : ` / ${num(w.threshold)}`);
  const fired = w.last_fired_at ? ` · last fired ${new Date(w.last_fired_at * 1000).toLocaleTimeString()}` : "";
  return h("li", { class: "watch", dataset: { watch: String(w.id), status: w.status } },
    w.snapshot_url ? h("a", { href: withToken(w.snapshot_url), target: "_blank", rel: "noopener", class: "thumb", "aria-label": `watch ${w.id}'s last firing, full size` },
      h("img", { src: fresh(w.snapshot_url, w.fires), alt: `what watch ${w.id} saw when it fired` })) : null,
    h("span", { class: "name" },
      h("b", {}, w.condition), ` — ${w.instruction}`,
      h("span", { class: "meta state" }, `${state} · every ${w.every_s} s · fired ${w.fires}×${score}${fired}`)),
    confirmButton("Delete", "Delete?", `delete watch ${w.id}`, () => deleteWatch(w.id)));
}

async function addWatch(ev) {
  ev.preventDefault();
  showError("watch-error", null);
  const condition = $("watch-condition").value.trim();
  const body = { instruction: $("watch-where").value.trim() || condition, condition };
  if ($("watch-every").value) body.every_s = Number($("watch-every").value);
  try {
    await call("POST", "/watches", body);
    for (const id of ["watch-condition", "watch-where", "watch-every"]) $(id).value = "";
    loadWatches();
  } catch (e) { showError("watch-error", e); }
}

async function deleteWatch(id) {
  showError("watch-error", null);
  try { await call("DELETE", `/watches/${id}`); } catch (e) { showError("watch-error", e); }
  loadWatches();
}

// ---------------------------------------------------------------- patrols

const list = (text) => text.split(",").map((x) => x.trim()).filter(Boolean);

async function loadPatrols() {
  try {
    const v = await call("GET", "/patrols");
    $("patrols").replaceChildren(...v.patrols.map(patrolItem));
    $("patrols-empty").hidden = v.patrols.length > 0;
    if (page.patrolShown && !v.patrols.some((p) => p.name === page.patrolShown)) {
      page.patrolShown = null;
      $("patrol-shots-box").hidden = true;
    }
  } catch { /* banner or login */ }
}

function patrolItem(p) {
  const when = [p.every_min ? `every ${p.every_min} min` : null, p.at && p.at.length ? `at ${p.at.join(", ")}` : null].filter(Boolean).join(", ") || "when asked";
  const last = p.last_result ? ` · last run: ${p.last_result}` : "";
  return h("li", { class: "patrol", dataset: { patrol: p.name, state: p.state } },
    h("span", { class: "name" }, h("b", {}, p.name), ` — ${p.stops.join(" → ")}`,
      h("span", { class: "meta state" }, `${p.state} · ${when} · dwell ${p.dwell_s} s · ${p.runs} run${p.runs === 1 ? "" : "s"}${last}`)),
    h("span", { class: "row actions" },
      h("button", { type: "button", class: "small primary", "aria-label": `run ${p.name} now`, onclick: () => runPatrol(p.name) }, "Run now"),
      h("button", { type: "button", class: "small", "aria-label": `snapshots of ${p.name}`, onclick: () => loadPatrolShots(p.name) }, "Snapshots"),
      confirmButton("Delete", "Delete?", `delete patrol ${p.name}`, () => deletePatrol(p.name))));
}

async function addPatrol(ev) {
  ev.preventDefault();
  showError("patrol-error", null);
  const body = { name: $("patrol-name").value.trim(), stops: list($("patrol-stops").value), at: list($("patrol-at").value) };
  if ($("patrol-dwell").value) body.dwell_s = Number($("patrol-dwell").value);
  if ($("patrol-every").value) body.every_min = Number($("patrol-every").value);
  try {
    await call("POST", "/patrols", body);
    for (const id of ["patrol-name", "patrol-stops", "patrol-dwell", "patrol-every", "patrol-at"]) $(id).value = "";
    loadPatrols();
  } catch (e) { showError("patrol-error", e); }
}

async function runPatrol(name) {
  showError("patrol-error", null);
  try { await call("POST", `/patrols/${enc(name)}/run`); } catch (e) { showError("patrol-error", e); }
  loadPatrols();
}

async function deletePatrol(name) {
  showError("patrol-error", null);
  try { await call("DELETE", `/patrols/${enc(name)}`); } catch (e) { showError("patrol-error", e); }
  loadPatrols();
}

async function loadPatrolShots(name) {
  try {
    const v = await call("GET", `/patrols/${enc(name)}/snapshots`);
    page.patrolShown = name;
    $("patrol-shots-box").hidden = false;
    $("patrol-shots-title").textContent = `Snapshots of ${name}`;
    $("patrol-shots").replaceChildren(...(v.snapshots.length ? v.snapshots.map((sn) =>
      h("a", { class: "card", href: withToken(sn.url), target: "_blank", rel: "noopener", dataset: { shot: String(sn.id) },
        "aria-label": `${name} run ${sn.run}, stop ${sn.stop + 1}: ${sn.instruction}, full size` },
        h("img", { src: withToken(sn.url), alt: "", loading: "lazy" }),
        h("span", { class: "ins" }, sn.instruction),
        h("span", { class: "meta" }, `run ${sn.run} · ${new Date(sn.taken_at * 1000).toLocaleTimeString()}`)))
      : [h("p", { class: "muted" }, "No snapshots yet.")]));
  } catch (e) { showError("patrol-error", e); }
}

// ---------------------------------------------------------------- events feed

/** What an event says, in the daemon's own fields; null for the ones the feed leaves out
 * (state that other panels show as it changes). */
function describe(e) {
  const f = (x, d = 2) => num(x, d);
  switch (e.type) {
    case "watch_fired": return `watch ${e.id} fired (${e.fires}×): ${e.condition} — score ${f(e.score, 3)} ≥ ${f(e.threshold, 3)}`;
    case "watch_created": return `watch ${e.id} started: ${e.condition} (at ${e.instruction})`;
    case "watch_ended": return `watch ${e.id} ended: ${e.reason}`;
    case "room_changed": return `room looks like ${e.trial || "none of the trained states"}` +
      (e.previous ? ` (was ${e.previous})` : "") + `: ${e.reason}`;
    case "room_novel": return `room noticed as new: familiarity ${f(e.familiarity)} above ${f(e.threshold)} for ${Math.round(e.for_s)} s` +
      (e.best_trained ? ` (best trained: ${e.best_trained}, ${f(e.best_trained_nll)})` : "");
    case "retrain_started": return `retraining started (job ${e.job}, ${e.model}): ${e.reason}`;
    case "model_promoted": return `retrained model ${e.model} promoted, replacing ${e.replaced}`;
    case "candidate_rejected": return `retrained candidate ${e.model} rejected: ${e.reasons.join("; ")}`;
    case "operation_refused": return `${e.operation} from ${e.via} refused: ${e.message} (${e.code})` + (e.hint ? ` — ${e.hint}` : "");
    case "privacy_changed": return `privacy mode ${e.on ? "on" : "off"}`;
    case "privacy_store_failed": return `privacy mode ${e.on ? "on" : "off"}, not stored: ${e.message}`;
    case "patrol_created": return `patrol ${e.name} made (${e.stops} stops)`;
    case "patrol_deleted": return `patrol ${e.name} deleted`;
    case "patrol_started": return `patrol ${e.name} run ${e.run} started (${e.reason})`;
    case "patrol_paused": return `patrol ${e.name} run ${e.run} paused: ${e.reason}`;
    case "patrol_finished": return `patrol ${e.name} run ${e.run}: ${e.result}`;
    case "preset_saved": return `preset ${e.name} saved` + (e.replaced ? " (replacing the old one)" : "");
    case "preset_renamed": return `preset ${e.from} renamed ${e.to}`;
    case "preset_deleted": return `preset ${e.name} deleted`;
    case "memory_answered": return `memory (${e.via}): ${e.text}`;
    case "memory_forgotten": return `memory: forgot ${e.forgotten} frame${e.forgotten === 1 ? "" : "s"}`;
    case "look_failed": return `look ${e.id} failed: ${e.message} (${e.code})`;
    case "search_started": return `look ${e.id} missed: searching ${e.views} views` + (e.from_memory ? ` (${e.from_memory} where last seen)` : "") + ` for “${e.instruction}”`;
    case "search_view": return `look ${e.id} search: view ${e.n} of ${e.of}` + (e.found ? " shows it" : "");
    case "search_found": return `look ${e.id} search: found at view ${e.n} of ${e.of} (confidence ${f(e.confidence)}, ${f(e.seconds, 1)} s)`;
    case "search_not_found": return `look ${e.id} search: not found after ${e.views} of ${e.of} views (${e.reason})`;
    case "model_activated": return `model ${e.model} active`;
    case "training_done": return `trained ${e.model}, final loss ${f(e.final_loss, 4)}`;
    case "training_failed": return `training ${e.model} failed: ${e.message}`;
    case "arm_offline": return `arm offline: ${e.detail}`;
    case "arm_online": return "arm online";
    case "camera_offline": return `camera offline: ${e.detail}`;
    case "camera_online": return "camera online";
    case "quarantined": return `moved aside: ${e.entry}`;
    case "chat_command": return `${e.platform} ${e.user}: ${e.command}${e.instruction ? ` “${e.instruction}”` : ""}`;
    default: return null;
  }
}

const FEED_MAX = 60;
function feed(e) {
  const text = describe(e);
  if (!text) return;
  const bad = ["operation_refused", "look_failed", "candidate_rejected", "training_failed", "arm_offline", "camera_offline", "privacy_store_failed"].includes(e.type);
  const li = h("li", { dataset: { type: e.type }, class: bad ? "bad" : "" },
    h("time", {}, new Date().toLocaleTimeString()), " ", text);
  if (e.type === "watch_fired" && e.snapshot_url) {
    li.append(h("a", { href: withToken(e.snapshot_url), target: "_blank", rel: "noopener", class: "thumb", "aria-label": `the frame of watch ${e.id}'s firing` },
      h("img", { src: fresh(e.snapshot_url, e.fires), alt: "" })));
  }
  const ol = $("events");
  ol.prepend(li);
  while (ol.children.length > FEED_MAX) ol.lastChild.remove();
  $("events-empty").hidden = true;
}

// ---------------------------------------------------------------- moving in the picture

/** The camera's horizontal field of view when the daemon does not know it (a real camera
 * without `camera.hfov_deg`): a common webcam's. */
const DEFAULT_HFOV_DEG = 60;

/** The turn that brings a point of the picture to its centre, for a pinhole camera of
 * horizontal field of view `hfovDeg`: (px, py) in the image's pixels of a W×H frame.
 * The daemon turns about the camera's up axis first, then about its right axis
 * (`kinematics::turned_view`), so the pitch is atan(−y) and the yaw atan(x / √(1 + y²)). */
function turnTowards(px, py, W, H, hfovDeg) {
  const f = W / 2 / Math.tan((hfovDeg * Math.PI) / 360);
  const x = (px - W / 2) / f, y = (py - H / 2) / f;
  const deg = (r) => (r * 180) / Math.PI;
  return { right_deg: deg(Math.atan(x / Math.sqrt(1 + y * y))), up_deg: deg(Math.atan(-y)) };
}

/** A click (tap) on the picture: turns the view so that the point comes to the centre. */
async function centreOn(ev) {
  const img = $("live");
  const r = img.getBoundingClientRect();
  const W = img.naturalWidth || 1, H = img.naturalHeight || 1;
  // The picture is contained in its box (object-fit: contain).
  const scale = Math.min(r.width / W, r.height / H);
  const x0 = r.left + (r.width - W * scale) / 2, y0 = r.top + (r.height - H * scale) / 2;
  const px = (ev.clientX - x0) / scale, py = (ev.clientY - y0) / scale;
  if (px < 0 || py < 0 || px > W || py > H) return;
  const hfov = (page.state && page.state.camera && page.state.camera.hfov_deg) || DEFAULT_HFOV_DEG;
  const t = turnTowards(px, py, W, H, hfov);
  if (Math.hypot(t.right_deg, t.up_deg) < 0.5) {
    $("move-msg").textContent = "that point is the centre already";
    return;
  }
  const side = (v, pos, neg) => `${Math.abs(v).toFixed(1)}° ${v < 0 ? neg : pos}`;
  $("move-msg").textContent = `towards the point: ${side(t.right_deg, "right", "left")}, ${side(t.up_deg, "up", "down")}`;
  const turn = { right_deg: Math.round(t.right_deg * 10) / 10, up_deg: Math.round(t.up_deg * 10) / 10 };
  await ask("the point tapped", { keepBox: true, turn });
}

function turn(dir) {
  return ask(dir, { keepBox: true });
}

function toggleFullscreen() {
  const box = $("live-box");
  if (document.fullscreenElement) document.exitFullscreen().catch(() => {});
  else if (box.requestFullscreen) box.requestFullscreen().catch((e) => { $("move-msg").textContent = `fullscreen: ${e.message}`; });
}

function shortcuts(ev) {
  if (ev.defaultPrevented || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const t = ev.target;
  const typing = t && (t.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(t.tagName));
  if (typing || document.querySelector("dialog[open]")) return;
  const k = ev.key;
  if (k === "s" || k === "S" || k === "Escape") { ev.preventDefault(); stop(); }
  else if (k === "ArrowLeft") { ev.preventDefault(); turn("left"); }
  else if (k === "ArrowRight") { ev.preventDefault(); turn("right"); }
  else if (k === "ArrowUp") { ev.preventDefault(); turn("up"); }
  else if (k === "ArrowDown") { ev.preventDefault(); turn("down"); }
  else if (k === "f" || k === "F") { ev.preventDefault(); toggleFullscreen(); }
  else if (k === "/") { ev.preventDefault(); $("instruction").focus(); }
}

// ---------------------------------------------------------------- looks

let oldest = null;

function card(l) {
  const when = new Date(l.time * 1000);
  const open = () => {
    $("viewer-img").src = withToken(l.snapshot_url);
    $("viewer-caption").textContent = `${l.instruction} · ${when.toLocaleString()} · joints ${l.joints.commanded.map((x) => deg(x)).join(" ")}` +
      ` · score ${num(l.score)} ± ${num(l.sigma)} · ${l.found ? "seen" : "not seen"} (confidence ${num(l.confidence, 2)})`;
    $("viewer").showModal();
  };
  return h("button", { type: "button", class: "card" + (l.found ? "" : " missed"), dataset: { look: String(l.id) }, onclick: open,
    "aria-label": `look ${l.id}: ${l.instruction}, open full size` },
    h("img", { src: withToken(l.snapshot_url), alt: "", loading: "lazy" }),
    h("span", { class: "ins" }, l.instruction),
    l.found ? null : h("span", { class: "miss" }, "not seen"),
    h("span", { class: "meta" }, when.toLocaleTimeString()),
    h("span", { class: "meta" }, l.joints.commanded.map((x) => Math.round(x)).join(" ") + "°"));
}

async function loadLooks(more = false) {
  try {
    const q = more && oldest ? `?limit=12&before=${oldest}` : "?limit=12";
    const v = await call("GET", "/looks" + q);
    const cards = v.looks.map(card);
    if (!page.lastLook && v.looks.length) {
      const l = v.looks[0];
      setOverlay({ instruction: l.instruction, score: l.score, sigma: l.sigma, found: l.found, joints: l.joints.commanded });
    }
    if (more) $("gallery").append(...cards); else $("gallery").replaceChildren(...cards);
    oldest = more ? (v.next_before ?? oldest) : v.next_before;
    $("gallery-more").hidden = v.next_before === null || v.next_before === undefined;
    $("gallery-empty").hidden = $("gallery").children.length > 0;
  } catch { /* banner or login */ }
}

// ---------------------------------------------------------------- teach

function parseLabels(text) {
  const labels = {};
  for (const part of text.split(",").map((s) => s.trim()).filter(Boolean)) {
    const [k, ...rest] = part.split("=");
    labels[k.trim()] = rest.join("=").trim();
  }
  return labels;
}

async function recordTrial(ev) {
  ev.preventDefault();
  showError("teach-error", null);
  const body = { name: $("trial-name").value.trim(), labels: parseLabels($("trial-labels").value), seconds: Number($("trial-seconds").value) };
  try {
    const r = await call("POST", "/trials", body);
    page.jobs.trial = r.job;
    $("trial-progress").hidden = false;
    $("trial-progress").value = 0;
    $("trial-status").textContent = `recording ${body.name}…`;
    followJob(r.job).then((res) => {
      if (res && res.stopped_early) $("trial-status").textContent = `${body.name}: stopped early, ${res.samples} samples kept`;
    }).catch((e) => showError("teach-error", e));
  } catch (e) { showError("teach-error", e); }
}

async function train(ev) {
  ev.preventDefault();
  showError("teach-error", null);
  const body = { name: $("train-name").value.trim() };
  const epochs = $("train-epochs").value;
  if (epochs) body.epochs = Number(epochs);
  try {
    const r = await call("POST", "/train", body);
    page.jobs.train = r.job;
    page.trainStart = Date.now();
    $("train-cancel").hidden = false;
    $("train-progress").hidden = false;
    $("train-progress").value = 0;
    $("train-status").textContent = `training ${body.name}…`;
    followJob(r.job).catch((e) => showError("teach-error", e));
  } catch (e) { showError("teach-error", e); }
}

function trainEnded() {
  page.jobs.train = null;
  $("train-cancel").hidden = true;
}

/** Cancels a job through the API (a training run, a trial). */
async function cancelJob(id) {
  showError("teach-error", null);
  if (!id) return;
  try { await call("POST", `/jobs/${id}/cancel`); } catch (e) { showError("teach-error", e); }
}

// ---------------------------------------------------------------- login

let loggedIn = null;

function askToken(message) {
  const d = $("login");
  const err = $("login-error");
  err.hidden = !message;
  err.textContent = message || "";
  if (!d.open) d.showModal();
  $("login-token").focus();
}

async function onLogin(ev) {
  ev.preventDefault();
  const t = $("login-token").value;
  try {
    const a = await checkToken(t);
    if (!a.authorized) { askToken("the daemon did not accept that token"); return; }
    setToken(t);
    page.authorized = true;
    $("login").close();
    $("login-token").value = "";
    $("logout").hidden = false;
    if (loggedIn) loggedIn();
    else { startStream(); page.socket.restart(); refreshAll(); }
  } catch (e) {
    askToken(e.message);
  }
}

/** Resolves once the page may call the API: at once without a token, else after login. */
async function authorize() {
  for (;;) {
    try {
      const a = await checkToken(getToken());
      if (a.token_required) $("logout").hidden = !getToken();
      if (a.authorized) { page.authorized = true; return; }
      askToken("");
    } catch (e) {
      if (e.code === "unreachable") { await new Promise((r) => setTimeout(r, 2000)); continue; }
      setToken("");
      askToken(e.message);
    }
    return new Promise((resolve) => { loggedIn = () => { loggedIn = null; resolve(); }; });
  }
}

// ---------------------------------------------------------------- start

function wire() {
  $("ask").addEventListener("submit", (ev) => { ev.preventDefault(); ask($("instruction").value); });
  $("ask-privacy-off").addEventListener("click", () => setPrivacy(false));
  $("privacy-toggle").addEventListener("click", () => setPrivacy(!(page.privacy && page.privacy.on)));
  $("preset-form").addEventListener("submit", savePreset);
  $("memory-form").addEventListener("submit", searchMemory);
  $("memory-forget-form").addEventListener("submit", forgetMemory);
  $("memory-forget-age").addEventListener("change", () => { delete $("memory-forget").dataset.sure; $("memory-forget").textContent = "Forget"; });
  $("watch-form").addEventListener("submit", addWatch);
  $("patrol-form").addEventListener("submit", addPatrol);
  for (const d of ["left", "right", "up", "down"]) $("turn-" + d).addEventListener("click", () => turn(d));
  $("fullscreen").addEventListener("click", toggleFullscreen);
  document.addEventListener("fullscreenchange", () => $("fullscreen").setAttribute("aria-pressed", document.fullscreenElement ? "true" : "false"));
  $("live").addEventListener("click", centreOn);
  document.addEventListener("keydown", shortcuts);
  setInterval(checkStale, 1000);
  $("snapshot").addEventListener("click", takeSnapshot);
  $("home").addEventListener("click", () => page.limits && pose(page.limits.map((r) => clamp(0, r))));
  $("stop").addEventListener("click", stop);
  $("pb-reset").addEventListener("click", resetPb);
  $("retrain-now").addEventListener("click", retrainNow);
  $("live-keep").addEventListener("change", (ev) => setLive(ev.target.checked));
  $("gallery-more").addEventListener("click", () => loadLooks(true));
  $("trial-form").addEventListener("submit", recordTrial);
  $("trial-stop").addEventListener("click", () => (page.jobs.trial ? cancelJob(page.jobs.trial) : stop()));
  $("train-cancel").addEventListener("click", () => cancelJob(page.jobs.train));
  $("train-form").addEventListener("submit", train);
  $("login-form").addEventListener("submit", onLogin);
  // The login cannot be dismissed: without the token the page can do nothing.
  // (closedby="none" keeps Esc from closing it; a browser that closes it anyway gets it back.)
  $("login").addEventListener("cancel", (ev) => ev.preventDefault());
  $("login").addEventListener("close", () => { if (!page.authorized) setTimeout(() => askToken($("login-error").textContent), 0); });
  $("logout").addEventListener("click", () => { setToken(""); location.reload(); });
  $("live").addEventListener("error", () => setTimeout(startStream, 2000));
  window.addEventListener("resize", drawPb);
  showHistory();
  setupVoice();
}

async function main() {
  wire();
  await authorize();
  setBadge("st-daemon", "daemon online", "ok");
  startStream();
  page.socket = openSocket(onMessage, (open) => {
    $("st-daemon").dataset.socket = open ? "open" : "closed";
    if (!open) probe();
  });
  refreshAll();
}

main();
