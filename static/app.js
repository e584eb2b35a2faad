// Status page: reads GET /api/health, GET /api/state and WS /api/stream (same schema as the console,
// see GET /api/schema) and has the E-stop (POST /api/estop). The token comes from ?token=... in the
// page URL (operator or supervisor).
"use strict";
const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const mm = (m) => (m === null || m === undefined ? "— (blinded)" : (m * 1e3).toFixed(2) + " mm");
const mN = (n) => (n * 1e3).toFixed(0) + " mN";
const ms = (x) => x.toFixed(2) + " ms";
const POLL_MS = 500;

function showError(text) { const e = $("error"); e.hidden = !text; e.textContent = text || ""; }

const safety = new SafetyView((v) => {
  $("safety").textContent = v.latched ? v.describe() + " · acknowledge on the supervisor page" : v.describe();
  $("safety").className = v.latched ? "alarm" : "";
});

function renderSample(s) {
  $("depth").textContent = mm(s.tip_depth_m);
  $("phase").textContent = s.phase;
  $("tip").textContent = mN(s.tip_force_n);
  $("shaft").textContent = mN(s.shaft_force_n);
  $("hand").textContent = s.hand_force_n.toFixed(2) + " N";
  $("mode").textContent = `${s.mode}, α = ${s.alpha}× (hand feels α × tip force)`;
  safety.fromFrame(s);
}

function renderLoop(l) {
  $("loop_time").textContent = l.loop_time_s.toFixed(2) + " s";
  $("steps").textContent = `${l.steps_run} / ${l.steps_due} steps`;
  $("lag").textContent = `${ms(l.lag_ms_p50)} / ${ms(l.lag_ms_p99)} / ${ms(l.lag_ms_max)}`;
  $("cost").textContent = `${l.step_us_median.toFixed(1)} µs / ${l.step_us_p99.toFixed(1)} µs`;
  $("overruns").textContent = `${l.overruns} steps (longest streak ${l.longest_overrun_streak} steps)`;
}

function addEvent(ev) {
  const li = document.createElement("li");
  li.className = ev.priority ? "prio-" + ev.priority : "";
  li.textContent = `t=${ev.t_s.toFixed(3)} s · ${ev.kind} ${ev.label} · depth ${mm(ev.tip_depth_m)} · ${ev.message}`;
  const list = $("events");
  list.prepend(li);
  while (list.children.length > 50) list.lastChild.remove();
}

async function pollHealthBadge() {
  const hb = await pollHealth(link);
  $("health").textContent = "health: " + (hb ? hb.status : "unreachable");
  $("health").className = "badge " + (hb && hb.status === "ok" ? "ok" : "bad");
}

async function pollState() {
  try {
    const r = await getWithTimeout(token, "/api/state");
    if (r.status === 401) { showError("Token missing or invalid: open this page with ?token=<operator token>."); return; }
    const st = await r.json();
    renderLoop(st.loop);
    safety.fromState(st);
    showError("");
  } catch (err) { /* the health badge and the link state say so */ }
}

function onMessage(msg) {
  if (msg.type === "frame") renderSample(msg.last);
  else if (msg.type === "event") { addEvent(msg); safety.fromEvent(msg); }
}

// The supervisor page (blinded trials, alarm acknowledge) needs the supervisor token; pass on the one given here.
$("supervisor-link").href = "supervisor.html?token=" + encodeURIComponent(token);
mountEstop(token, $("estop"), $("estop-result"));
const link = openStream(token, onMessage);
pollEvery(POLL_MS, pollHealthBadge);
pollEvery(POLL_MS, pollState);
