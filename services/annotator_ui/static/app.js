// AirInteraction base station page: plain JS, no build step.
//
// The queue is the base's pending scenes (highest score first, ties oldest first). The scene on
// screen stays until it is judged or skipped, even when a better one arrives, so a key press
// always applies to the scene the operator is looking at. Keys: N not interesting, I drawing
// mode (drag boxes, type labels, Enter submits, Backspace/Ctrl+Z removes the last box, Esc
// leaves), S skip. Live updates come from the WebSocket /ws.
"use strict";

const $ = (id) => document.getElementById(id);
const el = {
  body: document.body, frame: $("frame"), img: $("scene-img"), overlay: $("overlay"), empty: $("empty"),
  stage: $("stage"), label: $("label"), classes: $("classes"), boxList: $("box-list"), toast: $("toast"),
  metaScene: $("meta-scene"), metaScore: $("meta-score"), metaTime: $("meta-time"), metaWaiting: $("meta-waiting"),
  live: $("live"), robotsBar: $("robots-bar"), trainerBar: $("trainer-bar"), robots: $("robots"),
  trainer: $("trainer"), base: $("base"), links: $("links"),
};

const state = {
  pending: [],           // SceneOut of every pending scene we know
  skipped: [],           // scene ids skipped for now, in skip order (they go to the back)
  decided: new Set(),    // scene ids judged (here or in another browser)
  current: null,         // the scene on screen
  mode: "view",          // view | draw
  boxes: [],             // operator boxes of the current scene: {box: [x1, y1, x2, y2] image px, label}
  drag: null,            // box being dragged, image px
  busy: false,           // a verdict request is in flight
  attempt: null,         // {sceneId, verdict, id}: a retry reuses the id (idempotent)
  links: [],             // LinkOut of every configured link emulator (GET /api/links)
};

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------
function newId() {
  if (window.crypto && crypto.randomUUID) return crypto.randomUUID();
  return Array.from({length: 32}, () => Math.floor(Math.random() * 16).toString(16)).join("");
}

function ago(seconds) {
  if (seconds === null || seconds === undefined) return "never";
  if (seconds < 1.5) return "just now";
  if (seconds < 90) return `${Math.round(seconds)} s ago`;
  if (seconds < 5400) return `${Math.round(seconds / 60)} min ago`;
  return `${Math.round(seconds / 3600)} h ago`;
}

function h(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v; else if (k === "text") node.textContent = v; else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

let toastTimer = null;
function toast(message, kind = "ok") {
  el.toast.textContent = message;
  el.toast.className = kind;
  el.toast.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { el.toast.hidden = true; }, kind === "err" ? 6000 : 2500);
}

