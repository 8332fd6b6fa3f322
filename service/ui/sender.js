// The page's sender, a dedicated worker: it owns the /v1/stream socket and the 1 kHz schedule, so the
// drawing on the page's main thread cannot make a frame late (it did: docs/ui.md "Keeping up").
// It posts what it sent and what the server said; the page keeps no timer of its own.
"use strict";

let ws = null;
let timer = null;

onmessage = ({ data }) => {
  if (data.type === "play") play(data);
  else if (data.type === "stop") stop();
};

function stop() {
  clearInterval(timer);
  if (ws && ws.readyState <= WebSocket.OPEN) ws.close(1000);
}

function play({ url, protocols, start, values, frames }) {
  stop();
  const channels = start.channels.length;
  const sentAt = new Float64Array(frames); // when the message holding each frame went out
  ws = new WebSocket(url, protocols);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => ws.send(JSON.stringify(start));
  ws.onmessage = (event) => {
    const receivedAt = performance.now();
    const message = JSON.parse(event.data);
    if (message.type === "prediction") message.round_trip_ms = receivedAt - sentAt[message.seq];
    postMessage({ type: "server", message });
    if (message.type === "ready") send(ws, message);
  };
  ws.onclose = (event) => {
    clearInterval(timer);
    postMessage({ type: "closed", code: event.code, reason: event.reason });
  };

  // Frame i is due at t0 + i / rate. Each tick sends every frame whose time has come in one binary
  // message (PROTOCOL §1.3); a message's lag is how long its oldest frame waited.
  function send(socket, ready) {
    const framePeriodMs = 1000 / ready.sample_rate_hz;
    const maxFrames = ready.limits.max_frames_per_message;
    const t0 = performance.now();
    let sent = 0;
    timer = setInterval(() => {
      const now = performance.now();
      const due = Math.min(frames, Math.floor((now - t0) / framePeriodMs) + 1);
      const behind = due - sent;
      while (sent < due) {
        const n = Math.min(due - sent, maxFrames);
        const message = new ArrayBuffer(12 + 4 * n * channels);
        const header = new DataView(message);
        header.setBigUint64(0, BigInt(sent), true);
        header.setUint32(8, n, true);
        new Float32Array(message, 12).set(values.subarray(sent * channels, (sent + n) * channels));
        socket.send(message);
        sentAt.fill(now, sent, sent + n);
        postMessage({ type: "sent", seq: sent, n, lagMs: now - (t0 + sent * framePeriodMs), behind, buffered: socket.bufferedAmount });
        sent += n;
      }
      if (sent >= frames) {
        clearInterval(timer);
        setTimeout(() => socket.close(1000), 300); // the last forecasts are still on their way
      }
    }, 1);
  }
}
