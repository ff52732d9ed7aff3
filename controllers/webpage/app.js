// facerig control page: plain JavaScript, no framework, no build step, nothing fetched from elsewhere.
// One WebSocket (/ws) carries the controls up and, down, the preview (binary: 4-byte little-endian header
// length, JSON header, JPEG) and state messages (JSON, ten a second).  The manifolds are images from
// /api/manifold/REGION; the token, where one is needed, travels as a SameSite=Strict cookie.
"use strict";

const page = {            // what tests and the fps campaign read (window.facerigPage)
  ready: false, connected: false, previewFrames: 0, previewFps: 0, previewSeq: -1,
  lastSet: {}, latents: {}, errors: 0, lastError: null,
};
window.facerigPage = page;

const $ = (sel, root = document) => root.querySelector(sel);
const el = (tag, attrs = {}, ...kids) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "text") e.textContent = v; else e.setAttribute(k, v);
  }
  for (const kid of kids) e.append(kid);
  return e;
};
const fmt = (x, d = 1) => (x === null || x === undefined || Number.isNaN(x)) ? "-" : Number(x).toFixed(d);

let info = null;          // /api/regions
let ws = null;
const panels = {};        // region -> panel state

// -- the WebSocket ----------------------------------------------------------------------------------------
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    page.connected = true;
    setConn(true);
    send({ type: "preview", on: wantPreview() });
  };
  ws.onclose = () => { page.connected = false; setConn(false); setTimeout(connect, 1000); };
  ws.onerror = () => {};
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onText(JSON.parse(ev.data)); else onFrame(ev.data);
  };
}

function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(msg)); return true; }
  return false;
}

function setConn(on) {
  const c = $("#conn");
  c.textContent = on ? "connected" : "disconnected (retrying)";
  c.className = "conn " + (on ? "on" : "off");
}

function flash(text) {
  const m = $("#message");
  m.textContent = text;
  clearTimeout(flash.timer);
  flash.timer = setTimeout(() => { m.textContent = ""; }, 6000);
}

function onText(msg) {
  if (msg.type === "state") onState(msg);
  else if (msg.type === "reply") {
    if (!msg.ok) { page.errors += 1; page.lastError = msg; flash(`refused: ${msg.error} (${msg.detail})`); }
    if (msg.learn) showLearn(msg.learn);
    if (msg.result) flash(`recording ${msg.result}`);
  }
}

// -- the preview ------------------------------------------------------------------------------------------
const preview = { busy: false, next: null, times: [] };

function onFrame(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const jpeg = new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" });
  setLatents(header.latents);
  if (preview.busy) { preview.next = [header, jpeg]; return; }   // decoding one: keep only the newest
  draw(header, jpeg);
}

function draw(header, jpeg) {
  preview.busy = true;
  createImageBitmap(jpeg).then((bmp) => {
    const c = $("#preview");
    if (c.width !== bmp.width || c.height !== bmp.height) { c.width = bmp.width; c.height = bmp.height; }
    c.getContext("2d").drawImage(bmp, 0, 0);
    bmp.close();
    page.previewFrames += 1;
    page.previewSeq = header.seq;
    const now = performance.now();
    preview.times.push(now);
    while (preview.times.length && now - preview.times[0] > 1000) preview.times.shift();
    page.previewFps = preview.times.length;
  }).catch(() => {}).finally(() => {
    preview.busy = false;
    if (preview.next) { const [h, j] = preview.next; preview.next = null; draw(h, j); }
  });
}

function wantPreview() { return $("#preview-on").checked && document.visibilityState !== "hidden"; }

setInterval(() => {
  const t = preview.times, now = performance.now();
  while (t.length && now - t[0] > 1000) t.shift();
  page.previewFps = t.length;
  $("#preview-fps").textContent = wantPreview() ? `${t.length} fps` : "paused";
}, 250);

