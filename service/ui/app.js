// The kneecast live page: plays a recording over /v1/stream (binary frames, real time) or watches a
// session someone else opened (/v1/sessions/{id}/observe), and draws the knee angle and its forecasts.
// Vanilla JS and one canvas: no build step, nothing fetched from elsewhere. docs/ui.md explains it.
"use strict";

const $ = (id) => document.getElementById(id);
const COLORS = ["#f72585", "#4cc9f0", "#ffd166", "#80ed99", "#b388eb", "#ff8c42"];
const SHOWN_S = 4; // seconds of history on the plot
const RING = 20000; // latency and send-lag samples kept for the percentiles (60 s of 4 ms ticks)
const PLOT_EVERY_MS = 30; // ~30 frames a second: smooth enough, and half the CPU of 60 on a busy machine
const STATS_EVERY_MS = 250; // the figures are re-sorted 4 times a second, not every animation frame

// Everything the page knows, in one object; window.kneecast.snapshot() gives tests a plain copy.
const state = {
  mode: "idle", // idle | playing | observing | done
  sender: null, // the Worker that plays (sender.js)
  observer: null, // the observer WebSocket while watching
  ready: null,
  knee: null, // Float32Array: the target channel, by seq offset from firstSeq
  firstSeq: 0,
  received: 0, // frames known to the page (sent by it, or mirrored to it)
  models: [], // GET /v1/models: which coverages each model calibrated
  forecasts: [], // per horizon: [{seq, deg, lo, hi}] at the seq they predict, oldest first (lo/hi: the 90 % band, when asked)
  pending: [], // per horizon: forecasts whose true value has not arrived yet
  absError: [], // per horizon: sum of |forecast - actual|
  scored: [], // per horizon: forecasts scored
  inside: [], // per horizon: scored forecasts whose truth fell inside their band
  predictions: 0,
  stale: 0,
  gaps: 0,
  serverTotalMs: [],
  roundTripMs: [],
  sendLagMs: [],
  maxBehindFrames: 0,
  maxBufferedBytes: 0,
  drawnForecastPoints: 0,
  drawnBandPoints: 0,
  drawnFrames: 0,
  error: null,
};

// --- helpers ---------------------------------------------------------------------------------------

function token() {
  return $("token").value.trim();
}

function authHeaders() {
  return token() ? { Authorization: `Bearer ${token()}` } : {};
}

