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
  for (const c of children.flat()) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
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
};

// ---------------------------------------------------------------- status and reconnect

let healthTimer = null;

link.addEventListener("unreachable", () => {
  $("banner").hidden = false;
  setBadge("st-daemon", "daemon unreachable", "bad");
  if (!healthTimer) healthTimer = setInterval(probe, 2000);
});
link.addEventListener("reachable", () => {
  $("banner").hidden = true;
  setBadge("st-daemon", "daemon online", "ok");
  clearInterval(healthTimer);
  healthTimer = null;
  // Back: the stream and the socket start again, and everything is read anew.
  startStream();
  if (page.socket && !page.socket.open) page.socket.restart();
  refreshAll();
});
link.addEventListener("unauthorized", (ev) => askToken(ev.detail.message));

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
  page.state = s;
  const arm = s.arm, cam = s.camera, brain = s.brain, mo = s.motion;
  setBadge("st-arm", arm.status.online ? "arm online" + (arm.moving ? ", moving" : "") : "arm offline",
    arm.status.online ? "ok" : "bad");
  $("st-arm").title = arm.status.detail || arm.name;
  setBadge("st-camera", cam.status.online ? "camera online" : "camera offline", cam.status.online ? "ok" : "bad");
  $("st-camera").title = cam.status.detail || cam.name;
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
}

const sameVec = (a, b) => Array.isArray(a) && Array.isArray(b) && a.length === b.length && a.every((x, i) => x === b[i]);

function onMessage(m) {
  if (m.type === "state") showState(m.state);
  else if (m.type === "event") onEvent(m.event);
  else if (m.type === "lagged") refreshAll();
}

function onEvent(e) {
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
      break;
    case "look_done":
      setTimeout(loadLive, 1000);
      setOverlay({ instruction: page.instructions.get(e.id) || `look ${e.id}`, score: e.score, sigma: e.sigma, found: e.found });
      $("ask-status").textContent = "";
      loadLooks();
      break;
    case "look_failed":
      $("ask-status").textContent = `look ${e.id} failed: ${e.message} (${e.code})`;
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
    case "arm_offline": case "arm_online": case "camera_offline": case "camera_online":
      break;
    default:
      break;
  }
}

function refreshAll() {
  loadHealth();
  loadPb();
  loadModels();
  loadLive();
  loadLooks();
  loadVocabulary();
}

// ---------------------------------------------------------------- live view

function startStream() {
  const img = $("live");
  img.src = withToken("/api/v1/stream.mjpg?t=" + Date.now());
}

function setOverlay(look) {
  page.lastLook = look;
  $("overlay").hidden = false;
  $("ov-instruction").textContent = look.instruction + (look.found === false ? " (not seen)" : "");
  $("ov-score").textContent = look.action ? look.action : `score ${num(look.score)} · σ ${num(look.sigma)}`;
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

async function ask(instruction) {
  instruction = instruction.trim();
  $("instruction").value = instruction;
  showError("ask-error", null);
  if (!instruction) {
    showError("ask-error", new Error("say what to look at, e.g. “find the mug”"));
    return;
  }
  $("ask-status").textContent = `looking: ${instruction}`;
  const started = performance.now();
  try {
    let v = await call("POST", "/look", { instruction });
    if (v.status_url) v = await followJob(v.job, (j) => { $("ask-status").textContent = j.detail; });
    remember(instruction);
    showResult(v, performance.now() - started);
    loadLooks();
  } catch (e) {
    showError("ask-error", e);
  } finally {
    $("ask-status").textContent = "";
  }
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
    setOverlay({ instruction: v.instruction, action: v.action });
    return;
  }
  const n = v.attempts.length;
  $("r-found").textContent = (v.found ? "yes" : "not sure") + ` (confidence ${num(v.confidence, 2)}, ${n} view${n > 1 ? "s" : ""})`;
  $("r-score").textContent = `${num(v.predicted.score)} ± ${num(v.predicted.sigma)}`;
  setOverlay({ instruction: v.instruction, score: v.predicted.score, sigma: v.predicted.sigma, found: v.found });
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
    $("arm-msg").textContent = (r.ended_exploration ? "stopped (an exploration or trial was ended)" : "stopped") + ` at ${at}`;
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
    const last = r.last ? `last retraining: ${r.last.promoted ? "promoted" : "rejected"}` : "no retraining yet";
    $("retrain").textContent = !r.enabled ? "Retraining is off."
      : r.running ? "Retraining a candidate…"
      : `${last}; ${r.new_samples} of ${r.min_new_samples} new samples${r.waiting_for ? ` (waiting: ${r.waiting_for})` : ""}`;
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

async function resetPb() {
  showError("model-error", null);
  try { await call("POST", "/pb/reset", {}); loadPb(); } catch (e) { showError("model-error", e); }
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
      setOverlay({ instruction: l.instruction, score: l.score, sigma: l.sigma, found: l.found });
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
      if (a.authorized) return;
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
  $("snapshot").addEventListener("click", takeSnapshot);
  $("home").addEventListener("click", () => page.limits && pose(page.limits.map((r) => clamp(0, r))));
  $("stop").addEventListener("click", stop);
  $("pb-reset").addEventListener("click", resetPb);
  $("live-keep").addEventListener("change", (ev) => setLive(ev.target.checked));
  $("gallery-more").addEventListener("click", () => loadLooks(true));
  $("trial-form").addEventListener("submit", recordTrial);
  $("trial-stop").addEventListener("click", () => (page.jobs.trial ? cancelJob(page.jobs.trial) : stop()));
  $("train-cancel").addEventListener("click", () => cancelJob(page.jobs.train));
  $("train-form").addEventListener("submit", train);
  $("login-form").addEventListener("submit", onLogin);
  // The login cannot be dismissed: without the token the page can do nothing.
  $("login").addEventListener("cancel", (ev) => ev.preventDefault());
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