// -- state: figures, holders, show, learn -------------------------------------------------------------------
function onState(st) {
  if (!page.previewFrames || !wantPreview()) setLatents(st.latents);
  for (const [region, p] of Object.entries(panels)) {
    const holder = (st.holders || {})[region] || "-";
    if (p.holderName.textContent !== holder) p.holderName.textContent = holder;
  }
  const f = st.figures || {};
  setText($("#figures"), `${fmt(f.fps)} fps · frame ${fmt(f.frame_ms_p50)} ms · latency ${fmt(f.latency_ms_p50)} ms`);
  const rows = [
    ["fps", fmt(f.fps)], ["frame p50", `${fmt(f.frame_ms_p50)} ms`], ["latency p50", `${fmt(f.latency_ms_p50)} ms`],
    ["late frames", f.late_frames ?? "-"],
    ["dropped", Object.entries(f.dropped || {}).map(([k, v]) => `${k} ${v}`).join(", ") || "-"],
    ["bad input", Object.entries(f.bad || {}).map(([k, v]) => `${k} ${v}`).join(", ") || "-"],
    ["sources", Object.entries(f.sources || {}).map(([k, v]) =>
      `${k} ${v.messages}${v.age_s === null ? "" : ` (${fmt(v.age_s)} s ago)`}`).join(", ") || "none yet"],
    ["mixer", st.mixer_mode || "-"],
  ];
  const table = $("#status-table");
  if (table.rows.length !== rows.length) {
    table.innerHTML = "";
    for (const [k] of rows) table.append(el("tr", {}, el("td", { text: k }), el("td")));
  }
  rows.forEach(([, v], i) => {   // only text that changed is touched: ten updates a second stay cheap
    const cell = table.rows[i].cells[1];
    if (cell.textContent !== String(v)) cell.textContent = String(v);
  });
  const slider = $("#smoothing");
  if (document.activeElement !== slider && st.smoothing !== undefined && st.smoothing !== null) {
    slider.value = st.smoothing;
    $("#smoothing-value").textContent = `${fmt(st.smoothing, 3)} s`;
  }
  showActive(st.show);
  showLearn(st.learn || {});
}

function setText(node, text) { if (node.textContent !== text) node.textContent = text; }

function setLatents(latents) {
  if (!latents) return;
  page.latents = latents;
  for (const [region, z] of Object.entries(latents)) {
    const p = panels[region];
    if (!p) continue;
    p.current = z;
    setText(p.value, p.axes.map((a, k) => `${p.dims > 2 ? "axis " + a : "xy"[k]} ${fmt(z[a], 2)}`).join("  "));
    drawMarker(p);
  }
}

// -- region panels: the manifold ------------------------------------------------------------------------------
function buildRegions() {
  const host = $("#regions");
  host.innerHTML = "";
  for (const [region, r] of Object.entries(info.regions)) {
    const img = el("img", { alt: `${region} manifold`, draggable: "false" });
    const canvas = el("canvas");
    const box = el("div", { class: "manifold", "data-region": region }, el("div", { class: "pending", text: "decoding the manifold…" }));
    const value = el("span", { class: "value" });
    const holderName = el("b", { text: "-" });
    const holder = el("span", { class: "holder" }, "held by ", holderName);
    const p = { region, dims: r.dims, axes: [0, 1], img, canvas, box, value, holder, holderName, current: null,
                target: null, dragging: false, pendingSet: null };
    panels[region] = p;
    const learnButtons = [0, 1].map((k) => el("button", {
      type: "button", class: "learn", "data-slot": String(k),
      onclick: () => send({ type: "learn", region, axis: p.axes[k] }),
    }, `learn ${"xy"[k]}`));
    p.learnButtons = learnButtons;
    const card = el("div", { class: "card region", id: `region-${region}` },
      el("h2", {}, region, holder));
    if (r.dims > 2) card.append(axisPickers(p));
    card.append(box, el("div", { class: "coords" }, value, ...learnButtons));
    host.append(card);
    box.addEventListener("pointerdown", (ev) => { p.dragging = true; box.setPointerCapture(ev.pointerId); pick(p, ev); });
    box.addEventListener("pointermove", (ev) => { if (p.dragging) pick(p, ev); });
    const stop = () => { p.dragging = false; };
    box.addEventListener("pointerup", stop);
    box.addEventListener("pointercancel", stop);
    img.addEventListener("load", () => { sizeOverlay(p); drawMarker(p); });
    loadManifold(p);
  }
  window.addEventListener("resize", () => Object.values(panels).forEach((p) => { sizeOverlay(p); drawMarker(p); }));
}

function axisPickers(p) {
  const pick = (k) => {
    const s = el("select", { "data-slot": String(k) });
    for (let a = 0; a < p.dims; a++) s.append(el("option", { value: String(a), text: `axis ${a}` }));
    s.value = String(p.axes[k]);
    s.addEventListener("change", () => {
      const a = Number(s.value);
      if (a === p.axes[1 - k]) { s.value = String(p.axes[k]); return; }
      p.axes[k] = a;
      loadManifold(p);
    });
    return s;
  };
  return el("div", { class: "axes" }, "x: ", pick(0), " y: ", pick(1), " (the other axes keep their values)");
}

