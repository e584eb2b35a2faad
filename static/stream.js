// WS /api/stream for the static pages and the link state they show: connects with the page's token,
// hands every parsed message to onMessage, reconnects by itself with back-off, and says
// "backend lost: <reason>" (badge #link, strip #link-banner, class "link-lost" on <body>, which
// greys every live number: style.css) when the stream closes, when no message arrives for 1 s, when
// a `link` heartbeat (LinkMsg, about every 0.25 s) says the loop is lost, or, from an API that sends
// no heartbeat, when the page's /api/health polls (link.report) report a problem.
//
// Without the heartbeat, silence is judged against what the stream is expected to send: frames come
// at >= 30 Hz unless the operator is blinded by an active trial session (no frames for that role) or
// a replay is paused or ended (no new samples); then the /api/health answers (every 0.5 s) must keep
// arriving instead.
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

const LINK_SILENCE_MS = 1000;        // no stream message for this long = backend lost
const LINK_REST_SILENCE_MS = 2000;   // quiet stream: no good /api/health answer for this long = lost
const LINK_SILENT_RECONNECT_MS = 4000;  // an open but silent socket is dropped and dialled again
const LINK_CHECK_MS = 100;
const RECONNECT_MIN_MS = 250;
const RECONNECT_MAX_MS = 5000;

function probeFrame(msg, receivedMs) {
  const rec = { t_s: msg.last.t_s, seq: msg.seq_last, received_ms: receivedMs, raf_ms: null, next_raf_ms: null };
  if (window.needleLatency.length < LATENCY_MAX) window.needleLatency.push(rec);
  requestAnimationFrame(() => {
    rec.raf_ms = performance.timeOrigin + performance.now();
    requestAnimationFrame(() => { rec.next_raf_ms = performance.timeOrigin + performance.now(); });
  });
}

function setText(el, text, cls) {
  if (!el) return;
  if (el.textContent !== text) el.textContent = text;
  if (el.className !== cls) el.className = cls;
}

// Returns the link object; pages call link.report(ok, reason) after each /api/health poll.
function openStream(token, onMessage) {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const url = `${proto}://${location.host}/api/stream?token=${encodeURIComponent(token)}`;
  const link = {
    ws: null,
    open: false,
    closedReason: "connecting to the stream",
    lastMsgMs: 0,
    lastRestOkMs: performance.now(),
    restProblem: null,      // reason from the last REST poll, null when it was fine
    loopLost: null,         // reason from the last `link` heartbeat saying "lost", null otherwise
    heartbeatSeen: false,
    role: null,
    trialActive: false,
    replayStatus: null,
    backoffMs: RECONNECT_MIN_MS,
    attempts: 0,
    lost: "connecting to the stream",  // what the page shows; null = link ok
    report(ok, reason) {
      if (ok) { link.restProblem = null; link.lastRestOkMs = performance.now(); } else link.restProblem = reason;
      render();
    },
  };
  window.needleLink = link;

  // Frames are not expected: blinded operator (active trial session) or a replay standing still.
  function quiet() {
    return !link.heartbeatSeen
      && ((link.role === "operator" && link.trialActive) || link.replayStatus === "paused" || link.replayStatus === "ended");
  }

  function reason(now) {
    if (!link.open) return link.closedReason;
    if (link.loopLost !== null) return link.loopLost;
    const silentMs = now - link.lastMsgMs;
    if (!quiet() && silentMs > LINK_SILENCE_MS) return `no message from the stream for ${(silentMs / 1e3).toFixed(1)} s`;
    if (quiet() && now - link.lastRestOkMs > LINK_REST_SILENCE_MS) {
      return `no answer from /api/health for ${((now - link.lastRestOkMs) / 1e3).toFixed(1)} s`;
    }
    // Once the heartbeat is heard it speaks for the loop; a slow REST answer alone is no loss then.
    return link.heartbeatSeen ? null : link.restProblem;
  }

  function render() {
    const now = performance.now();
    link.lost = reason(now);
    const badge = document.getElementById("link");
    const banner = document.getElementById("link-banner");
    const lost = link.lost !== null;
    document.body.classList.toggle("link-lost", lost);
    setText(badge, lost ? "stream: lost" : "stream: connected", "badge " + (lost ? "bad" : "ok"));
    setText(banner, lost ? "backend lost: " + link.lost : "backend link ok", "link-strip " + (lost ? "lost" : "ok"));
  }

  // Forget the current socket and dial again after the back-off (doubling up to 5 s).
  function retry(why) {
    const ws = link.ws;
    link.ws = null;
    link.open = false;
    if (ws) { ws.onopen = ws.onclose = ws.onmessage = null; ws.close(); }
    const delayMs = link.backoffMs;
    link.backoffMs = Math.min(RECONNECT_MAX_MS, link.backoffMs * 2);
    link.closedReason = `${why}; reconnecting in ${(delayMs / 1e3).toFixed(2)} s (attempt ${link.attempts + 1})`;
    render();
    setTimeout(connect, delayMs);
  }

  function connect() {
    link.attempts += 1;
    const ws = new WebSocket(url);
    link.ws = ws;
    ws.onopen = () => {
      if (link.ws !== ws) return;
      link.open = true;
      link.lastMsgMs = performance.now();  // the silence clock starts at the open
      link.loopLost = null;
      render();
    };
    ws.onclose = (ev) => {
      if (link.ws !== ws) return;  // an old socket we already replaced
      const why = ev.code === 1008 ? `stream refused the token (${ev.reason || "policy violation"})`
        : `stream closed (code ${ev.code}${ev.reason ? ", " + ev.reason : ""})`;
      retry(why);
    };
    ws.onmessage = (m) => {
      if (link.ws !== ws) return;
      const receivedMs = LATENCY_PROBE ? performance.timeOrigin + performance.now() : 0;
      const msg = JSON.parse(m.data);
      link.lastMsgMs = performance.now();
      if (msg.type === "hello") {
        link.role = msg.role;
        link.replayStatus = msg.replay ? msg.replay.status : null;
        link.backoffMs = RECONNECT_MIN_MS;  // a real answer: the next drop starts the back-off again
        link.attempts = 0;
      } else if (msg.type === "link") {
        link.heartbeatSeen = true;
        link.loopLost = msg.loop === "lost" ? (msg.reason || "loop lost") : null;
      } else if (msg.type === "trial") {
        link.trialActive = !!msg.active;
      } else if (msg.type === "event" && msg.kind === "replay") {
        link.replayStatus = msg.label;
      }
      onMessage(msg);
      if (LATENCY_PROBE && msg.type === "frame") probeFrame(msg, receivedMs);
      if (link.lost !== null) render();  // recovered: show it at once, not at the next check
    };
  }

  setInterval(() => {
    render();
    // A socket that stays open but says nothing (hung server, dead proxy): drop it and dial again.
    const silentMs = performance.now() - link.lastMsgMs;
    if (link.open && !quiet() && silentMs > LINK_SILENT_RECONNECT_MS) {
      retry(`no message from the stream for ${(silentMs / 1e3).toFixed(1)} s`);
    }
  }, LINK_CHECK_MS);
  connect();
  render();
  return link;
}