function base64url(text) {
  const bytes = new TextEncoder().encode(text);
  return btoa(String.fromCharCode(...bytes)).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

// Browsers cannot set headers on a WebSocket: the token travels as a subprotocol (docs/ui.md "Token").
function socketTarget(path) {
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${path}`;
  return { url, protocols: ["kneecast.v1", ...(token() ? [`kneecast.bearer.${base64url(token())}`] : [])] };
}

async function getJSON(path) {
  const response = await fetch(path, { headers: authHeaders() });
  if (!response.ok) throw new Error(`${path}: ${response.status} ${(await response.text()).slice(0, 200)}`);
  return response.json();
}

function say(text, isError = false) {
  $("status").textContent = text;
  $("status").className = isError ? "error" : "";
  if (isError) state.error = text;
}

function pushRing(ring, value) {
  if (ring.length >= RING) ring.shift();
  ring.push(value);
}

function percentile(values, p) {
  if (!values.length) return NaN;
  const sorted = Float64Array.from(values).sort();
  return sorted[Math.min(sorted.length - 1, Math.floor((p / 100) * sorted.length))];
}

// --- what arrives: frames and server messages (the same path for playing and observing) -----------

function resetSeries(ready, totalFrames, firstSeq) {
  const h = ready.horizons_ms.length;
  Object.assign(state, {
    ready, firstSeq, received: 0, knee: new Float32Array(totalFrames),
    forecasts: Array.from({ length: h }, () => []), pending: Array.from({ length: h }, () => []),
    absError: new Array(h).fill(0), scored: new Array(h).fill(0), inside: new Array(h).fill(0),
    predictions: 0, stale: 0, gaps: 0, serverTotalMs: [], roundTripMs: [], sendLagMs: [],
    maxBehindFrames: 0, maxBufferedBytes: 0, error: null,
  });
  fillHorizonTable();
}

// Frames [n, channels] (flat, ready.channels order) starting at seq: keep the knee, score forecasts.
function ingestFrames(seq, values, n) {
  const channels = state.ready.channels.length;
  const target = state.kneeIndex;
  if (state.firstSeq === null) state.firstSeq = seq; // an observer starts wherever it joined
  const offset = seq - state.firstSeq;
  if (offset + n > state.knee.length) {
    const grown = new Float32Array(Math.max(2 * state.knee.length, offset + n));
    grown.set(state.knee);
    state.knee = grown;
  }
  for (let i = 0; i < n; i++) state.knee[offset + i] = values[i * channels + target];
  state.received = Math.max(state.received, offset + n);
  score();
}

function score() {
  if (state.firstSeq === null) return;
  const known = state.firstSeq + state.received; // frames before this seq are known
  state.pending.forEach((queue, h) => {
    while (queue.length && queue[0].seq < known) {
      const f = queue.shift();
      const truth = state.knee[f.seq - state.firstSeq];
      state.absError[h] += Math.abs(f.deg - truth);
      state.scored[h] += 1;
      if (f.lo !== undefined && f.lo <= truth && truth <= f.hi) state.inside[h] += 1;
    }
  });
}

function onServerMessage(message) {
  switch (message.type) {
    case "prediction": {
      const perMs = state.ready.sample_rate_hz / 1000;
      message.horizons_ms.forEach((h, i) => {
        const f = { seq: message.seq + Math.round(h * perMs), deg: message.knee_angle_deg[i] };
        if (message.intervals) [f.lo, f.hi] = [message.intervals[0].lower_deg[i], message.intervals[0].upper_deg[i]];
        state.forecasts[i].push(f);
        state.pending[i].push(f);
        if (state.forecasts[i].length > 4 * SHOWN_S * state.ready.sample_rate_hz) state.forecasts[i].shift();
      });
      state.predictions += 1;
      state.stale += message.stale_replaced;
      pushRing(state.serverTotalMs, message.latency_ms.total);
      if (message.round_trip_ms !== undefined) pushRing(state.roundTripMs, message.round_trip_ms);
      score();
      break;
    }
    case "gap":
      state.gaps += 1;
      break;
    case "error":
      say(`server: ${message.code}: ${message.message}`, true);
      break;
  }
}

// --- playing a recording ---------------------------------------------------------------------------

async function loadRecording(mode, seconds) {
  const response = await fetch(`/v1/recordings/synthetic?mode=${mode}&seconds=${seconds}`, { headers: authHeaders() });
  if (!response.ok) throw new Error(`recording: ${response.status} ${(await response.text()).slice(0, 200)}`);
  const buffer = await response.arrayBuffer();
  const headerBytes = new DataView(buffer).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, headerBytes)));
  const values = new Float32Array(buffer, 4 + headerBytes, header.frames * header.channels.length);
  return { ...header, values };
}

// The sender worker (sender.js) streams; this thread only draws what it reports.
async function play() {
  stop();
  const [name, version] = $("model").value.split(":");
  say("generating the synthetic recording ...");
  const recording = await loadRecording($("recording").value, Number($("seconds").value));
  const start = {
    type: "start", model: name, version: Number(version), channels: recording.channels,
    stride: Number($("stride").value), horizons_ms: $("horizons").value.split(",").map(Number), encoding: "binary",
  };
  const served = state.models.find((m) => m.name === name && m.version === Number(version));
  if (served && served.manifest.intervals && "0.9" in served.manifest.intervals.half_width_deg) start.intervals = [0.9];
  state.sender = state.sender || new Worker("sender.js");
  state.sender.onmessage = ({ data }) => {
    if (data.type === "sent") {
      const channels = recording.channels.length;
      pushRing(state.sendLagMs, data.lagMs);
      state.maxBehindFrames = Math.max(state.maxBehindFrames, data.behind);
      state.maxBufferedBytes = Math.max(state.maxBufferedBytes, data.buffered);
      ingestFrames(data.seq, recording.values.subarray(data.seq * channels, (data.seq + data.n) * channels), data.n);
    } else if (data.type === "server" && data.message.type === "ready") {
      resetSeries(data.message, recording.frames, 0);
      state.kneeIndex = data.message.channels.indexOf(recording.target);
      state.mode = "playing";
      $("stop").disabled = false;
      say(`playing ${recording.name} on ${data.message.model} v${data.message.version} (session ${data.message.session})`);
    } else if (data.type === "server") {
      onServerMessage(data.message);
    } else if (data.type === "closed") {
      finish(data.code === 1000 ? null : `socket closed (${data.code}) ${data.reason}`);
    }
  };
  state.sender.postMessage({ type: "play", ...socketTarget("/v1/stream"), start, values: recording.values, frames: recording.frames });
}

function stop() {
  if (state.sender) state.sender.postMessage({ type: "stop" });
  if (state.observer && state.observer.readyState <= WebSocket.OPEN) state.observer.close(1000);
}

function finish(problem) {
  state.mode = "done";
  $("stop").disabled = true;
  if (problem && !state.error) say(problem, true);
  else if (!state.error) say(`done: ${state.predictions} forecasts, ${state.received} frames`);
}

// --- watching another session ----------------------------------------------------------------------

async function refreshSessions() {
  const rows = $("session-rows");
  try {
    const { sessions } = await getJSON("/v1/sessions");
    rows.replaceChildren(...sessions.map((s) => {
      const row = document.createElement("tr");
      for (const cell of [s.id, `${s.model} v${s.version}`, s.age_s.toFixed(1), s.frames_per_s.toFixed(0), s.observers]) {
        row.insertCell().textContent = cell;
      }
      const watch = document.createElement("button");
      watch.textContent = "watch";
      watch.type = "button";
      watch.onclick = () => observe(s.id);
      row.insertCell().append(watch);
      return row;
    }));
  } catch (error) {
    say(String(error), true);
  }
}

function observe(id) {
  stop();
  const { url, protocols } = socketTarget(`/v1/sessions/${id}/observe`);
  const ws = new WebSocket(url, protocols);
  ws.binaryType = "arraybuffer";
  state.observer = ws;
  ws.onmessage = (event) => {
    if (event.data instanceof ArrayBuffer) {
      const header = new DataView(event.data);
      const n = header.getUint32(8, true);
      return ingestFrames(Number(header.getBigUint64(0, true)), new Float32Array(event.data, 12), n);
    }
    for (const line of event.data.split("\n")) { // an observer's text messages are JSON lines (PROTOCOL §5)
      const message = JSON.parse(line);
      if (message.type === "observing") {
        resetSeries(message.ready, 60 * message.ready.sample_rate_hz, null);
        state.kneeIndex = message.ready.channels.indexOf(message.target);
        state.mode = "observing";
        $("stop").disabled = false;
        say(`watching session ${id} (${message.ready.model} v${message.ready.version}), read-only`);
      } else {
        onServerMessage(message);
      }
    }
  };
  ws.onclose = (event) => finish(event.code === 1000 ? null : `observer closed (${event.code}) ${event.reason}`);
}

// --- drawing ---------------------------------------------------------------------------------------

function fillHorizonTable() {
  const body = $("horizon-table").tBodies[0];
  body.replaceChildren(...state.ready.horizons_ms.map((h, i) => {
    const row = body.insertRow();
    row.insertCell().innerHTML = `<span class="swatch" style="background:${COLORS[i % COLORS.length]}"></span>${h} ms`;
    row.insertCell();
    row.insertCell();
    row.insertCell();
    return row;
  }));
}

function drawStats() {
  if (!state.ready) return;
  const rows = $("horizon-table").tBodies[0].rows;
  state.ready.horizons_ms.forEach((h, i) => {
    rows[i].cells[1].textContent = state.scored[i] ? (state.absError[i] / state.scored[i]).toFixed(2) : "-";
    rows[i].cells[2].textContent = state.scored[i];
    rows[i].cells[3].textContent = state.ready.intervals && state.scored[i] ? `${((100 * state.inside[i]) / state.scored[i]).toFixed(1)} %` : "-";
  });
  const ms = (values, p) => (values.length ? percentile(values, p).toFixed(2) : "-");
  const figures = [
    ["forecasts", state.predictions], ["stale", state.stale],
    ["server p50 ms", ms(state.serverTotalMs, 50)], ["server p99 ms", ms(state.serverTotalMs, 99)],
    ["round trip p50 ms", ms(state.roundTripMs, 50)], ["round trip p99 ms", ms(state.roundTripMs, 99)],
    ["send lag p50 ms", ms(state.sendLagMs, 50)], ["send lag p99 ms", ms(state.sendLagMs, 99)],
    ["frames", state.received], ["gaps", state.gaps],
  ];
  $("figures").replaceChildren(...figures.flatMap(([name, value]) => {
    const dt = document.createElement("dt");
    const dd = document.createElement("dd");
    dt.textContent = name;
    dd.textContent = value;
    return [dt, dd];
  }));
}

// x: seq -> pixels, the newest known frame at 80% of the width (forecasts reach past it); y: degrees.
function drawPlot() {
  const canvas = $("plot");
  const g = canvas.getContext("2d");
  const { width, height } = canvas;
  g.fillStyle = "#0c0e13";
  g.fillRect(0, 0, width, height);
  if (!state.ready || !state.received) return;
  const rate = state.ready.sample_rate_hz;
  const span = SHOWN_S * rate;
  const newest = state.firstSeq + state.received - 1;
  const left = newest - 0.8 * span;
  const x = (seq) => ((seq - left) / span) * width;
  const from = Math.max(0, Math.ceil(left) - state.firstSeq);
  const knee = state.knee.subarray(from, state.received);
  let low = Math.min(...knee), high = Math.max(...knee);
  if (!(high - low > 5)) (low -= 5), (high += 5);
  const pad = 0.08 * (high - low);
  const y = (deg) => height - ((deg - low + pad) / (high - low + 2 * pad)) * height;

  g.strokeStyle = "#232838";
  g.fillStyle = "#8a93a8";
  g.font = "12px system-ui";
  g.lineWidth = 1;
  for (let deg = Math.ceil(low / 10) * 10; deg <= high; deg += 10) {
    g.beginPath(); g.moveTo(0, y(deg)); g.lineTo(width, y(deg)); g.stroke();
    g.fillText(`${deg} deg`, 4, y(deg) - 3);
  }
  g.strokeStyle = "#556";
  g.beginPath(); g.moveTo(x(newest), 0); g.lineTo(x(newest), height); g.stroke();
  g.fillText("now", x(newest) + 4, 14);

  let band = 0; // each forecast's 90 % interval, shaded in its horizon's colour
  state.forecasts.forEach((series, h) => {
    const shown = series.filter((f) => f.seq >= left && f.lo !== undefined);
    if (shown.length < 2) return;
    g.fillStyle = COLORS[h % COLORS.length] + "33";
    g.beginPath();
    shown.forEach((f) => g.lineTo(x(f.seq), y(f.hi)));
    for (let i = shown.length - 1; i >= 0; i--) g.lineTo(x(shown[i].seq), y(shown[i].lo));
    g.fill();
    band += shown.length;
  });
  state.drawnBandPoints = band;

  g.strokeStyle = "#e6e8ee";
  g.lineWidth = 2;
  g.beginPath();
  const step = Math.max(1, Math.floor(knee.length / width));
  for (let i = 0; i < knee.length; i += step) g.lineTo(x(state.firstSeq + from + i), y(knee[i]));
  g.stroke();
  state.drawnFrames = knee.length;


  let points = 0;
  g.lineWidth = 1.5;
  state.forecasts.forEach((series, h) => {
    g.strokeStyle = COLORS[h % COLORS.length];
    g.beginPath();
    for (const f of series) {
      if (f.seq < left) continue;
      g.lineTo(x(f.seq), y(f.deg));
      points += 1;
    }
    g.stroke();
  });
  state.drawnForecastPoints = points;
  state.ready.horizons_ms.forEach((h, i) => {
    g.fillStyle = COLORS[i % COLORS.length];
    g.fillText(`+${h} ms`, width - 70, 18 + 16 * i);
  });
  g.fillStyle = "#e6e8ee";
  g.fillText("knee angle", width - 70, 18 + 16 * state.ready.horizons_ms.length);
}

let plotDrawnAt = 0;
let statsDrawnAt = 0;
function frame(now) {
  if (now - plotDrawnAt >= PLOT_EVERY_MS) {
    drawPlot();
    plotDrawnAt = now;
  }
  if (now - statsDrawnAt > STATS_EVERY_MS) {
    drawStats();
    statsDrawnAt = now;
  }
  requestAnimationFrame(frame);
}

// --- start-up --------------------------------------------------------------------------------------

async function loadModels() {
  try {
    const { models } = await getJSON("/v1/models");
    state.models = models;
    $("model").replaceChildren(...models.map((m) => new Option(`${m.name} v${m.version} (${m.variant})`, `${m.name}:${m.version}`)));
    say(`${models.length} model(s) served; press play`);
  } catch (error) {
    say(`${error}: enter the server's token`, true);
  }
}