function loadManifold(p) {
  fetch(`api/manifold/${encodeURIComponent(p.region)}?axes=${p.axes.join(",")}`).then((res) => {
    if (res.status === 503) { setTimeout(() => loadManifold(p), 1000); return null; }
    if (!res.ok) throw new Error(`manifold ${p.region}: HTTP ${res.status}`);
    return res.blob();
  }).then((blob) => {
    if (!blob) return;
    if (p.img.src) URL.revokeObjectURL(p.img.src);
    p.img.src = URL.createObjectURL(blob);
    p.box.innerHTML = "";
    p.box.append(p.img, p.canvas);
    p.box.dataset.ready = "1";
    page.ready = Object.values(panels).every((q) => q.box.dataset.ready === "1");
  }).catch((e) => { flash(String(e)); setTimeout(() => loadManifold(p), 2000); });
}

// The image spans each axis from view[0] - step/2 to view[1] + step/2 (a tile is centred on its latent).
function extent() {
  const [lo, hi] = info.view, step = (hi - lo) / (info.cells - 1);
  return [lo - step / 2, hi + step / 2];
}

function valueAt(p, ev) {
  const r = p.img.getBoundingClientRect();
  const fx = (ev.clientX - r.left) / r.width, fy = 1 - (ev.clientY - r.top) / r.height;
  const [e0, e1] = extent(), [lo, hi] = info.view;
  const clamp = (v) => Math.min(hi, Math.max(lo, v));
  return [clamp(e0 + fx * (e1 - e0)), clamp(e0 + fy * (e1 - e0))];
}

function pick(p, ev) {
  if (p.box.dataset.ready !== "1") return;
  p.target = valueAt(p, ev);
  if (!p.pendingSet) requestAnimationFrame(() => flush(p));   // at most one message a frame while dragging
  p.pendingSet = p.target;
  drawMarker(p);
}

function flush(p) {
  const v = p.pendingSet;
  p.pendingSet = null;
  if (!v) return;
  const values = v.map((x) => Math.round(x * 1000) / 1000);
  if (send({ type: "set", region: p.region, axes: p.axes.slice(), values })) {
    page.lastSet[p.region] = values;
    p.box.dataset.lastSet = values.join(",");
  }
}

function sizeOverlay(p) {
  const r = p.img.getBoundingClientRect();
  p.canvas.width = Math.max(1, Math.round(r.width * devicePixelRatio));
  p.canvas.height = Math.max(1, Math.round(r.height * devicePixelRatio));
}

function drawMarker(p) {
  const c = p.canvas, ctx = c.getContext("2d");
  if (!c.width) return;
  ctx.clearRect(0, 0, c.width, c.height);
  const [e0, e1] = extent();
  const toPx = (vx, vy) => [(vx - e0) / (e1 - e0) * c.width, (1 - (vy - e0) / (e1 - e0)) * c.height];
  const s = devicePixelRatio;
  if (p.target) {                                   // the last point set from this page: a cross
    const [x, y] = toPx(p.target[0], p.target[1]);
    ctx.strokeStyle = "rgba(255,255,255,0.7)"; ctx.lineWidth = 1.5 * s;
    ctx.beginPath(); ctx.moveTo(x - 7 * s, y); ctx.lineTo(x + 7 * s, y); ctx.moveTo(x, y - 7 * s); ctx.lineTo(x, y + 7 * s); ctx.stroke();
  }
  if (p.current) {                                  // where the face is now, whoever moved it: a ring
    const [x, y] = toPx(p.current[p.axes[0]], p.current[p.axes[1]]);
    ctx.strokeStyle = "#4fa3ff"; ctx.lineWidth = 3 * s;
    ctx.beginPath(); ctx.arc(x, y, 8 * s, 0, 2 * Math.PI); ctx.stroke();
    ctx.strokeStyle = "#000"; ctx.lineWidth = 1 * s;
    ctx.beginPath(); ctx.arc(x, y, 10 * s, 0, 2 * Math.PI); ctx.stroke();
  }
}

// -- the show ------------------------------------------------------------------------------------------
let showNames = null;