async function api(path, options = {}) {
  const response = await fetch(path, {headers: {"Content-Type": "application/json"}, ...options});
  let body = null;
  try { body = await response.json(); } catch (_) { /* empty body */ }
  if (!response.ok) {
    const detail = body && body.detail;
    const text = Array.isArray(detail)
      ? detail.map((d) => `${(d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ")
      : (detail || response.statusText);
    const error = new Error(text);
    error.status = response.status;
    throw error;
  }
  return body;
}

// ---------------------------------------------------------------------------------------------
// The queue
// ---------------------------------------------------------------------------------------------
function queue() {
  const skippedAt = new Map(state.skipped.map((id, i) => [id, i]));
  return state.pending.slice().sort((a, b) => {
    const sa = skippedAt.has(a.id), sb = skippedAt.has(b.id);
    if (sa !== sb) return sa ? 1 : -1;
    if (sa) return skippedAt.get(a.id) - skippedAt.get(b.id);
    return b.score - a.score || a.stamp - b.stamp || a.id - b.id;
  });
}

function addScene(scene) {
  if (scene.status !== "pending" || state.decided.has(scene.id)) return;
  if (state.pending.some((s) => s.id === scene.id)) return;
  state.pending.push(scene);
}

function markDecided(sceneId) {
  state.decided.add(sceneId);
  state.pending = state.pending.filter((s) => s.id !== sceneId);
  state.skipped = state.skipped.filter((id) => id !== sceneId);
  if (state.current && state.current.id === sceneId) {
    if (state.mode === "draw") leaveDrawing(false);
    state.current = null;
  }
}

async function loadPending() {
  const page = await api("/api/scenes?status=pending&limit=1000");
  const known = new Map(state.pending.map((s) => [s.id, s]));
  state.pending = [];
  for (const s of page.scenes) addScene(known.get(s.id) || s);
  if (state.current && !state.pending.some((s) => s.id === state.current.id)) state.current = null;
  render();
}

async function loadClasses() {
  const classes = await api("/api/classes");
  el.classes.replaceChildren(...classes.map((c) => h("option", {value: c.name})));
}

// ---------------------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------------------
function render() {
  if (!state.current) {
    state.current = queue()[0] || null;
    state.boxes = [];
  }
  const s = state.current;
  el.metaWaiting.textContent = `${state.pending.length} waiting`;
  el.frame.hidden = !s;
  el.empty.hidden = !!s;
  if (!s) {
    el.frame.removeAttribute("data-scene-id");
    el.metaScene.textContent = "—";
    el.metaScore.textContent = el.metaTime.textContent = "";
    renderBoxes();
    return;
  }
  if (el.frame.dataset.sceneId !== String(s.id)) {
    el.frame.dataset.sceneId = String(s.id);
    el.frame.dataset.robot = s.robot;
    el.frame.dataset.seq = String(s.seq);
    el.img.src = s.image_url;
  }
  el.metaScene.textContent = `${s.robot} · scene ${s.seq}`;
  el.metaScore.textContent = `score ${s.score.toFixed(3)}` + (s.source !== "memory" ? ` · ${s.source}` : "");
  el.metaTime.textContent = new Date(s.stamp * 1000).toLocaleTimeString() + ` (${ago(Date.now() / 1000 - s.stamp)})`;
  fit();
  renderBoxes();
}

function fit() {
  const s = state.current;
  if (!s) return;
  const r = el.stage.getBoundingClientRect();
  const scale = Math.max(0.05, Math.min((r.width - 4) / s.width, (r.height - 4) / s.height));
  el.frame.style.width = `${Math.floor(s.width * scale)}px`;
  el.frame.style.height = `${Math.floor(s.height * scale)}px`;
}

function boxNode(box, cls, caption) {
  const s = state.current;
  const [x1, y1, x2, y2] = box;
  const node = h("div", {class: `box ${cls}`});
  node.style.left = `${(100 * x1) / s.width}%`;
  node.style.top = `${(100 * y1) / s.height}%`;
  node.style.width = `${(100 * (x2 - x1)) / s.width}%`;
  node.style.height = `${(100 * (y2 - y1)) / s.height}%`;
  if (caption) node.append(h("span", {class: "caption", text: caption}));
  return node;
}

function renderBoxes() {
  const s = state.current;
  const nodes = [];
  const typed = el.label.value.trim();
  const next = state.boxes.findIndex((b) => !b.label);   // the box the label field is for
  if (s) {
    for (const b of s.boxes) nodes.push(boxNode(b.box, "detector", `${b.label} ${Math.round(100 * b.score)}%`));
    state.boxes.forEach((b, i) => {
      if (b.label) nodes.push(boxNode(b.box, "mine", `${i + 1} ${b.label}`));
      else if (i === next && typed) nodes.push(boxNode(b.box, "mine typing", `${i + 1} ${typed}…`));
      else nodes.push(boxNode(b.box, "mine unlabeled", `${i + 1} label?`));
    });
    if (state.drag) nodes.push(boxNode(normalized(state.drag), "mine dragging", ""));
  }
  el.overlay.replaceChildren(...nodes);
  el.boxList.replaceChildren(...state.boxes.map((b, i) => {
    const pendingText = i === next && typed ? `${typed}…` : "no label yet";
    return h("li", {class: b.label ? "" : (i === next && typed ? "typing" : "missing")}, `${b.label || pendingText} `,
             h("span", {class: "muted", text: `[${b.box.map(Math.round).join(", ")}] px`}));
  }));
  if (!state.boxes.length) el.boxList.append(h("li", {class: "muted", text: "drag on the image to draw a box"}));
}

// ---------------------------------------------------------------------------------------------
// Drawing (boxes are kept in the image's own pixels)
// ---------------------------------------------------------------------------------------------
function toImage(ev) {
  const s = state.current;
  const r = el.img.getBoundingClientRect();
  const x = ((ev.clientX - r.left) * s.width) / r.width;
  const y = ((ev.clientY - r.top) * s.height) / r.height;
  return [Math.min(Math.max(x, 0), s.width), Math.min(Math.max(y, 0), s.height)];
}

function normalized(d) {
  const round = (v) => Math.round(v * 10) / 10;
  return [round(Math.min(d.x0, d.x1)), round(Math.min(d.y0, d.y1)), round(Math.max(d.x0, d.x1)), round(Math.max(d.y0, d.y1))];
}

function applyTypedLabel() {
  const text = el.label.value.trim();
  const target = state.boxes.find((b) => !b.label);
  if (text && target) {
    target.label = text;
    el.label.value = "";
  }
  return {text, target};
}

el.overlay.addEventListener("pointerdown", (ev) => {
  if (state.mode !== "draw" || ev.button !== 0 || !state.current) return;
  ev.preventDefault();
  el.overlay.setPointerCapture(ev.pointerId);
  const [x, y] = toImage(ev);
  state.drag = {x0: x, y0: y, x1: x, y1: y};
  renderBoxes();
});

el.overlay.addEventListener("pointermove", (ev) => {
  if (!state.drag) return;
  [state.drag.x1, state.drag.y1] = toImage(ev);
  renderBoxes();
});

el.overlay.addEventListener("pointerup", (ev) => {
  if (!state.drag) return;
  [state.drag.x1, state.drag.y1] = toImage(ev);
  const box = normalized(state.drag);
  state.drag = null;
  const shown = el.img.getBoundingClientRect().width / state.current.width;  // screen px per image px
  if ((box[2] - box[0]) * shown >= 3 && (box[3] - box[1]) * shown >= 3) {
    applyTypedLabel();                       // a label typed for the previous box belongs to it
    state.boxes.push({box, label: null});
    el.label.focus();
  }
  renderBoxes();
});

function undoBox() {
  if (!state.boxes.length) return;
  state.boxes.pop();
  renderBoxes();
}

function enterDrawing() {
  if (!state.current || state.busy) return;
  state.mode = "draw";
  state.boxes = [];
  el.body.dataset.mode = "draw";
  el.label.value = "";
  renderBoxes();
}

function leaveDrawing(refocus = true) {
  state.mode = "view";
  state.boxes = [];
  state.drag = null;
  el.body.dataset.mode = "view";
  el.label.value = "";
  if (refocus) el.label.blur();
  renderBoxes();
}

// ---------------------------------------------------------------------------------------------
// Verdicts
// ---------------------------------------------------------------------------------------------
async function sendVerdict(verdict, boxes) {
  const s = state.current;
  if (!s || state.busy) return null;
  if (!state.attempt || state.attempt.sceneId !== s.id || state.attempt.verdict !== verdict) {
    state.attempt = {sceneId: s.id, verdict, id: newId()};
  }
  state.busy = true;
  try {
    const result = await api(`/api/scenes/${s.id}/verdict`, {
      method: "POST", body: JSON.stringify({verdict, boxes, id: state.attempt.id}),
    });
    state.attempt = null;
    return result;
  } catch (e) {
    if (e.status === 409) {            // judged meanwhile elsewhere: move on
      toast(`${s.robot}/${s.seq}: ${e.message}`, "err");
      markDecided(s.id);
      render();
    } else {
      toast(`Not stored: ${e.message}`, "err");
    }
    return null;
  } finally {
    state.busy = false;
  }
}

async function judgeUninteresting() {
  const s = state.current;
  const result = await sendVerdict("uninteresting", []);
  if (!result) return;
  toast(`${s.robot}/${s.seq}: not interesting` + (result.published ? " → sent to the robot" : " (stored; sent when the bus is back)"));
  markDecided(s.id);
  render();
}

async function submitInteresting() {
  const s = state.current;
  if (!s) return;
  const {text, target} = applyTypedLabel();
  if (text && !target) {
    toast(`Draw a box for "${text}" first (or clear the label field).`, "err");
    return;
  }
  const missing = state.boxes.findIndex((b) => !b.label);
  if (missing >= 0) {
    renderBoxes();
    toast(`Box ${missing + 1} has no label: type one, then Enter.`, "err");
    el.label.focus();
    return;
  }
  const boxes = state.boxes.map((b) => ({box: b.box, label: b.label}));
  const result = await sendVerdict("interesting", boxes);
  if (!result) { renderBoxes(); return; }
  toast(`${s.robot}/${s.seq}: interesting, ${boxes.length} box${boxes.length === 1 ? "" : "es"}` +
        (result.published ? " → sent to the trainer" : " (stored; sent when the bus is back)"));
  leaveDrawing();
  markDecided(s.id);
  render();
  loadClasses().catch(() => {});
}

function skip() {
  const s = state.current;
  if (!s) return;
  if (state.pending.length < 2) { toast("This is the only scene waiting."); return; }
  state.skipped = state.skipped.filter((id) => id !== s.id).concat([s.id]);
  state.current = null;
  render();
}

// ---------------------------------------------------------------------------------------------
// Keys and buttons
// ---------------------------------------------------------------------------------------------
document.addEventListener("keydown", (ev) => {
  if (ev.isComposing) return;
  if (ev.target.closest && ev.target.closest("#links")) return;  // the link panel's own inputs and buttons
  const typing = ev.target === el.label;
  const plain = !ev.ctrlKey && !ev.metaKey && !ev.altKey;
  if (state.mode === "view") {
    if (typing || !plain) return;
    const k = ev.key.toLowerCase();
    if (k === "n") { ev.preventDefault(); judgeUninteresting(); }
    else if (k === "i") { ev.preventDefault(); enterDrawing(); }
    else if (k === "s") { ev.preventDefault(); skip(); }
    return;
  }
  if (ev.key === "Escape") { ev.preventDefault(); leaveDrawing(); }
  else if (ev.key === "Enter") { ev.preventDefault(); submitInteresting(); }
  else if ((ev.ctrlKey || ev.metaKey) && ev.key.toLowerCase() === "z") { ev.preventDefault(); undoBox(); }
  else if (ev.key === "Backspace" && (!typing || el.label.value === "")) { ev.preventDefault(); undoBox(); }
  else if (!typing && plain && ev.key.length === 1) { el.label.focus(); }  // typing goes into the label
});

el.label.addEventListener("input", () => renderBoxes());
$("btn-n").addEventListener("click", () => judgeUninteresting());
$("btn-i").addEventListener("click", () => enterDrawing());
$("btn-s").addEventListener("click", () => skip());
$("btn-undo").addEventListener("click", () => undoBox());
$("btn-submit").addEventListener("click", () => submitInteresting());
$("btn-cancel").addEventListener("click", () => leaveDrawing());
new ResizeObserver(() => fit()).observe(el.stage);

// ---------------------------------------------------------------------------------------------
// Status panel
// ---------------------------------------------------------------------------------------------
function dot(on, title) { return h("span", {class: `dot ${on ? "on" : "off"}`, title}); }

function renderStatus(st) {
  el.robotsBar.replaceChildren(...st.robots.map((r) => h("span", {class: `chip ${r.online ? "" : "off"}`},
    dot(r.online, r.online ? "online" : "offline"), `${r.robot} · ${r.link} · ${r.pending} pending` +
      state.links.filter((l) => (l.robot === null || l.robot === r.robot) && l.state !== "up")
        .map((l) => ` · radio ${l.state}`).join(""))));
  if (!st.robots.length) el.robotsBar.append(h("span", {class: "chip off", text: "no robot yet"}));

  el.robots.replaceChildren(...st.robots.map((r) => h("div", {class: "robot"},
    h("div", {class: "robot-head"}, dot(r.online, ""), h("strong", {text: r.robot}),
      h("span", {class: `link ${r.link.replace(" ", "-")}`, text: r.link})),
    h("dl", {},
      h("dt", {text: "services"}), h("dd", {}, ...(r.services.length ? r.services.map((s) =>
        h("span", {class: "svc"}, dot(s.alive, ""), `${s.name}${r.fps[s.name] ? ` ${r.fps[s.name].toFixed(1)}/s` : ""}`))
        : [h("span", {class: "muted", text: "none"})])),
      h("dt", {text: "last heard"}), h("dd", {text: ago(r.last_seen_s)}),
      h("dt", {text: "pending here"}), h("dd", {text: String(r.pending)}),
      h("dt", {text: "outbox"}), h("dd", {text: r.outbox === null ? "—" : `${r.outbox} unacked`}),
      h("dt", {text: "verdicts"}), h("dd", {text: r.verdicts_unacked ? `${r.verdicts_unacked} not yet applied` : "all applied"}),
      h("dt", {text: "model"}), h("dd", {text: r.model_version === null ? "no detector head yet" : `head v${r.model_version}`}),
      h("dt", {text: "radio link"}), h("dd", {class: "robot-link", "data-robot": r.robot})))));
  if (!st.robots.length) el.robots.replaceChildren(h("p", {class: "muted", text: "No robot seen yet."}));
  renderRobotLinks();

  const t = st.trainer;
  if (!t) {
    el.trainer.replaceChildren(h("p", {class: "muted", text: "no trainer yet"}));
    el.trainerBar.textContent = "no trainer yet";
    el.trainerBar.className = "chip off";
  } else {
    const c = t.counters;
    const rows = [["state", c.state], ["iteration", c.iteration], ["loss", typeof c.loss === "number" ? c.loss.toFixed(4) : c.loss],
                  ["head", c.head_version !== undefined ? `v${c.head_version}` : undefined], ["pool images", c.pool_images],
                  ["annotations", c.annotations],
                  ["classes", c.classes && typeof c.classes === "object" ? Object.entries(c.classes).map(([k, v]) => `${k} ${v}`).join(", ") : undefined],
                  // each taught class's score threshold on the robots, calibrated on base photos (docs/detector.md)
                  ["thresholds", c.thresholds && typeof c.thresholds === "object" && Object.keys(c.thresholds).length
                    ? Object.entries(c.thresholds).map(([k, v]) => `${k} ${Number(v).toFixed(2)}`).join(", ") : undefined]]
      .filter(([, v]) => v !== undefined && v !== "");
    if (!rows.length) rows.push(...Object.entries(c).slice(0, 8).map(([k, v]) => [k, String(v)]));
    el.trainer.replaceChildren(h("div", {class: "robot-head"}, dot(t.alive, ""), h("strong", {text: t.alive ? "running" : "not running"}),
                                 h("span", {class: "muted", text: ago(t.age_s)})),
                               h("dl", {}, ...rows.flatMap(([k, v]) => [h("dt", {text: k}), h("dd", {text: String(v)})])));
    el.trainerBar.textContent = `trainer ${c.state || ""}` + (c.head_version !== undefined ? ` · head v${c.head_version}` : "");
    el.trainerBar.className = `chip ${t.alive ? "" : "off"}`;
  }

  const i = st.inbox;
  el.base.replaceChildren(h("dl", {},
    h("dt", {text: "inbox"}), h("dd", {}, dot(i.up, ""), i.up ? "storing" : (i.beat_age_s === null ? "never started" : `down (${ago(i.beat_age_s)})`)),
    h("dt", {text: "bus"}), h("dd", {}, dot(st.bus_connected, ""), st.bus_connected ? "connected" : "no router"),
    h("dt", {text: "stored"}), h("dd", {text: `${i.counters.scenes_stored ?? 0} scenes, ${i.counters.bad_messages ?? 0} rejected`}),
    h("dt", {text: "pending"}), h("dd", {text: String(st.pending_total)})));
}

// ---------------------------------------------------------------------------------------------
// Link panel: the link emulators' state and controls, through the UI's /api/links proxy
// ---------------------------------------------------------------------------------------------
const LINK_POLL_MS = 2000;

function linkSummary(l) {
  if (!l.reachable) return "control not reachable";
  const s = l.settings;
  const parts = [`loss ${s.loss_pct} %`, `delay ${s.delay_ms}±${s.jitter_ms} ms`,
                 s.rate_kbit ? `${s.rate_kbit} kbit/s` : "rate unlimited"];
  if (l.connections !== null) parts.push(`${l.connections} connection${l.connections === 1 ? "" : "s"}`);
  if (l.schedule && l.schedule.running) parts.push("schedule running");
  return parts.join(" · ");
}

function renderRobotLinks() {
  for (const dd of el.robots.querySelectorAll(".robot-link")) {
    const mine = state.links.filter((l) => l.robot === null || l.robot === dd.dataset.robot);
    dd.replaceChildren(...(mine.length ? mine.map((l) => h("span", {class: `link ${l.state}`, title: `${l.id}: ${linkSummary(l)}`,
                                                                text: mine.length > 1 ? `${l.id} ${l.state}` : l.state}))
                                       : [h("span", {class: "muted", text: "not emulated here"})]));
  }
}

async function setLink(id, changes) {
  try {
    const out = await api(`/api/links/${encodeURIComponent(id)}`, {method: "POST", body: JSON.stringify(changes)});
    state.links = state.links.map((l) => (l.id === out.id ? out : l));
    renderLinks();
    toast(`${id === "link" ? "link" : `link ${id}`}: ${out.state}`);
  } catch (e) {
    toast(`link ${id}: ${e.message}`, "err");
    loadLinks();
  }
}

function linkCard(l) {
  const s = l.settings || {loss_pct: 0, delay_ms: 0};
  const loss = h("input", {type: "number", min: "0", max: "100", step: "any", value: String(s.loss_pct),
                           class: "link-loss", "aria-label": `${l.id} loss in percent`});
  const delay = h("input", {type: "number", min: "0", max: "60000", step: "any", value: String(s.delay_ms),
                            class: "link-delay", "aria-label": `${l.id} one-way delay in ms`});
  const button = (text, cls, changes) => {
    const b = h("button", {class: cls, type: "button", text});
    b.addEventListener("click", () => setLink(l.id, typeof changes === "function" ? changes() : changes));
    return b;
  };
  return h("div", {class: "robot link-card", "data-link": l.id},
    h("div", {class: "robot-head"}, dot(l.state === "up" || l.state === "impaired", ""), h("strong", {text: l.id}),
      h("span", {class: `link link-state ${l.state}`, text: l.state})),
    h("p", {class: "muted link-summary", text: `${l.robot === null ? "every robot" : l.robot} · ${linkSummary(l)}`}),
    ...(l.error ? [h("p", {class: "link-error", text: l.error})] : []),
    h("div", {class: "link-buttons"},
      button("Down", "danger link-down", {up: false}), button("Up", "primary link-up", {up: true})),
    h("div", {class: "link-inputs"},
      h("label", {}, "loss %", loss), h("label", {}, "delay ms", delay),
      button("Apply", "link-apply", () => ({loss_pct: Number(loss.value), delay_ms: Number(delay.value)}))));
}

function renderLinks() {
  const typing = document.activeElement && document.activeElement.tagName === "INPUT" &&
                 el.links.contains(document.activeElement);
  if (!typing) {  // never replace an input the operator is typing in
    el.links.replaceChildren(...(state.links.length ? state.links.map(linkCard)
      : [h("p", {class: "muted", text: "No link control configured (ui.link_controls)."})]));
  }
  renderRobotLinks();
}

async function loadLinks() {
  try {
    state.links = await api("/api/links");
  } catch (e) {
    state.links = [];
  }
  renderLinks();
}

// ---------------------------------------------------------------------------------------------
// Live updates
// ---------------------------------------------------------------------------------------------
function setLive(on, text) {
  el.live.textContent = text;
  el.live.className = `chip ${on ? "live" : "off"}`;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => setLive(true, "live");
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "hello") loadPending().catch((e) => toast(`Cannot load the queue: ${e.message}`, "err"));
    else if (m.type === "scene") { addScene(m.scene); render(); }
    else if (m.type === "decided") { if (!state.decided.has(m.scene_id)) { markDecided(m.scene_id); render(); } }
    else if (m.type === "status") renderStatus(m.status);
  };
  ws.onclose = () => {
    setLive(false, "reconnecting…");
    setTimeout(connect, 1000);
  };
}

leaveDrawing(false);
loadClasses().catch(() => {});
loadLinks();
setInterval(loadLinks, LINK_POLL_MS);
connect();
