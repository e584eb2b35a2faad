// WS /api/stream for the static pages: connects with the page's token, shows the link state in the
// element with id "link", reconnects after 1 s, and hands every parsed message to onMessage.
"use strict";
function openStream(token, onMessage) {
  const link = document.getElementById("link");
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/stream?token=${encodeURIComponent(token)}`);
  ws.onopen = () => { link.textContent = "stream: connected"; link.className = "badge ok"; };
  ws.onclose = () => {
    link.textContent = "stream: reconnecting"; link.className = "badge bad";
    setTimeout(() => openStream(token, onMessage), 1000);
  };
  ws.onmessage = (m) => onMessage(JSON.parse(m.data));
}