$("controls").onsubmit = (event) => {
  event.preventDefault();
  play().catch((error) => say(String(error), true));
};
$("stop").onclick = stop;
$("token").onchange = loadModels;
$("refresh-sessions").onclick = refreshSessions;

window.kneecast = {
  loadModels,
  snapshot: () => ({
    mode: state.mode, error: state.error, predictions: state.predictions, received: state.received,
    stale: state.stale, gaps: state.gaps, horizons_ms: state.ready && state.ready.horizons_ms,
    mae: state.scored.map((n, i) => (n ? state.absError[i] / n : null)), scored: [...state.scored],
    drawnForecastPoints: state.drawnForecastPoints, drawnBandPoints: state.drawnBandPoints, drawnFrames: state.drawnFrames,
    intervals: state.ready && state.ready.intervals, inside: [...state.inside],
    sendLagMs: { p50: percentile(state.sendLagMs, 50), p99: percentile(state.sendLagMs, 99), max: Math.max(...state.sendLagMs), n: state.sendLagMs.length },
    serverTotalMs: { p50: percentile(state.serverTotalMs, 50), p99: percentile(state.serverTotalMs, 99) },
    roundTripMs: { p50: percentile(state.roundTripMs, 50), p99: percentile(state.roundTripMs, 99) },
    maxBehindFrames: state.maxBehindFrames, maxBufferedBytes: state.maxBufferedBytes,
    plot: $("plot").getBoundingClientRect().toJSON(), // where the plot is on a screenshot
  }),
};
loadModels();
requestAnimationFrame(frame);
