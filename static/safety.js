// Safety controls shared by the static pages: the E-stop button (POST /api/estop), the command call
// that reports an answer or its refusal in words (HTTP status + the API's `detail`), the health poll
// that feeds the link state (stream.js), and the safety/alarm summary both pages show.
"use strict";

const COMMAND_TIMEOUT_MS = 5000;  // the API itself gives up waiting for the loop after 2 s (503)
const HEALTH_TIMEOUT_MS = 1500;

function reasonOf(data, fallback) {
  const detail = data && data.detail !== undefined ? data.detail : fallback;
  return typeof detail === "string" ? detail : JSON.stringify(detail);
}

// POST `path` with the bearer token. Resolves {ok, status, data, reason}; never throws
// (status 0 = no HTTP answer at all).
async function postCommand(token, path) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), COMMAND_TIMEOUT_MS);
  try {
    const r = await fetch(path, { method: "POST", headers: { Authorization: "Bearer " + token }, signal: ctl.signal });
    let data = null;
    try { data = await r.json(); } catch (_) { data = null; }
    return { ok: r.ok, status: r.status, data, reason: r.ok ? "" : reasonOf(data, r.statusText) };
  } catch (err) {
    const reason = err.name === "AbortError" ? `no answer within ${(COMMAND_TIMEOUT_MS / 1e3).toFixed(1)} s`
      : `no answer from the API (${err.message})`;
    return { ok: false, status: 0, data: null, reason };
  } finally {
    clearTimeout(timer);
  }
}

// GET with the bearer token and a deadline (a hung request would stop a pollEvery loop).
async function getWithTimeout(token, path, timeoutMs = HEALTH_TIMEOUT_MS) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  try {
    return await fetch(path, { headers: { Authorization: "Bearer " + token }, signal: ctl.signal });
  } finally {
    clearTimeout(timer);
  }
}

// One line of the top bar; its box is fixed by the CSS, long text is cut with an ellipsis (title = all).
function setLine(el, text, kind) {
  el.textContent = text;
  el.title = text;
  el.className = "bar-line " + (kind || "");
}

// Wire the E-stop button: every click sends one POST /api/estop (never disabled, never debounced:
// a second press must go out even if the first is still waiting), the newest answer is shown.
function mountEstop(token, button, result) {
  let sent = 0;
  button.addEventListener("click", async () => {
    const mine = ++sent;
    setLine(result, "E-stop sent, waiting for the loop …", "pending");
    const a = await postCommand(token, "/api/estop");
    if (mine !== sent) return;  // a later press is in flight: its answer is the one to show
    if (a.ok) setLine(result, `E-stop latched at loop time ${a.data.event.t_s.toFixed(3)} s`, "latched");
    else setLine(result, `E-stop FAILED: HTTP ${a.status || "– (no answer)"}: ${a.reason}`, "bad");
  });
}

// Run `fn` (async) now and again `periodMs` after each run ends: a slow answer never piles up requests.
function pollEvery(periodMs, fn) {
  const run = async () => {
    try { await fn(); } finally { setTimeout(run, periodMs); }
  };
  run();
}

// GET /api/health (no token) and tell the link state; also returns the body (or null).
async function pollHealth(link) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), HEALTH_TIMEOUT_MS);
  try {
    const r = await fetch("/api/health", { signal: ctl.signal });
    const hb = await r.json();
    if (hb.status === "ok") link.report(true, null);
    else link.report(false, `health ${hb.status}: loop heartbeat ${hb.heartbeat_age_s.toFixed(2)} s old`
      + (hb.loop_running ? "" : ", loop not running"));
    return hb;
  } catch (err) {
    link.report(false, err.name === "AbortError"
      ? `/api/health did not answer within ${(HEALTH_TIMEOUT_MS / 1e3).toFixed(1)} s` : "/api/health unreachable");
    return null;
  } finally {
    clearTimeout(timer);
  }
}

// Safety as the page knows it, newest loop time wins: frames (safety state, 30 Hz), GET /api/state
// (state, alarm name and message) and alarm/estop/alarm_ack events (priority, prompt updates).
class SafetyView {
  constructor(onChange) {
    this.onChange = onChange;
    this.t_s = -Infinity;
    this.state = null;        // "normal" | "stopping" | "safe"; null = not known yet
    this.alarm = null;        // latched alarm code name
    this.message = null;
    this.priorities = {};     // alarm name -> "high" | "medium" | "low", from events
  }

  get latched() { return this.state !== null && this.state !== "normal"; }
  get priority() { return this.alarm ? this.priorities[this.alarm] || null : null; }

  update(t_s, state, alarm, message) {
    if (t_s < this.t_s) return;  // older than what is shown
    this.t_s = t_s;
    if (state !== undefined) this.state = state;
    if (this.state === "normal") { this.alarm = null; this.message = null; }
    else {
      if (alarm) this.alarm = alarm;
      if (message) this.message = message;
    }
    this.onChange(this);
  }

  fromFrame(last) { this.update(last.t_s, last.safety); }

  fromState(st) { this.update(st.loop_time_s, st.safety.state, st.safety.alarm, st.safety.alarm_message); }

  fromEvent(ev) {
    if ((ev.kind === "alarm" || ev.kind === "estop") && ev.priority) this.priorities[ev.label] = ev.priority;
    // An e-stop always latches; other alarms may be limit warnings that do not (frames/state tell).
    if (ev.kind === "estop") this.update(ev.t_s, this.latched ? this.state : "stopping", ev.label, ev.message);
    else if (ev.kind === "alarm_ack") this.update(ev.t_s, "normal");
    else this.onChange(this);
  }

  // "ESTOP · high priority · emergency stop pressed · safety safe"
  describe() {
    if (this.state === null) return "safety: not known yet";
    if (!this.latched) return "no alarm latched · safety normal";
    return [this.alarm || "alarm (name not known yet)", this.priority ? this.priority + " priority" : "priority not known",
            this.message || "", "safety " + this.state].filter((x) => x).join(" · ");
  }
}
