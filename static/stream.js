// WS /api/stream for the static pages: connects with the page's token, shows the link state in the
// element with id "link", reconnects after 1 s, and hands every parsed message to onMessage.
//
// Opt-in latency probe (benchmarks/page_latency.py): with ?latency=1 in the page URL, every frame
// message is timed after onMessage has updated the page. For each frame it records the sample's
// loop time and sequence number, when the message arrived, the requestAnimationFrame callback after
// the update (that animation frame paints it) and the next one (after the paint: an upper bound), as
// Unix milliseconds (performance.timeOrigin + performance.now()), in window.needleLatency (bounded).
"use strict";
const LATENCY_PROBE = new URLSearchParams(location.search).get("latency") === "1";
const LATENCY_MAX = 20000;
window.needleLatency = [];

function probeFrame(msg, receivedMs) {
  const rec = { t_s: msg.last.t_s, seq: msg.seq_last, received_ms: receivedMs, raf_ms: null, next_raf_ms: null };
  if (window.needleLatency.length < LATENCY_MAX) window.needleLatency.push(rec);
  requestAnimationFrame(() => {
    rec.raf_ms = performance.timeOrigin + performance.now();
    requestAnimationFrame(() => { rec.next_raf_ms = performance.timeOrigin + performance.now(); });
  });
}

function openStream(token, onMessage) {
  const link = document.getElementById("link");
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/stream?token=${encodeURIComponent(token)}`);
  ws.onopen = () => { link.textContent = "stream: connected"; link.className = "badge ok"; };
  ws.onclose = () => {
    link.textContent = "stream: reconnecting"; link.className = "badge bad";
    setTimeout(() => openStream(token, onMessage), 1000);
  };
  ws.onmessage = (m) => {
    const receivedMs = LATENCY_PROBE ? performance.timeOrigin + performance.now() : 0;
    const msg = JSON.parse(m.data);
    onMessage(msg);
    if (LATENCY_PROBE && msg.type === "frame") probeFrame(msg, receivedMs);
  };
}
