// ClearField dashboard: the endoscope feed with the detector's layers, the surgeon's
// decisions, live figures, the 3D view and the audit log. No build step.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "clearfield-token";
const ui = {
  state: null, token: null, lastEvent: 0, feedTimes: [], latencies: [],
  layers: null, layerImage: null, frame: null, header: null, busy: false, observer: false,
};

// -- the token: from the URL's fragment once, then kept for this browser session ---------
function takeToken() {
  const match = location.hash.match(/token=([^&]+)/);
  if (match) {
    sessionStorage.setItem(TOKEN_KEY, decodeURIComponent(match[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  return sessionStorage.getItem(TOKEN_KEY);
}

async function api(method, path, body) {
  const headers = { "Authorization": `Bearer ${ui.token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
    credentials: "same-origin",
  });
  let data = null;
  try { data = await response.json(); } catch (_) { /* no body */ }
  if (!response.ok) {
    const detail = data && data.detail ? data.detail : response.statusText;
    throw new Error(`${response.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  return data;
}

function say(text, kind = "") {
  const el = $("message");
  el.textContent = text;
  el.className = `message ${kind}`;
}

// -- the live channel -----------------------------------------------------------------------
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/live`);
  ws.binaryType = "arraybuffer";
  // The dead-man: while a real arm executes, the server holds it unless a dashboard has
  // answered within a second. This page answers four times a second while it is open.
  let beat = null;
  ws.onopen = () => {
    $("link").textContent = "live"; $("link").className = "link up";
    beat = setInterval(() => { if (ws.readyState === WebSocket.OPEN) ws.send("alive"); }, 250);
  };
  ws.onclose = () => {
    if (beat) clearInterval(beat);
    $("link").textContent = "reconnecting…"; $("link").className = "link";
    setTimeout(connect, 1000);
  };
  ws.onmessage = async (message) => {
    if (typeof message.data === "string") {
      const data = JSON.parse(message.data);
      if (data.type === "state") showState(data.state);
      return;
    }
    try { await showFrame(message.data); } finally { ws.send("ack"); }
  };
}

// Why nothing is proposed, in words: a surgeon must not have to guess whether the
// detector sees no bleeding, or sees it and is still building a path.
function whyNothing(state) {
  const f = state.figures;
  if (!state.phase || !f) return "No trajectory proposed.";
  if (state.phase === "EXECUTING") return "Executing.";
  if (state.fault) return "No trajectory proposed: the arm is holding.";
  if (!(f.blood_area_pct > 0)) return "No trajectory proposed: no flowing blood detected.";
  const area = `flowing blood on ${f.blood_area_pct.toFixed(1)} % of the view`;
  return f.path_ready ? `No trajectory proposed yet: ${area}, a path is ready.`
    : `No trajectory proposed: ${area}, not yet a path long enough to follow.`;
}

async function showFrame(buffer) {
  const view = new DataView(buffer);
  const headerLength = view.getUint32(0);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, headerLength)));
  const jpegStart = 4 + headerLength, pngStart = jpegStart + header.jpeg_bytes;
  const frame = await createImageBitmap(new Blob([new Uint8Array(buffer, jpegStart, header.jpeg_bytes)], { type: "image/jpeg" }));
  let layers = null;
  if (pngStart < buffer.byteLength) {
    const png = await createImageBitmap(new Blob([new Uint8Array(buffer, pngStart)], { type: "image/png" }));
    layers = decodeLayers(png);
  }
  if (ui.frame) ui.frame.close();
  ui.frame = frame; ui.header = header; ui.layers = layers;
  draw();
  const now = performance.now();
  ui.feedTimes.push(now);
  while (ui.feedTimes.length && now - ui.feedTimes[0] > 2000) ui.feedTimes.shift();
  ui.latencies.push(Date.now() - 1000 * header.sent_at);
  if (ui.latencies.length > 30) ui.latencies.shift();
  const fps = ui.feedTimes.length / 2;
  const latency = [...ui.latencies].sort((a, b) => a - b)[Math.floor(ui.latencies.length / 2)];
  $("feed-stats").textContent = `${fps.toFixed(0)} frames/s · ${Math.max(0, latency).toFixed(0)} ms behind`;
  $("feed-empty").hidden = true;
  document.body.dataset.frames = String(Number(document.body.dataset.frames || 0) + 1);
}

// The PNG's channels: R posterior x 255, G the largest region, B pixel age (0 = none).
function decodeLayers(png) {
  const c = new OffscreenCanvas(png.width, png.height);
  const g = c.getContext("2d");
  g.drawImage(png, 0, 0);
  return g.getImageData(0, 0, png.width, png.height);
}

function overlayImage(layers, showRegion, showAge) {
  const out = new ImageData(layers.width, layers.height);
  const src = layers.data, dst = out.data;
  for (let i = 0; i < src.length; i += 4) {
    const region = src[i + 1] > 127, age = src[i + 2];
    if (showAge && age > 0) {
      const t = age / 255; // young blood blue, old (near the source) red
      dst[i] = 255 * Math.min(1, 2 * t); dst[i + 1] = 255 * (1 - Math.abs(2 * t - 1));
      dst[i + 2] = 255 * Math.min(1, 2 * (1 - t)); dst[i + 3] = 150;
    } else if (showRegion && region) {
      dst[i] = 255; dst[i + 1] = 40; dst[i + 2] = 200; dst[i + 3] = 110;
    }
  }
  return out;
}

function draw() {
  const canvas = $("feed"), g = canvas.getContext("2d");
  const h = ui.header;
  if (!ui.frame || !h) return;
  if (canvas.width !== h.width * 2) { canvas.width = h.width * 2; canvas.height = h.height * 2; }
  const sx = canvas.width / h.width, sy = canvas.height / h.height;
  g.drawImage(ui.frame, 0, 0, canvas.width, canvas.height);
  const showRegion = $("show-region").checked, showAge = $("show-age").checked;
  if (ui.layers && (showRegion || showAge)) {
    const c = new OffscreenCanvas(ui.layers.width, ui.layers.height);
    c.getContext("2d").putImageData(overlayImage(ui.layers, showRegion, showAge), 0, 0);
    g.imageSmoothingEnabled = true;
    g.drawImage(c, 0, 0, canvas.width, canvas.height);
  }
  const line = (points, colour, width, dash = []) => {
    if (!points || points.length < 2) return;
    g.save(); g.strokeStyle = colour; g.lineWidth = width; g.setLineDash(dash);
    g.lineJoin = "round"; g.beginPath();
    points.forEach(([r, c], i) => (i ? g.lineTo : g.moveTo).call(g, (c + .5) * sx, (r + .5) * sy));
    g.stroke(); g.restore();
  };
  const dot = (p, colour) => {
    if (!p) return;
    g.save(); g.fillStyle = colour; g.strokeStyle = "#000"; g.lineWidth = 2; g.beginPath();
    g.arc((p[1] + .5) * sx, (p[0] + .5) * sy, 7, 0, 2 * Math.PI); g.fill(); g.stroke(); g.restore();
  };
  if ($("show-path").checked) {
    // One path only: the proposal's, which is what Approve executes; the detector's own
    // (newer) path is drawn only while nothing is proposed, so the two are never confused.
    if (h.proposal) line(h.proposal.path_px, "#ff8c1a", 4, h.proposal.status === "open" ? [10, 6] : []);
    else line(h.trajectory, "#46d2ff", 2, [3, 4]);
  }
  if ($("show-points").checked) { dot(h.start, "#3ee07a"); dot(h.end, "#ffd23f"); }
}

// -- state ------------------------------------------------------------------------------
const fmt = (v, digits, unit) => (v === null || v === undefined ? "–" : `${v.toFixed(digits)} ${unit}`);

function showState(state) {
  ui.state = state;
  const phase = state.phase || "";
  $("phase").textContent = phase || "NO TRIAL";
  $("phase").dataset.phase = phase;
  document.body.dataset.phase = phase;
  $("phase-text").textContent = state.phase_text || "";
  const p = state.proposal, open = p && p.status === "open";
  const advisory = Boolean(state.session && state.session.advisory);
  $("approve").disabled = !open || ui.busy || advisory || ui.observer;
  $("veto").disabled = !open || ui.busy || ui.observer;
  const box = $("proposal");
  if (!p) {
    box.className = "proposal empty"; box.textContent = whyNothing(state);
  } else {
    box.className = "proposal";
    const left = Math.max(0, p.expires_s - state.figures.time_s);
    box.innerHTML = `<dl><dt>Proposal</dt><dd id="proposal-id"></dd>
      <dt>Status</dt><dd>${p.status}</dd>
      ${p.waypoints ? `<dt>Length</dt><dd>${p.length_mm.toFixed(0)} mm, ${p.waypoints} waypoints</dd>
      <dt>Expected duration</dt><dd>${p.expected_duration_s.toFixed(1)} s</dd>`
      : `<dt>Path</dt><dd>in the image only (no arm or depth)</dd>`}
      ${advisory ? `<dt>Advisory</dt><dd class="advisory">no arm is connected: nothing can be executed</dd>` : ""}
      <dt>Age</dt><dd>${p.age_s.toFixed(1)} s${open ? ` (expires in ${left.toFixed(0)} s)` : ""}</dd></dl>`;
    $("proposal-id").textContent = p.id;
  }
  const f = state.figures, arm = state.arm, trial = state.trial, session = state.session;
  const records = state.records;
  $("records").hidden = !(records && records.error);
  if (records && records.error) {
    $("records").textContent = `Records not written (${records.backlog} waiting): ${records.error}`;
  }
  if (session) {
    $("session").textContent = `${session.source} · arm: ${session.arm}`;
    $("session").dataset.advisory = String(session.advisory);
    $("approve").title = session.advisory ? "No arm is connected: nothing can move" : "Approve (A)";
  }
  if (f) {
    $("fig-blood").textContent = fmt(f.blood_area_pct, 1, "% of the view");
    if (f.liquid_injected_ml !== undefined) {
      $("fig-remaining-label").textContent = "Liquid in the cavity";
      $("fig-remaining").textContent = `${f.liquid_remaining_ml.toFixed(1)} mL of ${f.liquid_injected_ml.toFixed(1)} mL injected`;
    } else {
      $("fig-remaining-label").textContent = "Frame";
      $("fig-remaining").textContent = `${f.frame ?? "–"} (${f.frames_dropped} dropped)`;
    }
    $("fig-suctioned").textContent = fmt(f.liquid_suctioned_pct, 1, "%");
    $("fig-react").textContent = fmt(f.time_to_react_s, 2, "s");
    $("fig-penetration").textContent = fmt(f.max_penetration_mm, 1, "mm");
  }
  if (arm) {
    $("fig-arm").textContent = `${arm.state}${arm.is_homed ? ", homed" : ""}${phase === "EXECUTING" ? ", moving" : ", holding"}`;
    document.body.dataset.arm = phase === "EXECUTING" ? "moving" : "holding";
  } else if (session) {
    $("fig-arm").textContent = state.fault ? `held: ${state.fault}` : "none connected (advisory)";
  }
  if (state.fault && arm) $("fig-arm").textContent += ` — held: ${state.fault}`;
  $("fig-registration").textContent = registrationText(state.registration);
  // A hold the loop made by itself: Resume once its cause has cleared (the server says).
  const resume = state.resume;
  $("resume").hidden = !resume || ui.observer;
  if (resume) {
    $("resume").disabled = !resume.possible;
    $("resume").title = resume.possible ? "Leave the hold: detect again (a new proposal still needs approval)"
                                        : `Not yet: ${resume.why}`;
  }
  if (trial) {
    $("fig-trial").textContent = `${trial.id} · ${trial.mode} · ${session && session.kind === "video" ? "advisory" : trial.injection} · ${trial.status} · t = ${trial.time_s.toFixed(1)} s`;
  }
  if (state.last_event && state.last_event > ui.lastEvent) loadEvents();
}

// The camera-to-arm registration: the calibration file's (prior) or estimated from the tool.
function registrationText(r) {
  if (!r) return "–";
  if (r.mode === "fixed") return "fixed: the calibration file's";
  const source = r.source === "estimated" ? "estimated from the tool"
    : r.confirmed ? "calibration file, confirmed by the tool" : "calibration file (prior)";
  if (r.rms_mm === null || r.rms_mm === undefined) return `${source} · ${r.pairs} pairs`;
  return `${source} · ${r.rms_mm.toFixed(1)} mm RMS · ${r.pairs} pairs · ±${r.sigma_mm.toFixed(1)} mm · ${r.age_s.toFixed(1)} s ago`;
}

// The WebGL renderer's name when it is a software one (SwiftShader, llvmpipe, ...), else "".
function softwareRenderer() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return "no WebGL";
    const info = gl.getExtension("WEBGL_debug_renderer_info");
    const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software|basic render/i.test(name) ? name : "";
  } catch (error) { return ""; }
}

async function loadEvents() {
  const after = ui.lastEvent;
  ui.lastEvent = ui.state.last_event;
  try {
    const events = await api("GET", `/api/events?after=${after}`);
    const list = $("events");
    for (const e of events) {
      const li = document.createElement("li");
      li.className = `ev-${e.kind}`;
      const when = new Date(1000 * e.at).toLocaleTimeString();
      const what = e.proposal_id ? ` ${e.proposal_id}` : "";
      const who = e.actor ? ` by ${e.actor}` : "";
      const why = e.detail && e.detail.reason ? ` (${e.detail.reason})` : "";
      li.innerHTML = `<span class="muted"></span> <span class="kind"></span><span class="rest"></span>`;
      li.children[0].textContent = when;
      li.children[1].textContent = e.kind;
      li.children[2].textContent = `${what}${who}${why}`;
      list.appendChild(li);
      ui.lastEvent = Math.max(ui.lastEvent, e.seq);
    }
    list.scrollTop = list.scrollHeight;
  } catch (error) { say(`Event log: ${error.message}`, "error"); }
}

// -- decisions --------------------------------------------------------------------------
async function decide(kind) {
  const p = ui.state && ui.state.proposal;
  if (!p || p.status !== "open") return;
  if (kind === "approve" && ui.state.session && ui.state.session.advisory) {
    say("No arm is connected: this proposal is advice, nothing can be executed.", "error");
    return;
  }
  ui.busy = true;
  try {
    const body = kind === "veto" ? { reason: "vetoed from the dashboard" } : undefined;
    const result = await api("POST", `/api/proposals/${encodeURIComponent(p.id)}/${kind}`, body);
    say(`${kind === "approve" ? "Approved" : "Vetoed"} ${result.id}.`, "ok");
  } catch (error) { say(error.message, "error"); }
  ui.busy = false;
}

async function abortArm() {
  try {
    const result = await api("POST", "/api/abort");
    say(result.aborted ? `Aborted: the arm holds (${result.hold_latency_ms.toFixed(1)} ms).`
                       : "Nothing was moving.", result.aborted ? "ok" : "");
  } catch (error) { say(error.message, "error"); }
}

async function resumeHold() {
  try {
    const result = await api("POST", "/api/resume");
    say(`Resumed after: ${result.fault}. Watching for blood; nothing moves without an approval.`, "ok");
  } catch (error) { say(error.message, "error"); }
}

async function startTrial(event) {
  event.preventDefault();
  try {
    const result = await api("POST", "/api/trials", {
      scene: "cavity", injection: $("trial-injection").value, mode: $("trial-mode").value,
      seed: Number($("trial-seed").value), auto_approve: $("trial-auto").checked, realtime: true,
    });
    say(`Started trial ${result.id}.`, "ok");
  } catch (error) { say(error.message, "error"); }
}

function keys(event) {
  if (event.target.matches("input, select, textarea")) return;
  // A focused button must not also take the key (Space would click it).
  if (event.target.matches("button")) event.target.blur();
  if (event.key === "Escape" || event.key === " ") { event.preventDefault(); abortArm(); }
  else if (event.key === "a" || event.key === "A") decide("approve");
  else if (event.key === "v" || event.key === "V") decide("veto");
}

async function start() {
  ui.token = takeToken();
  if (!ui.token) {
    $("login").hidden = false;
    $("login-form").onsubmit = (e) => {
      e.preventDefault();
      sessionStorage.setItem(TOKEN_KEY, $("login-token").value.trim());
      location.reload();
    };
    return;
  }
  try {
    const me = await api("POST", "/api/session");
    // An observer watches: the server refuses their decisions and aborts, and their
    // dashboard keeps no execution going (the dead-man counts a surgeon's only).
    ui.observer = me.role === "observer";
    $("who").textContent = ui.observer ? `watching as ${me.name} (observer)` : `signed in as ${me.name}`;
    if (ui.observer) {
      $("abort").disabled = true;
      $("abort").title = "An observer cannot abort: a surgeon's dashboard must be open";
      $("new-trial").closest("details").hidden = true;  // starting trials is a decision too
    }
  } catch (error) {
    sessionStorage.removeItem(TOKEN_KEY);
    say(`The access token was refused (${error.message}). Open the address clearfield serve printed.`, "error");
    $("login").hidden = false;
    return;
  }
  const config = await api("GET", "/api/config");
  if (config.viser_url) {
    const software = softwareRenderer();
    const show = () => {
      $("viser-software").hidden = true; $("viser").hidden = false;
      $("viser").src = config.viser_url;  // same origin, behind the session cookie
    };
    if (software) {
      // WebGL in software (a PC without a GPU, headless chromium) renders the 3D view on
      // the CPU the feed's decoding needs: the endoscope comes first.
      $("viser").hidden = true; $("viser-software").hidden = false;
      $("viser-renderer").textContent = software;
      $("viser-show").onclick = show;
    } else { show(); }
  } else { $("viser").hidden = true; $("viser-missing").hidden = false; }
  for (const name of config.scenes.cavity || []) {
    const option = document.createElement("option"); option.textContent = name;
    $("trial-injection").appendChild(option);
  }
  $("approve").onclick = () => decide("approve");
  $("veto").onclick = () => decide("veto");
  $("abort").onclick = abortArm;
  $("resume").onclick = resumeHold;
  $("new-trial").onsubmit = startTrial;
  for (const id of ["show-region", "show-age", "show-points", "show-path"]) $(id).onchange = draw;
  document.addEventListener("keydown", keys);
  document.addEventListener("keyup", (e) => { if (e.key === " ") e.preventDefault(); });
  for (const id of ["approve", "veto", "abort"]) $(id).addEventListener("mouseup", (e) => e.currentTarget.blur());
  connect();
}

start();
