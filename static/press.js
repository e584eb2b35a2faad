// Membrane press page: "Membrane detected" from a button, the keyboard or a USB foot pedal that
// presents as one, sent as POST /api/press with the operator token from ?token=...; the answer
// (press number, loop time, depth unless blinded) or the refusal with its reason is shown at once.
// A page of our own beside the viser console: viser applies messages only at the start of a WebGL
// frame, and without a GPU a frame takes 50-100 ms, so its acknowledgement can show late; here the
// answer goes straight into the DOM.
"use strict";
const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const PRESS_KEYS = new Set(["Space", "Enter", "NumpadEnter", "PageDown"]);
const PRESS_DEBOUNCE_MS = 250;  // as the console's PRESS_DEBOUNCE_S (console/app.py): a bouncing pedal is one press
const POLL_MS = 500;

let lastPressMs = -Infinity;
let pending = 0;

function showResult(text, kind) {
  const el = $("press-result");
  el.textContent = text;
  el.className = "press-result " + (kind || "");
}

async function press() {
  const now = performance.now();
  if (now - lastPressMs < PRESS_DEBOUNCE_MS) return;
  lastPressMs = now;
  const mine = ++pending;
  showResult("Press sent, waiting for the backend …", "pending");
  const a = await postCommand(token, "/api/press");
  if (mine !== pending) return;  // a later press is in flight: its answer is the one to show
  if (a.ok) {
    const p = a.data;
    const depth = p.tip_depth_m === null || p.tip_depth_m === undefined ? ""
      : ` at needle depth ${(p.tip_depth_m * 1e3).toFixed(2)} mm`;
    showResult(`Press #${p.press_id} acknowledged${depth} (loop time ${p.loop_time_s.toFixed(3)} s)`, "done");
  } else if (a.status === 401) {
    showResult("Press NOT recorded: token missing or invalid (open this page with ?token=<operator token>)", "bad");
  } else {
    showResult(`Press NOT recorded: HTTP ${a.status || "– (no answer)"}: ${a.reason}`, "bad");
  }
}

document.addEventListener("keydown", (e) => {
  if (!PRESS_KEYS.has(e.code) || e.repeat || e.ctrlKey || e.altKey || e.metaKey) return;
  if (e.target && e.target.id === "estop") return;  // Enter/Space on the focused E-stop is the E-stop
  e.preventDefault();  // no click on a focused button, no page scroll: one key, one press
  press();
}, true);
$("press").addEventListener("click", (e) => { if (e.detail !== 0) press(); });  // keyboard "clicks" come via keydown

async function pollHealthBadge() {
  const hb = await pollHealth(link);
  $("health").textContent = "health: " + (hb ? hb.status : "unreachable");
  $("health").className = "badge " + (hb && hb.status === "ok" ? "ok" : "bad");
}

mountEstop(token, $("estop"), $("estop-result"));
const link = openStream(token, () => {});
pollEvery(POLL_MS, pollHealthBadge);
