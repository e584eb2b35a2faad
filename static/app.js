// Status page: reads GET /api/health, GET /api/state and WS /api/stream (same schema as the console,
// see GET /api/schema). The token comes from ?token=... in the page URL.
"use strict";
const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const mm = (m) => (m === null || m === undefined ? "— (blinded)" : (m * 1e3).toFixed(2) + " mm");
const mN = (n) => (n * 1e3).toFixed(0) + " mN";
const ms = (x) => x.toFixed(2) + " ms";

function showError(text) { const e = $("error"); e.hidden = !text; e.textContent = text || ""; }

function renderSample(s) {
  $("depth").textContent = mm(s.tip_depth_m);
  $("phase").textContent = s.phase;
  $("tip").textContent = mN(s.tip_force_n);
  $("shaft").textContent = mN(s.shaft_force_n);
  $("hand").textContent = s.hand_force_n.toFixed(2) + " N";
  $("mode").textContent = `${s.mode}, α = ${s.alpha}`;
  $("safety").textContent = s.safety;
}

function renderLoop(l) {
  $("loop_time").textContent = l.loop_time_s.toFixed(2) + " s";
  $("steps").textContent = `${l.steps_run} / ${l.steps_due}`;
  $("lag").textContent = `${ms(l.lag_ms_p50)} / ${ms(l.lag_ms_p99)} / ${ms(l.lag_ms_max)}`;
  $("cost").textContent = `${l.step_us_median.toFixed(1)} µs / ${l.step_us_p99.toFixed(1)} µs`;
  $("overruns").textContent = `${l.overruns} (${l.longest_overrun_streak})`;
}

function addEvent(ev) {
  const li = document.createElement("li");
  li.className = ev.priority ? "prio-" + ev.priority : "";
  li.textContent = `t=${ev.t_s.toFixed(3)} s · ${ev.kind} ${ev.label} · depth ${mm(ev.tip_depth_m)} · ${ev.message}`;
  const list = $("events");
  list.prepend(li);
  while (list.children.length > 50) list.lastChild.remove();
}

async function poll() {
  try {
    const h = await fetch("/api/health");
    const hb = await h.json();
    $("health").textContent = "health: " + hb.status;
    $("health").className = "badge " + (hb.status === "ok" ? "ok" : "bad");
    const r = await fetch("/api/state", { headers: { Authorization: "Bearer " + token } });
    if (r.status === 401) { showError("Token missing or invalid: open this page with ?token=<operator token>."); return; }
    const st = await r.json();
    renderLoop(st.loop);
    showError("");
  } catch (err) {
    $("health").textContent = "health: unreachable";
    $("health").className = "badge bad";
  }
}

function onMessage(msg) {
  if (msg.type === "frame") renderSample(msg.last);
  else if (msg.type === "event") addEvent(msg);
}

// The supervisor page (blinded trials) needs the supervisor token; pass on the one given here.
$("supervisor-link").href = "supervisor.html?token=" + encodeURIComponent(token);
poll();
setInterval(poll, 1000);
openStream(token, onMessage);