function buildShow(names) {
  const body = $("#show-body");
  const key = JSON.stringify(names);
  if (key === showNames) return;
  showNames = key;
  body.innerHTML = "";
  if (!names) { body.append(el("p", { class: "hint", text: "no show folder (facerig serve --show none)" })); return; }
  const call = (c, ...args) => () => send({ type: "show", call: c, args });
  const group = (label, ...kids) => el("div", { class: "group" }, el("span", { class: "label", text: label }), ...kids);
  const presets = names.presets.map((n) => el("button", { type: "button", "data-preset": n, onclick: call("preset_recall", n) }, n));
  const name = el("input", { type: "text", placeholder: "new preset", id: "preset-name" });
  const save = el("button", { type: "button", onclick: () => { if (name.value) send({ type: "show", call: "preset_save", args: [name.value] }); } }, "save");
  body.append(group("presets", ...(presets.length ? presets : [el("span", { class: "hint", text: "none yet " })]), el("br"), name, save));
  const clips = names.clips.map((n) => el("button", { type: "button", "data-clip": n, onclick: call("clip_play", n) }, n));
  body.append(group("clips", ...clips, el("button", { type: "button", onclick: call("clip_stop") }, "stop")));
  const cues = names.cues.map((n) => el("button", { type: "button", "data-cue": n, onclick: call("cue_go", n) }, n));
  body.append(group("cues", el("button", { type: "button", id: "cue-go", onclick: call("cue_go") }, "GO"), ...cues,
    el("button", { type: "button", onclick: call("cue_stop") }, "stop"), el("button", { type: "button", onclick: call("all_off") }, "all off")));
  const take = el("input", { type: "text", placeholder: "take name" });
  const rec = el("button", { type: "button", class: "rec", id: "record", onclick: () => {
    if (rec.classList.contains("active")) send({ type: "show", call: "record_stop", args: [] });
    else send({ type: "show", call: "record_start", args: take.value ? [take.value] : [] });
  } }, "record");
  body.append(group("record", take, rec));
}

function showActive(show) {
  const mark = (sel, attr, value) => document.querySelectorAll(sel).forEach((b) =>
    b.classList.toggle("active", value !== null && value !== undefined && b.getAttribute(attr) === String(value)));
  if (!show) return;
  mark("[data-preset]", "data-preset", show.preset);
  mark("[data-clip]", "data-clip", show.clip);
  mark("[data-cue]", "data-cue", show.cue);
  const rec = $("#record");
  if (rec) { rec.classList.toggle("active", !!show.recording); rec.textContent = show.recording ? `stop ${show.recording}` : "record"; }
  const go = $("#cue-go");
  if (go) go.textContent = show.standby ? `GO ${show.standby}` : "GO";
}

// -- MIDI learn ----------------------------------------------------------------------------------------------
function showLearn(l) {
  const p = $("#learn-state");
  const texts = {
    listening: `listening for ${l.target}: ${l.detail || ""}`, learnt: `learnt: ${l.detail}`,
    failed: `not learnt (${l.target}): ${l.detail}`, cancelled: `cancelled (${l.target})`,
  };
  if (l.available === false) p.textContent = "no MIDI input (facerig serve --midi none, or no MIDI system)";
  else if (texts[l.state]) p.textContent = texts[l.state];
  for (const q of Object.values(panels)) {
    q.learnButtons.forEach((b, k) => {
      b.disabled = l.available === false;
      b.classList.toggle("learning", l.state === "listening" && l.target === `${q.region}.${q.axes[k]}`);
    });
  }
}

// -- start -----------------------------------------------------------------------------------------------------
function loadInfo() {
  return fetch("api/regions").then((r) => {
    if (!r.ok) throw new Error(`HTTP ${r.status}: ${r.status === 401 ? "open the URL with its token" : "api/regions"}`);
    return r.json();
  });
}

loadInfo().then((i) => {
  info = i;
  buildRegions();
  buildShow(i.show);
  showLearn(i.learn);
  connect();
  setInterval(() => loadInfo().then((j) => { info.show = j.show; buildShow(j.show); }).catch(() => {}), 5000);
}).catch((e) => { flash(String(e)); setConn(false); });

$("#learn-cancel").addEventListener("click", () => send({ type: "learn_cancel" }));
$("#preview-on").addEventListener("change", () => send({ type: "preview", on: wantPreview() }));
document.addEventListener("visibilitychange", () => send({ type: "preview", on: wantPreview() }));
const slider = $("#smoothing");
slider.addEventListener("input", () => {
  $("#smoothing-value").textContent = `${fmt(Number(slider.value), 3)} s`;
  send({ type: "smoothing", value: Number(slider.value) });
});
